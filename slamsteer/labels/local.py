"""The ground plane of a trajectory and the local frame of a frame (paper supplement,
"Global to Local Frame Transformations").

The map frame of VO is the first camera's frame (OpenCV: x right, y DOWN, z forward), not z-up,
and a simulator's ground truth is z-up; neither is assumed. The up direction is estimated from
the trajectories themselves (:func:`estimate_ground_plane`):

1. ``up0`` = minus the mean camera y axis over all frames (cameras are mounted upright);
2. if the camera positions span a plane (second singular value of the centred positions at
   least ``min_extent_m`` and the third below ``max_flatness`` of it), the plane normal, signed
   to agree with ``up0``, is the up direction (a plane fit is immune to camera pitch);
3. otherwise (a straight drive) ``up0`` with its component along the principal direction of
   motion removed (a pitched camera tilts its y axis only along the motion).

Ground-plane coordinates are ``(e1, e2)`` with ``e1 x e2 = up`` (right-handed, seen from above),
so a counter-clockwise rotation is positive and "left of a direction d" is ``+90 deg`` from d.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from slamsteer.errors import UserError


@dataclass(frozen=True)
class GroundPlane:
    """Orthonormal ground basis in the map frame: ``up`` (3,), ``e1`` (3,), ``e2`` (3,)."""

    up: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    method: str

    def to_2d(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) map-frame points or vectors -> (N, 2) ground-plane coordinates (m)."""
        points = np.asarray(points, dtype=np.float64)
        return np.stack([points @ self.e1, points @ self.e2], axis=-1)

    def as_dict(self) -> dict:
        return {
            "up": self.up.tolist(),
            "e1": self.e1.tolist(),
            "e2": self.e2.tolist(),
            "method": self.method,
        }


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def estimate_ground_plane(
    trajectories: Iterable[np.ndarray], min_extent_m: float = 2.0, max_flatness: float = 0.1
) -> GroundPlane:
    """Ground plane shared by trajectories of ``world_from_cam`` (N, 4, 4) in one frame.

    The rule is in the module docstring; ``method`` of the result says which branch was used.
    """
    poses = np.concatenate(
        [np.asarray(t, dtype=np.float64).reshape(-1, 4, 4) for t in trajectories]
    )
    if len(poses) == 0:
        raise UserError("no poses to estimate the ground plane from")
    up0 = -poses[:, :3, 1].mean(axis=0)
    if not np.linalg.norm(up0) > 1e-6:
        raise UserError("camera y axes cancel out; cannot tell up from the poses")
    up0 = _unit(up0)
    centred = poses[:, :3, 3] - poses[:, :3, 3].mean(axis=0)
    sv, basis = (
        np.linalg.svd(centred, full_matrices=False)[1:]
        if len(poses) >= 3
        else (np.zeros(3), np.eye(3))
    )
    rms = sv / np.sqrt(max(len(poses), 1))
    normal = basis[2] if len(basis) == 3 else up0
    if (
        rms[1] >= min_extent_m
        and rms[2] <= max_flatness * rms[1]
        and abs(normal @ up0) > np.cos(np.radians(45))
    ):
        up, method = _unit(normal if normal @ up0 > 0 else -normal), "plane_fit"
    elif rms[0] > 1e-9:
        direction = basis[0]
        up = up0 - (up0 @ direction) * direction
        if not np.linalg.norm(up) > 1e-6:
            raise UserError("the cameras' y axes lie along the direction of motion; cannot tell up")
        up, method = _unit(up), "camera_y_minus_motion"
    else:
        up, method = up0, "camera_y"
    forward = poses[0, :3, 2] - (poses[0, :3, 2] @ up) * up
    if not np.linalg.norm(forward) > 1e-6:
        forward = (
            np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0])
        )
    e1 = _unit(forward)
    e2 = np.cross(up, e1)
    return GroundPlane(up=up, e1=e1, e2=e2, method=method)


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
