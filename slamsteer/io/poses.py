"""Trajectory files: KITTI (12 numbers a line, 3x4 row-major world_from_cam) and TUM
(``t x y z qx qy qz qw``), as read by ``evo`` and the KITTI devkit."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from slamsteer.errors import UserError
from slamsteer.geometry import matrix_from_quat_wxyz, quat_wxyz_from_matrix
from slamsteer.io.atomic import write_text


def read_kitti_poses(path: str | os.PathLike) -> np.ndarray:
    """Read a KITTI pose file. Returns (N, 4, 4) float64 world_from_cam."""
    path = Path(path)
    try:
        data = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as exc:
        raise UserError(f"{path}: not a readable KITTI pose file ({exc})") from None
    if data.size == 0 or data.shape[1] != 12:
        raise UserError(
            f"{path}: expected 12 numbers a line (KITTI poses), got "
            f"{data.shape[1] if data.size else 0}"
        )
    if not np.all(np.isfinite(data)):
        raise UserError(f"{path}: pose file holds NaN or infinite values")
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    poses[:, :3, :4] = data.reshape(-1, 3, 4)
    return poses


def write_kitti_poses(path: str | os.PathLike, world_from_cam: np.ndarray) -> None:
    """Write (N, 4, 4) poses as a KITTI pose file, atomically."""
    rows = np.asarray(world_from_cam)[:, :3, :4].reshape(-1, 12)
    write_text(path, "".join(" ".join(f"{v:.9e}" for v in row) + "\n" for row in rows))


def read_tum_poses(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory. Returns (times (N,) s, world_from_cam (N, 4, 4))."""
    path = Path(path)
    try:
        data = np.loadtxt(path, dtype=np.float64, ndmin=2, comments="#")
    except (OSError, ValueError) as exc:
        raise UserError(f"{path}: not a readable TUM trajectory ({exc})") from None
    if data.size == 0 or data.shape[1] != 8:
        raise UserError(f"{path}: expected 8 numbers a line (TUM: t x y z qx qy qz qw)")
    if not np.all(np.isfinite(data)):
        raise UserError(f"{path}: trajectory holds NaN or infinite values")
    norms = np.linalg.norm(data[:, 4:8], axis=1)
    if np.any(norms < 1e-6):
        line = int(np.argmax(norms < 1e-6)) + 1
        raise UserError(
            f"{path}: quaternion of pose {line} is zero (qx qy qz qw must be a rotation)"
        )
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    poses[:, :3, 3] = data[:, 1:4]
    quat_wxyz = np.concatenate([data[:, 7:8], data[:, 4:7]], axis=1)
    poses[:, :3, :3] = matrix_from_quat_wxyz(quat_wxyz)
    return data[:, 0], poses


def write_tum_poses(path: str | os.PathLike, times: np.ndarray, world_from_cam: np.ndarray) -> None:
    """Write a TUM trajectory (``t x y z qx qy qz qw``), atomically."""
    world_from_cam = np.asarray(world_from_cam)
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    if len(times) != len(world_from_cam):
        raise ValueError(f"{len(times)} times for {len(world_from_cam)} poses")
    quat_wxyz = quat_wxyz_from_matrix(world_from_cam[:, :3, :3]).reshape(-1, 4)
    lines = []
    for t, pose, q in zip(times, world_from_cam, quat_wxyz):
        x, y, z = pose[:3, 3]
        lines.append(
            f"{t:.9f} {x:.9f} {y:.9f} {z:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f} {q[0]:.9f}\n"
        )
    write_text(path, "".join(lines))


def read_poses(path: str | os.PathLike) -> tuple[np.ndarray | None, np.ndarray]:
    """Read a KITTI or TUM file, told apart by the count of numbers a line.

    Returns (times or None for KITTI, world_from_cam (N, 4, 4)).
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such trajectory file")
    try:
        with open(path) as handle:
            first = next(
                (ln for ln in handle if ln.strip() and not ln.lstrip().startswith("#")), ""
            )
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(
            f"{path}: not a readable text trajectory ({exc.__class__.__name__})"
        ) from None
    count = len(first.split())
    if count == 12:
        return None, read_kitti_poses(path)
    if count == 8:
        return read_tum_poses(path)
    raise UserError(f"{path}: neither KITTI (12 numbers a line) nor TUM (8 numbers a line)")
