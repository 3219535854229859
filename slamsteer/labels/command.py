"""The high-level command (left, straight, right) of a frame, from the trajectory itself.

Self-supervised: the command is the sign of the heading change of the run's own path over the
next ``horizon_m`` metres, thresholded at ``turn_threshold_deg`` (DESIGN.md section 3). Nothing
comes from the simulator. Headings are directions of motion (chords of length ``dx_m``).
"""

from __future__ import annotations

import numpy as np

from slamsteer.labels.local import signed_angle
from slamsteer.paths import ArcPath

#: Command names by index (the order of the one-hot vector).
COMMANDS = ("left", "straight", "right")
LEFT, STRAIGHT, RIGHT = 0, 1, 2


def heading_change(path: ArcPath, s: np.ndarray, dx_m: float, horizon_m: float) -> np.ndarray:
    """(M,) counter-clockwise change (rad) of the direction of motion from path length ``s`` to
    ``s + horizon_m`` (clipped to the path's end); direction = chord over the preceding ``dx_m``."""
    s = np.asarray(s, dtype=np.float64)
    future = np.minimum(s + horizon_m, path.length)
    now_dir = path.at(s) - path.at(np.maximum(s - dx_m, 0.0))
    fut_dir = path.at(future) - path.at(np.maximum(future - dx_m, 0.0))
    return signed_angle(now_dir, fut_dir)


def commands_from_heading(change_rad: np.ndarray, turn_threshold_deg: float) -> np.ndarray:
    """(M,) int8 command index: LEFT above +threshold, RIGHT below -threshold, else STRAIGHT."""
    thr = np.radians(turn_threshold_deg)
    out = np.full(len(change_rad), STRAIGHT, dtype=np.int8)
    out[change_rad > thr] = LEFT
    out[change_rad < -thr] = RIGHT
    return out


def commands_along(
    xy: np.ndarray, dx_m: float, horizon_m: float, turn_threshold_deg: float
) -> np.ndarray:
    """(N,) int8 command of every point of a path ``xy`` (N, 2) metres in a plane (a route's
    lane centre, a recorded rear-axle path) by the rule above, evaluated at each point."""
    path = ArcPath.from_xy(np.asarray(xy, dtype=np.float64))
    return commands_from_heading(heading_change(path, path.s, dx_m, horizon_m), turn_threshold_deg)
