"""The ground plane of a trajectory and the local frame of a frame (paper supplement,
"Global to Local Frame Transformations").

The ground plane itself (:class:`slamsteer.paths.GroundPlane`, estimated from the trajectories
by :func:`slamsteer.paths.estimate_ground_plane`) lives below the labels and the map.

Ground-plane coordinates are ``(e1, e2)`` with ``e1 x e2 = up`` (right-handed, seen from above),
so a counter-clockwise rotation is positive and "left of a direction d" is ``+90 deg`` from d.
"""

from __future__ import annotations

import numpy as np

from slamsteer.errors import UserError
from slamsteer.paths import GroundPlane


def camera_directions(world_from_cam: np.ndarray, plane: GroundPlane) -> np.ndarray:
    """(N, 2) unit ground-plane directions of the camera's optical (z) axis of (N, 4, 4) poses.

    Rows whose optical axis is vertical come back as NaN (callers drop them).
    """
    d = plane.to_2d(np.asarray(world_from_cam)[:, :3, 2])
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(norm > 1e-9, d / norm, np.nan)


def to_local(vectors: np.ndarray, x_dirs: np.ndarray) -> np.ndarray:
    """Rotate (M, 2) ground-plane vectors into local frames whose x' is the unit (M, 2) ``x_dirs``
    and y' is 90 deg counter-clockwise (LEFT) of it. Returns (M, 2) = (dx, dy) in metres."""
    vx, vy = vectors[:, 0], vectors[:, 1]
    cx, cy = x_dirs[:, 0], x_dirs[:, 1]
    return np.stack([cx * vx + cy * vy, cx * vy - cy * vx], axis=-1)


def signed_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Counter-clockwise angle (rad, in (-pi, pi]) from 2D vectors ``a`` to ``b``, both (M, 2)."""
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    dot = (a * b).sum(axis=1)
    return np.arctan2(cross, dot)


def move_to_point(world_from_cam: np.ndarray, point_cam: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses with the same orientation whose origin is moved to ``point_cam`` (3,),
    a point fixed in the camera frame (metres), e.g. the rear axle: ``cam_from_vehicle[:3, 3]``."""
    out = np.array(world_from_cam, dtype=np.float64, copy=True)
    out[:, :3, 3] = out[:, :3, 3] + out[:, :3, :3] @ np.asarray(
        point_cam, dtype=np.float64
    ).reshape(3)
    return out


def _vehicle_from_cam(meta: dict) -> np.ndarray | None:
    """The 4x4 ``camera_rig.vehicle_from_cam`` of a run's ``meta.json``; None when it has no rig."""
    rig = meta.get("camera_rig") if isinstance(meta, dict) else None
    if not isinstance(rig, dict) or "vehicle_from_cam" not in rig:
        return None
    vfc = np.asarray(rig["vehicle_from_cam"], dtype=np.float64)
    if vfc.shape != (4, 4) or not np.isfinite(vfc).all():
        raise UserError("meta.json: camera_rig.vehicle_from_cam must be a finite 4x4 matrix")
    return vfc


def rear_axle_in_camera(meta: dict) -> np.ndarray | None:
    """(3,) rear-axle point (vehicle-frame origin) in the camera frame, metres, from a run's
    ``meta.json`` key ``camera_rig.vehicle_from_cam`` (4x4); None when the run has no rig."""
    vfc = _vehicle_from_cam(meta)
    return None if vfc is None else -vfc[:3, :3].T @ vfc[:3, 3]


def vehicle_forward_in_camera(meta: dict) -> np.ndarray | None:
    """(3,) unit forward axis of the car (vehicle x) in the camera frame, from the same rig key;
    None when the run has no rig."""
    vfc = _vehicle_from_cam(meta)
    return None if vfc is None else vfc[0, :3] / np.linalg.norm(vfc[0, :3])
