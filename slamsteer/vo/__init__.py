"""slamsteer.vo"""
