"""A labels dataset (:mod:`slamsteer.labels.dataset`) in rerun.

Per run ``<run>`` of ``labels.parquet``, on the run's ``frame`` / ``time`` timelines:
``plots/labels/<run>/dy_m/vo`` and ``.../gt`` (the VO label's dy against the ground-truth
label's, m), ``plots/labels/<run>/steering_deg/vo`` and ``.../gt``;
``state/labels/<run>/command`` (left / straight / right); ``images/labels/<run>`` the 128x128
image of every k-th labelled frame. When the dataset's map (``report.json`` ``map``) is
readable: ``world/map/labels/<run>/target`` the current frame's target as an arrow (map frame,
coloured and named by its command) and ``world/map/labels/<run>/targets`` every k-th frame's
arrow (static overview). An arrow starts at the labelled point (the rear axle where the labels
used it) and is ``dx`` along the direction of motion plus ``dy`` to its left, in the
dataset's ground plane (``report.json``); the direction is taken over the last ``dx`` m of the
unsmoothed map path, so the tip lies near, not exactly at, the target the labels computed on
their smoothed path.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from slamsteer.view.logger import RerunLogger, every, every_text

COMMAND_COLOURS = {"left": (255, 170, 40), "straight": (200, 200, 200), "right": (60, 170, 255)}


def target_vectors(
    origins: np.ndarray, rows: np.ndarray, dx: np.ndarray, dy: np.ndarray, plane
) -> np.ndarray:
    """(M, 3) arrow vectors (map frame, m) of the labels at ``rows`` of a run's (N, 3) label
    points ``origins``: ``dx`` along the direction of motion (over the last ``dx`` m of the
    path through the finite origins) plus ``dy`` to its left, in ``plane`` (a
    :class:`slamsteer.paths.GroundPlane`). NaN rows where no direction is known."""
    out = np.full((len(rows), 3), np.nan)
    ok = np.isfinite(origins).all(axis=1)
    idx = np.flatnonzero(ok)
    if len(idx) < 2:
        return out
    xy = plane.to_2d(origins[idx])
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))]
    pos = np.searchsorted(idx, rows)
    valid = (pos < len(idx)) & (idx[np.minimum(pos, len(idx) - 1)] == rows)
    pos = np.minimum(pos, len(idx) - 1)
    s_back = s[pos] - dx
    behind = np.c_[np.interp(s_back, s, xy[:, 0]), np.interp(s_back, s, xy[:, 1])]
    motion = xy[pos] - behind
    norm = np.linalg.norm(motion, axis=1)
    valid &= (norm > 1e-6) & (s_back >= 0)
    x_dir = motion / np.maximum(norm, 1e-12)[:, None]
    y_dir = np.c_[-x_dir[:, 1], x_dir[:, 0]]
    v2 = dx[:, None] * x_dir + dy[:, None] * y_dir
    v3 = v2[:, :1] * plane.e1 + v2[:, 1:] * plane.e2
    out[valid] = v3[valid]
    return out


def _map_geometry(dataset: Path, report: dict):
    """(MapFolder, GroundPlane, world_from_map, label points per run) of the dataset's map;
    None when the map or the ground plane is not readable."""
    from slamsteer.errors import UserError
    from slamsteer.io.recording import read_meta
    from slamsteer.labels.local import move_to_point, rear_axle_in_camera
    from slamsteer.labels.mapfolder import read_map
    from slamsteer.paths import GroundPlane
    from slamsteer.view.map import world_from_map_poses

    map_dir, gp = report.get("map"), report.get("ground_plane")
    if not map_dir or not gp or not (Path(map_dir) / "map.json").is_file():
        return None
    try:
        folder = read_map(map_dir)
    except UserError:
        return None
    plane = GroundPlane(
        np.asarray(gp["up"], float), np.asarray(gp["e1"], float), np.asarray(gp["e2"], float), ""
    )
    points = {}
    for name, run in folder.runs.items():
        poses = np.asarray(run.world_from_cam, np.float64)
        where = (report.get("label_point") or {}).get(name)
        axle = rear_axle_in_camera(read_meta(run.path)) if where == "rear_axle" else None
        if axle is not None:
            poses = move_to_point(poses, axle)
        points[name] = poses[:, :3, 3]
    base = folder.manifest.get("base_run") or folder.reference_run or next(iter(folder.runs))
    frame = world_from_map_poses(folder.runs[base].path, folder.runs[base].world_from_cam)
    return folder, plane, frame, points


def log_labels(scene: RerunLogger, dataset: Path) -> list[str]:
    import pyarrow.parquet as pq
    import rerun.blueprint as rrb

    rr, cfg = scene.rr, scene.config
    table = pq.read_table(dataset / "labels.parquet").to_pandas()
    report_path = dataset / "report.json"
    report = json.loads(report_path.read_text()) if report_path.is_file() else {}
    geometry = _map_geometry(dataset, report)
    if geometry is not None:
        folder, plane, frame, points = geometry
        scene.map_frame(str(Path(folder.path).resolve()), frame)
    notes = [f"labels {dataset.name}: {len(table)} labels of {table['run'].nunique()} runs"]
    deg = 180.0 / math.pi
    for name, rows in table.groupby("run", sort=True):
        rows = rows.sort_values("frame")
        frames = rows["frame"].to_numpy(np.int64)
        times = rows["timestamp"].to_numpy(np.float64) if "timestamp" in rows else None
        p = f"plots/labels/{name}"
        for col, entity, scale in (
            ("dy", "dy_m/vo", 1.0),
            ("gt_dy", "dy_m/gt", 1.0),
            ("steering_rad", "steering_deg/vo", deg),
            ("gt_steering_rad", "steering_deg/gt", deg),
        ):
            if col in rows:
                values = rows[col].to_numpy(np.float64, na_value=np.nan) * scale
                colour = (66, 135, 245) if entity.endswith("vo") else (120, 200, 90)
                scene.scalars(f"{p}/{entity}", frames, values, times, entity, colour)
        commands = rows["command"].astype(str).to_numpy()
        scene.states(f"state/labels/{name}/command", frames, commands, times, COMMAND_COLOURS)
        k = every(len(rows), cfg.max_images)
        sent = 0
        if k:
            pick = np.arange(0, len(rows), k)
            stack = dataset / "images" / f"{name}.npy"
            if stack.is_file() and "image_index" in rows:
                images = np.load(stack, mmap_mode="r")
                items = [np.asarray(images[i]) for i in rows["image_index"].to_numpy()[pick]]
            else:
                items = [dataset / str(r) for r in rows["image"].to_numpy()[pick]]
            blobs = scene.encoded_images(items, None)
            sent = scene.image_column(
                f"images/labels/{name}", frames[pick], blobs, None if times is None else times[pick]
            )
        arrows = 0
        if geometry is not None and name in points:
            origins = points[name]
            ok_rows = frames < len(origins)
            vec = np.full((len(frames), 3), np.nan)
            vec[ok_rows] = target_vectors(
                origins,
                frames[ok_rows],
                rows["dx"].to_numpy(np.float64)[ok_rows],
                rows["dy"].to_numpy(np.float64)[ok_rows],
                plane,
            )
            good = np.isfinite(vec).all(axis=1)
            colours = np.array([COMMAND_COLOURS.get(c, (255, 255, 255)) for c in commands])
            base = f"world/map/labels/{name}"
            if good.any():
                org = origins[frames[good]].astype(np.float32)
                scene.columns(
                    f"{base}/target",
                    frames[good],
                    rr.Arrows3D.columns(
                        origins=org,
                        vectors=vec[good].astype(np.float32),
                        colors=colours[good].astype(np.uint8),
                        labels=commands[good].tolist(),
                    ),
                    None if times is None else times[good],
                )
                sel = np.flatnonzero(good)[:: cfg.label_arrows_every]
                scene.static(
                    f"{base}/targets",
                    rr.Arrows3D(
                        origins=origins[frames[sel]].astype(np.float32),
                        vectors=vec[sel].astype(np.float32),
                        colors=colours[sel].astype(np.uint8),
                        radii=rr.Radius.ui_points(0.75),
                    ),
                )
                arrows = int(good.sum())
        notes.append(
            f"  {name}: {len(rows)} labels, {arrows} target arrows, images of {every_text(k)} "
            f"label ({sent})"
        )
        scene.add_view(
            "images", rrb.Spatial2DView(name=f"labels {name}", origin=f"images/labels/{name}")
        )
    scene.add_view("plots", rrb.TimeSeriesView(name="labels", origin="plots/labels"))
    scene.add_view("states", rrb.StateTimelineView(name="commands", origin="state/labels"))
    if geometry is None:
        notes.append("  no target arrows: the dataset's map (report.json 'map') is not readable")
    return notes
