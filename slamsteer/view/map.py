"""A map folder (:mod:`slamsteer.mapping.store`) in rerun, under ``world/map`` (the map frame).

Per run ``<run>`` (coloured per run; the reference run drawn thicker and named so):
``world/map/<run>/trajectory`` (optimised camera centres, static) and ``trajectory_vo`` (VO
only, grey); ``world/map/<run>/cam`` the map pose per frame (Transform3D); ``cam/left`` a
static Pinhole at the logged image size, the images of every k-th keyframe and their features
(``cam/left/features``, coloured by tracking status); ``world/map/<run>/keyframes`` every
keyframe as a frustum (line segments, 0.5 m deep); ``world/map/<run>/landmarks`` the landmarks
seen by the logged keyframes, coloured by the pixel under their feature in that keyframe's left
image, and ``landmarks_uncoloured`` the others in the run's colour, dimmed (together at most
``max_landmarks`` over the map, every k-th); ``plots/map/<run>/inliers``
(per frame), ``plots/map/<run>/reprojection_px`` (per keyframe: median distance between its
features and its landmarks projected through its pose); ``state/map/<run>/tracking``
(tracked / relocalized / interpolated / lost). ``world/map/loops``: segments between loop
keyframes; ``world/map/relocalizations``: from every k-th relocalized frame of a run that is not
the base run to the nearest keyframe of the base run (the map it was relocalized against; the
matched keyframe itself is not stored); ``world/map/dense/mesh``: ``<map>/dense/mesh.ply`` (map
frame) where the map has one.

``world/map`` sits in the simulator world at the base run's ground-truth pose of the map
frame's camera when that run's ``gt/poses.txt`` is readable (so maps, runs and drives share one
world); otherwise the map frame is the world (RDF).
"""

from __future__ import annotations

import json
import math
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from slamsteer.geometry import invert
from slamsteer.view.logger import (
    PALETTE,
    RerunLogger,
    encode_jpeg,
    every,
    every_text,
    image_scale,
    read_rgb,
    scaled_K,
    segments_of_finite,
)

STATUS_COLOURS = {
    "tracked": (60, 200, 90),
    "relocalized": (70, 140, 255),
    "interpolated": (240, 200, 40),
    "lost": (230, 60, 50),
}
FRUSTUM_DEPTH_M = 0.5


def world_from_map(m) -> np.ndarray | None:
    """The map frame in the simulator world for a :class:`~slamsteer.mapping.store.Map`
    (:func:`world_from_map_poses` of its base run)."""
    return world_from_map_poses(Path(m.base.path), m.base.world_from_cam)


def world_from_map_poses(run_path: Path, map_from_cam: np.ndarray) -> np.ndarray | None:
    """The map frame in the simulator world: the base run's ground-truth pose of its first
    frame with a map pose, times the inverse of that map pose (``gt @ inv(map_from_cam)``);
    None without ground truth (no ``gt/poses.txt`` in ``run_path``, or another pose count)."""
    from slamsteer.errors import UserError
    from slamsteer.io.recording import read_gt_poses

    map_from_cam = np.asarray(map_from_cam, np.float64)
    try:
        gt = read_gt_poses(Path(run_path) / "gt" / "poses.txt", len(map_from_cam))
    except (UserError, OSError, ValueError):
        return None
    ok = np.flatnonzero(np.isfinite(map_from_cam).all(axis=(1, 2)))
    if gt is None or len(ok) == 0:
        return None
    i = int(ok[0])
    return gt[i] @ invert(map_from_cam[i])


def frustum_segments(poses: np.ndarray, K: np.ndarray, width: int, height: int, depth: float):
    """(8 * N, 2, 3) line segments of N camera frusta (``poses`` world_from_cam (N, 4, 4)):
    the centre to the four image corners at ``depth`` m, and the rectangle between them."""
    corners_px = np.array([[0, 0], [width, 0], [width, height], [0, height]], np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    cam = np.c_[(corners_px[:, 0] - cx) / fx, (corners_px[:, 1] - cy) / fy, np.ones(4)] * depth
    world = np.einsum("nij,kj->nki", poses[:, :3, :3], cam) + poses[:, None, :3, 3]
    centre = np.repeat(poses[:, None, :3, 3], 4, axis=1)
    spokes = np.stack([centre, world], axis=2)
    rect = np.stack([world, np.roll(world, -1, axis=1)], axis=2)
    return np.concatenate([spokes, rect], axis=1).reshape(-1, 2, 3)


def reprojection_px(kf, landmarks_world: np.ndarray, K: np.ndarray) -> float:
    """Median pixel distance between a keyframe's features and their landmarks projected
    through its pose (NaN without landmarks in front of it)."""
    ids = np.asarray(kf.landmark_ids)
    sel = ids >= 0
    if not sel.any():
        return float("nan")
    cam_from_world = invert(kf.world_from_cam)
    pc = landmarks_world[ids[sel]] @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    front = pc[:, 2] > 1e-6
    if not front.any():
        return float("nan")
    pc = pc[front]
    uv = np.c_[K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2], K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]]
    err = np.linalg.norm(uv - np.asarray(kf.keypoints, np.float64)[sel][front], axis=1)
    return float(np.median(err))


def read_ply_mesh(path: Path):
    """(vertices (V, 3) float32, triangles (T, 3) uint32, colours (V, 3) uint8 or None,
    normals (V, 3) or None) of a PLY mesh (Open3D's reader)."""
    import open3d as o3d

    from slamsteer.errors import UserError

    mesh = o3d.io.read_triangle_mesh(str(path))
    vertices = np.asarray(mesh.vertices, np.float32)
    if len(vertices) == 0:
        raise UserError(f"{path}: no vertices (not a PLY mesh?)")
    colours = (
        (np.clip(np.asarray(mesh.vertex_colors), 0, 1) * 255).astype(np.uint8)
        if mesh.has_vertex_colors()
        else None
    )
    normals = np.asarray(mesh.vertex_normals, np.float32) if mesh.has_vertex_normals() else None
    return vertices, np.asarray(mesh.triangles, np.uint32), colours, normals


def _keyframe_images(scene, run, picked, size, full_K):
    """Read the picked keyframes' left images once: JPEG bytes at ``size`` and, per keyframe,
    the RGB under each feature with a landmark (landmark ids, colours)."""
    q = scene.config.jpeg_quality

    def one(kf):
        i = kf.frame_index
        if i >= len(run.image_names):
            return None, None, None
        rgb = read_rgb(Path(run.path) / run.image_names[i])
        if rgb is None:
            return None, None, None
        ids = np.asarray(kf.landmark_ids)
        sel = ids >= 0
        uv = np.rint(np.asarray(kf.keypoints)[sel]).astype(np.int64)
        uv[:, 0] = np.clip(uv[:, 0], 0, rgb.shape[1] - 1)
        uv[:, 1] = np.clip(uv[:, 1], 0, rgb.shape[0] - 1)
        return encode_jpeg(rgb, size, q), ids[sel], rgb[uv[:, 1], uv[:, 0]]

    with ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1)) as pool:
        return list(pool.map(one, picked))


def log_map(scene: RerunLogger, map_dir: Path, m=None) -> list[str]:
    import rerun.blueprint as rrb

    from slamsteer.mapping.store import load_map

    rr, cfg = scene.rr, scene.config
    m = m if m is not None else load_map(map_dir)
    scene.map_frame(str(Path(map_dir).resolve()), world_from_map(m))
    c = m.calib
    w, h = image_scale(c.width, c.height, cfg.image_max_side)
    sx, sy = w / c.width, h / c.height
    K = scaled_K(c.K, c.width, c.height, w, h)
    notes = [f"map {Path(map_dir).name}: {len(m.runs)} runs, reference {m.reference_run}"]
    clouds: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for index, run in enumerate(m.runs.values()):
        base = f"world/map/{run.name}"
        colour = PALETTE[index % len(PALETTE)]
        is_ref = run.name == m.reference_run
        frames = np.arange(run.frames)
        times = np.asarray(run.timestamps, np.float64)
        poses = np.asarray(run.world_from_cam, np.float64)
        finite = np.isfinite(poses).all(axis=(1, 2))
        label = f"{run.name} (reference)" if is_ref else run.name
        strips = segments_of_finite(poses[:, :3, 3])
        if strips:
            scene.static(
                f"{base}/trajectory",
                rr.LineStrips3D(
                    strips,
                    colors=[colour],
                    radii=rr.Radius.ui_points(4.0 if is_ref else 2.0),
                    labels=[label] + [""] * (len(strips) - 1),
                ),
            )
        vo_strips = segments_of_finite(np.asarray(run.vo_world_from_cam)[:, :3, 3])
        if vo_strips:
            scene.static(
                f"{base}/trajectory_vo",
                rr.LineStrips3D(vo_strips, colors=[(160, 160, 160)], radii=rr.Radius.ui_points(1)),
            )
        scene.columns(
            f"{base}/cam",
            frames[finite],
            rr.Transform3D.columns(translation=poses[finite, :3, 3], mat3x3=poses[finite, :3, :3]),
            times[finite],
        )
        scene.pinhole(f"{base}/cam/left", K, w, h)
        scene.scalars(f"plots/map/{run.name}/inliers", frames, run.inliers, times, "inliers")
        scene.states(f"state/map/{run.name}/tracking", frames, run.status, times, STATUS_COLOURS)
        kfs = run.keyframes
        if kfs:
            kf_poses = np.array([kf.world_from_cam for kf in kfs], np.float64)
            segs = frustum_segments(kf_poses, c.K, c.width, c.height, FRUSTUM_DEPTH_M)
            scene.static(
                f"{base}/keyframes",
                rr.LineStrips3D(segs, colors=[colour], radii=rr.Radius.ui_points(0.75)),
            )
            lms = np.asarray(run.landmarks_world, np.float64).reshape(-1, 3)
            kf_frames = np.array([kf.frame_index for kf in kfs], np.int64)
            reproj = np.array([reprojection_px(kf, lms, c.K) for kf in kfs])
            scene.scalars(
                f"plots/map/{run.name}/reprojection_px",
                kf_frames,
                reproj,
                times[np.clip(kf_frames, 0, len(times) - 1)],
                "reprojection (px, median per keyframe)",
            )
            k = every(len(kfs), cfg.max_images)
            picked = kfs[::k] if k else []
            results = _keyframe_images(scene, run, picked, (w, h), c.K) if picked else []
            blobs = [r[0] for r in results]
            pf = np.array([kf.frame_index for kf in picked], np.int64)
            sent = scene.image_column(
                f"{base}/cam/left", pf, blobs, times[np.clip(pf, 0, len(times) - 1)]
            )
            # the features of the keyframes whose image is logged, coloured by status
            feats = [np.asarray(kf.keypoints, np.float64) * [sx, sy] for kf in picked]
            if picked:
                cols = [
                    np.tile(
                        STATUS_COLOURS.get(str(run.status[kf.frame_index]), (255, 255, 255)),
                        (len(f), 1),
                    )
                    for kf, f in zip(picked, feats)
                ]
                scene.columns(
                    f"{base}/cam/left/features",
                    pf,
                    rr.Points2D.columns(
                        positions=np.concatenate(feats).reshape(-1, 2),
                        colors=np.concatenate(cols).reshape(-1, 3).astype(np.uint8),
                        radii=np.full(sum(len(f) for f in feats), 1.5, np.float32),
                    ).partition([len(f) for f in feats]),
                    times[np.clip(pf, 0, len(times) - 1)],
                )
            got = [(r[1], r[2]) for r in results if r[1] is not None]
            seen = np.zeros(0, np.int64)
            if got:
                ids = np.concatenate([g[0] for g in got])
                rgb = np.concatenate([g[1] for g in got]).reshape(-1, 3)
                seen, first = np.unique(ids, return_index=True)
                clouds[f"{run.name}/landmarks"] = (lms[seen], rgb[first])
            rest = np.setdiff1d(np.arange(len(lms)), seen, assume_unique=True)
            if len(rest):  # the others (no logged image sees them): the run's colour, dimmed
                dim = (np.array(colour) * 0.6).astype(np.uint8)
                clouds[f"{run.name}/landmarks_uncoloured"] = (
                    lms[rest],
                    np.tile(dim, (len(rest), 1)),
                )
            notes.append(
                f"  {run.name}: {run.frames} frames, {len(kfs)} keyframes (frusta), images of "
                f"{every_text(k)} keyframe ({sent}) at {w}x{h}, {len(lms)} landmarks"
            )
        scene.add_view(
            "images", rrb.Spatial2DView(name=f"map {run.name}", origin=f"{base}/cam/left")
        )
    # the coloured landmarks first, the others fill what max_landmarks leaves (every k-th)
    counts = {"landmarks": 0, "landmarks_uncoloured": 0}
    for entity, (pts, _) in clouds.items():
        counts[entity.split("/")[-1]] += len(pts)
    stride = {"landmarks": every(counts["landmarks"], cfg.max_landmarks)}
    room = cfg.max_landmarks - math.ceil(counts["landmarks"] / max(stride["landmarks"], 1))
    stride["landmarks_uncoloured"] = every(counts["landmarks_uncoloured"], max(room, 0))
    kept = {"landmarks": 0, "landmarks_uncoloured": 0}
    for entity, (pts, rgb) in clouds.items():
        part = entity.split("/")[-1]
        k = stride[part]
        if k == 0 or len(pts) == 0:
            continue
        pts, rgb = pts[::k], rgb[::k]
        kept[part] += len(pts)
        scene.static(
            f"world/map/{entity}",
            rr.Points3D(pts.astype(np.float32), colors=rgb, radii=rr.Radius.ui_points(1.5)),
        )
    notes.append(
        f"  landmarks: {kept['landmarks']} of the {counts['landmarks']} the logged keyframes "
        f"see, coloured from their images; {kept['landmarks_uncoloured']} of the other "
        f"{counts['landmarks_uncoloured']} in the run's colour (max_landmarks "
        f"{cfg.max_landmarks})"
    )
    _log_links(scene, m)
    mesh = Path(map_dir) / "dense" / "mesh.ply"
    if mesh.is_file():
        vertices, triangles, colours, normals = read_ply_mesh(mesh)
        scene.static(
            "world/map/dense/mesh",
            rr.Mesh3D(
                vertex_positions=vertices,
                triangle_indices=triangles if len(triangles) else None,
                vertex_colors=colours,
                vertex_normals=normals,
            ),
        )
        notes.append(f"  dense mesh: {len(vertices)} vertices, {len(triangles)} triangles")
    stats = {k: v for k, v in m.stats.items() if not isinstance(v, dict)}
    scene.static(f"info/map/{Path(map_dir).name}", rr.TextDocument(json.dumps(stats, indent=1)))
    scene.add_view("plots", rrb.TimeSeriesView(name="map", origin="plots/map"))
    scene.add_view("states", rrb.StateTimelineView(name="tracking", origin="state/map"))
    return notes


def _log_links(scene: RerunLogger, m) -> None:
    """Loop closures and relocalization links as line segments in the map frame."""
    rr = scene.rr
    if m.loops:
        segments = []
        for loop in m.loops:
            ra, rb = m.runs[loop.run_a], m.runs[loop.run_b]
            pa = {kf.id: kf.world_from_cam[:3, 3] for kf in ra.keyframes}.get(loop.a)
            pb = {kf.id: kf.world_from_cam[:3, 3] for kf in rb.keyframes}.get(loop.b)
            if pa is not None and pb is not None:
                segments.append([pa, pb])
        if segments:
            scene.static(
                "world/map/loops",
                rr.LineStrips3D(segments, colors=[(255, 80, 200)], radii=rr.Radius.ui_points(2)),
            )
    base = m.base
    if not base.keyframes or len(m.runs) < 2:
        return
    from scipy.spatial import cKDTree

    centres = np.array([kf.world_from_cam[:3, 3] for kf in base.keyframes], np.float64)
    tree = cKDTree(centres)
    segments = []
    for run in m.runs.values():
        if run.name == m.base_run:
            continue
        idx = np.flatnonzero(np.asarray(run.status) == "relocalized")
        idx = idx[:: scene.config.relocalization_every]
        if len(idx) == 0:
            continue
        p = np.asarray(run.world_from_cam)[idx, :3, 3]
        p = p[np.isfinite(p).all(axis=1)]
        _, near = tree.query(p)
        segments += list(np.stack([p, centres[near]], axis=1))
    if segments:
        scene.static(
            "world/map/relocalizations",
            rr.LineStrips3D(segments, colors=[(70, 140, 255)], radii=rr.Radius.ui_points(0.75)),
        )
