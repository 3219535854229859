"""Reading a map folder (written by ``slamsteer build-map``) and its runs' ground truth.

Layout read here (DESIGN.md section 5): ``MAP/map.json`` = {"version": 1, "runs": [{"name",
"path", "frames", ...}], "reference_run": name or null, ...}; ``MAP/runs/<name>/poses_kitti.txt``
(every frame's world_from_cam of the left camera in the map frame); ``MAP/runs/<name>/status.csv``
(frame, status, inliers). Ground truth (analysis only) is read from the run folder:
``RUN/gt/poses.txt`` and ``RUN/gt/vehicle.csv`` (column ``steering_rad``).
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slamsteer.errors import UserError
from slamsteer.io.poses import read_kitti_poses
from slamsteer.io.recording import read_vehicle_column
from slamsteer.vo.types import TrackStatus

#: The values ``status.csv`` may hold (:class:`~slamsteer.vo.types.TrackStatus`).
STATUSES = tuple(s.value for s in TrackStatus)


@dataclass
class MapRun:
    """One run of a map: ``world_from_cam`` (N, 4, 4) in the map frame, ``status`` (N,) strings,
    ``path`` the run's recording folder."""

    name: str
    path: Path
    world_from_cam: np.ndarray
    status: np.ndarray


@dataclass
class MapFolder:
    path: Path
    runs: dict[str, MapRun]
    reference_run: str | None
    manifest: dict


def read_status(path: Path, count: int, run: str) -> np.ndarray:
    """(count,) status strings of ``status.csv``; all 'tracked' if the file is absent."""
    if not path.is_file():
        return np.full(count, TrackStatus.TRACKED.value, dtype=object)
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    if rows and ("frame" not in rows[0] or "status" not in rows[0]):
        raise UserError(f"{path}: needs columns 'frame' and 'status' (got {', '.join(rows[0])})")
    status = np.full(count, "", dtype=object)
    for row in rows:
        try:
            frame = int(row["frame"])
        except (TypeError, ValueError):
            raise UserError(f"{path}: frame {row['frame']!r} is not an integer") from None
        if not 0 <= frame < count:
            raise UserError(f"{path}: frame {frame} outside the {count} poses of run {run}")
        value = (row["status"] or "").strip()
        if value not in STATUSES:
            raise UserError(
                f"{path}: frame {frame}: status {value!r} is not one of {', '.join(STATUSES)}"
            )
        status[frame] = value
    missing = np.flatnonzero(status == "")
    if len(missing):
        raise UserError(
            f"{path}: no status for frame {int(missing[0])} of run {run} ({len(missing)} missing)"
        )
    return status


def read_map(map_dir: str | Path) -> MapFolder:
    """Read ``map.json`` and every run's poses and status; UserError naming the file and run."""
    map_dir = Path(map_dir)
    manifest_path = map_dir / "map.json"
    if not manifest_path.is_file():
        raise UserError(
            f"{manifest_path}: not found (is {map_dir} a map folder from 'slamsteer build-map'?)"
        )
    try:
        manifest = json.loads(manifest_path.read_text())
    except json.JSONDecodeError as exc:
        raise UserError(f"{manifest_path}: not valid JSON ({exc.msg})") from None
    entries = manifest.get("runs")
    if not isinstance(entries, list) or not entries:
        raise UserError(f"{manifest_path}: key 'runs' must be a non-empty list")
    runs: dict[str, MapRun] = {}
    for entry in entries:
        if not isinstance(entry, dict) or "name" not in entry or "path" not in entry:
            raise UserError(f"{manifest_path}: every entry of 'runs' needs 'name' and 'path'")
        name = str(entry["name"])
        if name in runs:
            raise UserError(f"{manifest_path}: run {name!r} is listed twice")
        poses_path = map_dir / "runs" / name / "poses_kitti.txt"
        if not poses_path.is_file():
            raise UserError(f"{manifest_path}: names run {name!r} but {poses_path} does not exist")
        poses = read_kitti_poses(poses_path)
        frames = entry.get("frames")
        if frames is not None and int(frames) != len(poses):
            raise UserError(
                f"{poses_path}: {len(poses)} poses but map.json says run {name!r} has {frames} "
                "frames"
            )
        status = read_status(map_dir / "runs" / name / "status.csv", len(poses), name)
        run_path = Path(entry["path"])
        if not run_path.is_absolute():
            run_path = (map_dir / run_path).resolve()
        runs[name] = MapRun(name, run_path, poses, status)
    reference = manifest.get("reference_run")
    if reference is not None and reference not in runs:
        raise UserError(
            f"{manifest_path}: reference_run {reference!r} is not among its runs "
            f"({', '.join(runs)})"
        )
    return MapFolder(map_dir, runs, reference, manifest)


def read_gt_steering(run_path: Path, count: int) -> np.ndarray | None:
    """(count,) true steering (rad) from ``RUN/gt/vehicle.csv``, or None without the file.

    Frames missing from the file are NaN here (the caller turns them into nulls)."""
    path = run_path / "gt" / "vehicle.csv"
    if not path.is_file():
        return None
    steering = read_vehicle_column(run_path, "steering_rad", count)
    if steering is None:
        raise UserError(f"{path}: needs columns 'frame' and 'steering_rad'")
    return steering
