"""Fixed-dx pairing: a trajectory parametrised by its path length in the ground plane.

Frame rate and speed vary, so a frame is not paired with "the next frame" but with the pose a
fixed path distance ``dx`` ahead (and, for the direction of motion, ``dx`` behind), interpolated
along the path by arc length (a chord-length cubic spline through the frames). A query whose two surrounding frames
are more than ``max_gap_m`` apart (frames dropped, a jump) or that falls outside the path gets no
pose, so every label is either exact to the interpolation or absent.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline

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
            return np.stack([np.interp(s_query, ks, kxy[:, 0]), np.interp(s_query, ks, kxy[:, 1])], axis=-1)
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


def fixed_dx_pairs(path: ArcPath, dx_m: float, max_gap_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For every frame: the positions ``dx_m`` behind and ahead along the path and whether both exist.

    Returns (behind (N, 2), ahead (N, 2), ok (N,) bool). Frames within ``dx_m`` of either end
    of the path, or whose pairs would be interpolated across a gap, have ``ok = False``.
    """
    back, fwd = path.s - dx_m, path.s + dx_m
    ok = path.valid(back, max_gap_m) & path.valid(fwd, max_gap_m)
    return path.at(back), path.at(fwd), ok
