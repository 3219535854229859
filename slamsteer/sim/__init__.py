"""slamsteer.sim"""
