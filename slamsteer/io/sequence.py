"""Stereo sequences on disk behind one small typed protocol.

``open_sequence(path)`` recognises:

- ``run``: our recordings (``image_2``/``image_3``, ``calib.txt`` with ``P2:``/``P3:``,
  ``times.txt``, ``meta.json``; ground truth under ``gt/poses.txt``). A run whose ``image_3/``
  folder is gone (the studies' data command drops the right images once the run is in its map)
  opens *left-only*: ``stereo`` is False, ``right_paths`` is empty, ``left_paths``,
  ``left_gray``, calibration, timestamps and ground truth work, and reading a stereo pair
  (``seq[i]``: VO, mapping, relocalization, dense fusion) is a one-line UserError naming the run;
- ``kitti_odometry``: ``image_0``/``image_1`` (grey) or ``image_2``/``image_3`` with
  ``calib.txt`` (labelled P0..P3), ``times.txt``, optional ``poses.txt`` beside them;
- ``lr``: ``image_l``/``image_r`` with a two-line unlabelled ``calib.txt`` and optional
  ``poses.txt`` (the shared KITTI excerpt);
- ``kitti_raw``: ``image_0k/data/*.png`` with ``calib_cam_to_cam.txt`` here or one folder up.

Ground-truth poses are ``world_from_cam`` of the left camera, (N, 4, 4). Readers never import the
simulator; ground truth is read from files only and is meant for metrics.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from slamsteer.errors import UserError
from slamsteer.io.calib import StereoCalib, read_calib
from slamsteer.io.recording import read_gt_poses, read_meta

#: Frame rate assumed for KITTI folders without ``times.txt`` (the KITTI cameras run at 10 Hz).
KITTI_FPS = 10.0
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".ppm")


@dataclass
class StereoFrame:
    """One rectified stereo pair.

    ``left``/``right``: uint8 images, (H, W) grey or (H, W, 3) RGB. ``timestamp`` in seconds.
    """

    index: int
    timestamp: float
    left: np.ndarray
    right: np.ndarray
    calib: StereoCalib

    @property
    def K(self) -> np.ndarray:
        return self.calib.K

    @property
    def baseline(self) -> float:
        return self.calib.baseline

    def gray(self) -> tuple[np.ndarray, np.ndarray]:
        """Left and right as (H, W) uint8 grey."""
        return to_gray(self.left), to_gray(self.right)


def to_gray(image: np.ndarray) -> np.ndarray:
    """(H, W) uint8 grey of an RGB or grey image."""
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


class StereoSequence(Protocol):
    """What every stereo source offers: a length, frames by index, calibration, optional GT.

    ``layout``: the reader that opened it (a :data:`LOADERS` key; ``"run"``, our recordings, has
    the simulator's z-up world as GT world), ``""`` for a source that is no folder layout.
    ``left_paths``: the left image file of each frame (``len(self)`` paths under ``path``),
    empty for a source without image files. ``stereo``: False for a left-only run (module
    docstring), whose stereo pairs cannot be read.
    """

    name: str
    path: Path
    layout: str
    left_paths: list[Path]
    calib: StereoCalib
    timestamps: np.ndarray
    gt_world_from_cam: np.ndarray | None
    meta: dict
    stereo: bool

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> StereoFrame: ...

    def __iter__(self) -> Iterator[StereoFrame]: ...

    def left_gray(self, index: int) -> np.ndarray:
        """The left image of frame ``index`` alone, (H, W) uint8 grey."""
        ...


def _list_images(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise UserError(f"{folder}: image folder not found")
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def read_image(path: Path, color: bool) -> np.ndarray:
    """Read an image as RGB (H, W, 3) if ``color`` else grey (H, W); UserError naming the file."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR if color else cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise UserError(f"{path}: unreadable image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB) if color else image


@dataclass
class FolderSequence:
    """A stereo sequence of two image folders with one calibration (any accepted layout).
    ``right_paths`` empty: a left-only run (module docstring); ``__getitem__`` refuses it."""

    path: Path
    layout: str
    left_paths: list[Path]
    right_paths: list[Path]
    calib: StereoCalib
    timestamps: np.ndarray
    gt_world_from_cam: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    color: bool = True

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def stereo(self) -> bool:
        """Whether the right images are there (False: a left-only run)."""
        return bool(self.right_paths)

    def __len__(self) -> int:
        return len(self.left_paths)

    def require_stereo(self, what: str = "this stage") -> None:
        """UserError (one line, naming the run) when the right images are not there."""
        if not self.stereo:
            raise UserError(
                f"{self.path}: left images only (its right images, image_3/, were discarded); "
                f"{what} needs the stereo pairs: re-record the run (slamsteer record resumes "
                "it byte-identical) or rerun the data command without discarding images"
            )

    def __getitem__(self, index: int) -> StereoFrame:
        if not -len(self) <= index < len(self):
            raise IndexError(index)
        self.require_stereo("reading a stereo pair (VO, mapping, relocalization, dense fusion)")
        index %= len(self)
        left = read_image(self.left_paths[index], self.color)
        right = read_image(self.right_paths[index], self.color)
        for side, image in (("left", left), ("right", right)):
            if image.shape[1] != self.calib.width or image.shape[0] != self.calib.height:
                path = self.left_paths[index] if side == "left" else self.right_paths[index]
                raise UserError(
                    f"{path}: image is {image.shape[1]}x{image.shape[0]}, the sequence is "
                    f"{self.calib.width}x{self.calib.height}"
                )
        return StereoFrame(index, float(self.timestamps[index]), left, right, self.calib)

    def __iter__(self) -> Iterator[StereoFrame]:
        for i in range(len(self)):
            yield self[i]

    def left_gray(self, index: int) -> np.ndarray:
        """The left image of frame ``index`` alone, (H, W) uint8 grey, read as grey from its file
        (no right image, no size check)."""
        return read_image(self.left_paths[index], color=False)


def _read_times(path: Path, count: int, fps: float) -> np.ndarray:
    if path.is_file():
        try:
            times = np.loadtxt(path, dtype=np.float64, ndmin=1)
        except (ValueError, OSError):
            raise UserError(f"{path}: timestamps are not numbers") from None
        if times.ndim != 1:
            raise UserError(f"{path}: expected one number a line (seconds), got {times.shape[1]}")
        if len(times) != count:
            raise UserError(f"{path}: {len(times)} timestamps for {count} frames")
        if np.any(np.diff(times) <= 0):
            raise UserError(f"{path}: timestamps are not strictly increasing")
        return times
    return np.arange(count, dtype=np.float64) / fps


def _check_right(
    path: Path,
    left_dir: Path,
    right_dir: Path,
    left_paths: list[Path],
    right_paths: list[Path],
    probe: np.ndarray,
) -> None:
    """UserError unless the right images pair with the left ones (count, names, size)."""
    if len(left_paths) != len(right_paths):
        raise UserError(
            f"{path}: {len(left_paths)} left images ({left_dir.name}) but {len(right_paths)} right "
            f"({right_dir.name})"
        )
    if [p.name for p in left_paths] != [p.name for p in right_paths]:
        raise UserError(
            f"{path}: left and right image names differ ({left_dir.name} vs {right_dir.name})"
        )
    probe_r = cv2.imread(str(right_paths[0]), cv2.IMREAD_UNCHANGED)
    if probe_r is None:
        raise UserError(f"{right_paths[0]}: unreadable image")
    if probe.shape[:2] != probe_r.shape[:2]:
        raise UserError(
            f"{path}: left images are {probe.shape[1]}x{probe.shape[0]}, right "
            f"{probe_r.shape[1]}x{probe_r.shape[0]}"
        )


def _build(
    path: Path,
    layout: str,
    left_dir: Path,
    right_dir: Path,
    calib_path: Path,
    times_path: Path,
    gt_path: Path | None,
    fps: float,
    cam_index: int | None,
    meta: dict | None = None,
    left_only: bool = False,
) -> FolderSequence:
    """``left_only``: ``right_dir`` is absent and the sequence opens without right images."""
    left_paths = _list_images(left_dir)
    right_paths = [] if left_only else _list_images(right_dir)
    if not left_paths:
        raise UserError(f"{left_dir}: no images")
    probe = cv2.imread(str(left_paths[0]), cv2.IMREAD_UNCHANGED)
    if probe is None:
        raise UserError(f"{left_paths[0]}: unreadable image")
    if not left_only:
        _check_right(path, left_dir, right_dir, left_paths, right_paths, probe)
    calib = read_calib(calib_path, probe.shape[1], probe.shape[0], cam_index)
    count = len(left_paths)
    return FolderSequence(
        path=path,
        layout=layout,
        left_paths=left_paths,
        right_paths=right_paths,
        calib=calib,
        timestamps=_read_times(times_path, count, fps),
        gt_world_from_cam=read_gt_poses(gt_path, count) if gt_path else None,
        meta=meta or {},
        color=probe.ndim == 3,
    )


def _open_run(path: Path) -> FolderSequence:
    meta = read_meta(path)
    if meta.get("complete") is False:
        raise UserError(
            f"{path}: the recording is incomplete (interrupted); resume it with 'slamsteer record'"
        )
    fps = float(meta.get("fps", 30.0))
    right = path / "image_3"
    return _build(
        path,
        "run",
        path / "image_2",
        right,
        path / "calib.txt",
        path / "times.txt",
        path / "gt" / "poses.txt",
        fps,
        2,
        meta,
        left_only=not right.exists(),
    )


def _open_kitti_odometry(path: Path) -> FolderSequence:
    cam = 0 if (path / "image_0").is_dir() else 2
    gt = path / "poses.txt"
    return _build(
        path,
        "kitti_odometry",
        path / f"image_{cam}",
        path / f"image_{cam + 1}",
        path / "calib.txt",
        path / "times.txt",
        gt,
        KITTI_FPS,
        cam,
    )


def _open_lr(path: Path) -> FolderSequence:
    return _build(
        path,
        "lr",
        path / "image_l",
        path / "image_r",
        path / "calib.txt",
        path / "times.txt",
        path / "poses.txt",
        KITTI_FPS,
        None,
    )


def _open_kitti_raw(path: Path) -> FolderSequence:
    cam = 0 if (path / "image_00").is_dir() else 2
    calib = path / "calib_cam_to_cam.txt"
    if not calib.is_file():
        calib = path.parent / "calib_cam_to_cam.txt"
    if not calib.is_file():
        raise UserError(f"{path}: calib_cam_to_cam.txt not found here nor in {path.parent}")
    left = path / f"image_{cam:02d}"
    seq = _build(
        path,
        "kitti_raw",
        left / "data",
        path / f"image_{cam + 1:02d}" / "data",
        calib,
        Path("/nonexistent"),
        None,
        KITTI_FPS,
        cam,
    )
    stamps = left / "timestamps.txt"
    if stamps.is_file():
        seq.timestamps = _read_raw_timestamps(stamps, len(seq))
    return seq


def _read_raw_timestamps(path: Path, count: int) -> np.ndarray:
    """KITTI raw ``timestamps.txt`` (``2011-09-26 13:02:25.964389445`` a line) as seconds from the
    first."""
    import datetime as dt

    try:
        rows = [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: unreadable timestamps ({exc.__class__.__name__})") from None
    if len(rows) != count:
        raise UserError(f"{path}: {len(rows)} timestamps for {count} frames")
    whole: list[dt.datetime] = []
    fractions: list[float] = []
    for i, row in enumerate(rows):
        date, _, frac = row.partition(".")
        try:
            whole.append(dt.datetime.fromisoformat(date))
            fractions.append(float("0." + frac) if frac else 0.0)
        except ValueError:
            raise UserError(
                f"{path}: line {i + 1} {row!r} is not a 'YYYY-MM-DD hh:mm:ss.fff' time"
            ) from None
    # Whole seconds and fractions apart: nanosecond stamps keep their precision in float64.
    times = np.array(
        [(w - whole[0]).total_seconds() + f - fractions[0] for w, f in zip(whole, fractions)]
    )
    if np.any(np.diff(times) <= 0):
        raise UserError(f"{path}: timestamps are not strictly increasing")
    return times


#: Layout name -> (detector, opener). Detection runs in this order.
LOADERS: dict[str, tuple[Callable[[Path], bool], Callable[[Path], FolderSequence]]] = {
    "run": (lambda p: (p / "image_2").is_dir() and (p / "meta.json").is_file(), _open_run),
    "kitti_odometry": (
        lambda p: (p / "image_0").is_dir() or (p / "image_2").is_dir(),
        _open_kitti_odometry,
    ),
    "lr": (lambda p: (p / "image_l").is_dir(), _open_lr),
    "kitti_raw": (
        lambda p: (p / "image_00").is_dir() or (p / "image_02").is_dir(),
        _open_kitti_raw,
    ),
}


def open_sequence(path: str | os.PathLike, layout: str | None = None) -> FolderSequence:
    """Open a stereo sequence folder; ``layout`` forces one of :data:`LOADERS`."""
    path = Path(path)
    if not path.is_dir():
        raise UserError(f"{path}: not a folder")
    if layout is not None:
        if layout not in LOADERS:
            raise UserError(f"unknown layout {layout!r}; valid: {', '.join(LOADERS)}")
        return LOADERS[layout][1](path)
    for detect, opener in LOADERS.values():
        if detect(path):
            return opener(path)
    raise UserError(
        f"{path}: no stereo layout recognised (expected image_2/image_3 + calib.txt, "
        "image_0/image_1, image_l/image_r, or KITTI raw image_00/data)"
    )
