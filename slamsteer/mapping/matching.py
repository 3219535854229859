"""Matching and PnP of one left image against a map (paper section 2.3): ORB descriptor matching
(brute force with Lowe's ratio, or guided by a predicted pose), PnP in LO-RANSAC with refinement
and covariance (pycolmap), and the acceptance of one frame (inliers, inlier ratio).
:func:`match_descriptors` also serves loop verification (:mod:`slamsteer.mapping.loops`).

Frames and conventions:

- poses are 4x4 float64 ``world_from_cam`` of the LEFT camera (OpenCV: x right, y down,
  z forward); "world" is the MAP frame for relocalizations and map keyframes (``map_from_cam``);
- covariances are 6x6 in GTSAM's Pose3 tangent order (rotation rx, ry, rz in rad, then
  translation tx, ty, tz in metres) for a RIGHT (body-frame) perturbation of ``world_from_cam``:
  ``world_from_cam_true = world_from_cam @ Expmap(xi)``, ``xi ~ N(0, covariance)``.

pycolmap (4.2) returns the covariance of ``cam_from_world`` in ceres' tangent space: rotation
first, as the vector part ``d`` of a LEFT quaternion increment ``q = [cos|d|, sin|d| d/|d|]``
(a rotation by ``2|d|``, so ``dtheta = 2 d``), then an additive translation ``dt``:
``R' = Exp(2 d) R``, ``t' = t + dt``. For ``world_from_cam = cam_from_world^-1`` the right
increment is, to first order, ``omega = -2 d`` and ``v = -dt - [t]x 2 d`` (``t`` the translation
of ``cam_from_world``); :func:`gtsam_covariance_from_colmap` applies this Jacobian. The test
``tests/test_relocalize.py`` checks it against a finite-difference reprojection Jacobian.

No simulator, torch or rerun here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import cv2
import numpy as np

from slamsteer.geometry import invert
from slamsteer.io.calib import StereoCalib
from slamsteer.mapping.colmap_export import colmap_camera
from slamsteer.mapping.config import RelocalizeConfig

if TYPE_CHECKING:
    from slamsteer.mapping.map_index import MapIndex


@dataclass
class Relocalization:
    """One frame placed in the map.

    ``world_from_cam`` (4, 4) in the map frame; ``covariance`` (6, 6) GTSAM order and frame (see
    module docstring); ``inliers`` PnP inliers among ``matches`` 2D-3D matches;
    ``keyframe_ids`` the map keyframes matched against; ``reproj_rms_px`` over the inliers;
    ``method``: "orb" (descriptor matches) or "klt" (:mod:`slamsteer.mapping.flow`).
    """

    world_from_cam: np.ndarray
    covariance: np.ndarray
    inliers: int
    matches: int
    inlier_ratio: float
    keyframe_ids: list[int] = field(default_factory=list)
    reproj_rms_px: float = float("nan")
    method: str = "orb"

    @property
    def cam_from_world(self) -> np.ndarray:
        return invert(self.world_from_cam)


# ---------------------------------------------------------------------------- covariance


def skew(v: np.ndarray) -> np.ndarray:
    """3x3 cross-product matrix ``[v]x``."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def gtsam_covariance_from_colmap(
    covariance_colmap: np.ndarray, cam_from_world: np.ndarray
) -> np.ndarray:
    """Convert pycolmap's 6x6 ``cam_from_world`` covariance (ceres quaternion tangent ``d`` then
    additive translation) into the covariance of a right perturbation of ``world_from_cam`` in
    GTSAM order (rx, ry, rz, tx, ty, tz). ``cam_from_world`` (4, 4) is the estimate."""
    t = np.asarray(cam_from_world, dtype=np.float64)[:3, 3]
    jac = np.zeros((6, 6))
    jac[:3, :3] = -2.0 * np.eye(3)
    jac[3:, :3] = -2.0 * skew(t)
    jac[3:, 3:] = -np.eye(3)
    cov = jac @ np.asarray(covariance_colmap, dtype=np.float64) @ jac.T
    return 0.5 * (cov + cov.T)


# ---------------------------------------------------------------------------- matching


def match_descriptors(
    query: np.ndarray,
    train: np.ndarray,
    ratio: float = 0.8,
    max_hamming: int = 64,
    matcher: cv2.DescriptorMatcher | None = None,
    group: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force Hamming k=2 matching of binary descriptors (``query`` (N, 32), ``train``
    (M, 32) uint8) with Lowe's ``ratio`` test and a best distance of at most ``max_hamming``
    bits, then one match per query and one per train descriptor (the smallest distance wins; on
    a tie, the lower query index).

    With ``group`` (M,) the ratio test runs inside each group (a keyframe) separately, so that
    one point seen by two keyframes is not its own second-best. ``matcher``: a
    ``cv2.BFMatcher(cv2.NORM_HAMMING)`` to reuse. Returns (query indices, train indices), both
    (K,) int64, ordered by train index.
    """
    empty = np.zeros(0, np.int64), np.zeros(0, np.int64)
    if len(query) == 0 or len(train) < 2:
        return empty
    matcher = matcher or cv2.BFMatcher(cv2.NORM_HAMMING)
    query = np.ascontiguousarray(query)
    groups = (
        [np.arange(len(train))]
        if group is None
        else [np.flatnonzero(group == g) for g in np.unique(group)]
    )
    qi, ti, d = [], [], []
    for rows in groups:
        if len(rows) < 2:
            continue
        for pair in matcher.knnMatch(query, np.ascontiguousarray(train[rows]), k=2):
            if (
                len(pair) == 2
                and pair[0].distance <= max_hamming
                and pair[0].distance < ratio * pair[1].distance
            ):
                qi.append(pair[0].queryIdx)
                ti.append(rows[pair[0].trainIdx])
                d.append(pair[0].distance)
    if not qi:
        return empty
    qi, ti, d = np.array(qi, np.int64), np.array(ti, np.int64), np.array(d)
    for by_train in (False, True):  # one per query, then one per train
        key = ti if by_train else qi
        order = np.lexsort((d, key))
        first = np.ones(len(order), bool)
        first[1:] = key[order][1:] != key[order][:-1]
        keep = order[first]
        qi, ti, d = qi[keep], ti[keep], d[keep]
    return qi, ti


def guided_windows(
    points_cam: np.ndarray,
    calib: StereoCalib,
    trans_m: float,
    rot_rad: float,
    floor_px: float,
    max_px: float = np.inf,
) -> np.ndarray:
    """Guided-search radius (P,) in pixels of each map point at ``points_cam`` (P, 3), its
    position in the PRIOR's camera frame (metres, z > 0): ``floor_px`` (keypoint and landmark
    noise) plus the largest shift of its projection that a prior pose error of at most
    ``trans_m`` metres and ``rot_rad`` radians can cause, capped at ``max_px``.

    For a right perturbation ``(omega, v)`` of ``world_from_cam`` the point moves in the camera
    frame by ``[p]x omega - v``, its pixel by ``J ([p]x omega - v)`` with ``J`` (2, 3) the
    projection's Jacobian; the shift is at most ``|J [p]x| rot_rad + |J| trans_m`` (spectral
    norms, exact to first order for the worst direction of each)."""
    p = np.asarray(points_cam, np.float64).reshape(-1, 3)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    jac = np.zeros((len(p), 2, 3))
    jac[:, 0, 0] = calib.fx / z
    jac[:, 0, 2] = -calib.fx * x / z**2
    jac[:, 1, 1] = calib.fy / z
    jac[:, 1, 2] = -calib.fy * y / z**2
    skew_p = np.zeros((len(p), 3, 3))
    skew_p[:, 0, 1], skew_p[:, 0, 2], skew_p[:, 1, 2] = -z, y, -x
    skew_p -= np.swapaxes(skew_p, 1, 2)

    def spectral(m: np.ndarray) -> np.ndarray:  # largest singular value of each (2, 3)
        g = m @ np.swapaxes(m, 1, 2)
        a, b, c = g[:, 0, 0], g[:, 0, 1], g[:, 1, 1]
        return np.sqrt(0.5 * (a + c) + np.sqrt(0.25 * (a - c) ** 2 + b**2))

    shift = spectral(jac @ skew_p) * rot_rad + spectral(jac) * trans_m
    return np.minimum(floor_px + shift, max_px)


def _pairs_within(
    keypoints: np.ndarray, uv: np.ndarray, radius: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(keypoint indices, point indices), both (K,) int64: every keypoint (N, 2) within
    ``radius`` (M,) px of a predicted point (M, 2). The points are banded by radius (powers of
    sqrt(2) from the smallest), each band searched through a grid of cells of its largest radius
    (the 3x3 cells around a point), so that a few wide windows do not widen every search."""
    radius = np.asarray(radius, np.float32)
    ok = radius > 0
    if not ok.any() or len(keypoints) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    band = np.zeros(len(radius), np.int64)
    band[ok] = np.floor(2.0 * np.log2(radius[ok] / radius[ok].min())).astype(np.int64)
    # coordinates apart (float32, as compared below) and squared radii, gathered per pair
    kx, ky = keypoints[:, 0].astype(np.float32), keypoints[:, 1].astype(np.float32)
    ux, uy = uv[:, 0].astype(np.float32), uv[:, 1].astype(np.float32)
    r2 = radius * radius
    big = np.int64(1 << 20)
    off = np.array([-1, 0, 1], np.int64)
    out_q, out_t = [], []
    for b in np.unique(band[ok]):
        rows = np.flatnonzero(ok & (band == b))
        cell = float(radius[rows].max())
        kc = np.floor(keypoints / cell).astype(np.int64)
        kkey = kc[:, 0] * big + kc[:, 1]
        order = np.argsort(kkey, kind="stable")
        sorted_keys = kkey[order]
        lc = np.floor(uv[rows] / cell).astype(np.int64)
        nb = (
            (lc[:, 0, None, None] + off[None, :, None]) * big
            + (lc[:, 1, None, None] + off[None, None, :])
        ).reshape(-1)
        start = np.searchsorted(sorted_keys, nb, "left")
        counts = np.searchsorted(sorted_keys, nb, "right") - start
        total = int(counts.sum())
        if total == 0:
            continue
        ti = np.repeat(np.repeat(rows, 9), counts)
        qi = order[np.repeat(start - (np.cumsum(counts) - counts), counts) + np.arange(total)]
        dx, dy = kx[qi] - ux[ti], ky[qi] - uy[ti]
        near = dx * dx + dy * dy <= r2[ti]
        out_q.append(qi[near])
        out_t.append(ti[near])
    if not out_q:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(out_q).astype(np.int64), np.concatenate(out_t).astype(np.int64)


def guided_match(
    keypoints: np.ndarray,
    descriptors: np.ndarray,
    uv_pred: np.ndarray,
    train_desc: np.ndarray,
    window_px: float | np.ndarray,
    ratio: float,
    max_hamming: int,
    duplicate_px: float = 2.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Match keypoints to map points predicted at ``uv_pred`` (M, 2) pixels: each keypoint is
    compared (Hamming) only with the points projected within ``window_px`` of it (one radius, or
    (M,) one per map point, :func:`guided_windows`; grids of cells of the radius,
    :func:`_pairs_within`); Lowe's ratio among those, then one keypoint per map point.

    ``keypoints`` (N, 2), ``descriptors`` (N, 32) uint8, ``train_desc`` (M, 32) uint8. Returns
    (query indices, train indices), both (K,) int64.
    """
    empty = np.zeros(0, np.int64), np.zeros(0, np.int64)
    if len(keypoints) == 0 or len(uv_pred) == 0:
        return empty
    radius = np.broadcast_to(np.asarray(window_px, np.float32), (len(uv_pred),))
    qi, ti = _pairs_within(keypoints, uv_pred, radius)
    if len(qi) == 0:
        return empty
    uv32 = uv_pred.astype(np.float32)
    q64 = np.ascontiguousarray(descriptors).view(np.uint64)
    t64 = np.ascontiguousarray(train_desc).view(np.uint64)
    ham = np.bitwise_count(q64[qi] ^ t64[ti]).sum(axis=1, dtype=np.int64)
    # best and second best map point per keypoint (one sort on keypoint * 512 + distance)
    o = np.argsort(qi * 512 + ham)
    qi, ti, ham = qi[o], ti[o], ham[o]
    first = np.ones(len(qi), bool)
    first[1:] = qi[1:] != qi[:-1]
    best = np.flatnonzero(first)
    # the second best is the best of the others that are not the same point seen by another
    # keyframe (projected within ``duplicate_px`` of the best)
    group = np.cumsum(first) - 1
    dup = np.sum((uv32[ti] - uv32[ti[best[group]]]) ** 2, axis=1) <= np.float32(duplicate_px) ** 2
    rival = np.flatnonzero(~first & ~dup)
    second_ham = np.full(len(best), 1 << 30, np.int64)
    g, at = np.unique(group[rival], return_index=True)
    second_ham[g] = ham[rival[at]]
    good = (ham[best] <= max_hamming) & (ham[best] < ratio * second_ham)
    qi, ti, ham = qi[best[good]], ti[best[good]], ham[best[good]]
    # one keypoint per map point
    o = np.argsort(ti * 512 + ham)
    keep = np.ones(len(o), bool)
    keep[1:] = ti[o][1:] != ti[o][:-1]
    return qi[o[keep]], ti[o[keep]]


def project(
    points_world: np.ndarray, world_from_cam: np.ndarray, calib: StereoCalib
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (P, 2) of map points seen from a camera pose, and depth (P,) along its z."""
    cam_from_world = invert(world_from_cam)
    pc = points_world @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack(
            [calib.fx * pc[:, 0] / z + calib.cx, calib.fy * pc[:, 1] / z + calib.cy], axis=1
        )
    return uv, z


# ---------------------------------------------------------------------------- one frame


def prior_error_bound(config: RelocalizeConfig) -> tuple[float, float]:
    """(metres, radians): the error that guided matching must absorb for a prior given without
    its uncertainty: ``guided_prior_trans_m`` / ``guided_prior_rot_deg``, by default the
    agreement gates (``agree_trans_m``, ``agree_rot_deg``). A prior farther off than the gates
    let through would be rejected anyway; a window narrower than the prior's error finds only
    the matches that agree with the prior, so that PnP returns the prior."""
    trans = (
        config.agree_trans_m if config.guided_prior_trans_m is None else config.guided_prior_trans_m
    )
    rot = (
        config.agree_rot_deg if config.guided_prior_rot_deg is None else config.guided_prior_rot_deg
    )
    return float(trans), float(np.radians(rot))


def predicted_error_bound(
    covariance: np.ndarray, path_m: float, config: RelocalizeConfig
) -> tuple[float, float]:
    """(metres, radians): the error of a pose predicted from a relocalization (its 6x6
    ``covariance``, GTSAM order) through ``path_m`` metres of VO: ``guided_sigmas`` of the
    covariance (norm of the translation and of the rotation sigmas) plus the VO drift
    (``guided_drift_*`` times the path)."""
    sd = np.sqrt(np.clip(np.diag(np.asarray(covariance, np.float64)), 0.0, None))
    k = config.guided_sigmas
    trans = k * float(np.linalg.norm(sd[3:])) + config.guided_drift_trans_frac * path_m
    rot = k * float(np.linalg.norm(sd[:3])) + np.radians(config.guided_drift_rot_deg_per_m * path_m)
    return trans, float(rot)


def relocalize_frame(
    keypoints: np.ndarray,
    descriptors: np.ndarray,
    map_index: MapIndex,
    calib: StereoCalib,
    config: RelocalizeConfig | None = None,
    prior_world_from_cam: np.ndarray | None = None,
    candidates: Sequence[int] | None = None,
    camera=None,
    matcher: cv2.DescriptorMatcher | None = None,
    prior_error: tuple[float, float] | None = None,
) -> Relocalization | None:
    """Place one left image in the map by PnP-RANSAC on 2D-3D ORB matches.

    ``keypoints`` (N, 2) pixels, ``descriptors`` (N, 32) uint8. Candidate keyframes are
    ``candidates`` (indices into ``map_index``) if given, else those nearest to
    ``prior_world_from_cam`` (map frame, 4x4) if given, else, for each of the
    ``n_candidates_appearance`` best keyframes by appearance, that keyframe and its map neighbours
    (the attempt with most inliers is returned). With a prior, matching is guided: a keypoint is
    compared only with the landmarks whose projection from the prior lies within the landmark's
    window (:func:`guided_windows`: ``guided_window_px`` plus the shift that a prior error of
    ``prior_error`` = (metres, radians) can cause, e.g. :func:`predicted_error_bound`; by
    default :func:`prior_error_bound`); fewer
    than ``guided_min_matches`` guided matches: brute force. Returns None unless inliers >=
    ``min_inliers`` and inliers / matches >= ``min_inlier_ratio``. A guided placement whose
    windows were more than twice as wide as its own uncertainty (``guided_sigmas`` of its
    covariance) is searched again from its own pose in windows of that uncertainty and solved
    again (kept when it has at least as many inliers).
    """
    config = config or RelocalizeConfig()
    keypoints = np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    descriptors = np.ascontiguousarray(descriptors, dtype=np.uint8).reshape(-1, 32)
    if len(keypoints) < config.min_inliers:
        return None
    if candidates is None:
        if prior_world_from_cam is not None:
            candidates = map_index.nearest(
                prior_world_from_cam, config.n_candidates_odometry, config.candidate_max_angle_deg
            )
        else:
            # each of the best keyframes by appearance, with its map neighbours; the best PnP wins
            best = None
            seen: set[tuple[int, ...]] = set()
            for seed in map_index.appearance(descriptors, config.n_candidates_appearance):
                near = tuple(
                    int(k)
                    for k in map_index.nearest(
                        map_index.world_from_cam[seed],
                        config.n_candidates_odometry,
                        config.candidate_max_angle_deg,
                    )
                )
                if near in seen:
                    continue
                seen.add(near)
                r = relocalize_frame(
                    keypoints,
                    descriptors,
                    map_index,
                    calib,
                    config,
                    candidates=near,
                    camera=camera,
                    matcher=matcher,
                )
                if r is not None and (best is None or r.inliers > best.inliers):
                    best = r
            return best
    gathered = map_index.gather(candidates)
    args = keypoints, descriptors, gathered, calib, config, camera, matcher
    guided = prior_world_from_cam is not None and config.guided_window_px > 0
    if guided and prior_error is None:
        prior_error = prior_error_bound(config)
    reloc = _match_and_solve(*args, prior_world_from_cam, prior_error)
    if reloc is None or not guided or config.guided_sigmas <= 0:
        return reloc
    # the windows were wider than the placement's own uncertainty (twice, in position or in
    # rotation): search again by projection from the PnP pose, in windows of its covariance
    error = predicted_error_bound(reloc.covariance, 0.0, config)
    if prior_error[0] <= 2.0 * error[0] and prior_error[1] <= 2.0 * error[1]:
        return reloc
    again = _match_and_solve(*args, reloc.world_from_cam, error)
    return again if again is not None and again.inliers >= reloc.inliers else reloc


def _match_and_solve(
    keypoints: np.ndarray,
    descriptors: np.ndarray,
    gathered: tuple[np.ndarray, np.ndarray, np.ndarray, list[int]],
    calib: StereoCalib,
    config: RelocalizeConfig,
    camera,
    matcher: cv2.DescriptorMatcher | None,
    prior_world_from_cam: np.ndarray | None,
    prior_error: tuple[float, float] | None,
) -> Relocalization | None:
    """One matching (guided by ``prior_world_from_cam`` when given, else brute force) and PnP
    of :func:`relocalize_frame` against the ``gathered`` landmarks (:meth:`MapIndex.gather`)."""
    train_desc, train_pts, train_group, kf_ids = gathered
    if prior_world_from_cam is not None and len(train_pts):
        uv_pred, z = project(train_pts, prior_world_from_cam, calib)
        margin = config.guided_max_window_px if config.guided_window_px > 0 else 1e9
        visible = (
            (z > 0.1)
            & (uv_pred[:, 0] > -margin)
            & (uv_pred[:, 0] < calib.width + margin)
            & (uv_pred[:, 1] > -margin)
            & (uv_pred[:, 1] < calib.height + margin)
        )
        train_desc, train_pts, uv_pred = train_desc[visible], train_pts[visible], uv_pred[visible]
        train_group = train_group[visible]
    qi = ti = np.zeros(0, np.int64)
    if prior_world_from_cam is not None and config.guided_window_px > 0:
        trans_m, rot_rad = prior_error_bound(config) if prior_error is None else prior_error
        points_cam = train_pts @ prior_world_from_cam[:3, :3] - (
            prior_world_from_cam[:3, 3] @ prior_world_from_cam[:3, :3]
        )
        windows = guided_windows(
            points_cam,
            calib,
            trans_m,
            rot_rad,
            config.guided_window_px,
            config.guided_max_window_px,
        )
        qi, ti = guided_match(
            keypoints, descriptors, uv_pred, train_desc, windows, config.ratio, config.max_hamming
        )
    if len(qi) < config.guided_min_matches:  # no prior, or a poor one: brute force
        qi, ti = match_descriptors(
            descriptors, train_desc, config.ratio, config.max_hamming, matcher, group=train_group
        )
    if len(qi) < config.min_inliers:
        return None
    return solve_pnp(keypoints[qi], train_pts[ti], kf_ids, calib, config, camera)


def solve_pnp(
    pts2d_all: np.ndarray,
    pts3d_all: np.ndarray,
    kf_ids: list[int],
    calib: StereoCalib,
    config: RelocalizeConfig,
    camera=None,
) -> Relocalization | None:
    """PnP (LO-RANSAC, refinement, covariance; pycolmap) of 2D-3D matches: ``pts2d_all`` (M, 2)
    pixels of the left image, ``pts3d_all`` (M, 3) map points (map frame, m), on a random subset
    of ``max_pnp_points``, inliers counted on all M. Returns None unless inliers >=
    ``min_inliers`` and inliers / M >= ``min_inlier_ratio``; ``kf_ids``: the map keyframes the
    matches came from."""
    import pycolmap

    n = len(pts2d_all)
    if n < config.min_inliers:
        return None
    pick = np.arange(n)
    if n > config.max_pnp_points:
        pick = np.sort(
            np.random.default_rng(config.seed).choice(n, config.max_pnp_points, replace=False)
        )
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = config.ransac_max_error_px
    est.ransac.confidence = config.ransac_confidence
    est.ransac.min_num_trials = config.ransac_min_trials
    est.ransac.max_num_trials = max(config.ransac_max_trials, config.ransac_min_trials)
    est.ransac.min_inlier_ratio = max(0.01, min(config.min_inlier_ratio, 0.5) * 0.5)
    est.ransac.random_seed = config.seed
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.loss_function_scale = config.refine_loss_scale_px
    ref.max_num_iterations = config.refine_max_iterations
    result = pycolmap.estimate_and_refine_absolute_pose(
        pts2d_all[pick],
        pts3d_all[pick],
        camera or colmap_camera(calib),
        est,
        ref,
        return_covariance=True,
    )
    if result is None:
        return None
    cam_from_world = np.eye(4)
    cam_from_world[:3, :] = result["cam_from_world"].matrix()
    world_from_cam = invert(cam_from_world)
    uv, z = project(pts3d_all, world_from_cam, calib)
    err2 = np.sum((uv - pts2d_all) ** 2, axis=1)
    mask = (z > 0) & (err2 <= config.ransac_max_error_px**2)
    inliers = int(mask.sum())
    ratio = inliers / n
    if inliers < config.min_inliers or ratio < config.min_inlier_ratio:
        return None
    cov = gtsam_covariance_from_colmap(result["covariance"], cam_from_world) * config.pixel_sigma**2
    if not np.isfinite(cov).all():
        return None
    rms = float(np.sqrt(np.mean(err2[mask])))
    return Relocalization(world_from_cam, cov, inliers, n, float(ratio), kf_ids, rms)
