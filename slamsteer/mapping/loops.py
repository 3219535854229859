"""Loop closure: a bag of binary words (ORB) with tf-idf scoring to propose candidates, and a
geometric check (descriptor matches to the old keyframe's stereo points, PnP-RANSAC with
pycolmap) to accept them.

The bag of words also proposes keyframes to relocalization (:mod:`slamsteer.mapping.map_index`),
and the descriptor matching is the one relocalization uses (:mod:`slamsteer.mapping.matching`).

Frames: a keyframe's ``points_cam`` are in its own camera frame (OpenCV, metres); a verified
loop is the relative pose ``old_from_new`` (4x4) between the two keyframe cameras.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Collection, Hashable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from slamsteer.geometry import invert, rotation_angle
from slamsteer.io.atomic import atomic_open
from slamsteer.io.calib import StereoCalib
from slamsteer.mapping.colmap_export import colmap_camera
from slamsteer.mapping.config import LoopConfig
from slamsteer.mapping.matching import match_descriptors
from slamsteer.vo.types import Keyframe, OdometryEdge

DESCRIPTOR_BYTES = 32


def _bits(descriptors: np.ndarray) -> np.ndarray:
    """(N, 32) uint8 -> (N, 256) float32 of 0/1 bits."""
    return np.unpackbits(np.ascontiguousarray(descriptors, dtype=np.uint8), axis=1).astype(
        np.float32
    )


def hamming_to_words(descriptors: np.ndarray, words_bits: np.ndarray) -> np.ndarray:
    """Hamming distances (N, K) between binary descriptors (N, 32) uint8 and words given as
    bits (K, 256) float32, computed as ``|a| + |b| - 2 a.b`` by one matrix product."""
    bits = _bits(descriptors)
    return bits.sum(1, keepdims=True) + words_bits.sum(1)[None, :] - 2.0 * bits @ words_bits.T


@dataclass
class Vocabulary:
    """A flat vocabulary of binary words: ``words`` (K, 32) uint8 ORB-like descriptors."""

    words: np.ndarray

    def __post_init__(self) -> None:
        self.words = np.ascontiguousarray(self.words, dtype=np.uint8).reshape(-1, DESCRIPTOR_BYTES)
        self._words_bits = _bits(self.words)

    def __len__(self) -> int:
        return len(self.words)

    @staticmethod
    def train(
        descriptors: np.ndarray,
        words: int = 256,
        iterations: int = 8,
        max_descriptors: int = 20000,
        seed: int = 0,
    ) -> Vocabulary:
        """k-majority clustering (k-means for binary strings: Hamming assignment, bitwise
        majority update) of (N, 32) uint8 descriptors into ``words`` words."""
        descriptors = np.ascontiguousarray(descriptors, dtype=np.uint8).reshape(
            -1, DESCRIPTOR_BYTES
        )
        if len(descriptors) == 0:
            raise ValueError("no descriptors to train a vocabulary on")
        rng = np.random.default_rng(seed)
        if len(descriptors) > max_descriptors:
            descriptors = descriptors[rng.choice(len(descriptors), max_descriptors, replace=False)]
        unique = np.unique(descriptors, axis=0)
        k = min(words, len(unique))
        centers = unique[rng.choice(len(unique), k, replace=False)]
        bits = _bits(descriptors)
        labels_prev = None
        for _ in range(iterations):
            labels = np.argmin(hamming_to_words(descriptors, _bits(centers)), axis=1)
            if labels_prev is not None and np.mean(labels != labels_prev) < 0.005:
                break
            labels_prev = labels
            counts = np.bincount(labels, minlength=k).astype(np.float32)
            sums = np.zeros((k, bits.shape[1]), np.float32)
            np.add.at(sums, labels, bits)
            majority = sums * 2 > counts[:, None]
            new = np.packbits(majority.astype(np.uint8), axis=1)
            empty = counts == 0
            if empty.any():
                new[empty] = descriptors[
                    rng.choice(len(descriptors), int(empty.sum()), replace=False)
                ]
            centers = new
        return Vocabulary(centers)

    def transform(self, descriptors: np.ndarray, chunk: int = 4096) -> np.ndarray:
        """Word id (N,) int64 of each (N, 32) uint8 descriptor (nearest word by Hamming)."""
        descriptors = np.asarray(descriptors, dtype=np.uint8).reshape(-1, DESCRIPTOR_BYTES)
        out = np.empty(len(descriptors), np.int64)
        for start in range(0, len(descriptors), chunk):
            out[start : start + chunk] = np.argmin(
                hamming_to_words(descriptors[start : start + chunk], self._words_bits), axis=1
            )
        return out

    def histogram(self, descriptors: np.ndarray) -> np.ndarray:
        """Term frequencies (K,) float64 of a descriptor set (counts / number of descriptors)."""
        ids = self.transform(descriptors)
        hist = np.bincount(ids, minlength=len(self)).astype(np.float64)
        return hist / max(len(ids), 1)

    def histograms(self, descriptor_sets: Sequence[np.ndarray]) -> np.ndarray:
        """Term frequencies (S, K) of several descriptor sets, words assigned in one batch."""
        sets = [
            np.asarray(d, dtype=np.uint8).reshape(-1, DESCRIPTOR_BYTES) for d in descriptor_sets
        ]
        counts = np.array([len(d) for d in sets], np.int64)
        ids = self.transform(np.concatenate(sets)) if counts.sum() else np.zeros(0, np.int64)
        rows = np.repeat(np.arange(len(sets)), counts)
        hist = np.zeros((len(sets), len(self)))
        np.add.at(hist, (rows, ids), 1.0)
        return hist / np.maximum(counts, 1)[:, None]

    def save(self, path: str | os.PathLike) -> None:
        with atomic_open(path, "wb") as handle:
            np.savez(handle, words=self.words)

    @staticmethod
    def load(path: str | os.PathLike) -> Vocabulary:
        with np.load(Path(path)) as data:
            return Vocabulary(data["words"])


class BowDatabase:
    """Keyframes as tf-idf weighted word histograms; a query returns them ranked by cosine
    score. Keys are any hashable (a keyframe id, or ``(run, keyframe_id)`` across runs)."""

    def __init__(self, vocabulary: Vocabulary) -> None:
        self.vocabulary = vocabulary
        self.keys: list[Hashable] = []
        self._tf = np.zeros((16, len(vocabulary)))
        self._df = np.zeros(len(vocabulary))

    def __len__(self) -> int:
        return len(self.keys)

    def add(
        self, key: Hashable, descriptors: np.ndarray | None = None, tf: np.ndarray | None = None
    ) -> np.ndarray:
        """Store a keyframe under ``key`` by its descriptors (N, 32) uint8 or its term frequencies
        ``tf`` (K,) from :meth:`Vocabulary.histogram`; returns the term frequencies."""
        if tf is None:
            tf = self.vocabulary.histogram(descriptors)
        n = len(self.keys)
        if n == len(self._tf):
            self._tf = np.vstack([self._tf, np.zeros_like(self._tf)])
        self._tf[n] = tf
        self.keys.append(key)
        self._df += tf > 0
        return tf

    def idf(self) -> np.ndarray:
        """Inverse document frequency (K,) of the stored keyframes: ``log(N / n_w)`` (0 for
        words no keyframe holds)."""
        n = max(len(self.keys), 1)
        return np.where(self._df > 0, np.log(n / np.maximum(self._df, 1)), 0.0)

    def scores(
        self, descriptors: np.ndarray | None = None, tf: np.ndarray | None = None
    ) -> np.ndarray:
        """Cosine scores (len(self),) in [0, 1] of the tf-idf vector of ``descriptors`` (or of
        a given histogram ``tf``) against every stored keyframe."""
        if tf is None:
            tf = self.vocabulary.histogram(descriptors)
        if not self.keys:
            return np.zeros(0)
        idf = self.idf()
        q = tf * idf
        db = self._tf[: len(self.keys)] * idf[None]
        denom = np.linalg.norm(db, axis=1) * np.linalg.norm(q)
        return np.where(denom > 0, db @ q / np.maximum(denom, 1e-300), 0.0)

    def query(
        self,
        descriptors: np.ndarray | None = None,
        top_k: int = 5,
        allowed: Callable[[Hashable], bool] | None = None,
        min_score: float = 0.0,
        tf: np.ndarray | None = None,
    ) -> list[tuple[Hashable, float]]:
        """The ``top_k`` stored keys best matching ``descriptors`` (N, 32) uint8 (or their term
        frequencies ``tf``), best first, as ``(key, score)``; ``allowed(key)`` filters candidates
        (e.g. skip temporal neighbours)."""
        scores = self.scores(descriptors, tf)
        order = np.argsort(-scores, kind="stable")
        out = []
        for i in order:
            if scores[i] < min_score:
                break
            if allowed is None or allowed(self.keys[i]):
                out.append((self.keys[i], float(scores[i])))
                if len(out) == top_k:
                    break
        return out


@dataclass
class PnPResult:
    """``cam_from_points`` (4x4): maps the 3D points' frame into the camera; ``inlier_mask``
    over the matches."""

    cam_from_points: np.ndarray
    inliers: int
    matches: int
    inlier_mask: np.ndarray

    @property
    def inlier_ratio(self) -> float:
        return self.inliers / max(self.matches, 1)


def estimate_pose_pnp(
    points2d: np.ndarray,
    points3d: np.ndarray,
    calib: StereoCalib,
    max_error_px: float = 3.0,
    seed: int = 0,
) -> PnPResult | None:
    """Camera pose from 2D pixels (M, 2) in the left image and their 3D points (M, 3) in any
    frame P: LO-RANSAC P3P then refinement, ``pycolmap.estimate_and_refine_absolute_pose``.
    Returns ``cam_from_P`` or None when no pose is found."""
    import pycolmap

    m = len(points2d)
    if m < 4:
        return None
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = float(max_error_px)
    options.ransac.random_seed = int(seed)
    result = pycolmap.estimate_and_refine_absolute_pose(
        np.asarray(points2d, np.float64),
        np.asarray(points3d, np.float64),
        colmap_camera(calib),
        options,
    )
    if result is None:
        return None
    pose = np.eye(4)
    pose[:3, :4] = result["cam_from_world"].matrix()
    mask = np.asarray(result["inlier_mask"], bool)
    return PnPResult(pose, int(mask.sum()), m, mask)


@dataclass
class LoopCheck:
    """Outcome of verifying a candidate (``old``) for the ``new`` keyframe."""

    old: int
    new: int
    score: float
    matches: int
    inliers: int
    accepted: bool
    old_from_new: np.ndarray | None = None
    reason: str = ""

    def as_dict(self) -> dict:
        return {
            "old": self.old,
            "new": self.new,
            "score": self.score,
            "matches": self.matches,
            "inliers": self.inliers,
            "accepted": self.accepted,
            "reason": self.reason,
            "old_from_new": None if self.old_from_new is None else self.old_from_new.tolist(),
        }


def valid_points(kf: Keyframe, max_depth_m: float) -> np.ndarray:
    """Mask of a keyframe's features with a usable stereo point (finite, 0 < z < max_depth)."""
    pts = np.asarray(kf.points_cam, dtype=np.float64).reshape(-1, 3)
    return np.isfinite(pts).all(1) & (pts[:, 2] > 0) & (pts[:, 2] < max_depth_m)


def verify_loop(
    new: Keyframe, old: Keyframe, calib: StereoCalib, config: LoopConfig, score: float = 0.0
) -> LoopCheck:
    """Match ``new``'s descriptors to ``old``'s stereo 3D points and solve PnP-RANSAC; accept when
    the inliers reach ``min_inliers`` and ``min_inlier_ratio`` of the matches. The accepted
    relative pose is ``old_from_new = inv(new_cam_from_old_cam)``."""
    mask = valid_points(old, config.max_depth_m)
    idx_old = np.flatnonzero(mask)
    query, train = match_descriptors(
        new.descriptors, old.descriptors[idx_old], config.match_ratio, config.match_max_hamming
    )
    pairs = np.stack([query, train], axis=1)[np.argsort(query)]  # PnP takes them by query
    check = LoopCheck(old.id, new.id, score, len(pairs), 0, False)
    if len(pairs) < config.min_inliers:
        check.reason = f"{len(pairs)} matches < {config.min_inliers}"
        return check
    pnp = estimate_pose_pnp(
        new.keypoints[pairs[:, 0]],
        old.points_cam[idx_old[pairs[:, 1]]],
        calib,
        config.ransac_max_error_px,
    )
    if pnp is None:
        check.reason = "PnP failed"
        return check
    check.inliers = pnp.inliers
    if pnp.inliers < config.min_inliers:
        check.reason = f"{pnp.inliers} inliers < {config.min_inliers}"
    elif pnp.inlier_ratio < config.min_inlier_ratio:
        check.reason = f"inlier ratio {pnp.inlier_ratio:.2f} < {config.min_inlier_ratio}"
    else:
        check.accepted = True
        check.old_from_new = invert(pnp.cam_from_points)
    return check


@dataclass
class LoopSearch:
    """Every candidate checked and the accepted loops as pose-graph edges (``kind="loop"``,
    ``a`` the old keyframe, ``b`` the new one, ``a_from_b`` = ``old_from_new``)."""

    checks: list[LoopCheck] = field(default_factory=list)
    edges: list[OdometryEdge] = field(default_factory=list)
    vocabulary: Vocabulary | None = None

    @property
    def candidates(self) -> int:
        return len(self.checks)

    @property
    def accepted(self) -> int:
        return len(self.edges)


def loop_covariance(sigma_rot_rad: float, sigma_trans_m: float) -> np.ndarray:
    """6x6 diagonal covariance (rx, ry, rz, tx, ty, tz) of a loop edge."""
    return np.diag([sigma_rot_rad**2] * 3 + [sigma_trans_m**2] * 3)


def detect_loops(
    keyframes: Sequence[Keyframe],
    calib: StereoCalib,
    config: LoopConfig,
    loop_covariance_6x6: np.ndarray,
    progress: bool = True,
    vocabulary: Vocabulary | None = None,
    restarts: Collection[int] = (),
) -> LoopSearch:
    """Find loops in one run: train a vocabulary on its keyframe descriptors (unless given),
    then for each keyframe in order query the keyframes added before it, skip those within
    ``min_keyframe_gap`` ids or ``min_time_gap_s`` seconds, verify the ``top_k`` best by PnP,
    drop those no VO drift can explain (:func:`drift_check`; ``restarts`` are the ids of
    keyframes where VO restarted after a loss, across which drift is unbounded) and keep the
    best accepted one (most inliers); finally keep the loops that neighbouring loops confirm
    (:func:`consistent_loops`)."""
    search = LoopSearch()
    if not config.enabled or len(keyframes) < 2:
        return search
    all_desc = [kf.descriptors for kf in keyframes if len(kf.descriptors)]
    if not all_desc:
        return search
    if vocabulary is None:
        vocabulary = Vocabulary.train(
            np.concatenate(all_desc),
            config.vocabulary_words,
            config.vocabulary_iterations,
            config.vocabulary_max_descriptors,
            config.vocabulary_seed,
        )
    search.vocabulary = vocabulary
    database = BowDatabase(vocabulary)
    by_id = {kf.id: kf for kf in keyframes}
    steps = [0.0] + [
        float(np.linalg.norm(b.world_from_cam[:3, 3] - a.world_from_cam[:3, 3]))
        for a, b in zip(keyframes[:-1], keyframes[1:])
    ]
    cumulative = np.cumsum(steps)
    path_m = {kf.id: float(c) for kf, c in zip(keyframes, cumulative)}
    restart_path = sorted(path_m[k] for k in restarts if k in path_m)
    show = progress and _is_tty()
    all_tf = vocabulary.histograms([kf.descriptors for kf in keyframes])
    best_checks: list[LoopCheck] = []
    for kf, tf in tqdm(
        zip(keyframes, all_tf),
        total=len(keyframes),
        desc="loops",
        unit="kf",
        disable=not show,
        leave=False,
    ):
        if len(database):

            def allowed(key: Hashable, kf: Keyframe = kf) -> bool:
                old = by_id[key]
                return (
                    kf.id - old.id >= config.min_keyframe_gap
                    and abs(kf.timestamp - old.timestamp) >= config.min_time_gap_s
                )

            candidates = database.query(None, config.top_k, allowed, config.min_score, tf=tf)
            best: LoopCheck | None = None
            for key, score in candidates:
                check = verify_loop(kf, by_id[key], calib, config, score)
                if check.accepted:
                    drift_check(check, by_id[key], kf, path_m, restart_path, config)
                search.checks.append(check)
                if check.accepted and (best is None or check.inliers > best.inliers):
                    best = check
            if best is not None:
                best_checks.append(best)
        database.add(kf.id, tf=tf)
    for check in consistent_loops(best_checks, config.min_consistent, config.consistency_window):
        search.edges.append(
            OdometryEdge(
                check.old, check.new, check.old_from_new, loop_covariance_6x6.copy(), kind="loop"
            )
        )
    return search


def drift_check(
    check: LoopCheck,
    old: Keyframe,
    new: Keyframe,
    path_m: dict[int, float],
    restart_path: Sequence[float],
    config: LoopConfig,
) -> None:
    """Mark ``check`` not accepted when the correction it asks of the VO (the loop's
    ``old_from_new`` against the VO's own) exceeds what drift over the path driven between the
    two keyframes can explain: ``floor + frac * path`` metres and ``floor + rate * path``
    degrees. Unbounded when VO restarted (``restart_path``, path positions in metres) between."""
    if config.drift_bound_frac is None or check.old_from_new is None:
        return
    a, b = path_m[old.id], path_m[new.id]
    if any(a < r <= b for r in restart_path):
        return
    path = abs(b - a)
    correction = invert(invert(old.world_from_cam) @ new.world_from_cam) @ check.old_from_new
    dt = float(np.linalg.norm(correction[:3, 3]))
    dr = float(np.degrees(rotation_angle(correction[:3, :3])))
    bound_t = config.drift_bound_floor_m + config.drift_bound_frac * path
    bound_r = config.drift_bound_floor_rot_deg + config.drift_bound_rot_deg_per_m * path
    if dt > bound_t or dr > bound_r:
        check.accepted = False
        check.reason = (
            f"correction {dt:.2f} m / {dr:.2f} deg over {path:.1f} m driven exceeds "
            f"the drift bound {bound_t:.2f} m / {bound_r:.2f} deg (look-alike place)"
        )


def consistent_loops(checks: Sequence[LoopCheck], min_support: int, window: int) -> list[LoopCheck]:
    """The verified loops that ``min_support`` other verified loops back up: a supporter's new
    keyframe is within ``window`` ids of this one's and its old keyframe within ``2 * window``
    (a place revisited for a while, not one look-alike view). The others are marked not
    accepted, with the reason."""
    kept = []
    for check in checks:
        support = sum(
            1
            for other in checks
            if other is not check
            and abs(other.new - check.new) <= window
            and abs(other.old - check.old) <= 2 * window
        )
        if support >= min_support:
            kept.append(check)
        else:
            check.accepted = False
            check.reason = f"{support} consistent neighbouring loops < {min_support}"
    return kept


def _is_tty() -> bool:
    import sys

    return sys.stderr.isatty()
