"""Rigid-body helpers. Poses are 4x4 float64 ``a_from_b`` matrices (map points of frame b into a).

Frames (DESIGN.md section 2):
- camera: OpenCV, x right, y down, z forward;
- vehicle: x forward, y left, z up, origin on the ground below the rear axle;
- simulator world: z up, metres;
- map: the first left camera of the map's base run (OpenCV axes, so y down, not z up), metres;
  a map's poses are ``map_from_cam``.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

#: Rotation taking camera-frame vectors into the vehicle frame (camera looking along vehicle +x).
VEHICLE_FROM_CAM_ROT = np.array(
    [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=np.float64
)


def make_pose(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4x4 pose from a 3x3 rotation and a 3-vector translation."""
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return pose


def invert(pose: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 pose (or a stack of them, shape (..., 4, 4))."""
    pose = np.asarray(pose, dtype=np.float64)
    out = np.zeros_like(pose)
    rot_t = np.swapaxes(pose[..., :3, :3], -1, -2)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rot_t, pose[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def rot_z(yaw: float) -> np.ndarray:
    """3x3 rotation about +z by ``yaw`` radians (counter-clockwise seen from above)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def world_from_vehicle(x: float, y: float, yaw: float, z: float = 0.0) -> np.ndarray:
    """Pose of a vehicle on the ground plane: position (x, y, z) in metres, heading ``yaw`` rad."""
    return make_pose(rot_z(yaw), (x, y, z))


def vehicle_from_cam(forward: float, left: float, up: float, pitch: float = 0.0) -> np.ndarray:
    """Mounting of a camera on the vehicle: offset in metres, ``pitch`` rad (positive looks
    down)."""
    pitch_rot = np.array(
        [[np.cos(pitch), 0.0, np.sin(pitch)], [0.0, 1.0, 0.0], [-np.sin(pitch), 0.0, np.cos(pitch)]]
    )
    return make_pose(pitch_rot @ VEHICLE_FROM_CAM_ROT, (forward, left, up))


def yaw_from_rotation(rotation: np.ndarray) -> float:
    """Heading (rad) of a world_from_vehicle rotation: angle of the vehicle x axis in world xy."""
    return float(np.arctan2(rotation[1, 0], rotation[0, 0]))


def quat_wxyz_from_matrix(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a 3x3 rotation, or (N, 4) for (N, 3, 3)."""
    q_xyzw = Rotation.from_matrix(rotation).as_quat()
    return np.roll(q_xyzw, 1, axis=-1)


def matrix_from_quat_wxyz(quat_wxyz: np.ndarray) -> np.ndarray:
    """3x3 rotation of a (w, x, y, z) quaternion, or (N, 3, 3) for (N, 4)."""
    return Rotation.from_quat(
        np.roll(np.asarray(quat_wxyz, dtype=np.float64), -1, axis=-1)
    ).as_matrix()


def interpolate_poses(times: np.ndarray, poses: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Poses at ``query`` times: linear in translation, SLERP in rotation.

    ``times`` (N,) strictly increasing, ``poses`` (N, 4, 4); query times are clipped to the range.
    Returns (M, 4, 4).
    """
    times = np.asarray(times, dtype=np.float64)
    query = np.clip(np.asarray(query, dtype=np.float64), times[0], times[-1])
    slerp = Slerp(times, Rotation.from_matrix(poses[:, :3, :3]))
    out = np.tile(np.eye(4), (len(query), 1, 1))
    out[:, :3, :3] = slerp(query).as_matrix()
    for k in range(3):
        out[:, k, 3] = np.interp(query, times, poses[:, k, 3])
    return out


def rotation_angle(rotation: np.ndarray) -> np.ndarray:
    """Angle (rad, in [0, pi]) of a rotation matrix (3, 3) or stack (..., 3, 3); NaN for NaN.

    ``atan2(|vee(R - R^T)| / 2, (trace(R) - 1) / 2)`` of the nearest rotation (SVD projection,
    only for matrices that are not orthonormal to 1e-12, e.g. KITTI's 7-digit pose files): accurate
    near 0, where the arccos of the trace loses half the digits (0.002 deg on those files), and the
    angle SciPy's (and so evo's) rotation vector has. The KITTI devkit port in
    :mod:`slamsteer.metrics` keeps the devkit's own arccos formula.
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    flat = rotation.reshape(-1, 3, 3)
    gram = np.swapaxes(flat, 1, 2) @ flat - np.eye(3)
    fix = ~(np.abs(gram) <= 1e-12).all(axis=(1, 2)) & np.isfinite(flat).all(axis=(1, 2))
    if fix.any():
        u, _, vt = np.linalg.svd(flat[fix])
        u[:, :, 2] *= np.sign(np.linalg.det(u @ vt))[:, None]
        flat = flat.copy()
        flat[fix] = u @ vt
    skew = np.stack(
        [
            flat[:, 2, 1] - flat[:, 1, 2],
            flat[:, 0, 2] - flat[:, 2, 0],
            flat[:, 1, 0] - flat[:, 0, 1],
        ],
        axis=-1,
    )
    cos = 0.5 * (np.trace(flat, axis1=1, axis2=2) - 1.0)
    return np.arctan2(0.5 * np.linalg.norm(skew, axis=-1), cos).reshape(rotation.shape[:-2])


@lru_cache(maxsize=16)
def _box_grid(length: float, width: float, nx: int, ny: int) -> np.ndarray:
    uu, vv = np.meshgrid(
        np.linspace(-length / 2, length / 2, nx), np.linspace(-width / 2, width / 2, ny)
    )
    grid = np.stack([uu.ravel(), vv.ravel()], axis=1)
    grid.flags.writeable = False
    return grid


def box_points(
    x: np.ndarray, y: np.ndarray, yaw: np.ndarray, length: float, width: float, nx=9, ny=5
) -> np.ndarray:
    """(M * nx * ny, 2) sample points (a regular nx x ny grid, edges included) of boxes centred
    at ``x``, ``y`` (M,) m with headings ``yaw`` (M,) rad, ``length`` x ``width`` m; the points
    of box m are rows ``m * nx * ny`` to ``(m + 1) * nx * ny``. The lane queries of the towns and
    the replay's corridor sample a car's footprint with it."""
    x, y, yaw = (np.atleast_1d(np.asarray(v, np.float64)) for v in (x, y, yaw))
    g = _box_grid(float(length), float(width), int(nx), int(ny))
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    px = x[:, None] + c * g[:, 0] - s * g[:, 1]
    py = y[:, None] + s * g[:, 0] + c * g[:, 1]
    return np.stack([px, py], axis=2).reshape(-1, 2)
