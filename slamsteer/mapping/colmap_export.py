"""COLMAP export of a map: one PINHOLE camera (the left camera), every keyframe a registered
image (``cam_from_world`` of its optimised pose) whose 2D points are its features, linked to 3D
points (the landmarks, map frame) where the VO associated them.

Pixel convention: slamsteer/OpenCV put the centre of the top-left pixel at (0, 0), COLMAP at
(0.5, 0.5); the export adds 0.5 to the principal point and to every keypoint, so projections
agree exactly in both conventions. Image names are ``<run>/<left image path in the run>``, so
COLMAP finds the images with ``--image_path`` set to the folder holding the runs.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from slamsteer.geometry import invert

if TYPE_CHECKING:
    from slamsteer.io.calib import StereoCalib
    from slamsteer.mapping.store import Map, RunMap

COLMAP_PIXEL_OFFSET = 0.5
CAMERA_ID = 1


def colmap_camera(calib: StereoCalib, pixel_offset: float = 0.0):
    """The rectified left camera as a ``pycolmap.Camera`` (PINHOLE: fx, fy, cx, cy; no
    distortion), id :data:`CAMERA_ID`. ``pixel_offset`` is added to the principal point: 0 for
    pixels in the slamsteer/OpenCV convention (PnP on our keypoints), :data:`COLMAP_PIXEL_OFFSET`
    for a model COLMAP reads (see the module docstring)."""
    import pycolmap

    return pycolmap.Camera(
        model="PINHOLE",
        width=int(calib.width),
        height=int(calib.height),
        params=[calib.fx, calib.fy, calib.cx + pixel_offset, calib.cy + pixel_offset],
        camera_id=CAMERA_ID,
    )


def keyframe_image_name(run_name: str, image_names: Sequence[str], kf_id: int, frame: int) -> str:
    """The COLMAP image name of keyframe ``kf_id`` (frame ``frame``) of run ``run_name``:
    ``<run>/<left image path in the run>`` (``<run>/keyframe_NNNNNN`` without one)."""
    if frame < len(image_names):
        return f"{run_name}/{image_names[frame]}"
    return f"{run_name}/keyframe_{kf_id:06d}"


def new_reconstruction(calib: StereoCalib):
    """An empty ``pycolmap.Reconstruction`` holding the map's camera (:func:`colmap_camera`,
    COLMAP pixel convention) on a trivial rig."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(colmap_camera(calib, COLMAP_PIXEL_OFFSET))
    return rec


def add_run_to_reconstruction(rec, run: RunMap, image_id: int, landmark_offset: int) -> int:
    """Add one run's keyframes (images ``image_id + 1`` on) and the landmarks they observe
    (3D points ``1 + landmark_offset + landmark index``) to ``rec``; returns the last image id.
    A landmark is seen by the keyframes of its own run only, so a run's points are complete."""
    import pycolmap

    tracks: dict[int, list[tuple[int, int]]] = {}
    for kf in run.keyframes:
        image_id += 1
        name = keyframe_image_name(run.name, run.image_names, kf.id, kf.frame_index)
        keypoints = np.asarray(kf.keypoints, np.float64).reshape(-1, 2) + COLMAP_PIXEL_OFFSET
        image = pycolmap.Image(
            name=name, keypoints=keypoints, camera_id=CAMERA_ID, image_id=image_id
        )
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(invert(kf.world_from_cam)[:3, :4]))
        seen: set[int] = set()
        for idx, lid in enumerate(np.asarray(kf.landmark_ids)):
            lid = int(lid)
            if lid < 0 or lid in seen:
                continue
            seen.add(lid)
            tracks.setdefault(lid, []).append((image_id, idx))
    for lid in sorted(tracks):
        track = pycolmap.Track()
        for iid, idx in tracks[lid]:
            track.add_element(iid, idx)
        point = pycolmap.Point3D(
            xyz=np.asarray(run.landmarks_world[lid], np.float64),
            track=track,
            color=np.array([128, 128, 128], np.uint8),
        )
        rec.add_point3D_with_id(1 + landmark_offset + lid, point)
    return image_id


def map_to_reconstruction(m: Map):
    """A ``pycolmap.Reconstruction`` of the map (see the module docstring). 3D point ids are
    ``1 + landmark index`` (landmark indices of later runs offset by the earlier runs' counts);
    landmarks no keyframe observes are left out."""
    rec = new_reconstruction(m.calib)
    image_id = 0
    landmark_offset = 0
    for run in m.runs.values():
        image_id = add_run_to_reconstruction(rec, run, image_id, landmark_offset)
        landmark_offset += len(run.landmarks_world)
    return rec


def colour_folder(
    run_paths: Iterable[str | os.PathLike], image_names: Iterable[str]
) -> Path | None:
    """The folder to colour the points from: the one parent folder of all runs, when every image
    (``image_names``, COLMAP names) is a file there; None otherwise (the points stay grey)."""
    parents = {Path(p).resolve().parent for p in run_paths}
    if len(parents) != 1:
        return None
    parent = parents.pop()
    return parent if all((parent / name).is_file() for name in image_names) else None


def _colour_from_images(rec, m: Map) -> bool:
    """Colour the points from the keyframe images when all runs sit in one parent folder."""
    names = [image.name for image in rec.images.values()]
    parent = colour_folder([run.path for run in m.runs.values()], names)
    return parent is not None and bool(rec.extract_colors_for_all_images(str(parent)))


def export_colmap(
    m: Map, folder: str | os.PathLike, fmt: str = "text", colour: bool = True
) -> Path:
    """Write the map as a COLMAP model into ``folder`` (``cameras/images/points3D`` + rigs and
    frames, ``.txt`` for ``fmt="text"``, ``.bin`` for ``"binary"``); read it back with
    ``pycolmap.Reconstruction(folder)``. The model is written into a sibling temp folder first and
    renamed into place."""
    folder = Path(folder)
    rec = map_to_reconstruction(m)
    if colour:
        _colour_from_images(rec, m)
    tmp = folder.parent / f".{folder.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        if fmt == "text":
            rec.write_text(str(tmp))
        elif fmt == "binary":
            rec.write_binary(str(tmp))
        else:
            raise ValueError(f"colmap format {fmt!r}: text or binary")
        if folder.exists():
            shutil.rmtree(folder)
        os.replace(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder
