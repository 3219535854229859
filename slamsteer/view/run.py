"""A recording (run folder, any layout :func:`slamsteer.io.sequence.open_sequence` reads) in rerun.

``world/runs/<run>/cam``: the left camera along the ground-truth path (``gt/poses.txt``,
simulator world, z up), a Transform3D per frame; ``cam/left`` and ``cam/right`` (the right one
``baseline`` m along the left camera's +x): static Pinholes at the logged image size and the
images of every k-th frame (:class:`~slamsteer.view.config.ViewConfig`); ``world/runs/<run>/path``
the ground-truth camera path (a left-only run, whose right images were discarded, logs the
left ones); ``plots/runs/<run>/speed_mps``, ``steering_deg``,
``lateral_offset_m`` from ``gt/vehicle.csv``; ``info/runs/<run>/meta`` the meta.json. A run
without ground truth (real KITTI) keeps its cameras at the world origin. The simulator writes
no depth, so none is logged.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from slamsteer.view.logger import RDF, Z_UP, RerunLogger, every, every_text, image_scale, scaled_K


def log_run(scene: RerunLogger, run_dir: Path) -> list[str]:
    from slamsteer.io.recording import read_vehicle_column
    from slamsteer.io.sequence import open_sequence

    rr, cfg = scene.rr, scene.config
    seq = open_sequence(run_dir)
    name, n, c = seq.name, len(seq), seq.calib
    base = f"world/runs/{name}"
    frames = np.arange(n)
    times = np.asarray(seq.timestamps, np.float64)
    gt = seq.gt_world_from_cam
    scene.set_world(Z_UP if gt is not None else RDF)

    w, h = image_scale(c.width, c.height, cfg.image_max_side)
    K = scaled_K(c.K, c.width, c.height, w, h)
    scene.pinhole(f"{base}/cam/left", K, w, h)
    scene.static(f"{base}/cam/right", rr.Transform3D(translation=[c.baseline, 0.0, 0.0]))
    scene.pinhole(f"{base}/cam/right", K, w, h)
    if gt is not None:
        scene.columns(
            f"{base}/cam",
            frames,
            rr.Transform3D.columns(translation=gt[:, :3, 3], mat3x3=gt[:, :3, :3]),
            times,
        )
        scene.static(
            f"{base}/path",
            rr.LineStrips3D([gt[:, :3, 3]], colors=[(60, 200, 90)], radii=rr.Radius.ui_points(2)),
        )
    k = every(n, cfg.max_images)
    picked = frames[::k] if k else frames[:0]
    sent = 0
    sides = (("left", seq.left_paths), ("right", seq.right_paths))
    for side, paths in sides if seq.stereo else sides[:1]:  # left-only run: its left images
        blobs = scene.encoded_images([paths[i] for i in picked], (w, h))
        sent += scene.image_column(f"{base}/cam/{side}", picked, blobs, times[picked])
    for column, entity, scale in (
        ("speed", "speed_mps", 1.0),
        ("steering_rad", "steering_deg", 180.0 / math.pi),
        ("lateral_offset_m", "lateral_offset_m", 1.0),
    ):
        values = read_vehicle_column(run_dir, column, n)
        if values is not None:
            scene.scalars(f"plots/runs/{name}/{entity}", frames, values * scale, times, entity)
    if seq.meta:
        scene.static(f"info/runs/{name}/meta", rr.TextDocument(json.dumps(seq.meta, indent=1)))
    import rerun.blueprint as rrb

    scene.add_view("images", rrb.Spatial2DView(name=f"{name} left", origin=f"{base}/cam/left"))
    scene.add_view("plots", rrb.TimeSeriesView(name=f"{name} drive", origin=f"plots/runs/{name}"))
    cams = "both cameras" if seq.stereo else "the left camera (a left-only run)"
    return [
        f"run {name}: {n} frames, camera on the ground truth"
        + ("" if gt is not None else " (none)"),
        f"  images: {every_text(k)} frame of {cams} ({sent} images) at {w}x{h} JPEG"
        if k
        else "  images: none",
    ]
