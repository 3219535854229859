"""Inspection with rerun (optional, imported lazily inside the functions).

Entity paths: ``world/<run>/cam`` (the left camera's pose per frame, ``Transform3D``),
``world/<run>/cam/left`` (static ``Pinhole`` from the calibration, keyframe images),
``world/<run>/trajectory`` and ``trajectory_vo`` (camera centres, optimised and VO only),
``world/<run>/landmarks`` (map frame), ``world/loops`` (segments between loop keyframes),
``plots/<run>/inliers``. Time line ``frame`` (``rr.set_time("frame", sequence=i)``).

The map frame is the first left camera of the map's base run (``Map.base_run``, the run whose
VO built the map; OpenCV axes: x right, y down, z forward; poses ``map_from_cam``), logged as
``ViewCoordinates.RDF``. The reference run (the centermost, for labels) may be another run.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from slamsteer.vo.types import TrackStatus

if TYPE_CHECKING:
    from slamsteer.mapping.store import Map

STATUS_COLOURS = {
    TrackStatus.TRACKED.value: (60, 200, 90),
    TrackStatus.RELOCALIZED.value: (70, 140, 255),
    TrackStatus.INTERPOLATED.value: (240, 200, 40),
    TrackStatus.LOST.value: (230, 60, 50),
}


def _rerun():
    try:
        import rerun as rr
    except ImportError:  # pragma: no cover - rerun is a dependency, but stays optional here
        from slamsteer.errors import UserError

        raise UserError("--rerun needs the rerun-sdk package (pip install rerun-sdk)") from None
    return rr


def log_map(
    m: Map, rrd_path: str | os.PathLike, images: bool = True, max_landmarks: int = 200_000
) -> Path:
    """Write a ``.rrd`` recording of a map: calibration, per-frame camera poses, trajectories,
    landmarks, loops and, when the run folders are readable and ``images``, the keyframes' left
    images (PNG bytes as they are on disk). Returns the path written."""
    rr = _rerun()
    rrd_path = Path(rrd_path)
    rrd_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = rrd_path.with_name(f".{rrd_path.name}.tmp-{os.getpid()}")
    rr.init("slamsteer", spawn=False)
    rr.save(tmp)
    c = m.calib
    rr.log("world", rr.ViewCoordinates.RDF, static=True)
    for run in m.runs.values():
        base = f"world/{run.name}"
        rr.log(
            f"{base}/cam/left",
            rr.Pinhole(
                image_from_camera=c.K,
                resolution=[c.width, c.height],
                camera_xyz=rr.ViewCoordinates.RDF,
            ),
            static=True,
        )
        rr.log(
            f"{base}/trajectory",
            rr.LineStrips3D([run.world_from_cam[:, :3, 3]], colors=[(60, 200, 90)]),
            static=True,
        )
        rr.log(
            f"{base}/trajectory_vo",
            rr.LineStrips3D([run.vo_world_from_cam[:, :3, 3]], colors=[(160, 160, 160)]),
            static=True,
        )
        lms = np.asarray(run.landmarks_world)
        if len(lms) > max_landmarks:
            lms = lms[np.linspace(0, len(lms) - 1, max_landmarks).astype(int)]
        rr.log(
            f"{base}/landmarks", rr.Points3D(lms, radii=0.05, colors=[(200, 200, 255)]), static=True
        )
        kf_by_frame = {kf.frame_index: kf for kf in run.keyframes}
        for i in range(run.frames):
            rr.set_time("frame", sequence=i)
            pose = run.world_from_cam[i]
            rr.log(f"{base}/cam", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
            rr.log(f"plots/{run.name}/inliers", rr.Scalars(float(run.inliers[i])))
            kf = kf_by_frame.get(i)
            if kf is not None:
                image = Path(run.path) / run.image_names[i] if i < len(run.image_names) else None
                if images and image is not None and image.is_file():
                    rr.log(f"{base}/cam/left", rr.EncodedImage(path=image))
                rr.log(
                    f"{base}/cam/left/features",
                    rr.Points2D(
                        np.asarray(kf.keypoints),
                        radii=1.5,
                        colors=[STATUS_COLOURS.get(str(run.status[i]), (255, 255, 255))],
                    ),
                )
    if m.loops:
        segments = []
        for loop in m.loops:
            ra, rb = m.runs[loop.run_a], m.runs[loop.run_b]
            pa = {kf.id: kf.world_from_cam[:3, 3] for kf in ra.keyframes}[loop.a]
            pb = {kf.id: kf.world_from_cam[:3, 3] for kf in rb.keyframes}[loop.b]
            segments.append([pa, pb])
        rr.log("world/loops", rr.LineStrips3D(segments, colors=[(255, 80, 200)]), static=True)
    rr.disconnect()
    os.replace(tmp, rrd_path)
    return rrd_path
