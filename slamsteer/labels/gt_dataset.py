"""``slamsteer labels-gt``: a labels dataset from recordings' ground truth, without any map.

The oracle's data (DESIGN.md section 3: the same network on the simulator's true steering, in any
weather). The layout and Parquet schema are those of :mod:`slamsteer.labels.dataset`, made from
each run's ``gt/`` files alone:

- ``steering_rad`` = ``gt_steering_rad`` = the true steering angle of ``gt/vehicle.csv`` (rad,
  positive LEFT);
- ``dy`` = ``gt_dy`` = the label geometry of the labels stage (fixed-dx pairs, local frame of
  motion, rear axle where the run has a camera rig) on the run's ground-truth poses against the
  run's own path (metres, positive LEFT), so ``lateral_to_reference_m`` is 0;
- ``command`` from the heading change of the run's true path, i.e. of the route it drove;
- ``route_s`` = the true distance along the route (``gt/vehicle.csv`` ``route_s_m``; without that
  column, the run's start ``meta.json`` ``route.start_s_m`` plus its path length), modulo the
  route length for closed routes: the same blocks of road for every run;
- ``status`` "ground_truth"; ``is_reference`` true for the first run given.

Ground truth never reaches the VO labels this way: this is a separate dataset, and only the
oracle's and gt_labels' configs read ground-truth columns.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from slamsteer.errors import UserError
from slamsteer.io.atomic import write_json
from slamsteer.labels.command import COMMANDS
from slamsteer.labels.config import LabelConfig
from slamsteer.labels.dataset import (
    _prepare_out,
    _run_meta,
    _write_parquet,
    label_points,
    write_images,
)
from slamsteer.labels.label import label_run, make_reference
from slamsteer.labels.local import move_to_point
from slamsteer.paths import estimate_ground_plane
from slamsteer.labels.mapfolder import read_gt_steering


def _gt_poses(run: Path) -> np.ndarray:
    from slamsteer.io.poses import read_kitti_poses

    path = run / "gt" / "poses.txt"
    if not (run / "gt").is_dir():
        raise UserError(f"{run}: no gt/ folder (ground truth); labels-gt needs a simulator run")
    if not path.is_file() or not (run / "gt" / "vehicle.csv").is_file():
        raise UserError(f"{run}/gt: needs poses.txt and vehicle.csv")
    return read_kitti_poses(path)


def _gt_route_s(run: Path, count: int) -> np.ndarray | None:
    """(count,) ``route_s_m`` of ``gt/vehicle.csv`` (m along the route; NaN for missing frames),
    or None when the file has no such column."""
    import csv

    with open(run / "gt" / "vehicle.csv", newline="") as handle:
        reader = csv.DictReader(handle)
        if not reader.fieldnames or "route_s_m" not in reader.fieldnames:
            return None
        out = np.full(count, np.nan)
        for row in reader:
            try:
                frame, value = int(row["frame"]), float(row["route_s_m"])
            except (TypeError, ValueError):
                raise UserError(f"{run}/gt/vehicle.csv: row {row} is not numeric") from None
            if 0 <= frame < count:
                out[frame] = value
    return out


def build_gt_dataset(
    runs: list[str | os.PathLike],
    out_dir: str | os.PathLike,
    config: LabelConfig | None = None,
    overwrite: bool = False,
    progress: bool | None = None,
) -> dict:
    """Label ``runs`` from their ground truth and write the dataset (module docstring).

    Every run is checked before anything is written: a run without ``gt/`` is a UserError and
    leaves ``out_dir`` as it was. Returns the report (also ``report.json``).
    """
    import sys

    config = (config or LabelConfig()).model_copy(update={"repeated_poses": "keep"})
    progress = sys.stderr.isatty() if progress is None else progress
    t0 = time.perf_counter()
    paths = [Path(r) for r in runs]
    names = [p.name for p in paths]
    if len(set(names)) != len(names):
        raise UserError("labels-gt: two runs with the same folder name")
    for p in paths:
        if not p.is_dir():
            raise UserError(f"{p}: no such run folder")
    poses = {p.name: _gt_poses(p) for p in paths}
    steer = {p.name: read_gt_steering(p, len(poses[p.name])) for p in paths}
    metas = {p.name: _run_meta(p, len(poses[p.name])) for p in paths}
    points, forward = label_points(metas, config)
    traj = {n: poses[n] if points[n] is None else move_to_point(poses[n], points[n]) for n in names}
    labels = {}
    for n in names:  # every run against its own path; the plane from its own poses
        plane = estimate_ground_plane([traj[n]])
        ref = make_reference(n, traj[n], plane, None, config, forward.get(n))
        labels[n] = label_run(n, traj[n], plane, ref, config, None, forward.get(n))
    _prepare_out(Path(out_dir), overwrite)
    out_dir = Path(out_dir)

    columns: dict[str, list] = {
        k: []
        for k in (
            "run",
            "frame",
            "timestamp",
            "image",
            "image_index",
            "dx",
            "dy",
            "steering_rad",
            "command",
            "command_id",
            "heading_change_rad",
            "lateral_to_reference_m",
            "route_s",
            "status",
            "is_reference",
            "weather",
            "gt_dy",
            "gt_steering_rad",
        )
    }
    per_run = {}
    for i, (p, n) in enumerate(zip(paths, names)):
        lab, (meta, times) = labels[n], metas[n]
        st = steer[n][lab.frames]
        good = np.isfinite(st)
        frames = lab.frames[good]
        m = len(frames)
        route = meta.get("route", {}) or {}
        true_s = _gt_route_s(p, len(poses[n]))
        if true_s is not None:
            route_s = true_s[frames]
        else:
            route_s = lab.route_s[good] + float(route.get("start_s_m", 0.0) or 0.0)
        if route.get("closed") and route.get("length_m"):
            route_s = np.mod(route_s, float(route["length_m"]))
        dy = lab.dy[good]
        weather = str(meta.get("weather", "unknown"))
        image_paths = write_images(n, p, frames, out_dir, config, progress) if m else []
        columns["run"] += [n] * m
        columns["frame"] += frames.astype(np.int64).tolist()
        columns["timestamp"] += (
            times[frames] if times is not None else np.full(m, np.nan)
        ).tolist()
        columns["image"] += image_paths
        columns["image_index"] += list(range(m))
        columns["dx"] += lab.dx[good].tolist()
        columns["dy"] += dy.tolist()
        columns["steering_rad"] += st[good].tolist()
        columns["command"] += [COMMANDS[c] for c in lab.command[good]]
        columns["command_id"] += lab.command[good].astype(np.int64).tolist()
        columns["heading_change_rad"] += lab.heading_change_rad[good].tolist()
        columns["lateral_to_reference_m"] += [0.0] * m
        columns["route_s"] += route_s.tolist()
        columns["status"] += ["ground_truth"] * m
        columns["is_reference"] += [i == 0] * m
        columns["weather"] += [weather] * m
        columns["gt_dy"] += dy.tolist()
        columns["gt_steering_rad"] += st[good].tolist()
        per_run[n] = {
            "path": str(p.resolve()),
            "frames": len(poses[n]),
            "labelled": m,
            "dropped": {**lab.dropped, "no_true_steering": int((~good).sum())},
            "weather": weather,
        }
    _write_parquet(out_dir / "labels.parquet", columns)
    report = {
        "source": "ground truth (labels-gt)",
        "runs": names,
        "reference_run": names[0],
        "alpha": config.steering_alpha(),
        "weathers": sorted({v["weather"] for v in per_run.values()}),
        "frames_total": int(sum(len(v) for v in poses.values())),
        "frames_labelled": len(columns["run"]),
        "per_run": per_run,
        "timing_s": {"total": time.perf_counter() - t0},
    }
    write_json(out_dir / "report.json", report)
    config.save(out_dir / "config.yaml")
    return report
