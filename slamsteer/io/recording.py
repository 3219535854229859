"""The files of a run folder besides its images and calibration: ``meta.json``, the
ground-truth poses and ``gt/vehicle.csv`` (DESIGN.md section 5). One reader each, for the
sequence reader, the labels stages, the demo and the recorder's resume check.

Ground truth is ``world_from_cam`` of the left camera, (N, 4, 4) float64, KITTI format (12
numbers a line); it is for metrics and analysis only.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from slamsteer.errors import UserError
from slamsteer.io.poses import read_kitti_poses


def read_meta(run_dir: str | Path) -> dict:
    """``RUN/meta.json`` as a dict; {} when the run has none (KITTI folders). A file that is not
    valid JSON is a one-line UserError naming it."""
    path = Path(run_dir) / "meta.json"
    if not path.is_file():
        return {}
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise UserError(f"{path}: not valid JSON ({exc.msg})") from None
    if not isinstance(meta, dict):
        raise UserError(f"{path}: expected a JSON object, got {type(meta).__name__}")
    return meta


def read_gt_poses(path: str | Path, count: int) -> np.ndarray | None:
    """(count, 4, 4) ground-truth ``world_from_cam`` of the left camera from the KITTI poses file
    ``path``; None when there is no such file; UserError when it holds another number of poses."""
    path = Path(path)
    if not path.is_file():
        return None
    poses = read_kitti_poses(path)
    if len(poses) != count:
        raise UserError(f"{path}: {len(poses)} poses for {count} frames")
    return poses


def read_vehicle_column(run_dir: str | Path, column: str, count: int | None = None):
    """Column ``column`` of ``RUN/gt/vehicle.csv`` (the simulator's per-frame truth: x, y, yaw
    of the rear axle in m / rad, speed, steering_rad, lateral_offset_m, route_s_m) by frame.

    ``count`` given: a (count,) float64 array indexed by the ``frame`` column, NaN for frames
    the file lacks; else the values in file order. None when the file or the column is absent;
    UserError (naming the file) when a row is not numeric or ``frame`` is missing."""
    path = Path(run_dir) / "gt" / "vehicle.csv"
    if not path.is_file():
        return None
    with open(path, newline="") as handle:
        reader = csv.DictReader(handle)
        names = reader.fieldnames or []
        if column not in names:
            return None
        if "frame" not in names:
            raise UserError(f"{path}: needs a 'frame' column")
        frames, values = [], []
        for row in reader:
            try:
                frames.append(int(row["frame"]))
                values.append(float(row[column]))
            except (TypeError, ValueError):
                raise UserError(f"{path}: row {row} is not numeric") from None
    if count is None:
        return np.asarray(values, np.float64)
    out = np.full(count, np.nan)
    for frame, value in zip(frames, values):
        if 0 <= frame < count:
            out[frame] = value
    return out
