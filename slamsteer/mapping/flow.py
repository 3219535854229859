"""Relocalization by KLT from the map's keyframe images, for weathers whose haze leaves ORB
descriptors unmatched (issue 17: hard rain's fog, ``I = J t + A (1 - t)``, moves the descriptor at
the true pixel ~83 of 256 bits from the clear one's).

Both images are first contrast normalised (:func:`contrast_normalise`: minus the local mean,
over the local standard deviation), which undoes the haze's locally affine change of intensity;
then the keyframe's landmark pixels are tracked into the frame by pyramidal Lucas-Kanade (21 x 21
windows integrate over the noise that flips single BRIEF tests), kept where tracking back lands
within ``flow_fb_max_px`` of the start, and the frame is placed by the same PnP and gates as the
ORB path (:func:`slamsteer.mapping.matching.solve_pnp`). Keyframes come from the predicted pose
when there is one, else by place recognition on contrast-normalised thumbnails
(:class:`KeyframeImages`).

Frames: pixels of left images; poses ``map_from_cam`` 4x4 (see :mod:`slamsteer.mapping.matching`).
No simulator, torch or rerun here.

The keyframe images in the map folder (``runs/<run>/keyframe_images.npz``, written by
:func:`write_keyframe_images` when the map is saved, or by ``slamsteer keyframe-images MAP`` for
a map whose runs' images still exist), so that a map whose runs' images were discarded keeps the
fallback. An uncompressed ``.npz`` (a zip: each member read on its own)::

    frame_index     (K,) int64    the run frame of each keyframe, in the run's keyframe order
    thumbs          (K, S*S) float32  each keyframe's :func:`thumbnail` (S = thumb_px)
    thumb_px        () int64      S, the thumbnails' side (px)
    thumb_sigma_px  () float64    their contrast normalisation's sigma (thumbnail px)
    png_<f>         (B,) uint8    frame f's left image, grey (H, W) uint8 as read from the run
                                  (cv2.IMREAD_GRAYSCALE), lossless PNG bytes; one member a frame

The whole grey image is kept rather than patches around the landmark pixels: KLT reads 19 x 19
px about each of up to ``flow_max_points`` = 400 landmarks at each of 4 pyramid levels (the 15 px
window, its derivative and interpolation), about 190 KB raw a keyframe by that count, and its
coarse levels are built from the whole image; the lossless PNG of the whole 512 x 512 grey image
is about 150 KiB (131-134 MB for the 852-868 keyframes of a 3-lap run). Decoded, it is bit for
bit the array the run's image gives, so the fallback's frames and poses are the same from either.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import zipfile
from collections import OrderedDict
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from slamsteer.errors import UserError
from slamsteer.io.atomic import atomic_open
from slamsteer.io.calib import StereoCalib
from slamsteer.mapping.config import RelocalizeConfig
from slamsteer.mapping.map_index import MapIndex
from slamsteer.mapping.matching import Relocalization, project, solve_pnp


def contrast_normalise(gray: np.ndarray, sigma_px: float) -> np.ndarray:
    """Local contrast normalisation of a grey (H, W) image: ``(I - mean) / std`` over a Gaussian
    window of ``sigma_px``, mapped to uint8 as ``128 + 40 z`` (clipped). Invariant to a locally
    affine change of intensity (haze, exposure)."""
    f = np.asarray(gray, dtype=np.float32)
    d = f - cv2.GaussianBlur(f, (0, 0), sigma_px)
    sd = np.sqrt(cv2.GaussianBlur(d * d, (0, 0), sigma_px))
    out = 128.0 + 40.0 * d / (sd + 2.0)
    return np.clip(out, 0, 255).astype(np.uint8)


def thumbnail(gray: np.ndarray, size_px: int, sigma_px: float) -> np.ndarray:
    """Place-recognition descriptor of a grey image: resized to ``size_px`` squared (area),
    contrast normalised over ``sigma_px`` (thumbnail pixels), zero mean, unit norm; (S*S,)
    float32. Two images' dot product is their normalised correlation."""
    t = cv2.resize(gray, (size_px, size_px), interpolation=cv2.INTER_AREA).astype(np.float32)
    d = t - cv2.GaussianBlur(t, (0, 0), sigma_px)
    sd = np.sqrt(cv2.GaussianBlur(d * d, (0, 0), sigma_px))
    v = (d / (sd + 1.0)).ravel()
    v -= v.mean()
    return v / (float(np.linalg.norm(v)) + 1e-9)


@dataclass(frozen=True)
class FlowFrame:
    """What the KLT fallback needs of a frame: its left image contrast normalised
    (:func:`contrast_normalise`, (H, W) uint8) and its :func:`thumbnail` ((S*S,) float32)."""

    image: np.ndarray
    thumb: np.ndarray

    @classmethod
    def from_gray(cls, gray: np.ndarray, config: RelocalizeConfig) -> FlowFrame:
        """From the frame's grey (H, W) uint8 left image."""
        return cls(
            contrast_normalise(gray, config.flow_lcn_sigma_px),
            thumbnail(gray, config.place_thumb_px, config.place_thumb_sigma_px),
        )


def keyframe_images(index: MapIndex, config: RelocalizeConfig) -> KeyframeImages | None:
    """The :class:`KeyframeImages` of a map index for these settings (kept on the index, so that
    the thumbnails are computed once for all runs relocalized into it); None without images."""
    if index.images is None:
        return None
    key = (
        config.flow_lcn_sigma_px,
        config.place_thumb_px,
        config.place_thumb_sigma_px,
    )
    cached = index.__dict__.setdefault("_keyframe_images", {})
    if key not in cached:
        cached[key] = KeyframeImages(index, config)
    return cached[key]


class KeyframeImages:
    """The map keyframes' images as the KLT fallback uses them: contrast-normalised left images
    (the ``cache`` most recent kept) and the thumbnails of all keyframes (computed on first use,
    each image read once). ``index.images`` must be set."""

    def __init__(self, index: MapIndex, config: RelocalizeConfig, cache: int = 16) -> None:
        if index.images is None:
            raise UserError("map: no keyframe images at hand for the KLT fallback")
        self.index, self.config, self.cache = index, config, cache
        self._normalised: OrderedDict[int, np.ndarray] = OrderedDict()
        self._thumbs: np.ndarray | None = None

    def normalised(self, k: int) -> np.ndarray:
        """Keyframe k's left image, contrast normalised (H, W) uint8."""
        k = int(k)
        if k in self._normalised:
            self._normalised.move_to_end(k)
            return self._normalised[k]
        img = contrast_normalise(self.index.images(k), self.config.flow_lcn_sigma_px)
        self._normalised[k] = img
        while len(self._normalised) > self.cache:
            self._normalised.popitem(last=False)
        return img

    def thumbnails(self) -> np.ndarray:
        """(K, S*S) float32: every keyframe's :func:`thumbnail` (the map's stored ones where it
        has them for these settings, ``index.thumbnails``; else from each image)."""
        if self._thumbs is None:
            cfg = self.config
            px, sigma = cfg.place_thumb_px, cfg.place_thumb_sigma_px
            stored = self.index.thumbnails
            self._thumbs = np.stack(
                [
                    thumbnail(self.index.images(k), px, sigma)
                    if stored is None or (t := stored(k, px, sigma)) is None
                    else t
                    for k in range(len(self.index))
                ]
            )
        return self._thumbs

    def places(self, thumb: np.ndarray, k: int) -> np.ndarray:
        """The ``k`` keyframe indices whose thumbnails correlate best with a frame's (S*S,),
        best first."""
        scores = self.thumbnails() @ thumb
        return np.argsort(-scores, kind="stable")[:k]


def track_keyframe(
    kf_image: np.ndarray,
    image: np.ndarray,
    start_px: np.ndarray,
    guess_px: np.ndarray | None,
    config: RelocalizeConfig,
) -> np.ndarray:
    """Pyramidal KLT of pixels ``start_px`` (M, 2) of a contrast-normalised keyframe image into a
    contrast-normalised frame ``image`` (from ``guess_px`` (M, 2), else from the same pixels),
    checked by tracking back and by the patches' correlation. Returns (M, 2) float64 pixels in
    the frame, NaN where lost, where the way back ends more than ``flow_fb_max_px`` from the
    start, or where the two patches (:func:`patch_ncc`) correlate below ``flow_min_ncc``."""
    out = np.full((len(start_px), 2), np.nan)
    if len(start_px) == 0:
        return out
    p0 = np.ascontiguousarray(start_px, dtype=np.float32).reshape(-1, 1, 2)
    win = (config.flow_window_px, config.flow_window_px)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    kw = dict(winSize=win, maxLevel=config.flow_levels, criteria=crit)
    if guess_px is not None:
        p1 = np.ascontiguousarray(guess_px, dtype=np.float32).reshape(-1, 1, 2)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(
            kf_image, image, p0, p1.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **kw
        )
    else:
        p1, st, _ = cv2.calcOpticalFlowPyrLK(kf_image, image, p0, None, **kw)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(
        image, kf_image, p1, p0.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **kw
    )
    h, w = image.shape[:2]
    p1, back = p1.reshape(-1, 2), back.reshape(-1, 2)
    ok = (
        (st.ravel() == 1)
        & (st2.ravel() == 1)
        & (np.linalg.norm(back - p0.reshape(-1, 2), axis=1) <= config.flow_fb_max_px)
        & (p1[:, 0] >= 0)
        & (p1[:, 0] < w)
        & (p1[:, 1] >= 0)
        & (p1[:, 1] < h)
    )
    if config.flow_min_ncc > -1.0 and ok.any():
        idx = np.flatnonzero(ok)
        ncc = patch_ncc(kf_image, image, p0.reshape(-1, 2)[idx], p1[idx], config.flow_ncc_half_px)
        ok[idx[ncc < config.flow_min_ncc]] = False
    out[ok] = p1[ok]
    return out


def patch_ncc(
    a: np.ndarray, b: np.ndarray, pa: np.ndarray, pb: np.ndarray, half: int
) -> np.ndarray:
    """Normalised cross-correlation (M,) of the (2 half + 1)^2 patches of images ``a`` at pixels
    ``pa`` (M, 2) and ``b`` at ``pb`` (M, 2), bilinear at sub-pixel positions; -1 .. 1."""
    d = np.arange(-half, half + 1, dtype=np.float32)
    dx, dy = np.meshgrid(d, d)

    def patches(img: np.ndarray, p: np.ndarray) -> np.ndarray:
        mx = (p[:, 0, None, None] + dx[None]).astype(np.float32).reshape(-1, dx.shape[1])
        my = (p[:, 1, None, None] + dy[None]).astype(np.float32).reshape(-1, dx.shape[1])
        v = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        v = v.reshape(len(p), -1).astype(np.float32)
        return v - v.mean(axis=1, keepdims=True)

    va, vb = patches(a, pa), patches(b, pb)
    den = np.linalg.norm(va, axis=1) * np.linalg.norm(vb, axis=1) + 1e-6
    return np.sum(va * vb, axis=1) / den


def flow_relocalize(
    image: np.ndarray,
    images: KeyframeImages,
    calib: StereoCalib,
    config: RelocalizeConfig,
    keyframes: Sequence[int],
    prior_world_from_cam: np.ndarray | None = None,
    camera=None,
) -> Relocalization | None:
    """Place a frame (its contrast-normalised left image, :func:`contrast_normalise`) by KLT of
    the landmarks of map ``keyframes`` (indices into the index) and PnP. With a prior map pose
    (4, 4) the landmarks start from their projections and the keyframes are tracked together;
    without one each keyframe is tracked from its own pixels and solved alone (a place
    recognition's candidates), and the placement with most inliers is returned. Gates as
    :func:`slamsteer.mapping.matching.solve_pnp`."""
    index = images.index
    groups = [list(keyframes)] if prior_world_from_cam is not None else [[k] for k in keyframes]
    best = None
    for group in groups:
        px, pw, lids, used = [], [], [], []
        for k in group:
            rows = np.arange(index.offsets[k], index.offsets[k + 1])
            start = index.keypoints[rows]
            keep = np.isfinite(start).all(axis=1)
            rows, start = rows[keep], start[keep]
            if len(rows) > config.flow_max_points:  # evenly thinned, deterministic
                pick = np.linspace(0, len(rows) - 1, config.flow_max_points).round().astype(int)
                rows, start = rows[pick], start[pick]
            guess = None
            if prior_world_from_cam is not None:
                guess, z = project(index.points_world[rows], prior_world_from_cam, calib)
                vis = (
                    (z > 0.1)
                    & (guess[:, 0] >= 0)
                    & (guess[:, 0] < calib.width)
                    & (guess[:, 1] >= 0)
                    & (guess[:, 1] < calib.height)
                )
                rows, start, guess = rows[vis], start[vis], guess[vis]
            got = track_keyframe(images.normalised(k), image, start, guess, config)
            ok = np.isfinite(got).all(axis=1)
            px.append(got[ok])
            pw.append(index.points_world[rows[ok]])
            lids.append(index.landmark_ids[rows[ok]])
            used.append(int(index.keyframe_ids[k]))
        if not px:
            continue
        px, pw, lids = np.concatenate(px), np.concatenate(pw), np.concatenate(lids)
        # one observation per landmark (the nearest keyframe's, listed first)
        keep = lids < 0
        _, first = np.unique(lids[~keep], return_index=True)
        keep[np.flatnonzero(~keep)[first]] = True
        r = solve_pnp(px[keep], pw[keep], used, calib, config, camera)
        if r is not None and (best is None or r.inliers > best.inliers):
            best = r
    return None if best is None else dataclasses.replace(best, method="klt")


# ---------------------------------------------------------------- keyframe images in the map


def write_keyframe_images(
    path: str | os.PathLike,
    frame_indices: Sequence[int],
    gray_of: Callable[[int], np.ndarray],
    thumb_px: int = 32,
    thumb_sigma_px: float = 2.0,
    workers: int = 2,
) -> int:
    """Write a run's ``keyframe_images.npz`` (module docstring) to ``path`` atomically:
    ``gray_of(f)`` is run frame f's grey (H, W) uint8 left image, for each keyframe's frame
    ``frame_indices`` (the run's keyframe order), read and encoded in ``workers`` threads. Returns
    the file's size in bytes."""
    frames = [int(f) for f in frame_indices]

    def one(f: int) -> tuple[np.ndarray, np.ndarray]:
        gray = np.ascontiguousarray(gray_of(f), dtype=np.uint8)
        ok, png = cv2.imencode(".png", gray, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            raise UserError(f"{path}: frame {f}'s image could not be PNG-encoded")
        return png.reshape(-1), thumbnail(gray, thumb_px, thumb_sigma_px)

    if workers > 0:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            done = list(pool.map(one, frames))
    else:
        done = [one(f) for f in frames]
    thumbs = (
        np.stack([t for _, t in done]) if done else np.zeros((0, thumb_px * thumb_px), np.float32)
    )
    arrays = {
        "frame_index": np.array(frames, dtype=np.int64),
        "thumbs": thumbs.astype(np.float32, copy=False),
        "thumb_px": np.int64(thumb_px),
        "thumb_sigma_px": np.float64(thumb_sigma_px),
        **{f"png_{f}": png for f, (png, _) in zip(frames, done, strict=True)},
    }
    with atomic_open(path, "wb") as handle:
        np.savez(handle, **arrays)
    return Path(path).stat().st_size


class StoredKeyframeImages:
    """A run's ``keyframe_images.npz`` (module docstring) opened for reading: ``frame_index``
    (K,), ``thumbs`` (K, S*S) float32; :meth:`gray` decodes one frame's image on demand.
    Problems are UserErrors naming the file."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        try:
            self._npz = np.load(self.path)
            self.frame_index = np.asarray(self._npz["frame_index"], np.int64)
            self.thumbs = np.asarray(self._npz["thumbs"], np.float32)
            self.thumb_px = int(self._npz["thumb_px"])
            self.thumb_sigma_px = float(self._npz["thumb_sigma_px"])
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
            raise UserError(f"{self.path}: unreadable keyframe images ({exc})") from None
        self._row = {int(f): r for r, f in enumerate(self.frame_index)}
        if len(self.thumbs) != len(self.frame_index) or any(
            f"png_{f}" not in self._npz.files for f in self._row
        ):
            raise UserError(f"{self.path}: keyframe images incomplete (rewrite the file)")

    def has(self, frame: int) -> bool:
        """Whether run frame ``frame``'s image is stored."""
        return int(frame) in self._row

    def gray(self, frame: int) -> np.ndarray:
        """Run frame ``frame``'s grey (H, W) uint8 left image, as stored."""
        try:
            img = cv2.imdecode(self._npz[f"png_{int(frame)}"], cv2.IMREAD_UNCHANGED)
        except KeyError:
            img = None
        if img is None:
            raise UserError(f"{self.path}: no readable image of frame {frame}")
        return img

    def thumbnail(self, frame: int, size_px: int, sigma_px: float) -> np.ndarray | None:
        """The stored (S*S,) :func:`thumbnail` of ``frame`` when it was made with these settings,
        else None."""
        if (size_px, sigma_px) != (self.thumb_px, self.thumb_sigma_px) or not self.has(frame):
            return None
        return self.thumbs[self._row[int(frame)]]


def fallback_off_note(reason: str) -> None:
    """The one line on stderr that says the KLT fallback is off, and why."""
    print(f"note: relocalization's KLT fallback (hard rain) is off: {reason}", file=sys.stderr)
