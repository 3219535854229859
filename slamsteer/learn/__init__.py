"""slamsteer.learn"""
