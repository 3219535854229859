"""Relocalization of another run's frames into a map (paper section 2.3): ORB 2D-3D matching
against the map's keyframe landmarks, PnP in LO-RANSAC with refinement and covariance (pycolmap),
strict acceptance (inliers, inlier ratio, agreement with the run's own odometry).

Frames and conventions:

- poses are 4x4 float64 ``world_from_cam`` of the LEFT camera (OpenCV: x right, y down,
  z forward); "world" is the MAP frame for relocalizations and map keyframes, and the run's own VO
  frame for ``VOResult.frames``;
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

Use (the multi-session graph is in :mod:`slamsteer.mapping.multisession`)::

    index = map_index_from_map(load_map(map_dir))    # or MapIndex.from_keyframes(keyframes)
    out, result = merge_run(index, run_vo, sequence.calib, sequence)   # multisession.merge_run

No simulator, torch or rerun here: the module reads keyframes, VO results and images only.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from pydantic import Field

from slamsteer.config import StageConfig
from slamsteer.errors import UserError
from slamsteer.geometry import invert, rotation_angle
from slamsteer.io.calib import StereoCalib
from slamsteer.mapping.colmap_export import colmap_camera
from slamsteer.vo.types import Keyframe, TrackStatus, VOResult

#: (keypoints (N, 2) float32 pixels, descriptors (N, 32) uint8) of one left image.
Features = tuple[np.ndarray, np.ndarray]


class RelocalizeConfig(StageConfig):
    """Thresholds of frame relocalization (pixels, metres, degrees as named)."""

    # ORB extraction for frames that bring their own images (sequence given)
    n_features: int = Field(1500, ge=100, description="ORB features per frame (at most)")
    orb_scale_factor: float = Field(1.2, gt=1.0)
    orb_levels: int = Field(
        1, ge=1, description="1: level-0 descriptors, as the VO's keyframes describe their corners"
    )
    orb_fast_threshold: int = Field(
        6, ge=1, description="low: enough corners in wet and low-contrast weathers"
    )
    # candidate keyframes
    n_candidates_appearance: int = Field(
        3,
        ge=1,
        description="best keyframes by appearance tried (each with its neighbours) when not locked",
    )
    n_candidates_odometry: int = Field(
        3,
        ge=1,
        description="keyframes nearest to the predicted pose (or to an appearance candidate)",
    )
    candidate_max_angle_deg: float = Field(
        60.0, gt=0, description="max viewing-direction difference to a candidate"
    )
    vocabulary_words: int = Field(
        500, ge=8, description="bag-of-words vocabulary size when the map brings none"
    )
    # matching
    ratio: float = Field(0.8, gt=0, le=1, description="Lowe ratio on Hamming distances")
    max_hamming: int = Field(64, ge=1, le=256)
    guided_min_matches: int = Field(
        80, ge=0, description="fewer guided matches: brute-force matching instead"
    )
    guided_window_px: float = Field(
        12.0,
        ge=0,
        description="guided search: match only landmarks projected (predicted pose) within this of "
        "a keypoint (0: brute force)",
    )
    # PnP
    ransac_max_error_px: float = Field(3.0, gt=0)
    ransac_confidence: float = Field(0.9999, gt=0, lt=1)
    ransac_min_trials: int = Field(
        30,
        ge=1,
        description="RANSAC trials at least (its dynamic count stops earlier at high inlier "
        "ratios)",
    )
    ransac_max_trials: int = Field(2000, ge=10)
    max_pnp_points: int = Field(
        150, ge=6, description="matches handed to PnP (random subset); inliers are counted on all"
    )
    refine_max_iterations: int = Field(20, ge=1)
    feature_workers: int = Field(
        2, ge=0, description="threads extracting frame features ahead (0: inline)"
    )
    refine_loss_scale_px: float = Field(
        1.0, gt=0, description="Cauchy scale of the pose refinement"
    )
    pixel_sigma: float = Field(
        1.0, gt=0, description="keypoint noise (px) that scales pycolmap's unit covariance"
    )
    seed: int = 0
    # acceptance
    min_inliers: int = Field(30, ge=6)
    min_inlier_ratio: float = Field(0.2, ge=0, le=1, description="PnP inliers / ratio-test matches")
    lock_count: int = Field(
        3, ge=1, description="consecutive mutually consistent relocalizations needed to lock on"
    )
    lock_max_gap: int = Field(
        5, ge=1, description="max frames between two relocalizations of a lock-on"
    )
    agree_trans_m: float = Field(
        0.4, gt=0, description="max disagreement with the odometry prediction"
    )
    agree_trans_frac: float = Field(
        0.02, ge=0, description="... plus this fraction of the path since the last accepted one"
    )
    agree_rot_deg: float = Field(2.0, gt=0)
    max_predict_frames: int = Field(
        60, ge=1, description="frames the odometry prediction may bridge before unlocking"
    )
    search_backoff_frames: int = Field(
        10, ge=1, description="unlocked and failing this many frames: try only every k-th frame"
    )
    search_max_stride: int = Field(4, ge=1, description="largest k of that back-off")
    max_disagreements: int = Field(
        8, ge=1, description="consecutive disagreeing relocalizations that unlock"
    )


@dataclass
class Relocalization:
    """One frame placed in the map.

    ``world_from_cam`` (4, 4) in the map frame; ``covariance`` (6, 6) GTSAM order and frame (see
    module docstring); ``inliers`` PnP inliers among ``matches`` 2D-3D matches;
    ``keyframe_ids`` the map keyframes matched against; ``reproj_rms_px`` over the inliers.
    """

    world_from_cam: np.ndarray
    covariance: np.ndarray
    inliers: int
    matches: int
    inlier_ratio: float
    keyframe_ids: list[int] = field(default_factory=list)
    reproj_rms_px: float = float("nan")

    @property
    def cam_from_world(self) -> np.ndarray:
        return invert(self.world_from_cam)


@dataclass
class RunRelocalization:
    """Result of :func:`relocalize_run`: one entry per run frame (same order as ``run.frames``).

    ``relocs[i]`` is the accepted :class:`Relocalization` of frame i or None; ``attempts[i]``
    the PnP result before the odometry checks (None if PnP failed or was not tried).
    """

    relocs: list[Relocalization | None]
    attempts: list[Relocalization | None]
    stats: dict

    @property
    def accepted(self) -> np.ndarray:
        """(N,) bool: frames with an accepted relocalization."""
        return np.array([r is not None for r in self.relocs], dtype=bool)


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


# ---------------------------------------------------------------------------- features


def make_orb(config: RelocalizeConfig) -> cv2.ORB:
    """The ORB extractor of relocalization (OpenCV)."""
    return cv2.ORB_create(
        nfeatures=config.n_features,
        scaleFactor=config.orb_scale_factor,
        nlevels=config.orb_levels,
        fastThreshold=config.orb_fast_threshold,
    )


def extract_features(gray: np.ndarray, orb: cv2.ORB) -> Features:
    """ORB keypoints (N, 2) float32 pixels and descriptors (N, 32) uint8 of a grey (H, W) image."""
    kps, desc = orb.detectAndCompute(gray, None)
    if desc is None or not kps:
        return np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8)
    return cv2.KeyPoint_convert(kps).reshape(-1, 2).astype(np.float32, copy=False), desc


def sequence_features(sequence, config: RelocalizeConfig) -> Callable[[int], Features]:
    """Features of frame ``i`` of a stereo sequence (its LEFT image only, grey, ORB), computed on
    demand. Folder sequences read just the left file; other sources go through ``sequence[i]``."""
    from slamsteer.io.sequence import to_gray

    orb = make_orb(config)
    left_paths = getattr(sequence, "left_paths", None)

    def features(i: int) -> Features:
        if left_paths is not None:
            gray = cv2.imread(str(left_paths[i]), cv2.IMREAD_GRAYSCALE)
            if gray is None:
                raise UserError(f"{left_paths[i]}: unreadable image")
        else:
            gray = to_gray(sequence[i].left)
        return extract_features(gray, orb)

    return features


# ---------------------------------------------------------------------------- map index


class AppearanceIndex:
    """Candidate keyframes by appearance: the bag of binary words of
    :mod:`slamsteer.mapping.loops` (k-majority ORB vocabulary trained on the map's descriptors,
    tf-idf database of the keyframes). Callable as ``(descriptors (N, 32), k) -> keyframe
    indices`` (into the map's keyframe list), best first."""

    def __init__(
        self,
        keyframe_descriptors: Sequence[np.ndarray],
        words: int,
        iterations: int = 6,
        max_descriptors: int = 6000,
        seed: int = 0,
        vocabulary=None,
    ):
        from slamsteer.mapping.loops import BowDatabase, Vocabulary

        stacked = np.concatenate(
            [d for d in keyframe_descriptors if len(d)] or [np.zeros((0, 32), np.uint8)]
        )
        if len(stacked) == 0:
            raise UserError("map: keyframes hold no descriptors; nothing to relocalize against")
        vocabulary = vocabulary or Vocabulary.train(
            stacked, words=words, iterations=iterations, max_descriptors=max_descriptors, seed=seed
        )
        self.database = BowDatabase(vocabulary)
        for k, d in enumerate(keyframe_descriptors):
            self.database.add(k, d)

    def __call__(self, descriptors: np.ndarray, k: int) -> np.ndarray:
        scores = self.database.scores(descriptors)
        return np.argsort(-scores, kind="stable")[:k]


@dataclass
class MapIndex:
    """The map's keyframes flattened for matching.

    ``world_from_cam`` (K, 4, 4) map frame; per keyframe k, its points are rows
    ``offsets[k]:offsets[k+1]`` of ``descriptors`` (P, 32) uint8, ``points_world`` (P, 3) metres
    (keyframe ``points_cam`` moved by the keyframe's map pose) and ``landmark_ids`` (P,) int64.
    ``appearance(descriptors, k) -> keyframe indices`` proposes candidates when not locked on.
    """

    keyframe_ids: np.ndarray
    world_from_cam: np.ndarray
    offsets: np.ndarray
    descriptors: np.ndarray
    points_world: np.ndarray
    landmark_ids: np.ndarray
    appearance: Callable[[np.ndarray, int], np.ndarray]

    @classmethod
    def from_keyframes(
        cls, keyframes: Sequence[Keyframe], config: RelocalizeConfig | None = None, vocabulary=None
    ) -> MapIndex:
        """Index map keyframes (their ``world_from_cam`` in the map frame). ``vocabulary``: a
        trained :class:`slamsteer.mapping.loops.Vocabulary` to reuse (else one is trained)."""
        config = config or RelocalizeConfig()
        if not keyframes:
            raise UserError("map: no keyframes to relocalize against")
        descs, pts, lids, offsets = [], [], [], [0]
        for kf in keyframes:
            pc = np.asarray(kf.points_cam, dtype=np.float64).reshape(-1, 3)
            d = np.asarray(kf.descriptors, dtype=np.uint8).reshape(-1, 32)
            if len(pc) != len(d):
                raise UserError(
                    f"map keyframe {kf.id}: {len(d)} descriptors but {len(pc)} points_cam"
                )
            ok = np.isfinite(pc).all(axis=1) & (pc[:, 2] > 0)
            wc = np.asarray(kf.world_from_cam, dtype=np.float64)
            pts.append(pc[ok] @ wc[:3, :3].T + wc[:3, 3])
            descs.append(d[ok])
            lid = np.asarray(kf.landmark_ids, dtype=np.int64).reshape(-1)
            lids.append(lid[ok] if len(lid) == len(pc) else np.full(int(ok.sum()), -1, np.int64))
            offsets.append(offsets[-1] + int(ok.sum()))
        bow = AppearanceIndex(
            descs, config.vocabulary_words, seed=config.seed, vocabulary=vocabulary
        )
        return cls(
            keyframe_ids=np.array([kf.id for kf in keyframes], dtype=np.int64),
            world_from_cam=np.stack(
                [np.asarray(kf.world_from_cam, dtype=np.float64) for kf in keyframes]
            ),
            offsets=np.array(offsets, dtype=np.int64),
            descriptors=np.ascontiguousarray(np.concatenate(descs)),
            points_world=np.concatenate(pts),
            landmark_ids=np.concatenate(lids),
            appearance=bow,
        )

    def __len__(self) -> int:
        return len(self.keyframe_ids)

    def nearest(
        self, world_from_cam: np.ndarray, k: int, max_angle_deg: float = 180.0
    ) -> np.ndarray:
        """Indices of the ``k`` keyframes nearest (position) to a map pose whose optical axis is
        within ``max_angle_deg`` of it, nearest first."""
        dist = np.linalg.norm(self.world_from_cam[:, :3, 3] - world_from_cam[:3, 3], axis=1)
        cos = self.world_from_cam[:, :3, 2] @ world_from_cam[:3, 2]
        dist = np.where(cos >= np.cos(np.radians(max_angle_deg)), dist, np.inf)
        order = np.argsort(dist, kind="stable")[:k]
        return order[np.isfinite(dist[order])]

    def gather(
        self, kf_indices: Iterable[int]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]:
        """Descriptors (P, 32) and map points (P, 3) of the given keyframes, one row per
        landmark id (the first keyframe in the list wins), the position (P,) of each row's
        keyframe in ``kf_indices``, and the keyframe ids used."""
        kf_indices = [int(k) for k in kf_indices]
        if not kf_indices:
            return np.zeros((0, 32), np.uint8), np.zeros((0, 3)), np.zeros(0, np.int64), []
        rows = np.concatenate([np.arange(self.offsets[k], self.offsets[k + 1]) for k in kf_indices])
        group = np.repeat(
            np.arange(len(kf_indices)), [self.offsets[k + 1] - self.offsets[k] for k in kf_indices]
        )
        lid = self.landmark_ids[rows]
        keep = lid < 0
        _, first = np.unique(lid[~keep], return_index=True)
        keep[np.flatnonzero(~keep)[first]] = True
        rows, group = rows[keep], group[keep]
        return (
            self.descriptors[rows],
            self.points_world[rows],
            group,
            [int(self.keyframe_ids[k]) for k in kf_indices],
        )


# ---------------------------------------------------------------------------- one frame


def match_descriptors(
    query: np.ndarray,
    train: np.ndarray,
    ratio: float,
    max_hamming: int,
    matcher: cv2.DescriptorMatcher | None = None,
    group: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force Hamming k=2 matching with Lowe's ratio test, then one match per query and one
    per train descriptor (the smallest distance wins).

    With ``group`` (len(train),) the ratio test runs inside each group (a keyframe) separately,
    so that one point seen by two keyframes is not its own second-best. Returns (query indices,
    train indices), both (M,) int64.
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


def guided_match(
    keypoints: np.ndarray,
    descriptors: np.ndarray,
    uv_pred: np.ndarray,
    train_desc: np.ndarray,
    window_px: float,
    ratio: float,
    max_hamming: int,
    duplicate_px: float = 2.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Match keypoints to map points predicted at ``uv_pred`` (M, 2) pixels: each keypoint is
    compared (Hamming) only with the points projected within ``window_px`` of it, through a grid
    of ``window_px`` cells; Lowe's ratio among those, then one keypoint per map point.

    ``keypoints`` (N, 2), ``descriptors`` (N, 32) uint8, ``train_desc`` (M, 32) uint8. Returns
    (query indices, train indices), both (K,) int64.
    """
    empty = np.zeros(0, np.int64), np.zeros(0, np.int64)
    if len(keypoints) == 0 or len(uv_pred) == 0:
        return empty
    cell = float(window_px)
    big = np.int64(1 << 20)
    kc = np.floor(keypoints / cell).astype(np.int64)
    kkey = kc[:, 0] * big + kc[:, 1]
    order = np.argsort(kkey, kind="stable")
    sorted_keys = kkey[order]
    lc = np.floor(uv_pred / cell).astype(np.int64)
    off = np.array([-1, 0, 1], np.int64)
    nb = (
        (lc[:, 0, None, None] + off[None, :, None]) * big
        + (lc[:, 1, None, None] + off[None, None, :])
    ).reshape(len(lc), 9)
    start = np.searchsorted(sorted_keys, nb, "left").ravel()
    counts = np.searchsorted(sorted_keys, nb, "right").ravel() - start
    total = int(counts.sum())
    if total == 0:
        return empty
    ti = np.repeat(np.repeat(np.arange(len(lc)), 9), counts)
    qi = order[np.repeat(start - (np.cumsum(counts) - counts), counts) + np.arange(total)]
    kp32, uv32 = keypoints.astype(np.float32), uv_pred.astype(np.float32)
    dxy = kp32[qi] - uv32[ti]
    near = np.einsum("ij,ij->i", dxy, dxy) <= np.float32(window_px) ** 2
    qi, ti = qi[near], ti[near]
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
) -> Relocalization | None:
    """Place one left image in the map by PnP-RANSAC on 2D-3D ORB matches.

    ``keypoints`` (N, 2) pixels, ``descriptors`` (N, 32) uint8. Candidate keyframes are
    ``candidates`` (indices into ``map_index``) if given, else those nearest to
    ``prior_world_from_cam`` (map frame, 4x4) if given, else, for each of the
    ``n_candidates_appearance`` best keyframes by appearance, that keyframe and its map neighbours
    (the attempt with most inliers is returned). With a prior,
    matches farther than ``guided_window_px`` from their landmark's predicted projection are
    dropped. Returns None unless inliers >= ``min_inliers`` and inliers / matches >=
    ``min_inlier_ratio``.
    """
    import pycolmap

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
    train_desc, train_pts, train_group, kf_ids = map_index.gather(candidates)
    if prior_world_from_cam is not None and len(train_pts):
        uv_pred, z = project(train_pts, prior_world_from_cam, calib)
        margin = config.guided_window_px if config.guided_window_px > 0 else 1e9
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
        qi, ti = guided_match(
            keypoints,
            descriptors,
            uv_pred,
            train_desc,
            config.guided_window_px,
            config.ratio,
            config.max_hamming,
        )
    if len(qi) < config.guided_min_matches:  # no prior, or a poor one: brute force
        qi, ti = match_descriptors(
            descriptors, train_desc, config.ratio, config.max_hamming, matcher, group=train_group
        )
    if len(qi) < config.min_inliers:
        return None
    pts2d_all, pts3d_all = keypoints[qi], train_pts[ti]
    pick = np.arange(len(qi))
    if len(qi) > config.max_pnp_points:
        pick = np.sort(
            np.random.default_rng(config.seed).choice(len(qi), config.max_pnp_points, replace=False)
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
    ratio = inliers / len(qi)
    if inliers < config.min_inliers or ratio < config.min_inlier_ratio:
        return None
    cov = gtsam_covariance_from_colmap(result["covariance"], cam_from_world) * config.pixel_sigma**2
    if not np.isfinite(cov).all():
        return None
    rms = float(np.sqrt(np.mean(err2[mask])))
    return Relocalization(world_from_cam, cov, inliers, len(qi), float(ratio), kf_ids, rms)


# ---------------------------------------------------------------------------- a whole run


def pose_disagreement(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(translation distance in m, rotation angle in deg) between two 4x4 poses."""
    delta = invert(a) @ b
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3])), float(
        np.degrees(rotation_angle(delta[:3, :3]))
    )


def _prefetched(
    features: Callable[[int], Features], n: int, workers: int
) -> Callable[[int], Features]:
    """``features`` computed ahead in ``workers`` threads (image decoding and ORB release the
    GIL), for in-order access ``0, 1, .., n-1``; other access falls back to a direct call."""
    if workers <= 0:
        return features
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="reloc-features")
    ahead = 2 * workers + 2
    queue: deque = deque()
    state = {"next": 0}

    def fill() -> None:
        while len(queue) < ahead and state["next"] < n:
            queue.append((state["next"], pool.submit(features, state["next"])))
            state["next"] += 1

    def get(i: int) -> Features:
        fill()
        while queue and queue[0][0] < i:
            queue.popleft()[1].cancel()
        if queue and queue[0][0] == i:
            out = queue.popleft()[1].result()
            fill()
            return out
        return features(i)

    def close() -> None:
        for _, fut in queue:
            fut.cancel()
        pool.shutdown(wait=True)

    get.close = close  # type: ignore[attr-defined]
    return get


def relocalize_run(
    map_index: MapIndex | Sequence[Keyframe],
    run: VOResult,
    calib: StereoCalib,
    config: RelocalizeConfig | None = None,
    features: Callable[[int], Features] | Sequence[Features] | None = None,
    progress: bool = True,
) -> RunRelocalization:
    """Relocalize the frames of ``run`` into the map, frame by frame.

    ``features(i)`` (or ``features[i]``) gives the ORB features of frame i of ``run.frames``
    (e.g. :func:`sequence_features`); without it only the run's keyframes are tried, with their
    own keypoints and descriptors. Unlocked, candidates come by appearance and an accepted
    relocalization needs ``lock_count`` consecutive relocalizations that agree with each other
    through the run's VO motion; locked, the next frame's map pose is predicted from the last
    accepted one and the VO motion (``map_from_cam_j @ vo_cam_j_from_cam_i``), candidates are the
    keyframes near it, matching is guided, and a relocalization is accepted only if it agrees with
    the prediction. Returns one entry per run frame.
    """
    from tqdm.auto import tqdm

    config = config or RelocalizeConfig()
    index = (
        map_index if isinstance(map_index, MapIndex) else MapIndex.from_keyframes(map_index, config)
    )
    n = len(run.frames)
    vo = (
        np.stack([np.asarray(f.world_from_cam, dtype=np.float64) for f in run.frames])
        if n
        else np.zeros((0, 4, 4))
    )
    lost = np.array([f.status == TrackStatus.LOST for f in run.frames], dtype=bool)
    if features is None:
        by_frame = {kf.frame_index: (kf.keypoints, kf.descriptors) for kf in run.keyframes}
        position = {f.index: i for i, f in enumerate(run.frames)}
        table = {position[k]: v for k, v in by_frame.items() if k in position}
        get = table.get
    elif callable(features):
        get = _prefetched(features, n, config.feature_workers)
    else:
        if len(features) != n:
            raise UserError(f"relocalize_run: {len(features)} feature sets for {n} frames")
        get = features.__getitem__
    camera = colmap_camera(calib)
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    path = (
        np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(vo[:, :3, 3], axis=0), axis=1))])
        if n
        else np.zeros(0)
    )

    relocs: list[Relocalization | None] = [None] * n
    attempts: list[Relocalization | None] = [None] * n
    stats = {
        "frames": n,
        "tried": 0,
        "pnp_ok": 0,
        "accepted": 0,
        "rejected_disagree": 0,
        "locks": 0,
        "unlocks": 0,
    }
    last: int | None = None  # last accepted frame (locked when not None)
    pending: list[int] = []
    disagreements = 0
    misses = 0  # consecutive failed attempts while not locked on

    def predict(j: int, i: int) -> np.ndarray:
        return relocs[j].world_from_cam @ invert(vo[j]) @ vo[i]

    def agrees(j: int, pose_j: np.ndarray, i: int, pose_i: np.ndarray) -> bool:
        if lost[j + 1 : i + 1].any():
            return False
        pred = pose_j @ invert(vo[j]) @ vo[i]
        dt, dr = pose_disagreement(pred, pose_i)
        return (
            dt <= config.agree_trans_m + config.agree_trans_frac * (path[i] - path[j])
            and dr <= config.agree_rot_deg
        )

    try:
        for i in tqdm(range(n), desc="relocalize", unit="frame", disable=not progress, leave=False):
            if last is not None and (
                i - last > config.max_predict_frames or lost[last + 1 : i + 1].any()
            ):
                last, disagreements = None, 0
                stats["unlocks"] += 1
            if last is None and not pending and misses >= config.search_backoff_frames:
                stride = min(config.search_max_stride, 1 + misses // config.search_backoff_frames)
                if i % stride:
                    continue
            feats = get(i)
            if feats is None:
                continue
            stats["tried"] += 1
            if last is not None:
                prior = predict(last, i)
            elif pending:  # follow a tentative lock-on by odometry
                j = pending[-1]
                prior = attempts[j].world_from_cam @ invert(vo[j]) @ vo[i]
            else:
                prior = None
            reloc = relocalize_frame(
                feats[0],
                feats[1],
                index,
                calib,
                config,
                prior_world_from_cam=prior,
                camera=camera,
                matcher=matcher,
            )
            if reloc is None and last is None and prior is not None:
                reloc = relocalize_frame(
                    feats[0], feats[1], index, calib, config, camera=camera, matcher=matcher
                )
            misses = misses + 1 if (reloc is None and last is None) else 0
            attempts[i] = reloc
            if reloc is None:
                continue
            stats["pnp_ok"] += 1
            if last is not None:
                if agrees(last, relocs[last].world_from_cam, i, reloc.world_from_cam):
                    relocs[i], last, disagreements = reloc, i, 0
                    stats["accepted"] += 1
                else:
                    stats["rejected_disagree"] += 1
                    disagreements += 1
                    if disagreements >= config.max_disagreements:
                        last, disagreements = None, 0
                        stats["unlocks"] += 1
                        pending = [i]
                continue
            if pending and (
                i - pending[-1] > config.lock_max_gap
                or not agrees(
                    pending[-1], attempts[pending[-1]].world_from_cam, i, reloc.world_from_cam
                )
            ):
                pending = []
            pending.append(i)
            if len(pending) >= config.lock_count:
                for j in pending:
                    relocs[j] = attempts[j]
                stats["accepted"] += len(pending)
                stats["locks"] += 1
                last, pending, disagreements = i, [], 0
    finally:
        if hasattr(get, "close"):
            get.close()
    stats["accepted_fraction"] = stats["accepted"] / n if n else 0.0
    return RunRelocalization(relocs, attempts, stats)


def map_index_from_map(
    slam_map, config: RelocalizeConfig | None = None, runs: Sequence[str] | None = None
) -> MapIndex:
    """The :class:`MapIndex` of a loaded map (:class:`slamsteer.mapping.store.Map`): the
    keyframes of the reference run (or of ``runs``), reusing the map's vocabulary if it has one."""
    from slamsteer.mapping.loops import Vocabulary

    names = list(runs) if runs is not None else [slam_map.reference_run]
    missing = [n for n in names if n not in slam_map.runs]
    if missing:
        raise UserError(f"map: no run named {missing[0]!r} (runs: {', '.join(slam_map.runs)})")
    keyframes = [kf for n in names for kf in slam_map.runs[n].keyframes]
    vocabulary = (
        Vocabulary(slam_map.vocabulary_words) if slam_map.vocabulary_words is not None else None
    )
    return MapIndex.from_keyframes(keyframes, config, vocabulary=vocabulary)
