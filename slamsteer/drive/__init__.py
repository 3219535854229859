"""Closed-loop driving: episodes from a town's road graph, the control loop (render -> controller
-> bicycle), the lane metrics. The only layer that imports both the simulator and the learned
controller (DESIGN.md section 6). The studies call :func:`run_episodes`."""

from slamsteer.drive.api import DriveResult, run_episodes
from slamsteer.drive.config import DriveConfig
from slamsteer.drive.controllers import REFERENCES, load_controller
from slamsteer.drive.episodes import Episode, make_episodes

__all__ = [
    "REFERENCES",
    "DriveConfig",
    "DriveResult",
    "Episode",
    "load_controller",
    "make_episodes",
    "run_episodes",
]
