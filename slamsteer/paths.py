"""Trajectories in the ground plane, below the map and the labels: the ground plane shared by
trajectories, a path parametrised by its length, closest points on a path.

A map's frame is its base run's first left camera (OpenCV: x right, y DOWN, z forward), not z-up,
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
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial import cKDTree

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


#: Steps shorter than this (m) count as "no motion" when building the arc-length knots.
STATIONARY_M = 1e-9


@dataclass
class ArcPath:
    """A ground-plane path. ``xy`` (N, 2) metres, one row per frame; ``s`` (N,) cumulative path
    length (m, non-decreasing, ``s[0] = 0``). ``knots`` indexes the rows where the path moved,
    so ``s[knots]`` is strictly increasing for interpolation."""

    xy: np.ndarray
    s: np.ndarray
    knots: np.ndarray
    _spline: CubicSpline | None = field(default=None, repr=False)

    @classmethod
    def from_xy(cls, xy: np.ndarray) -> ArcPath:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(step)])
        knots = np.concatenate([[0], np.flatnonzero(step > STATIONARY_M) + 1])
        return cls(xy=xy, s=s, knots=knots)

    @property
    def length(self) -> float:
        """Total path length (m)."""
        return float(self.s[-1])

    def at(self, s_query: np.ndarray) -> np.ndarray:
        """(M, 2) positions at path lengths ``s_query`` (M,), clipped to the path.

        A cubic spline through the frames, parametrised by chord length (linear below 4 frames):
        linear interpolation would cut corners by the sagitta step^2 / 8R (12 mm at KITTI's
        1 m steps in a 10 m turn), the spline by orders of magnitude less."""
        ks, kxy = self.s[self.knots], self.xy[self.knots]
        if len(ks) == 1:
            return np.repeat(kxy, len(np.atleast_1d(s_query)), axis=0)
        s_query = np.clip(np.asarray(s_query, dtype=np.float64), ks[0], ks[-1])
        if len(ks) < 4:
            return np.stack(
                [np.interp(s_query, ks, kxy[:, 0]), np.interp(s_query, ks, kxy[:, 1])], axis=-1
            )
        if self._spline is None:
            self._spline = CubicSpline(ks, kxy, axis=0)
        return self._spline(s_query)

    def valid(self, s_query: np.ndarray, max_gap_m: float, eps: float = 1e-9) -> np.ndarray:
        """(M,) bool: ``s_query`` lies on the path and its two surrounding frames are at most
        ``max_gap_m`` apart along the path."""
        ks = self.s[self.knots]
        s_query = np.asarray(s_query, dtype=np.float64)
        inside = (s_query >= -eps) & (s_query <= ks[-1] + eps)
        if len(ks) == 1:
            return inside & (np.abs(s_query) <= eps)
        hi = np.clip(np.searchsorted(ks, s_query, side="left"), 1, len(ks) - 1)
        gap = ks[hi] - ks[hi - 1]
        return inside & (gap <= max_gap_m + eps)


#: Nearest path vertices examined per query (their two adjacent segments each).
K_CANDIDATES = 8


@dataclass
class ClosestPoints:
    """Closest points of M query positions on a path.

    ``s`` (M,) path length of the closest point (m); ``distance`` (M,) Euclidean distance to it
    (m; inf where no segment passed the heading test); ``lateral`` (M,) signed offset of the query
    from the path (m, positive = LEFT of the path's direction); ``alongside`` (M,) bool: the foot
    of the perpendicular lies on the path (not before its start or past its end) and the distance
    is finite.
    """

    s: np.ndarray
    distance: np.ndarray
    lateral: np.ndarray
    alongside: np.ndarray


class PathIndex:
    """A path with a k-d tree over its vertices for closest-point queries."""

    def __init__(self, path: ArcPath):
        self.path = path
        self.points = path.xy[path.knots]
        self.s_knots = path.s[path.knots]
        seg = np.diff(self.points, axis=0)
        self.seg_len = np.linalg.norm(seg, axis=1)
        self.seg_dir = seg / self.seg_len[:, None] if len(seg) else seg
        self.tree = cKDTree(self.points)

    def closest(
        self, xy: np.ndarray, dirs: np.ndarray | None = None, max_heading_diff_deg: float = 180.0
    ) -> ClosestPoints:
        """Closest points of (M, 2) positions on the path (polyline through the frames).

        With ``dirs`` (M, 2) unit motion directions, only path segments whose direction is
        within ``max_heading_diff_deg`` of the query's count (so a crossing road at an
        intersection or the opposite leg of a loop is never taken); NaN directions disable the test.
        """
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        m, nseg = len(xy), len(self.seg_len)
        if nseg == 0:
            d = np.linalg.norm(xy - self.points[0], axis=1)
            return ClosestPoints(np.zeros(m), d, np.zeros(m), np.zeros(m, dtype=bool))
        k = min(K_CANDIDATES, len(self.points))
        _, idx = self.tree.query(xy, k=k)
        idx = np.asarray(idx).reshape(m, k)
        cand = np.clip(np.concatenate([idx - 1, idx], axis=1), 0, nseg - 1)
        start, direction, length = self.points[cand], self.seg_dir[cand], self.seg_len[cand]
        rel = xy[:, None, :] - start
        t_raw = (rel * direction).sum(axis=-1)
        t = np.clip(t_raw, 0.0, length)
        foot = start + t[..., None] * direction
        dist = np.linalg.norm(xy[:, None, :] - foot, axis=-1)
        if dirs is not None:
            cos = (direction * np.asarray(dirs)[:, None, :]).sum(axis=-1)
            reject = cos < np.cos(np.radians(max_heading_diff_deg)) - 1e-12
            dist = np.where(reject & np.isfinite(cos), np.inf, dist)
        best = np.argmin(dist, axis=1)
        rows = np.arange(m)
        seg_b, t_b, traw_b = cand[rows, best], t[rows, best], t_raw[rows, best]
        dist_b = dist[rows, best]
        dir_b, rel_b = direction[rows, best], rel[rows, best]
        lateral = dir_b[:, 0] * rel_b[:, 1] - dir_b[:, 1] * rel_b[:, 0]
        eps = 1e-9
        alongside = np.isfinite(dist_b)
        alongside &= ~((seg_b == 0) & (traw_b < -eps))
        alongside &= ~((seg_b == nseg - 1) & (traw_b > self.seg_len[seg_b] + eps))
        return ClosestPoints(self.s_knots[seg_b] + t_b, dist_b, lateral, alongside)


def path_directions(path: ArcPath, half_window_m: float = 0.5) -> np.ndarray:
    """(N, 2) unit direction of motion at every frame: the chord over +-``half_window_m``."""
    ahead = path.at(np.minimum(path.s + half_window_m, path.length))
    behind = path.at(np.maximum(path.s - half_window_m, 0.0))
    chord = ahead - behind
    norm = np.linalg.norm(chord, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(norm > 1e-9, chord / norm, np.nan)


def check_trajectory(name: str, world_from_cam: np.ndarray) -> np.ndarray:
    """(N, 4, 4) float64 of a run's poses, or a UserError naming the run (shape, NaN)."""
    poses = np.asarray(world_from_cam, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise UserError(
            f"run {name}: poses must be a non-empty (N, 4, 4) array, got shape {poses.shape}"
        )
    bad = ~np.isfinite(poses).all(axis=(1, 2))
    if bad.any():
        raise UserError(
            f"run {name}: pose of frame {int(np.flatnonzero(bad)[0])} is NaN or infinite "
            f"({int(bad.sum())} such frames)"
        )
    return poses
