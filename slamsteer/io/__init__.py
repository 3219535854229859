"""Readers and writers of the formats on disk (DESIGN.md section 5). Below everything but
geometry."""
