"""The labels runner: a map folder in, a training dataset out.

``DATASET/`` holds (DESIGN.md section 5):

- ``labels.parquet``: a row per labelled frame, columns ``run, frame, timestamp, image,
  image_index, dx, dy, steering_rad, command, command_id, heading_change_rad,
  lateral_to_reference_m, route_s, status, is_reference, weather, gt_dy, gt_steering_rad``.
  ``image`` is the PNG path relative to the dataset; ``image_index`` the row of the same image in
  ``images/<run>.npy``. ``gt_*`` are for analysis only and null (never NaN) without ground truth.
  Frames whose status is lost, that lack a pose dx behind/ahead, or (other runs) that are off the
  reference path get no row; ``report.json`` counts them per reason.
- ``images/<run>/%06d.png`` 128x128 RGB (cv2.INTER_AREA from the left image), and
  ``images/<run>.npy`` the same images as one uint8 (M, 128, 128, 3) stack in row order, for
  ``np.load(..., mmap_mode="r")``;
- ``report.json``, ``report.png`` (label quality vs ground truth, dx sweep), ``config.yaml``.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from slamsteer.errors import UserError
from slamsteer.io.atomic import atomic_open, write_json
from slamsteer.io.recording import read_gt_poses, read_meta
from slamsteer.labels.command import COMMANDS
from slamsteer.labels.config import DEFAULT_WHEELBASE_M, LabelConfig
from slamsteer.labels.label import RunLabels, label_run, label_runs, make_reference, smoother_used
from slamsteer.labels.local import move_to_point, rear_axle_in_camera, vehicle_forward_in_camera
from slamsteer.labels.mapfolder import MapFolder, read_gt_steering, read_map
from slamsteer.labels.observe import observation
from slamsteer.labels.report import (
    TARGET_DY_MAE_M,
    TARGET_SIGN_AGREEMENT,
    choose_dx,
    command_counts,
    label_metrics,
    plot_report,
)
from slamsteer.mapping.reference import choose_reference
from slamsteer.paths import GroundPlane, estimate_ground_plane

OUTPUTS = ("labels.parquet", "report.json", "report.png", "config.yaml", "images")


def _keep(folder: MapFolder, config: LabelConfig) -> dict[str, np.ndarray]:
    return {n: ~np.isin(r.status, config.drop_statuses) for n, r in folder.runs.items()}


def gt_label_columns(
    gt_poses: dict[str, np.ndarray],
    reference: str,
    config: LabelConfig,
    forward: dict[str, np.ndarray] | None = None,
) -> tuple[dict[str, np.ndarray], dict]:
    """``gt_dy`` per frame (NaN where no GT label) for runs with ground truth, from the GT poses
    with the same reference run and the same path smoother (``forward`` as :func:`label_runs`).
    Returns (run -> (N,) gt_dy, notes)."""
    if reference not in gt_poses:
        return {}, {"gt_labels": f"reference run {reference} has no gt/poses.txt; no gt_dy"}
    gt_config = config.model_copy(update={"repeated_poses": "keep"})
    labels, plane = label_runs(gt_poses, reference, gt_config, forward=forward)
    out = {}
    for name, lab in labels.items():
        col = np.full(len(gt_poses[name]), np.nan)
        col[lab.frames] = lab.dy
        out[name] = col
    return out, {"gt_ground_plane": plane.as_dict()}


def _sweep(
    trajectories: dict[str, np.ndarray],
    keep: dict[str, np.ndarray],
    gt_poses: dict[str, np.ndarray],
    gt_steer: dict[str, np.ndarray],
    reference: str,
    config: LabelConfig,
    forward: dict[str, np.ndarray],
) -> list[dict]:
    """Label quality for each dx of ``config.report_dx_m`` (label math only, no images)."""
    plane = estimate_ground_plane([trajectories[n][keep[n]] for n in trajectories])
    rows = []
    for dx in config.report_dx_m:
        cfg = config.model_copy(update={"dx_m": float(dx)})
        try:
            labels, _ = label_runs(trajectories, reference, cfg, keep, plane, forward)
            gt_cols, _ = gt_label_columns(gt_poses, reference, cfg, forward)
        except UserError as exc:
            rows.append({"dx_m": float(dx), "error": str(exc)})
            continue
        cols = _join(labels, gt_cols, gt_steer, reference)
        row = {"dx_m": float(dx), "alpha": cfg.steering_alpha(), **label_metrics(*cols[:4])}
        ref_m = cols[4]
        ref_metrics = label_metrics(*(c[ref_m] for c in cols[:4]))
        row["reference_steering_mae_deg"] = ref_metrics.get("steering_mae_deg")
        row["reference_sign_agreement_turning"] = ref_metrics.get("sign_agreement_turning")
        own = own_path_metrics(trajectories, keep, gt_steer, plane, cfg, forward)["overall"]
        row["own_path_sign_agreement_turning"] = own.get("sign_agreement_turning")
        row["own_path_steering_mae_deg"] = own.get("steering_mae_deg")
        rows.append(row)
    return rows


def own_path_metrics(
    trajectories: dict[str, np.ndarray],
    keep: dict[str, np.ndarray],
    gt_steer: dict[str, np.ndarray],
    plane: GroundPlane,
    config: LabelConfig,
    forward: dict[str, np.ndarray],
) -> dict:
    """Every run labelled against its own path (as if it were the reference) against the
    simulator's true steering: the check of the label geometry on runs whose real labels steer
    back to the reference (and so differ from the steering their driver used).

    Returns {"per_run": run -> metrics, "overall": metrics over all runs} (label_metrics keys).
    """
    per_run, dy, st, gst = {}, [], [], []
    for name in gt_steer:
        try:
            ref = make_reference(
                name, trajectories[name], plane, keep.get(name), config, forward.get(name)
            )
            lab = label_run(
                name, trajectories[name], plane, ref, config, keep.get(name), forward.get(name)
            )
        except UserError as exc:
            per_run[name] = {"error": str(exc)}
            continue
        g = gt_steer[name][lab.frames]
        m = label_metrics(lab.dy, np.full(len(lab), np.nan), lab.steering_rad, g)
        per_run[name] = {
            k: m[k]
            for k in ("frames_turning", "sign_agreement_turning", "steering_mae_deg")
            if k in m
        }
        dy.append(lab.dy)
        st.append(lab.steering_rad)
        gst.append(g)
    if not dy:
        return {"per_run": per_run, "overall": {}}
    m = label_metrics(
        np.concatenate(dy),
        np.full(sum(map(len, dy)), np.nan),
        np.concatenate(st),
        np.concatenate(gst),
    )
    overall = {
        k: m[k] for k in ("frames_turning", "sign_agreement_turning", "steering_mae_deg") if k in m
    }
    return {"per_run": per_run, "overall": overall}


def _met(value: float | None) -> bool | None:
    return None if value is None else value >= TARGET_SIGN_AGREEMENT


def _join(
    labels: dict[str, RunLabels],
    gt_cols: dict[str, np.ndarray],
    gt_steer: dict[str, np.ndarray],
    reference: str,
) -> tuple[np.ndarray, ...]:
    """(dy, gt_dy, steering, gt_steering, is_reference) over all labelled frames; NaN = no GT."""
    dy, gdy, st, gst, is_ref = [], [], [], [], []
    for name, lab in labels.items():
        m = len(lab)
        dy.append(lab.dy)
        st.append(lab.steering_rad)
        gdy.append(gt_cols[name][lab.frames] if name in gt_cols else np.full(m, np.nan))
        gst.append(gt_steer[name][lab.frames] if name in gt_steer else np.full(m, np.nan))
        is_ref.append(np.full(m, name == reference))
    return tuple(np.concatenate(c) for c in (dy, gdy, st, gst, is_ref))


def _prepare_out(out_dir: Path, overwrite: bool) -> None:
    existing = [name for name in OUTPUTS if (out_dir / name).exists()]
    if existing and not overwrite:
        raise UserError(
            f"{out_dir}: already holds a dataset ({', '.join(existing)}); pass --overwrite to "
            "replace it"
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    if overwrite and (out_dir / "images").is_dir():
        shutil.rmtree(out_dir / "images")


def write_images(
    run_name: str,
    run_path: Path,
    frames: np.ndarray,
    out_dir: Path,
    config: LabelConfig,
    progress: bool = True,
) -> list[str]:
    """Downscale the left images of ``frames`` to ``image_size``^2 RGB (:func:`observation`); write
    ``images/<run>/%06d.png`` and the stack ``images/<run>.npy``. Returns the PNG paths relative
    to ``out_dir``, in the order of ``frames``.

    Atomic per run, not per file (an fsync per small PNG cost more than the decoding): the PNGs
    go to a hidden temp folder that replaces ``images/<run>`` when complete, then the stack
    replaces ``images/<run>.npy``; an interrupted run leaves no partial folder behind.
    """
    import cv2
    from tqdm import tqdm

    from slamsteer.io.sequence import open_sequence, read_image

    seq = open_sequence(run_path)
    if len(seq) <= int(frames.max(initial=-1)):
        raise UserError(
            f"{run_path}: {len(seq)} images but the map has poses up to frame {int(frames.max())} "
            f"for run {run_name}"
        )
    size = config.image_size
    names = [f"{int(f):06d}.png" for f in frames]
    images_dir = out_dir / "images"
    images_dir.mkdir(parents=True, exist_ok=True)
    final_dir, npy_path = images_dir / run_name, images_dir / f"{run_name}.npy"
    tmp_dir = Path(tempfile.mkdtemp(prefix=f".{run_name}.", suffix=".tmp", dir=images_dir))
    tmp_npy = tmp_dir / "stack.npy"
    params = [cv2.IMWRITE_PNG_COMPRESSION, config.png_compression]
    try:
        stack = np.lib.format.open_memmap(
            tmp_npy, mode="w+", dtype=np.uint8, shape=(len(frames), size, size, 3)
        )

        def work(k: int) -> np.ndarray:
            small = observation(read_image(seq.left_paths[int(frames[k])], color=True), size)
            ok, buf = cv2.imencode(".png", np.ascontiguousarray(small[..., ::-1]), params)
            if not ok:
                raise OSError(f"{tmp_dir / names[k]}: could not encode image")
            (tmp_dir / names[k]).write_bytes(buf.tobytes())
            return small

        with ThreadPoolExecutor(max_workers=config.workers) as pool:
            images = pool.map(work, range(len(frames)))
            for k, small in enumerate(
                tqdm(
                    images,
                    total=len(frames),
                    desc=f"images {run_name}",
                    disable=not progress,
                    leave=False,
                )
            ):
                stack[k] = small
        stack.flush()
        del stack
        tmp_stack = images_dir / f".{run_name}.npy.tmp"
        os.replace(tmp_npy, tmp_stack)
        if final_dir.exists():
            shutil.rmtree(final_dir)
        os.replace(tmp_dir, final_dir)
        os.replace(tmp_stack, npy_path)
    except BaseException:
        shutil.rmtree(tmp_dir, ignore_errors=True)
        raise
    return [f"images/{run_name}/{n}" for n in names]


def _write_parquet(path: Path, columns: dict[str, list | np.ndarray]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays = {}
    for name, values in columns.items():
        if name in ("gt_dy", "gt_steering_rad", "timestamp"):
            v = np.asarray(values, dtype=np.float64)
            arrays[name] = pa.array(v, mask=~np.isfinite(v), type=pa.float64())
        else:
            arrays[name] = pa.array(values)
    table = pa.table(arrays)
    with atomic_open(path, "wb") as handle:
        pq.write_table(table, handle)


def label_points(
    metas: dict[str, tuple[dict, np.ndarray | None]], config: LabelConfig
) -> tuple[dict[str, np.ndarray | None], dict[str, np.ndarray]]:
    """Per run (``metas``: name -> (meta.json dict, times)): the labelled point in the camera frame
    (the rear axle when ``config.label_point`` asks for it and the run has a camera rig, else None =
    the camera), and, for the runs labelled at the rear axle, the car's forward axis in the camera
    frame (what the non-holonomic smoother needs)."""
    points = {
        n: rear_axle_in_camera(m[0]) if config.label_point == "rear_axle" else None
        for n, m in metas.items()
    }
    forward = {
        n: vehicle_forward_in_camera(metas[n][0]) for n, p in points.items() if p is not None
    }
    return points, forward


def resolve_wheelbase(
    config: LabelConfig, metas: dict[str, tuple[dict, np.ndarray | None]]
) -> tuple[LabelConfig, dict]:
    """``config`` with ``wheelbase_m`` set, and the report's entries saying where it came from.

    The config's own value overrides; else the runs' ``meta.json`` ``vehicle.wheelbase_m`` (m; a
    UserError when runs disagree: one dataset has one alpha); else :data:`DEFAULT_WHEELBASE_M`
    with a note (runs without the key, e.g. real KITTI drives). ``metas``: name -> (meta, times).
    """
    if config.wheelbase_m is not None:
        return config, {"wheelbase_m": config.wheelbase_m, "wheelbase_source": "config"}
    found = {}
    for name, (meta, _) in metas.items():
        vehicle = meta.get("vehicle")
        value = vehicle.get("wheelbase_m") if isinstance(vehicle, dict) else None
        if value is None:
            continue
        if not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0:
            raise UserError(f"run {name}: meta.json vehicle.wheelbase_m {value!r} is not > 0")
        found[name] = float(value)
    values = sorted(set(found.values()))
    if len(values) > 1:
        named = ", ".join(f"{n} {v:g} m" for n, v in found.items())
        raise UserError(
            f"the runs' meta.json name different wheelbases ({named}); set wheelbase_m "
            "(--wheelbase) to label them with one"
        )
    missing = [n for n in metas if n not in found]
    if values:
        entry = {"wheelbase_m": values[0], "wheelbase_source": "meta.json"}
        if missing:
            entry["wheelbase_note"] = (
                f"runs {', '.join(missing)} name no vehicle.wheelbase_m in meta.json; the "
                f"{values[0]:g} m of the others is used"
            )
    else:
        entry = {
            "wheelbase_m": DEFAULT_WHEELBASE_M,
            "wheelbase_source": "default",
            "wheelbase_note": f"no run's meta.json names vehicle.wheelbase_m (e.g. real KITTI "
            f"drives): the default {DEFAULT_WHEELBASE_M:g} m is used; set wheelbase_m "
            "(--wheelbase) for the real car",
        }
    return config.model_copy(update={"wheelbase_m": entry["wheelbase_m"]}), entry


def build_dataset(
    map_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    config: LabelConfig | None = None,
    overwrite: bool = False,
    images: bool = True,
    progress: bool | None = None,
    reference: str | None = None,
) -> dict:
    """Label every run of a map and write the dataset (layout in the module docstring).

    Returns the report (also written to ``report.json``). ``images=False`` skips the images
    (the ``image`` column is then empty strings) - for benchmarks of the label math.
    ``reference``: a run name, ``"auto"`` (:func:`choose_reference` on the map's poses) or None
    (``map.json``'s ``reference_run``, chosen when that is null).
    """
    import sys

    config = config or LabelConfig()
    progress = sys.stderr.isatty() if progress is None else progress
    t0 = time.perf_counter()
    map_dir, out_dir = Path(map_dir), Path(out_dir)
    folder = read_map(map_dir)
    _prepare_out(out_dir, overwrite)
    keep = _keep(folder, config)
    metas = {n: _run_meta(r.path, len(r.world_from_cam)) for n, r in folder.runs.items()}
    config, wheelbase = resolve_wheelbase(config, metas)
    points, forward = label_points(metas, config)
    label_point = {n: "rear_axle" if p is not None else "camera" for n, p in points.items()}

    def move(n: str, poses: np.ndarray) -> np.ndarray:
        return poses if points[n] is None else move_to_point(poses, points[n])

    trajectories = {n: move(n, r.world_from_cam) for n, r in folder.runs.items()}
    reference_table = None
    if reference is not None and reference != "auto" and reference not in folder.runs:
        raise UserError(
            f"--reference {reference!r}: not a run of {map_dir} ({', '.join(folder.runs)})"
        )
    reference = (
        folder.reference_run if reference is None else None if reference == "auto" else reference
    )
    if reference is None:
        reference, reference_table = choose_reference(
            {n: t[keep[n]] for n, t in trajectories.items()},
            max_heading_diff_deg=config.max_heading_diff_deg,
        )
    labels, plane = label_runs(trajectories, reference, config, keep, forward=forward)
    gt_poses = {}
    gt_steer = {}
    for name, run in folder.runs.items():
        gp = read_gt_poses(run.path / "gt" / "poses.txt", len(run.world_from_cam))
        if gp is not None:
            gt_poses[name] = move(name, gp)
        gs = read_gt_steering(run.path, len(run.world_from_cam))
        if gs is not None:
            gt_steer[name] = gs
    try:
        gt_cols, gt_notes = gt_label_columns(gt_poses, reference, config, forward)
    except UserError as exc:  # ground truth is for analysis only: never fails the dataset
        gt_cols, gt_notes = {}, {"gt_labels": f"no gt_dy: {exc}"}
    t_labels = time.perf_counter() - t0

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
    t_img = 0.0
    for name, lab in labels.items():
        run = folder.runs[name]
        meta, times = metas[name]
        weather = str(meta.get("weather", "unknown"))
        t1 = time.perf_counter()
        paths = (
            write_images(name, run.path, lab.frames, out_dir, config, progress)
            if images and len(lab)
            else [""] * len(lab)
        )
        t_img += time.perf_counter() - t1
        m = len(lab)
        gdy = gt_cols[name][lab.frames] if name in gt_cols else np.full(m, np.nan)
        gst = gt_steer[name][lab.frames] if name in gt_steer else np.full(m, np.nan)
        columns["run"] += [name] * m
        columns["frame"] += lab.frames.astype(np.int64).tolist()
        columns["timestamp"] += (
            times[lab.frames] if times is not None else np.full(m, np.nan)
        ).tolist()
        columns["image"] += paths
        columns["image_index"] += list(range(m))
        columns["dx"] += lab.dx.tolist()
        columns["dy"] += lab.dy.tolist()
        columns["steering_rad"] += lab.steering_rad.tolist()
        columns["command"] += [COMMANDS[c] for c in lab.command]
        columns["command_id"] += lab.command.astype(np.int64).tolist()
        columns["heading_change_rad"] += lab.heading_change_rad.tolist()
        columns["lateral_to_reference_m"] += lab.lateral_to_reference_m.tolist()
        columns["route_s"] += lab.route_s.tolist()
        columns["status"] += run.status[lab.frames].astype(str).tolist()
        columns["is_reference"] += [name == reference] * m
        columns["weather"] += [weather] * m
        columns["gt_dy"] += gdy.tolist()
        columns["gt_steering_rad"] += gst.tolist()
        per_run[name] = {
            "frames": len(run.world_from_cam),
            "labelled": m,
            "dropped": lab.dropped,
            "weather": weather,
            "is_reference": name == reference,
            "label_point": label_point[name],
            "smoother": smoother_used(config, forward.get(name)),
            "has_gt_poses": name in gt_poses,
            "has_gt_steering": name in gt_steer,
            "commands": command_counts([COMMANDS[c] for c in lab.command]),
            "dy_mean_m": float(lab.dy.mean()) if m else None,
            "lateral_to_reference_mean_abs_m": float(np.abs(lab.lateral_to_reference_m).mean())
            if m
            else None,
            **{
                k: v
                for k, v in label_metrics(lab.dy, gdy, lab.steering_rad, gst).items()
                if k != "frames"
            },
        }
    _write_parquet(out_dir / "labels.parquet", columns)

    rows = {k: np.asarray(v) for k, v in columns.items()}
    overall = label_metrics(
        rows["dy"], rows["gt_dy"], rows["steering_rad"], rows["gt_steering_rad"]
    )
    ref_m = rows["is_reference"].astype(bool)
    reference_metrics = label_metrics(
        rows["dy"][ref_m],
        rows["gt_dy"][ref_m],
        rows["steering_rad"][ref_m],
        rows["gt_steering_rad"][ref_m],
    )
    sweep = (
        _sweep(trajectories, keep, gt_poses, gt_steer, reference, config, forward)
        if gt_poses
        else []
    )
    own_path = own_path_metrics(trajectories, keep, gt_steer, plane, config, forward)
    total = time.perf_counter() - t0
    n = len(rows["run"])
    report = {
        "map": str(map_dir.resolve()),
        "reference_run": reference,
        "reference_chosen_here": reference_table is not None,
        "reference_table": reference_table,
        "ground_plane": plane.as_dict(),
        "alpha": config.steering_alpha(),
        **wheelbase,
        "label_point": label_point,
        "frames_total": int(sum(len(r.world_from_cam) for r in folder.runs.values())),
        "frames_labelled": n,
        "commands": command_counts(rows["command"]),
        "overall": overall,
        "reference_run_metrics": reference_metrics,
        "own_path": own_path,
        "per_run": per_run,
        "targets": {
            "dy_mae_m<=": TARGET_DY_MAE_M,
            "dy_mae_met": None
            if overall.get("dy_mae_m") is None
            else overall["dy_mae_m"] <= TARGET_DY_MAE_M,
            "sign_agreement>=": TARGET_SIGN_AGREEMENT,
            # the reference run's labels and every run's own-path labels describe the path driven,
            # so they must agree with the true steering; other runs' real labels steer back to the
            # reference (overall["sign_agreement_turning"]) and differ from it wherever the pull
            # outweighs the curve
            "sign_agreement_reference_met": _met(reference_metrics.get("sign_agreement_turning")),
            "sign_agreement_own_path_met": _met(own_path["overall"].get("sign_agreement_turning")),
        },
        "dx_sweep": sweep,
        "dx_choice": {**choose_dx(sweep, config.min_lookahead_m), "dx_used_m": config.dx_m},
        "timing_s": {
            "labels": t_labels,
            "images": t_img,
            "total": total,
            "labelled_frames_per_s": n / total if total > 0 else None,
        },
        **gt_notes,
    }
    write_json(out_dir / "report.json", report)
    plot_report(out_dir / "report.png", rows, sweep)
    config.save(out_dir / "config.yaml")
    return report


def _run_meta(run_path: Path, count: int) -> tuple[dict, np.ndarray | None]:
    """``meta.json`` of a run (or {}) and its ``times.txt`` if it has one line per frame."""
    meta = read_meta(run_path)
    times = None
    times_path = run_path / "times.txt"
    if times_path.is_file():
        t = np.loadtxt(times_path, ndmin=1)
        if len(t) == count:
            times = t
    return meta, times
