"""slamsteer.labels"""
