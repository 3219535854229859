"""Stereo front end: gridded FAST corners, KLT tracking, row-constrained sub-pixel stereo, ORB.

Images are (H, W) uint8 grey, rectified. Points are (N, 2) float32 pixel coordinates (x right,
y down) of the full-resolution image. Nothing here knows about poses or the simulator.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from slamsteer.vo.config import VOConfig

#: ORB's patch radius (``HALF_PATCH_SIZE`` in OpenCV's orb.cpp) for the intensity-centroid angle.
ORB_HALF_PATCH = 15
_ORB_PAD = 32
# one pyramid level: descriptors are computed at level 0 only, and ORB would otherwise build
# (and blur) its 8 levels on every call (same descriptors, about 2.5x faster on KITTI frames)
_ORB = cv2.ORB_create(nfeatures=1, nlevels=1, edgeThreshold=31, patchSize=31)

_r = np.arange(-ORB_HALF_PATCH, ORB_HALF_PATCH + 1)
_PATCH_X, _PATCH_Y = np.meshgrid(_r, _r)
_PATCH_MASK = (_PATCH_X**2 + _PATCH_Y**2) <= ORB_HALF_PATCH**2 + 1
# the disc's pixels only: their offsets (dx, dy) and the centroid weights x and y
_DISC_DX = _PATCH_X[_PATCH_MASK].astype(np.int64)
_DISC_DY = _PATCH_Y[_PATCH_MASK].astype(np.int64)
_WEIGHT_X = _DISC_DX.astype(np.float32)
_WEIGHT_Y = _DISC_DY.astype(np.float32)


@dataclass
class Pyramid:
    """A grey image prepared for KLT. (OpenCV 5's Python binding of ``calcOpticalFlowPyrLK``
    no longer takes prebuilt pyramids, so the pyramid is built inside each KLT call.)"""

    image: np.ndarray
    max_level: int

    @staticmethod
    def build(gray: np.ndarray, window: int, max_level: int) -> Pyramid:
        """Wrap ``gray`` (H, W) uint8 for windows of ``window`` px and ``max_level`` levels."""
        return Pyramid(np.ascontiguousarray(gray), int(max_level))


def _klt(
    prev: Pyramid,
    cur: Pyramid,
    pts: np.ndarray,
    guess: np.ndarray,
    window: int,
    levels: int,
    iterations: int,
) -> tuple[np.ndarray, np.ndarray]:
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iterations, 0.01)
    levels = min(levels, prev.max_level, cur.max_level)
    nxt, status, _ = cv2.calcOpticalFlowPyrLK(
        prev.image,
        cur.image,
        pts.reshape(-1, 1, 2),
        guess.reshape(-1, 1, 2).copy(),
        winSize=(window, window),
        maxLevel=levels,
        criteria=criteria,
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
    )
    return nxt.reshape(-1, 2), status.reshape(-1).astype(bool)


def _inside(pts: np.ndarray, width: int, height: int, border: float) -> np.ndarray:
    return (
        (pts[:, 0] >= border)
        & (pts[:, 1] >= border)
        & (pts[:, 0] <= width - 1 - border)
        & (pts[:, 1] <= height - 1 - border)
    )


def track_features(
    prev: Pyramid, cur: Pyramid, pts: np.ndarray, guess: np.ndarray | None, config: VOConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Track ``pts`` (N, 2) from ``prev`` to ``cur`` with pyramidal KLT.

    ``guess`` (N, 2) is the predicted position in ``cur`` (e.g. landmarks projected with a
    constant-velocity pose), or None for "no motion". Returns the tracked points (N, 2) float32
    and a validity mask (N,) (KLT converged, inside the image, forward-backward consistent).
    """
    if len(pts) == 0:
        return pts.reshape(0, 2).astype(np.float32), np.zeros(0, bool)
    pts = np.ascontiguousarray(pts, dtype=np.float32)
    guess = pts if guess is None else np.ascontiguousarray(guess, dtype=np.float32)
    h, w = cur.image.shape[:2]
    nxt, ok = _klt(
        prev, cur, pts, guess, config.klt_window, config.klt_levels, config.klt_iterations
    )
    ok &= _inside(nxt, w, h, 1.0)
    if config.klt_fb_check and ok.any():
        # started at the original points, the backward pass needs no coarse levels
        back, ok_back = _klt(
            cur,
            prev,
            nxt[ok],
            pts[ok],
            config.klt_window,
            config.klt_fb_levels,
            config.klt_iterations,
        )
        err = np.linalg.norm(back - pts[ok], axis=1)
        idx = np.flatnonzero(ok)
        ok[idx[~(ok_back & (err <= config.klt_fb_max_px))]] = False
    return nxt, ok


def stereo_match(
    left: Pyramid,
    right: Pyramid,
    pts: np.ndarray,
    disparity_guess: np.ndarray | float,
    config: VOConfig,
    levels: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel stereo correspondences of left-image points ``pts`` (N, 2) in a rectified pair.

    KLT from left to right starting at ``x - disparity_guess`` (pixels, scalar or (N,)), then
    the epipolar constraint (|dy| <= ``stereo_max_dy_px``), the disparity range and an optional
    right-to-left consistency check. ``levels`` (default ``stereo_levels``) sets the pyramid
    depth of the search. Returns the disparity (N,) float64 (``x_left - x_right``, positive) and
    a validity mask (N,).
    """
    n = len(pts)
    if n == 0:
        return np.zeros(0), np.zeros(0, bool)
    pts = np.ascontiguousarray(pts, dtype=np.float32)
    guess = pts.copy()
    guess[:, 0] -= np.broadcast_to(np.asarray(disparity_guess, dtype=np.float32), (n,))
    h, w = right.image.shape[:2]
    levels = config.stereo_levels if levels is None else levels
    nxt, ok = _klt(left, right, pts, guess, config.stereo_window, levels, config.klt_iterations)
    disparity = (pts[:, 0] - nxt[:, 0]).astype(np.float64)
    ok &= np.abs(nxt[:, 1] - pts[:, 1]) <= config.stereo_max_dy_px
    ok &= (disparity >= config.min_disparity_px) & (disparity <= config.max_disparity_px)
    ok &= _inside(nxt, w, h, 1.0)
    if config.stereo_lr_check and ok.any():
        idx = np.flatnonzero(ok)
        back, ok_back = _klt(
            right,
            left,
            nxt[idx],
            pts[idx],
            config.stereo_window,
            config.stereo_lr_levels,
            config.klt_iterations,
        )
        err = np.abs(back[:, 0] - pts[idx, 0]) + np.abs(back[:, 1] - pts[idx, 1])
        ok[idx[~(ok_back & (err <= config.stereo_lr_max_px))]] = False
    return disparity, ok


def detect_features(
    gray: np.ndarray, existing: np.ndarray, config: VOConfig, budget: int | None = None
) -> np.ndarray:
    """New FAST corners spread over a grid of ``grid_cell_px`` buckets, away from ``existing``.

    ``existing`` (M, 2) are points already tracked; a bucket's quota (``max_features`` over the
    number of buckets) counts them, and new corners keep ``min_corner_distance_px`` from them.
    The strongest corners of each bucket win. Returns (K, 2) float32, K <= ``budget``
    (default ``max_features - M``). A textureless image yields (0, 2).
    """
    h, w = gray.shape[:2]
    budget = config.max_features - len(existing) if budget is None else budget
    if budget <= 0:
        return np.zeros((0, 2), np.float32)
    cell = config.grid_cell_px
    cols, rows = -(-w // cell), -(-h // cell)
    quota = max(1, round(config.max_features / (cols * rows)))
    mask = np.zeros((h, w), np.uint8)
    b = config.border_px
    mask[b : h - b, b : w - b] = 255
    radius = round(config.min_corner_distance_px)
    if radius > 0:
        for x, y in np.round(existing).astype(int):
            cv2.circle(mask, (int(x), int(y)), radius, 0, -1)
    threshold = config.fast_threshold
    while True:
        fast = cv2.FastFeatureDetector_create(threshold, nonmaxSuppression=True)
        kps = fast.detect(gray, mask)
        if len(kps) >= budget or threshold <= config.fast_threshold_min:
            break
        threshold = max(config.fast_threshold_min, threshold // 2)
    if not kps:
        return np.zeros((0, 2), np.float32)
    pts = cv2.KeyPoint_convert(kps).reshape(-1, 2).astype(np.float32)
    response = np.array([k.response for k in kps], np.float32)
    cell_id = (pts[:, 1] // cell).astype(np.int64) * cols + (pts[:, 0] // cell).astype(np.int64)
    used = np.zeros(cols * rows, np.int64)
    if len(existing):
        ex = np.asarray(existing)
        ex_cell = (np.clip(ex[:, 1], 0, h - 1) // cell).astype(np.int64) * cols + (
            np.clip(ex[:, 0], 0, w - 1) // cell
        ).astype(np.int64)
        used = np.bincount(ex_cell, minlength=cols * rows)
    order = np.lexsort((-response, cell_id))
    sorted_cells = cell_id[order]
    first = np.searchsorted(sorted_cells, sorted_cells, side="left")
    rank = np.arange(len(order)) - first
    keep = order[rank < quota - used[sorted_cells]]
    if len(keep) > budget:
        keep = keep[np.argsort(-response[keep])[:budget]]
    return pts[keep]


def orb_angles(gray: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """ORB orientation (degrees, [0, 360)) of ``pts`` (N, 2): the intensity centroid over a
    disc of radius 15 px, as OpenCV's ORB computes it at pyramid level 0."""
    if len(pts) == 0:
        return np.zeros(0, np.float32)
    r = ORB_HALF_PATCH
    padded = cv2.copyMakeBorder(gray, r, r, r, r, cv2.BORDER_REFLECT_101)
    width = padded.shape[1]
    ij = np.round(pts).astype(np.int64)
    x = np.clip(ij[:, 0], 0, gray.shape[1] - 1)
    y = np.clip(ij[:, 1], 0, gray.shape[0] - 1)
    centre = (y + r) * width + (x + r)
    patches = padded.ravel()[centre[:, None] + (_DISC_DY * width + _DISC_DX)[None, :]]
    patches = patches.astype(np.float32)
    # einsum, not BLAS: the sums are exact integers either way, and a threaded sgemv stalls on a
    # busy machine. (N, disc) x (disc,) -> (N,)
    m10 = np.einsum("ij,j->i", patches, _WEIGHT_X)
    m01 = np.einsum("ij,j->i", patches, _WEIGHT_Y)
    return (np.degrees(np.arctan2(m01, m10)) % 360.0).astype(np.float32)


def describe(gray: np.ndarray, pts: np.ndarray, angles: np.ndarray | None = None) -> np.ndarray:
    """Oriented 32-byte ORB descriptors (N, 32) uint8 of ``pts`` (N, 2) at pyramid level 0.

    Every point gets a descriptor: the image is padded (reflected) so that ORB keeps points near
    the border. ``angles`` in degrees default to :func:`orb_angles`.
    """
    n = len(pts)
    if n == 0:
        return np.zeros((0, 32), np.uint8)
    angles = orb_angles(gray, pts) if angles is None else angles
    padded = cv2.copyMakeBorder(
        gray, _ORB_PAD, _ORB_PAD, _ORB_PAD, _ORB_PAD, cv2.BORDER_REFLECT_101
    )
    kps = [
        cv2.KeyPoint(float(x) + _ORB_PAD, float(y) + _ORB_PAD, 31.0, float(a), 0.0, 0, i)
        for i, ((x, y), a) in enumerate(zip(pts, angles))
    ]
    kps_out, desc = _ORB.compute(padded, kps)
    out = np.zeros((n, 32), np.uint8)
    if desc is not None and len(kps_out):
        out[np.array([k.class_id for k in kps_out])] = desc
    return out


def triangulate(
    pts: np.ndarray,
    disparity: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    baseline: float,
) -> np.ndarray:
    """Points (N, 3) float64 in the left camera frame (metres, OpenCV axes) of left pixels
    ``pts`` (N, 2) and disparities (N,) px of a rectified rig with ``baseline`` metres."""
    z = fx * baseline / disparity
    x = (pts[:, 0] - cx) * z / fx
    y = (pts[:, 1] - cy) * z / fy
    return np.stack([x, y, z], axis=1)
