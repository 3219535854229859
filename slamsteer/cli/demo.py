"""CLI commands of this stage (filled in by its issue)."""

from slamsteer.cli.app import app  # noqa: F401
