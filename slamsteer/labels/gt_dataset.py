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

Runs recorded with noise injection (``slamsteer record --noise-share``; ``gt/vehicle.csv`` then
has ``autopilot_steering_rad`` and ``perturbation_rad`` beside the executed ``steering_rad``):

- ``steering_rad`` = ``gt_steering_rad`` = the autopilot's CLEAN command
  (``autopilot_steering_rad``), the correction an expert makes from the perturbed state; the
  executed angle (clean + perturbation) would teach the noise. The executed angle and the
  perturbation are kept as the extra columns ``executed_steering_rad`` and
  ``perturbation_rad`` (rad, positive LEFT; written only when some run has noise);
- ``dy`` = ``gt_dy`` is NaN (null) on every perturbed frame and every frame whose path AHEAD
  (``dx_m`` plus ``max_gap_m``, measured along the true path: where the label's target point
  lies) touches a perturbed frame: the own path there bends with the perturbation, so it is the
  geometry of the noise, not of a recovery. The frames after a stretch keep their dy: their
  path ahead is the autopilot's recovery, the label a recovery policy needs (the path behind
  only sets the frame of motion, the car's true motion there as at drive time). Trainers drop
  non-finite targets, so a ``dy`` model simply skips them; ``report.json`` counts them per run
  (``dy_masked_by_noise``). The oracle (``training/oracle.yaml``) trains on
  ``gt_steering_rad`` and keeps every frame.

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
from slamsteer.io.recording import read_gt_poses, read_vehicle_column
from slamsteer.io.sequence import open_sequence
from slamsteer.labels.command import COMMANDS
from slamsteer.labels.config import LabelConfig
from slamsteer.labels.dataset import (
    LABEL_COLUMNS,
    _prepare_out,
    _run_meta,
    _write_parquet,
    label_points,
    write_images,
)
from slamsteer.labels.label import label_run, make_reference
from slamsteer.labels.local import move_to_point
from slamsteer.labels.mapfolder import read_gt_steering
from slamsteer.paths import estimate_ground_plane


def _gt_poses(run: Path) -> np.ndarray:
    """(N, 4, 4) ground-truth ``world_from_cam`` of a simulator run (one per left image)."""
    if not (run / "gt").is_dir():
        raise UserError(f"{run}: no gt/ folder (ground truth); labels-gt needs a simulator run")
    if not (run / "gt" / "poses.txt").is_file() or not (run / "gt" / "vehicle.csv").is_file():
        raise UserError(f"{run}/gt: needs poses.txt and vehicle.csv")
    return read_gt_poses(run / "gt" / "poses.txt", len(open_sequence(run)))


#: Extra columns of a dataset with noise-injected runs (rad, positive left; module docstring).
NOISE_COLUMNS = ("executed_steering_rad", "perturbation_rad")


def noise_window(
    world_from_cam: np.ndarray,
    perturbation: np.ndarray,
    reach_m: float,
    behind_m: float | None = None,
) -> np.ndarray:
    """(N,) bool: frames that have a frame whose ``perturbation`` (N,) rad is non-zero (NaN
    counts as zero) within ``reach_m`` metres AHEAD of them, or within ``behind_m`` metres
    behind them (None: ``reach_m``, a symmetric window), along the path of the poses (N, 4, 4)
    camera positions. A perturbed frame itself is always in."""
    xyz = np.asarray(world_from_cam, dtype=np.float64)[:, :3, 3]
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))])
    hit = np.nan_to_num(np.asarray(perturbation, dtype=np.float64)) != 0.0
    if not hit.any():
        return np.zeros(len(along), dtype=bool)
    behind_m = reach_m if behind_m is None else behind_m
    s_hit = along[hit]
    i = np.searchsorted(s_hit, along)
    # the nearest perturbed frame at or ahead (s_hit >= along) and the nearest one behind
    ahead = s_hit[np.clip(i, 0, len(s_hit) - 1)] - along
    ahead = np.where(i < len(s_hit), ahead, np.inf)
    back = along - s_hit[np.clip(i - 1, 0, len(s_hit) - 1)]
    back = np.where(i > 0, back, np.inf)
    return hit | (ahead <= reach_m) | (back <= behind_m)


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
    clean = {
        p.name: read_vehicle_column(p, "autopilot_steering_rad", len(poses[p.name])) for p in paths
    }
    added = {p.name: read_vehicle_column(p, "perturbation_rad", len(poses[p.name])) for p in paths}
    noisy = any(c is not None for c in clean.values())
    for p in paths:
        if (clean[p.name] is None) != (added[p.name] is None):
            raise UserError(
                f"{p}/gt/vehicle.csv: has only one of autopilot_steering_rad and perturbation_rad"
            )
    points, forward = label_points(metas, config)
    traj = {n: poses[n] if points[n] is None else move_to_point(poses[n], points[n]) for n in names}
    labels = {}
    for n in names:  # every run against its own path; the plane from its own poses
        plane = estimate_ground_plane([traj[n]])
        ref = make_reference(n, traj[n], plane, None, config, forward.get(n))
        labels[n] = label_run(n, traj[n], plane, ref, config, None, forward.get(n))
    if not any(len(lab) for lab in labels.values()):
        dropped: dict[str, int] = {}
        for lab in labels.values():
            for reason, count in lab.dropped.items():
                dropped[reason] = dropped.get(reason, 0) + count
        reasons = ", ".join(f"{k} {v}" for k, v in dropped.items() if v)
        raise UserError(
            f"labels-gt: no frame of {', '.join(names)} could be labelled ({reasons}); a pose "
            f"dx = {config.dx_m:g} m behind and ahead within max_gap_m = {config.max_gap_m:g} m "
            "is needed: record at a higher frame rate or raise --dx"
        )
    _prepare_out(Path(out_dir), overwrite)
    out_dir = Path(out_dir)

    names_out = LABEL_COLUMNS + (NOISE_COLUMNS if noisy else ())
    columns: dict[str, list] = {k: [] for k in names_out}
    per_run = {}
    for i, (p, n) in enumerate(zip(paths, names)):
        lab, (meta, times) = labels[n], metas[n]
        executed = steer[n][lab.frames]
        st = executed if clean[n] is None else clean[n][lab.frames]
        good = np.isfinite(st)
        frames = lab.frames[good]
        m = len(frames)
        route = meta.get("route", {}) or {}
        true_s = read_vehicle_column(p, "route_s_m", len(poses[n]))
        if true_s is not None:
            route_s = true_s[frames]
        else:
            route_s = lab.route_s[good] + float(route.get("start_s_m", 0.0) or 0.0)
        if route.get("closed") and route.get("length_m"):
            route_s = np.mod(route_s, float(route["length_m"]))
        dy = lab.dy[good]
        masked = 0
        if clean[n] is not None:
            near = noise_window(poses[n], added[n], config.dx_m + config.max_gap_m, 0.0)[frames]
            dy = np.where(near, np.nan, dy)
            masked = int(near.sum())
            columns["executed_steering_rad"] += executed[good].tolist()
            columns["perturbation_rad"] += added[n][frames].tolist()
        elif noisy:
            columns["executed_steering_rad"] += executed[good].tolist()
            columns["perturbation_rad"] += [0.0] * m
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
        if clean[n] is not None:
            per_run[n]["steering_label"] = "autopilot_steering_rad (clean command; noise injected)"
            per_run[n]["dy_masked_by_noise"] = masked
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
