"""Fixed-dx pairing: a trajectory parametrised by its path length in the ground plane.

Frame rate and speed vary, so a frame is not paired with "the next frame" but with the pose a fixed
path distance ``dx`` ahead (and, for the direction of motion, ``dx`` behind), interpolated along the
path by arc length (a chord-length cubic spline through the frames). A query whose two surrounding
frames are more than ``max_gap_m`` apart (frames dropped, a jump) or that falls outside the path
gets no pose, so every label is either exact to the interpolation or absent.
"""

from __future__ import annotations

import numpy as np

from slamsteer.paths import ArcPath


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
