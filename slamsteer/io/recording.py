"""The files of a run folder besides its images and calibration: ``meta.json`` and the
ground-truth poses (DESIGN.md section 5). One reader each, for the sequence reader, the labels
stage and the recorder's resume check.

Ground truth is ``world_from_cam`` of the left camera, (N, 4, 4) float64, KITTI format (12
numbers a line); it is for metrics and analysis only.
"""

from __future__ import annotations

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
