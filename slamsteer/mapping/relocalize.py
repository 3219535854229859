"""Relocalization of another run's frames into a map (paper section 2.3), frame by frame: the
lock-on state machine as a stateful core with one verb (:meth:`RunRelocalizer.track`), and a thin
runner (:func:`relocalize_run`) that owns the I/O (ORB features of the run's left images,
computed ahead in threads).

Below it: :mod:`slamsteer.mapping.map_index` (the map's landmarks and its bag of words),
:mod:`slamsteer.mapping.matching` (matching, PnP and covariance of one frame; the frame and
covariance conventions are written there), :mod:`slamsteer.mapping.flow` (the KLT fallback from
the map's keyframe images where ORB places no frame: hard rain's haze); above it
:mod:`slamsteer.mapping.multisession` (the run's VO graph anchored in the map by the accepted
relocalizations). Thresholds:
:class:`slamsteer.mapping.config.RelocalizeConfig`.

Frames: a run frame's VO pose ``world_from_cam`` is in the run's own VO frame; a relocalization's
``world_from_cam`` is ``map_from_cam`` (4x4, the map frame is the first left camera of the map's
base run, OpenCV axes).

Use::

    index = map_index_from_map(load_map(map_dir))    # or MapIndex.from_keyframes(keyframes)
    relocalizer = RunRelocalizer(index, sequence.calib, config)
    for i, frame in enumerate(run_vo.frames):         # the run's VO, in order
        step = relocalizer.track(frame, features(i))  # a FrameRelocalization
    out = relocalizer.result()                        # = relocalize_run(index, run_vo, ...)
    out, merged = merge_run(index, run_vo, sequence.calib, sequence)   # with the graph

No simulator, torch or rerun here: the module reads keyframes, VO results and images only.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import nullcontext
from dataclasses import dataclass
from enum import StrEnum

import cv2
import numpy as np

from slamsteer.errors import UserError
from slamsteer.geometry import invert, rotation_angle
from slamsteer.io.calib import StereoCalib
from slamsteer.io.sequence import StereoSequence
from slamsteer.mapping.config import RelocalizeConfig
from slamsteer.mapping.flow import FlowFrame, flow_relocalize, keyframe_images
from slamsteer.mapping.map_index import MapIndex, map_index_from_map
from slamsteer.mapping.matching import (
    Relocalization,
    colmap_camera,
    gtsam_covariance_from_colmap,
    predicted_error_bound,
    relocalize_frame,
)
from slamsteer.vo.types import FrameEstimate, Keyframe, TrackStatus, VOResult

#: The module's names and, re-exported for callers of the former single module, those now in
#: map_index, matching and config (MapIndex, map_index_from_map, Relocalization, relocalize_frame,
#: colmap_camera, gtsam_covariance_from_colmap, RelocalizeConfig).
__all__ = [
    "FeaturePrefetch",
    "Features",
    "FrameRelocalization",
    "MapIndex",
    "RelocStatus",
    "Relocalization",
    "RelocalizationStats",
    "RelocalizeConfig",
    "RunRelocalization",
    "RunRelocalizer",
    "colmap_camera",
    "extract_features",
    "gtsam_covariance_from_colmap",
    "make_orb",
    "map_index_from_map",
    "pose_disagreement",
    "relocalize_frame",
    "relocalize_run",
    "sequence_features",
]


class Features(tuple):
    """(keypoints (N, 2) float32 pixels, descriptors (N, 32) uint8) of one left image, a 2-tuple
    (any such tuple serves), with ``flow``: the image's :class:`slamsteer.mapping.flow.FlowFrame`
    for the KLT fallback, or None. Given the grey (H, W) image and a config instead, ``flow`` is
    computed on first use (most frames of a clear weather never need it)."""

    def __new__(
        cls,
        keypoints: np.ndarray,
        descriptors: np.ndarray,
        flow: FlowFrame | None = None,
        gray: np.ndarray | None = None,
        config: RelocalizeConfig | None = None,
    ) -> Features:
        self = super().__new__(cls, (keypoints, descriptors))
        self._flow, self._gray, self._config = flow, gray, config
        return self

    def __getnewargs__(self) -> tuple:  # pickling: the tuple's items and the lazy parts
        return (self[0], self[1], self._flow, self._gray, self._config)

    @property
    def flow(self) -> FlowFrame | None:
        if self._flow is None and self._gray is not None and self._config is not None:
            self._flow = FlowFrame.from_gray(self._gray, self._config)
            self._gray = None
        return self._flow


class RelocStatus(StrEnum):
    """What :meth:`RunRelocalizer.track` did with one frame."""

    SKIPPED = "skipped"  # not matched: no features, or the unlocked search backs off
    FAILED = "failed"  # matched, but no PnP pose passed the inlier checks
    PENDING = "pending"  # unlocked: a PnP pose waiting for lock_count agreeing ones
    ACCEPTED = "accepted"  # accepted (locked on and agreeing, or completing a lock-on)
    REJECTED = "rejected"  # locked on: a PnP pose that disagrees with the odometry prediction


@dataclass(frozen=True)
class FrameRelocalization:
    """One frame through :meth:`RunRelocalizer.track`.

    ``index``: the frame's position in the run (0, 1, .. in the order given). ``attempt``: its
    PnP placement before the odometry checks (pose ``map_from_cam``, covariance, inliers; None
    when not matched or PnP failed). ``accepted``: positions of the frames whose relocalization
    this step accepted, in order: this frame when it agrees while locked on; every frame of the
    tentative lock-on (PENDING before) when the lock-on completes here; else none. ``locked``:
    whether the run is locked on after this frame.
    """

    index: int
    status: RelocStatus
    attempt: Relocalization | None
    accepted: tuple[int, ...]
    locked: bool

    @property
    def map_from_cam(self) -> np.ndarray | None:
        """(4, 4) map pose of this frame when accepted at this step, else None."""
        return self.attempt.world_from_cam if self.status == RelocStatus.ACCEPTED else None

    @property
    def inliers(self) -> int:
        """PnP inliers of the attempt (0 without one)."""
        return self.attempt.inliers if self.attempt is not None else 0


@dataclass
class RelocalizationStats:
    """Counts of one run's relocalization: ``frames`` given to ``track``, ``tried`` (matched),
    ``pnp_ok`` (a PnP pose passed the inlier checks; ``flow_ok`` of them by the KLT fallback of
    :mod:`slamsteer.mapping.flow`), ``accepted`` relocalizations,
    ``rejected_disagree`` (locked on, the pose disagreed with the odometry prediction), ``locks``
    (lock-ons completed) and ``unlocks``."""

    frames: int = 0
    tried: int = 0
    pnp_ok: int = 0
    accepted: int = 0
    rejected_disagree: int = 0
    locks: int = 0
    unlocks: int = 0
    flow_ok: int = 0

    @property
    def accepted_fraction(self) -> float:
        return self.accepted / self.frames if self.frames else 0.0

    def as_dict(self) -> dict:
        """The counts and ``accepted_fraction``, as the map's report writes them."""
        return {**dataclasses.asdict(self), "accepted_fraction": self.accepted_fraction}


@dataclass
class RunRelocalization:
    """Result of :func:`relocalize_run` (or :meth:`RunRelocalizer.result`): one entry per run
    frame (same order as ``run.frames``).

    ``relocs[i]`` is the accepted :class:`Relocalization` of frame i or None; ``attempts[i]``
    the PnP result before the odometry checks (None if PnP failed or was not tried).
    """

    relocs: list[Relocalization | None]
    attempts: list[Relocalization | None]
    stats: RelocalizationStats

    @property
    def accepted(self) -> np.ndarray:
        """(N,) bool: frames with an accepted relocalization."""
        return np.array([r is not None for r in self.relocs], dtype=bool)


def pose_disagreement(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(translation distance in m, rotation angle in deg) between two 4x4 poses."""
    delta = invert(a) @ b
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3])), float(
        np.degrees(rotation_angle(delta[:3, :3]))
    )


# ---------------------------------------------------------------------------- the stateful core


class RunRelocalizer:
    """The lock-on state machine of one run's relocalization into a map, fed the run's VO frames
    in order (:meth:`track`), each with the ORB features of its left image.

    Unlocked, candidate keyframes come by appearance, and relocalizations are accepted only once
    ``lock_count`` consecutive ones (at most ``lock_max_gap`` frames apart) agree with each other
    through the run's VO motion. Locked, the frame's map pose is predicted from the last accepted
    one and the VO motion (``map_from_cam_j @ vo_cam_j_from_cam_i``), candidates are the keyframes
    near it, matching is guided, PnP's gates are ``locked_min_inliers`` and
    ``locked_min_inlier_ratio``, and a relocalization is accepted only if it agrees with the
    prediction (``agree_*``). A LOST VO frame, ``max_predict_frames`` frames without an accepted
    one, or ``max_disagreements`` disagreeing ones in a row unlock. Unlocked and failing for
    ``search_backoff_frames`` frames, only every k-th frame is tried (k grows to
    ``search_max_stride``); :meth:`needs_features` tells a runner whether to read the next frame.
    """

    def __init__(
        self, map_index: MapIndex, calib: StereoCalib, config: RelocalizeConfig | None = None
    ) -> None:
        self.map_index, self.calib = map_index, calib
        self.config = config or RelocalizeConfig()
        self.stats = RelocalizationStats()
        # locked on, a placement must also agree with the odometry prediction: looser PnP gates
        self._locked_config = self.config.model_copy(
            update={
                "min_inliers": self.config.locked_min_inliers,
                "min_inlier_ratio": self.config.locked_min_inlier_ratio,
            }
        )
        self._camera = colmap_camera(calib)
        self._images = (
            keyframe_images(map_index, self.config) if self.config.flow_fallback else None
        )
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self._vo: list[np.ndarray] = []  # (4, 4) VO world_from_cam of each frame so far
        self._path: list[float] = []  # VO path length (m) from the first frame
        self._relocs: list[Relocalization | None] = []
        self._attempts: list[Relocalization | None] = []
        self._last_lost = -1  # position of the latest LOST frame
        self._last: int | None = None  # last accepted frame (locked on when not None)
        self._pending: list[int] = []  # the frames of a tentative lock-on
        self._disagreements = 0
        self._misses = 0  # consecutive failed attempts while not locked on

    @property
    def locked(self) -> bool:
        return self._last is not None

    def needs_features(self) -> bool:
        """Whether the next :meth:`track` matches its frame (False while the unlocked search backs
        off: its features would not be looked at). Locked on, the search never backs off, so an
        unlock by that frame cannot change the answer."""
        return not self._backs_off(len(self._vo))

    def track(self, frame: FrameEstimate, features: Features | None = None) -> FrameRelocalization:
        """Relocalize the run's next frame: ``frame.world_from_cam`` (4, 4) its pose in the run's
        VO frame (``frame.status`` LOST breaks the odometry chain), ``features`` the keypoints
        (N, 2) px and descriptors (N, 32) uint8 of its left image (None: the frame is skipped)."""
        cfg = self.config
        i = len(self._vo)
        vo_i = np.asarray(frame.world_from_cam, dtype=np.float64)
        step = np.linalg.norm((vo_i[:3, 3] - self._vo[-1][:3, 3])[None], axis=1)[0] if i else 0.0
        self._path.append(self._path[-1] + step if i else 0.0)
        self._vo.append(vo_i)
        self._relocs.append(None)
        self._attempts.append(None)
        if frame.status == TrackStatus.LOST:
            self._last_lost = i
        self.stats.frames += 1
        if self._last is not None and (
            i - self._last > cfg.max_predict_frames or self._last_lost > self._last
        ):
            self._unlock()
        if self._backs_off(i) or features is None:
            return self._step(i, RelocStatus.SKIPPED)
        self.stats.tried += 1
        prior = error = start = None
        if self._last is not None or self._pending:  # locked, or following a tentative lock-on
            j = self._last if self._last is not None else self._pending[-1]
            start = self._relocs[j] if self._last is not None else self._attempts[j]
            prior = self._predict(start, j, i)
            error = predicted_error_bound(start.covariance, self._path[i] - self._path[j], cfg)
        # a prediction from a KLT placement: the haze that stopped ORB there likely still does,
        # so KLT first (and ORB only if it fails); with flow_preferred after any placement
        flow_first = prior is not None and (start.method == "klt" or cfg.flow_preferred)
        reloc = self._flow(features, prior) if flow_first else None
        if reloc is None:
            reloc = self._relocalize(features, prior, error)
            if reloc is None and self._last is None and prior is not None:
                reloc = self._relocalize(features, None)
        if reloc is None and not flow_first:
            reloc = self._flow(features, prior)
        self.stats.flow_ok += reloc is not None and reloc.method == "klt"
        self._misses = self._misses + 1 if (reloc is None and self._last is None) else 0
        self._attempts[i] = reloc
        if reloc is None:
            return self._step(i, RelocStatus.FAILED)
        self.stats.pnp_ok += 1
        if self._last is not None:
            if self._agrees(self._last, self._relocs[self._last], i, reloc):
                self._relocs[i], self._last, self._disagreements = reloc, i, 0
                self.stats.accepted += 1
                return self._step(i, RelocStatus.ACCEPTED, (i,))
            self.stats.rejected_disagree += 1
            self._disagreements += 1
            if self._disagreements >= cfg.max_disagreements:
                self._unlock()
                self._pending = [i]
            return self._step(i, RelocStatus.REJECTED)
        if self._pending and (
            i - self._pending[-1] > cfg.lock_max_gap
            or not self._agrees(self._pending[-1], self._attempts[self._pending[-1]], i, reloc)
        ):
            self._pending = []
        self._pending.append(i)
        if len(self._pending) < cfg.lock_count:
            return self._step(i, RelocStatus.PENDING)
        accepted = tuple(self._pending)
        for j in accepted:
            self._relocs[j] = self._attempts[j]
        self.stats.accepted += len(accepted)
        self.stats.locks += 1
        self._last, self._pending, self._disagreements = i, [], 0
        return self._step(i, RelocStatus.ACCEPTED, accepted)

    def result(self) -> RunRelocalization:
        """Every frame tracked so far: accepted relocalizations, PnP attempts, a copy of the
        stats."""
        return RunRelocalization(
            list(self._relocs), list(self._attempts), dataclasses.replace(self.stats)
        )

    # -- the pieces of track

    def _step(
        self, i: int, status: RelocStatus, accepted: tuple[int, ...] = ()
    ) -> FrameRelocalization:
        return FrameRelocalization(i, status, self._attempts[i], accepted, self.locked)

    def _unlock(self) -> None:
        self._last, self._disagreements = None, 0
        self.stats.unlocks += 1

    def _backs_off(self, i: int) -> bool:
        """Whether frame ``i`` is skipped by the search back-off (unlocked, no tentative lock-on,
        ``search_backoff_frames`` failures or more in a row: only every k-th frame is tried)."""
        cfg = self.config
        if self._last is not None or self._pending or self._misses < cfg.search_backoff_frames:
            return False
        stride = min(cfg.search_max_stride, 1 + self._misses // cfg.search_backoff_frames)
        return i % stride != 0

    def _predict(self, reloc_j: Relocalization, j: int, i: int) -> np.ndarray:
        """Map pose (4, 4) of frame i from frame j's map pose and the VO motion between them."""
        return reloc_j.world_from_cam @ invert(self._vo[j]) @ self._vo[i]

    def _agrees(self, j: int, reloc_j: Relocalization, i: int, reloc_i: Relocalization) -> bool:
        """Whether frame i's relocalization agrees with frame j's moved by the VO motion (no
        LOST frame after j; within ``agree_trans_m`` + ``agree_trans_frac`` of the path between
        them, and ``agree_rot_deg``)."""
        cfg = self.config
        if self._last_lost > j:
            return False
        dt, dr = pose_disagreement(self._predict(reloc_j, j, i), reloc_i.world_from_cam)
        return (
            dt <= cfg.agree_trans_m + cfg.agree_trans_frac * (self._path[i] - self._path[j])
            and dr <= cfg.agree_rot_deg
        )

    def _flow(self, features: Features, prior: np.ndarray | None) -> Relocalization | None:
        """The KLT fallback (:func:`slamsteer.mapping.flow.flow_relocalize`) when the map has
        images and the frame its :class:`~slamsteer.mapping.flow.FlowFrame`: from the keyframes
        nearest to ``prior`` (a predicted map pose) when given; else, or unlocked when that
        fails, from the best keyframes by thumbnail, each alone."""
        frame = getattr(features, "flow", None)
        if self._images is None or frame is None:
            return None
        cfg = self._locked_config if self._last is not None else self.config
        reloc = None
        if prior is not None:
            near = self.map_index.nearest(prior, cfg.flow_keyframes, cfg.candidate_max_angle_deg)
            reloc = flow_relocalize(
                frame.image, self._images, self.calib, cfg, near, prior, self._camera
            )
        if reloc is None and self._last is None:
            places = self._images.places(frame.thumb, cfg.place_candidates)
            reloc = flow_relocalize(
                frame.image, self._images, self.calib, cfg, places, None, self._camera
            )
        return reloc

    def _relocalize(
        self,
        features: Features,
        prior: np.ndarray | None,
        error: tuple[float, float] | None = None,
    ) -> Relocalization | None:
        """PnP of one frame, guided by ``prior`` (a predicted map pose) when given, in windows
        that hold its ``error`` (metres, radians; :func:`predicted_error_bound`)."""
        return relocalize_frame(
            features[0],
            features[1],
            self.map_index,
            self.calib,
            self._locked_config if self._last is not None else self.config,
            prior_world_from_cam=prior,
            camera=self._camera,
            matcher=self._matcher,
            prior_error=error,
        )


# ---------------------------------------------------------------------------- the runner


class FeaturePrefetch:
    """``features(i)`` computed ahead in ``workers`` threads (image decoding and ORB release the
    GIL), for in-order access ``0, 1, .., n-1``; other access falls back to a direct call, and
    so does every call with ``workers`` 0. A context manager: leaving it cancels what is queued
    and joins the threads."""

    def __init__(self, features: Callable[[int], Features], n: int, workers: int) -> None:
        self.features, self.n = features, n
        self._pool = (
            ThreadPoolExecutor(max_workers=workers, thread_name_prefix="reloc-features")
            if workers > 0
            else None
        )
        self._ahead = 2 * workers + 2
        self._queue: deque[tuple[int, Future]] = deque()
        self._next = 0

    def __call__(self, i: int) -> Features:
        if self._pool is None:
            return self.features(i)
        self._fill()
        while self._queue and self._queue[0][0] < i:
            self._queue.popleft()[1].cancel()
        if self._queue and self._queue[0][0] == i:
            out = self._queue.popleft()[1].result()
            self._fill()
            return out
        return self.features(i)

    def _fill(self) -> None:
        while len(self._queue) < self._ahead and self._next < self.n:
            self._queue.append((self._next, self._pool.submit(self.features, self._next)))
            self._next += 1

    def close(self) -> None:
        if self._pool is None:
            return
        for _, fut in self._queue:
            fut.cancel()
        self._pool.shutdown(wait=True)

    def __enter__(self) -> FeaturePrefetch:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def relocalize_run(
    map_index: MapIndex | Sequence[Keyframe],
    run: VOResult,
    calib: StereoCalib,
    config: RelocalizeConfig | None = None,
    features: Callable[[int], Features] | Sequence[Features] | None = None,
    progress: bool = True,
) -> RunRelocalization:
    """Relocalize the frames of ``run`` into the map with a :class:`RunRelocalizer`, frame by
    frame, and return its :class:`RunRelocalization` (one entry per run frame).

    ``features(i)`` (or ``features[i]``) gives the ORB features of frame i of ``run.frames``
    (e.g. :func:`sequence_features`; a callable is computed ahead in ``feature_workers`` threads
    and not called for frames the search skips); without it only the run's keyframes are tried,
    with their own keypoints and descriptors.
    """
    from tqdm.auto import tqdm

    config = config or RelocalizeConfig()
    index = (
        map_index if isinstance(map_index, MapIndex) else MapIndex.from_keyframes(map_index, config)
    )
    n = len(run.frames)
    if features is None:
        by_frame = {kf.frame_index: (kf.keypoints, kf.descriptors) for kf in run.keyframes}
        position = {f.index: i for i, f in enumerate(run.frames)}
        table = {position[k]: v for k, v in by_frame.items() if k in position}
        source = nullcontext(table.get)
    elif callable(features):
        source = FeaturePrefetch(features, n, config.feature_workers)
    else:
        if len(features) != n:
            raise UserError(f"relocalize_run: {len(features)} feature sets for {n} frames")
        source = nullcontext(features.__getitem__)
    relocalizer = RunRelocalizer(index, calib, config)
    with source as get:
        for i in tqdm(range(n), desc="relocalize", unit="frame", disable=not progress, leave=False):
            relocalizer.track(run.frames[i], get(i) if relocalizer.needs_features() else None)
    return relocalizer.result()


# ---------------------------------------------------------------------------- features


def make_orb(config: RelocalizeConfig) -> cv2.ORB:
    """The ORB extractor of relocalization (OpenCV)."""
    return cv2.ORB_create(
        nfeatures=config.n_features,
        scaleFactor=config.orb_scale_factor,
        nlevels=config.orb_levels,
        fastThreshold=config.orb_fast_threshold,
    )


def extract_features(
    gray: np.ndarray, orb: cv2.ORB, config: RelocalizeConfig | None = None
) -> Features:
    """ORB keypoints (N, 2) float32 pixels and descriptors (N, 32) uint8 of a grey (H, W) image
    (:class:`Features`); with a ``config`` whose ``flow_fallback`` is on, ``flow`` gives the
    image's :class:`~slamsteer.mapping.flow.FlowFrame` (computed when first asked for)."""
    kps, desc = orb.detectAndCompute(gray, None)
    lazy = {"gray": gray, "config": config} if config is not None and config.flow_fallback else {}
    if desc is None or not kps:
        return Features(np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8), **lazy)
    return Features(
        cv2.KeyPoint_convert(kps).reshape(-1, 2).astype(np.float32, copy=False), desc, **lazy
    )


def sequence_features(
    sequence: StereoSequence, config: RelocalizeConfig
) -> Callable[[int], Features]:
    """Features of frame ``i`` of a stereo sequence (its LEFT image only, grey, ORB, and the
    KLT fallback's :class:`~slamsteer.mapping.flow.FlowFrame` when ``flow_fallback`` is on),
    computed on demand from :meth:`~slamsteer.io.sequence.StereoSequence.left_gray`."""
    orb = make_orb(config)

    def features(i: int) -> Features:
        return extract_features(sequence.left_gray(i), orb, config)

    return features
