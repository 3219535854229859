"""Fixed-dx pairing: a trajectory parametrised by its path length in the ground plane.

Frame rate and speed vary, so a frame is not paired with "the next frame" but with the pose a fixed
path distance ``dx`` ahead (and, for the direction of motion, ``dx`` behind), interpolated along the
path by arc length (a chord-length cubic spline through the frames). A query whose two surrounding
frames are more than ``max_gap_m`` apart (frames dropped, a jump) or that falls outside the path
gets no pose, so every label is either exact to the interpolation or absent.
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


def fixed_dx_pairs(
    path: ArcPath, dx_m: float, max_gap_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For every frame: the positions ``dx_m`` behind and ahead along the path and whether both
    exist.

    Returns (behind (N, 2), ahead (N, 2), ok (N,) bool). Frames within ``dx_m`` of either end
    of the path, or whose pairs would be interpolated across a gap, have ``ok = False``.
    """
    back, fwd = path.s - dx_m, path.s + dx_m
    ok = path.valid(back, max_gap_m) & path.valid(fwd, max_gap_m)
    return path.at(back), path.at(fwd), ok


def smooth_along_path(xy: np.ndarray, sigma_m: float) -> np.ndarray:
    """(N, 2) positions smoothed by a Gaussian of ``sigma_m`` metres of path length.

    Weights use the path length between frames, so the kernel is the same at any speed or frame
    rate; it is truncated at 3 sigma. Within 3 sigma of an end the sigma shrinks to a third of
    the distance to that end, so every window stays symmetric and inside the path (the end
    frames keep their raw positions). ``sigma_m = 0`` returns the input. Pose noise enters a
    label as a second difference of positions (dy ~ the angle between two chords), so a sigma
    well below dx removes most of it while a circle of radius R only shrinks by
    exp(-sigma^2 / 2R^2).
    """
    xy = np.asarray(xy, dtype=np.float64)
    n = len(xy)
    if sigma_m <= 0 or n < 3:
        return xy
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    sigma = np.minimum(sigma_m, np.minimum(s, s[-1] - s) / 3.0)
    lo = np.searchsorted(s, s - 3 * sigma, side="left")
    hi = np.searchsorted(s, s + 3 * sigma, side="right")
    idx = np.arange(n)
    width = int(max((idx - lo).max(), (hi - 1 - idx).max()))
    acc = np.zeros_like(xy)
    total = np.zeros(n)
    safe = np.maximum(sigma, 1e-12)
    for off in range(-width, width + 1):
        j = np.clip(idx + off, 0, n - 1)
        d = s[j] - s
        inside = (np.abs(d) <= 3 * sigma + 1e-12) & (idx + off >= 0) & (idx + off < n)
        w = np.where(inside, np.exp(-0.5 * (d / safe) ** 2), 0.0)
        acc += w[:, None] * xy[j]
        total += w
    return acc / total[:, None]
