"""The rerun logger (imports rerun): one recording, the shared helpers of the per-kind modules
(timelines, images, the world and map frames) and the default blueprint sent on close."""

from __future__ import annotations

import math
import os
import time
import uuid
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from slamsteer.errors import UserError
from slamsteer.view import Logger
from slamsteer.view.config import ViewConfig

#: World frames: the simulator's (z up, metres) or a map's own (OpenCV axes) when no ground
#: truth places it.
Z_UP, RDF = "z_up", "rdf"

#: One colour per run of a map (and per controller of the drive kind), in order.
PALETTE = (
    (66, 135, 245),
    (245, 130, 48),
    (60, 180, 75),
    (220, 60, 200),
    (145, 30, 180),
    (70, 240, 240),
    (240, 50, 60),
    (210, 245, 60),
)


def _rerun():
    try:
        import rerun as rr
    except ImportError:  # pragma: no cover - rerun is a dependency, but stays optional here
        raise UserError("viewing needs the rerun-sdk package (pip install rerun-sdk)") from None
    return rr


def every(count: int, limit: int) -> int:
    """The stride k that keeps at most ``limit`` of ``count`` items (every k-th); 0 when
    ``limit`` is 0 (none kept)."""
    if limit <= 0:
        return 0
    return max(1, math.ceil(count / limit))


def every_text(k: int) -> str:
    """'every frame', 'every 2nd', 'every 3rd', 'every 9th' ... for a stride ``k``."""
    if k <= 1:
        return "every"
    suffix = "th" if 10 <= k % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(k % 10, "th")
    return f"every {k}{suffix}"


def image_scale(width: int, height: int, max_side: int) -> tuple[int, int]:
    """(width, height) of an image downscaled so its longer side is at most ``max_side``."""
    s = min(1.0, max_side / max(width, height))
    return max(1, round(width * s)), max(1, round(height * s))


def scaled_K(K: np.ndarray, width: int, height: int, new_w: int, new_h: int) -> np.ndarray:
    """3x3 intrinsics (pixels) of a camera whose ``width`` x ``height`` image is resized to
    ``new_w`` x ``new_h`` (pixel centres kept: u' = s (u + 0.5) - 0.5)."""
    sx, sy = new_w / width, new_h / height
    out = np.asarray(K, np.float64).copy()
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = sx * (out[0, 2] + 0.5) - 0.5
    out[1, 2] = sy * (out[1, 2] + 0.5) - 0.5
    return out


def encode_jpeg(rgb: np.ndarray, size: tuple[int, int] | None, quality: int) -> bytes:
    """JPEG bytes of an (H, W, 3) uint8 RGB image, first resized to ``size`` (w, h) with
    cv2.INTER_AREA when given and different."""
    import cv2

    if size is not None and (rgb.shape[1], rgb.shape[0]) != tuple(size):
        rgb = cv2.resize(rgb, tuple(size), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:  # pragma: no cover - OpenCV always encodes uint8 RGB
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def read_rgb(path: str | os.PathLike) -> np.ndarray | None:
    """(H, W, 3) uint8 RGB of an image file; None when it is missing or unreadable."""
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return None if image is None else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def segments_of_finite(points: np.ndarray) -> list[np.ndarray]:
    """The runs of consecutive finite rows of (N, 3) ``points`` (a line strip each, >= 2 points)."""
    ok = np.isfinite(points).all(axis=1)
    out, start = [], None
    for i, good in enumerate(np.r_[ok, False]):
        if good and start is None:
            start = i
        elif not good and start is not None:
            if i - start >= 2:
                out.append(points[start:i])
            start = None
    return out


def state_changes(values: Sequence[str]) -> np.ndarray:
    """Indices where a sequence of states changes (the first included)."""
    v = np.asarray(values, dtype=object)
    if len(v) == 0:
        return np.zeros(0, np.int64)
    return np.flatnonzero(np.r_[True, v[1:] != v[:-1]])


class RerunLogger(Logger):
    """A :class:`slamsteer.view.Logger` that records into rerun (see :func:`open_logger`).

    Per-kind modules log through it: :meth:`columns` (time-indexed columns on the ``frame``
    and ``time`` timelines), :meth:`static`, :meth:`images` (read, downscale, JPEG in threads),
    :meth:`set_world` / :meth:`map_frame` (the root frames) and :meth:`add_view` (the blueprint).
    ``logged`` lists (kind, folder, seconds, notes) of what went in, for reports.
    """

    enabled = True

    def __init__(
        self,
        save: str | os.PathLike | None = None,
        spawn: bool = False,
        connect: str | None = None,
        config: ViewConfig | None = None,
        name: str = "slamsteer",
    ) -> None:
        rr = _rerun()
        self.rr = rr
        self.config = config or ViewConfig()
        self.rec = rr.RecordingStream(name, recording_id=uuid.uuid4())
        self.target: Path | None = None
        self._tmp: Path | None = None
        if save is not None:
            self.target = Path(save)
            if self.target.is_dir():
                raise UserError(f"{self.target}: is a folder; --save wants a FILE.rrd")
            self.target.parent.mkdir(parents=True, exist_ok=True)
            self._tmp = self.target.with_name(f".{self.target.name}.tmp-{os.getpid()}")
            self.rec.save(self._tmp)
        elif spawn:
            self.rec.spawn()
        else:
            self.rec.connect_grpc(connect)
        self.world: str | None = None
        self._map_frames: set[str] = set()
        self._pinholes: set[str] = set()
        self.views: dict[str, list] = {"images": [], "plots": [], "states": [], "text": []}
        self.logged: list[dict] = []
        #: what the kinds share across folders (a loaded town, a renderer); closed on close
        self.cache: dict = {}
        self._closed = False
        self.static("info/view_config", rr.TextDocument(self.config.to_yaml()))

    # ------------------------------------------------------------------ the kinds

    def _log(self, kind: str, path, fn, *args) -> None:
        t0 = time.perf_counter()
        notes = fn(self, *args) or []
        self.logged.append(
            {"kind": kind, "path": str(path), "seconds": time.perf_counter() - t0, "notes": notes}
        )

    def log_run(self, run_dir) -> None:
        from slamsteer.view.run import log_run

        self._log("run", run_dir, log_run, Path(run_dir))

    def log_map(self, map_dir, m=None) -> None:
        from slamsteer.view.map import log_map

        self._log("map", map_dir, log_map, Path(map_dir), m)

    def log_labels(self, dataset_dir) -> None:
        from slamsteer.view.labels import log_labels

        self._log("labels", dataset_dir, log_labels, Path(dataset_dir))

    def log_training(self, out_dir) -> None:
        from slamsteer.view.training import log_training

        self._log("training", out_dir, log_training, Path(out_dir))

    def log_drive(self, out_dir) -> None:
        from slamsteer.view.drive import log_drive

        self._log("drive", out_dir, log_drive, Path(out_dir))

    # ------------------------------------------------------------------ helpers for the kinds

    def static(self, entity: str, *archetypes) -> None:
        """Log ``archetypes`` at ``entity`` once, for every time."""
        self.rec.log(entity, *archetypes, static=True)

    def columns(
        self,
        entity: str,
        frames: np.ndarray,
        columns,
        times: np.ndarray | None = None,
        timeline: str = "frame",
    ) -> None:
        """Send ``columns`` (an archetype's ``.columns(...)``, or a list of them) for the
        sequence ``frames`` (on ``timeline``) and, when given, ``times`` s (on ``time``)."""
        rr = self.rr
        frames = np.asarray(frames, np.int64)
        if len(frames) == 0:
            return
        indexes = [rr.TimeColumn(timeline, sequence=frames)]
        if times is not None:
            indexes.append(rr.TimeColumn("time", duration=np.asarray(times, np.float64)))
        cols = list(columns) if isinstance(columns, list) else columns
        self.rec.send_columns(entity, indexes=indexes, columns=cols)

    def scalars(
        self, entity: str, frames, values, times=None, name: str | None = None, colour=None
    ) -> None:
        """A time series at ``entity`` (NaN rows dropped), styled once with ``name``/``colour``."""
        rr = self.rr
        values = np.asarray(values, np.float64)
        frames = np.asarray(frames, np.int64)
        ok = np.isfinite(values)
        if not ok.any():
            return
        style = {"names": [name]} if name else {}
        if colour is not None:
            style["colors"] = [colour]
        if style:
            self.static(entity, rr.SeriesLines(**style))
        self.columns(
            entity,
            frames[ok],
            rr.Scalars.columns(scalars=values[ok]),
            None if times is None else np.asarray(times)[ok],
        )

    def states(self, entity: str, frames, values, times=None, colours: dict | None = None) -> None:
        """A StateChange track at ``entity``: the state at each change of ``values``."""
        rr = self.rr
        values = [str(v) for v in values]
        idx = state_changes(values)
        if len(idx) == 0:
            return
        if colours:
            keys = list(colours)
            self.static(
                entity, rr.StateConfiguration(values=keys, colors=[colours[k] for k in keys])
            )
        self.columns(
            entity,
            np.asarray(frames)[idx],
            rr.StateChange.columns(state=[values[i] for i in idx]),
            None if times is None else np.asarray(times)[idx],
        )

    def pinhole(self, entity: str, K: np.ndarray, width: int, height: int) -> None:
        """The static Pinhole of a camera (OpenCV axes), once per entity."""
        if entity in self._pinholes:
            return
        self._pinholes.add(entity)
        rr = self.rr
        self.static(
            entity,
            rr.Pinhole(
                image_from_camera=K,
                resolution=[width, height],
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=1.0,
            ),
        )

    def encoded_images(self, images, size: tuple[int, int] | None) -> list[bytes | None]:
        """JPEG bytes (None where unreadable) of ``images`` (file paths or RGB arrays), resized
        to ``size`` (w, h); files are read and encoded in a thread pool (OpenCV frees the GIL)."""
        q = self.config.jpeg_quality

        def one(item):
            rgb = read_rgb(item) if isinstance(item, (str, Path)) else item
            return None if rgb is None else encode_jpeg(rgb, size, q)

        items = list(images)
        if len(items) < 8:
            return [one(i) for i in items]
        with ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1)) as pool:
            return list(pool.map(one, items))

    def image_column(self, entity: str, frames, blobs: list[bytes | None], times=None) -> int:
        """Send JPEG ``blobs`` (None skipped) at ``frames``; returns how many were sent."""
        rr = self.rr
        keep = [i for i, b in enumerate(blobs) if b is not None]
        if not keep:
            return 0
        self.columns(
            entity,
            np.asarray(frames)[keep],
            rr.EncodedImage.columns(
                blob=[blobs[i] for i in keep], media_type=["image/jpeg"] * len(keep)
            ),
            None if times is None else np.asarray(times)[keep],
        )
        return len(keep)

    def set_world(self, frame: str) -> None:
        """Log the root's axes once: :data:`Z_UP` (simulator world) or :data:`RDF` (a map's own
        frame, OpenCV axes). The first frame logged stays (one world per recording)."""
        if self.world is not None:
            return
        self.world = frame
        rr = self.rr
        axes = rr.ViewCoordinates.RIGHT_HAND_Z_UP if frame == Z_UP else rr.ViewCoordinates.RDF
        self.static("world", axes)

    def map_frame(self, key: str, world_from_map: np.ndarray | None) -> None:
        """Place ``world/map`` (static Transform3D ``world_from_map``) once per recording; with
        None the map frame is the world (RDF) unless a simulator world is already there."""
        if key in self._map_frames:
            return
        self._map_frames.add(key)
        if world_from_map is not None:
            self.set_world(Z_UP)
            self.static(
                "world/map",
                self.rr.Transform3D(
                    translation=world_from_map[:3, 3], mat3x3=world_from_map[:3, :3]
                ),
            )
        else:
            self.set_world(RDF)

    def add_view(self, group: str, view) -> None:
        """Add a blueprint view to ``group`` ('images', 'plots', 'states' or 'text')."""
        self.views[group].append(view)

    # ------------------------------------------------------------------ the end

    def blueprint(self):
        """The default layout: the 3D world on the left; images, plots and states in tabs."""
        import rerun.blueprint as rrb

        right = []
        for group in ("images", "plots", "states", "text"):
            views = self.views[group]
            if views:
                right.append(rrb.Tabs(*views) if len(views) > 1 else views[0])
        left = rrb.Spatial3DView(name="world", origin="world")
        if not right:
            return rrb.Blueprint(left, collapse_panels=False)
        return rrb.Blueprint(
            rrb.Horizontal(left, rrb.Vertical(*right), column_shares=[3, 2]),
            collapse_panels=False,
        )

    def _close_cache(self) -> None:
        for item in self.cache.values():
            if hasattr(item, "close"):
                item.close()
        self.cache.clear()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._close_cache()
        self.rec.send_blueprint(self.blueprint())
        self.rec.flush()
        self.rec.disconnect()
        if self._tmp is not None:
            os.replace(self._tmp, self.target)

    def abort(self) -> None:
        """Stop without moving a partial file into place."""
        self._closed = True
        self._close_cache()
        self.rec.disconnect()
        if self._tmp is not None and self._tmp.exists():
            self._tmp.unlink()

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is not None:
            self.abort()
        else:
            self.close()
