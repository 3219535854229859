"""The map as relocalization sees it: its keyframes' landmarks flattened for matching (map frame),
with a bag of binary words to propose keyframes by appearance.

Frames: ``MapIndex.world_from_cam`` are the keyframes' 4x4 ``map_from_cam`` (OpenCV camera, map
frame = the first left camera of the map's base run); ``points_world`` are landmark positions in
the map frame, metres. The vocabulary and tf-idf database are those of
:mod:`slamsteer.mapping.loops`.

Use::

    index = map_index_from_map(load_map(map_dir))    # or MapIndex.from_keyframes(keyframes)
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slamsteer.errors import UserError
from slamsteer.io.sequence import read_image
from slamsteer.mapping.config import RelocalizeConfig
from slamsteer.mapping.loops import BowDatabase, Vocabulary
from slamsteer.vo.types import Keyframe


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
        vocabulary: Vocabulary | None = None,
    ):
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
    (keyframe ``points_cam`` moved by the keyframe's map pose), ``landmark_ids`` (P,) int64 and
    ``keypoints`` (P, 2) float32, the pixels of the keyframe's left image they were seen at.
    ``appearance(descriptors, k) -> keyframe indices`` proposes candidates when not locked on.
    ``images(k) -> (H, W) uint8``: keyframe k's left image, grey (None: the map's images are
    not at hand, and relocalization has no KLT fallback, :mod:`slamsteer.mapping.flow`).
    ``thumbnails(k, size_px, sigma_px) -> (S*S,) float32 or None``: keyframe k's stored
    place-recognition thumbnail for those settings (None: compute it from ``images``).
    """

    keyframe_ids: np.ndarray
    world_from_cam: np.ndarray
    offsets: np.ndarray
    descriptors: np.ndarray
    points_world: np.ndarray
    landmark_ids: np.ndarray
    appearance: Callable[[np.ndarray, int], np.ndarray]
    keypoints: np.ndarray | None = None
    images: Callable[[int], np.ndarray] | None = None
    thumbnails: Callable[[int, int, float], np.ndarray | None] | None = None

    @classmethod
    def from_keyframes(
        cls,
        keyframes: Sequence[Keyframe],
        config: RelocalizeConfig | None = None,
        vocabulary: Vocabulary | None = None,
        image_of: Callable[[Keyframe], np.ndarray] | None = None,
        thumbnail_of: Callable[[Keyframe, int, float], np.ndarray | None] | None = None,
    ) -> MapIndex:
        """Index map keyframes (their ``world_from_cam`` in the map frame). ``vocabulary``: a
        trained :class:`slamsteer.mapping.loops.Vocabulary` to reuse (else one is trained).
        ``image_of(keyframe) -> (H, W) uint8``: its left image, grey (for the KLT fallback);
        ``thumbnail_of(keyframe, size_px, sigma_px)``: its stored thumbnail or None."""
        config = config or RelocalizeConfig()
        if not keyframes:
            raise UserError("map: no keyframes to relocalize against")
        descs, pts, lids, kps, offsets = [], [], [], [], [0]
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
            kp = np.asarray(kf.keypoints, dtype=np.float32).reshape(-1, 2)
            kps.append(kp[ok] if len(kp) == len(pc) else np.full((int(ok.sum()), 2), np.nan))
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
            keypoints=np.concatenate(kps).astype(np.float32),
            images=None if image_of is None else (lambda k: image_of(keyframes[int(k)])),
            thumbnails=None
            if thumbnail_of is None
            else (lambda k, px, sigma: thumbnail_of(keyframes[int(k)], px, sigma)),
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


def map_index_from_map(
    slam_map, config: RelocalizeConfig | None = None, runs: Sequence[str] | None = None
) -> MapIndex:
    """The :class:`MapIndex` of a loaded map (:class:`slamsteer.mapping.store.Map`): the
    keyframes of the base run (or of ``runs``), reusing the map's vocabulary if it has one."""
    names = list(runs) if runs is not None else [slam_map.base_run]
    missing = [n for n in names if n not in slam_map.runs]
    if missing:
        raise UserError(f"map: no run named {missing[0]!r} (runs: {', '.join(slam_map.runs)})")
    keyframes = [kf for n in names for kf in slam_map.runs[n].keyframes]
    vocabulary = (
        Vocabulary(slam_map.vocabulary_words) if slam_map.vocabulary_words is not None else None
    )
    image_of, thumbnail_of, missing_images = keyframe_image_source(slam_map, names)
    config = config or RelocalizeConfig()
    if missing_images and config.flow_fallback:
        from slamsteer.mapping.flow import fallback_off_note

        fallback_off_note(missing_images)
    return MapIndex.from_keyframes(
        keyframes, config, vocabulary=vocabulary, image_of=image_of, thumbnail_of=thumbnail_of
    )


def run_keyframe_files(run) -> list[Path] | None:
    """The left image file of each keyframe of a map run (:class:`slamsteer.mapping.store.RunMap`)
    in keyframe order, or None when any is not on disk."""
    files = [
        Path(run.path) / run.image_names[kf.frame_index]
        if 0 <= kf.frame_index < len(run.image_names)
        else None
        for kf in run.keyframes
    ]
    return files if all(f is not None and f.is_file() for f in files) else None


def keyframe_image_source(slam_map, names: Sequence[str]) -> tuple:
    """Where the keyframes of runs ``names`` of a loaded map find their grey left images, for
    the KLT fallback (:mod:`slamsteer.mapping.flow`): a run's stored ``keyframe_images.npz``
    first, else the run's own image files. Returns ``(image_of, thumbnail_of, why_not)``:
    ``image_of(keyframe) -> (H, W) uint8`` and ``thumbnail_of(keyframe, size_px, sigma_px)``
    (stored thumbnail or None), both None with ``why_not`` (a sentence) when some run has
    neither."""
    from slamsteer.mapping.flow import StoredKeyframeImages

    sources: dict[int, Callable[[], np.ndarray]] = {}
    stores: dict[int, tuple[StoredKeyframeImages, int]] = {}
    for n in names:
        run = slam_map.runs[n]
        stored_path = getattr(run, "keyframe_images", None)
        stored = StoredKeyframeImages(stored_path) if stored_path is not None else None
        if stored is not None and all(stored.has(kf.frame_index) for kf in run.keyframes):
            for kf in run.keyframes:
                sources[id(kf)] = lambda s=stored, f=kf.frame_index: s.gray(f)
                stores[id(kf)] = (stored, kf.frame_index)
            continue
        files = run_keyframe_files(run)
        if files is None:
            return (
                None,
                None,
                f"map run {n!r} has neither its left images (under {run.path}) nor a "
                f"keyframe_images.npz ('slamsteer keyframe-images MAP' adds it while the "
                f"images exist)",
            )
        for kf, f in zip(run.keyframes, files, strict=True):
            sources[id(kf)] = lambda f=f: read_image(f, color=False)

    def image_of(kf: Keyframe) -> np.ndarray:
        return sources[id(kf)]()

    def thumbnail_of(kf: Keyframe, size_px: int, sigma_px: float) -> np.ndarray | None:
        hit = stores.get(id(kf))
        return None if hit is None else hit[0].thumbnail(hit[1], size_px, sigma_px)

    return image_of, thumbnail_of, ""
