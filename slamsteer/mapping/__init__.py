"""slamsteer.mapping"""
