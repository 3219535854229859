"""Looking at every stage's output in rerun (``slamsteer view``, ``build-map --rerun``, the demo).

A stage receives a :class:`Logger`; the default one logs nothing (as kiss-icp's pipeline holds a
``StubVisualizer`` unless asked to show), so nothing here imports rerun: :func:`open_logger`
imports :mod:`slamsteer.view.logger` (and rerun) only when a recording is asked for. One module
per kind of output does the logging: :mod:`~slamsteer.view.run`, :mod:`~slamsteer.view.map`,
:mod:`~slamsteer.view.labels`, :mod:`~slamsteer.view.training`, :mod:`~slamsteer.view.drive`.

Entity paths (the same in every recording; ``<run>`` is a run folder's name)::

    world                              root; ViewCoordinates RIGHT_HAND_Z_UP (simulator world,
                                       metres) or, for a map without ground truth, RDF
    world/runs/<run>/cam               left camera along the ground-truth path (Transform3D/frame)
    world/runs/<run>/cam/left|right    Pinhole (static) + images (every k-th frame, downscaled)
    world/runs/<run>/path              the ground-truth camera path (static)
    world/map                          the map frame (first left camera of the base run, OpenCV
                                       axes); static Transform3D world_from_map when the base run
                                       has ground truth (its GT pose of that camera), else none
    world/map/<run>/cam, cam/left      the run's map pose per frame, keyframe images + features
    world/map/<run>/trajectory|trajectory_vo|landmarks|landmarks_uncoloured|keyframes
    world/map/loops, world/map/relocalizations, world/map/dense/mesh
    world/map/labels/<run>/target      the dy target of the current frame (Arrows3D per frame)
    world/map/labels/<run>/targets     every k-th frame's target arrow (static overview)
    world/town/lanes                   the drive town's lane geometry (z = 0)
    world/drive/<ctl>/<episode>/path   an episode's rear-axle path (static), .../car per step
    images/labels/<run>, images/drive/<ctl>/<episode>   128x128 images the network saw
    plots/...                          time series (runs, map, labels, drive, train/<name>)
    state/...                          StateChange tracks (tracking status, command, lane state)
    info/...                           TextDocuments (configs, what was downsampled)

Timelines: ``frame`` (sequence: a run's frame index, a drive's control step, a training's epoch
is on ``epoch``) and ``time`` (duration, seconds of the run or episode). Calibration is static,
logged once per camera. A default blueprint (3D world, images, plots, states) is sent on close.
"""

from __future__ import annotations

import os
from pathlib import Path

from slamsteer.errors import UserError

#: The kinds of folder ``slamsteer view`` opens, and the files that identify each.
KINDS: dict[str, str] = {
    "run": "meta.json or image_2/ + image_3/ (a recording, KITTI layouts too)",
    "map": "map.json (build-map)",
    "labels": "labels.parquet (labels)",
    "training": "metrics.jsonl + config.yaml (train)",
    "drive": "summary.json of kind drive + episodes.parquet (drive)",
}

_STEREO_FOLDERS = (("image_2", "image_3"), ("image_0", "image_1"), ("image_l", "image_r"))


def detect_kind(path: str | os.PathLike) -> str:
    """The kind (a :data:`KINDS` key) of the output folder ``path``; a one-line UserError listing
    the kinds accepted when it is none of them."""
    p = Path(path)
    if p.is_dir():
        if (p / "map.json").is_file():
            return "map"
        if (p / "labels.parquet").is_file():
            return "labels"
        if (p / "summary.json").is_file() and (p / "episodes.parquet").is_file():
            import json

            try:
                kind = json.loads((p / "summary.json").read_text()).get("kind", "")
            except (OSError, ValueError):
                kind = ""
            if "drive" in str(kind):
                return "drive"
        if (p / "metrics.jsonl").is_file() and (p / "config.yaml").is_file():
            return "training"
        if (p / "meta.json").is_file() or any(
            (p / a).is_dir() and (p / b).is_dir() for a, b in _STEREO_FOLDERS
        ):
            return "run"
        if (p / "image_00" / "data").is_dir() and (p / "image_01" / "data").is_dir():
            return "run"  # KITTI raw
    what = "not a folder" if not p.is_dir() else "none of the kinds slamsteer view opens"
    kinds = "; ".join(f"{k} ({v})" for k, v in KINDS.items())
    raise UserError(f"{p}: {what}; expected one of: {kinds}")


class Logger:
    """What a stage logs to: this base logs nothing (the default every stage holds). A
    recording logger (:func:`open_logger`) overrides each method; ``log_path`` dispatches a
    folder by its kind. ``enabled`` says whether anything is recorded."""

    enabled = False

    def log_path(self, path: str | os.PathLike) -> str:
        """Log the output folder ``path`` by its kind (:func:`detect_kind`); returns the kind."""
        kind = detect_kind(path)
        getattr(self, f"log_{kind}")(path)
        return kind

    def log_run(self, run_dir: str | os.PathLike) -> None:
        """A recording: images, the camera along the ground truth, speed and steering."""

    def log_map(self, map_dir: str | os.PathLike, m=None) -> None:
        """A map folder (``m``: the loaded :class:`slamsteer.mapping.store.Map`, if at hand)."""

    def log_labels(self, dataset_dir: str | os.PathLike) -> None:
        """A labels dataset: targets, commands, VO against ground-truth labels, images."""

    def log_training(self, out_dir: str | os.PathLike) -> None:
        """A training output: the loss and validation curves of ``metrics.jsonl``."""

    def log_drive(self, out_dir: str | os.PathLike) -> None:
        """A drive output: episodes over the lane geometry, images, dy, lane state."""

    def close(self) -> None:
        """Finish the recording (send the blueprint, move the file into place)."""

    def __enter__(self) -> Logger:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_logger(
    save: str | os.PathLike | None = None,
    spawn: bool = False,
    connect: str | None = None,
    config=None,
    name: str = "slamsteer",
) -> Logger:
    """A rerun logger writing ``save`` (an ``.rrd``, atomically on close), spawning a viewer or
    streaming to one at ``connect`` (e.g. ``rerun+http://127.0.0.1:9876/proxy``); exactly one of
    the three. ``config``: a :class:`slamsteer.view.config.ViewConfig` (defaults otherwise)."""
    chosen = [save is not None, bool(spawn), connect is not None]
    if sum(chosen) != 1:
        raise UserError("view: give exactly one of --save FILE.rrd, --spawn, --connect ADDR")
    from slamsteer.view.logger import RerunLogger

    return RerunLogger(save=save, spawn=spawn, connect=connect, config=config, name=name)


def record(paths, rrd: str | os.PathLike, config=None, maps: dict | None = None) -> list[dict]:
    """Log output folders (each by its kind, in order) into one ``.rrd`` written atomically;
    ``maps``: loaded maps by folder, to skip reading them again. Returns what went in: a
    dict per folder (kind, path, seconds, notes: lines saying what was logged and how it was
    downsampled)."""
    kinds = [(Path(p), detect_kind(p)) for p in paths]
    with open_logger(save=rrd, config=config) as logger:
        for path, kind in kinds:
            if kind == "map" and maps and str(path) in maps:
                logger.log_map(path, maps[str(path)])
            else:
                getattr(logger, f"log_{kind}")(path)
    return logger.logged


#: The files whose bytes identify what a folder of each kind holds (see :func:`signature`).
IDENTITY_FILES = {
    "run": ("meta.json", "times.txt", "gt/poses.txt"),
    "map": ("map.json",),
    "labels": ("report.json", "labels.parquet"),
    "training": ("metrics.jsonl", "config.yaml"),
    "drive": ("summary.json",),
}


def signature(paths, config=None) -> str:
    """SHA-256 of the identity files (:data:`IDENTITY_FILES`) of the output folders ``paths``
    and of the ViewConfig (defaults when None): equal signatures, equal recordings (the demo
    reuses its ``demo.rrd`` then)."""
    import hashlib

    from slamsteer.view.config import ViewConfig

    h = hashlib.sha256((config or ViewConfig()).to_yaml().encode())
    for p in paths:
        kind = detect_kind(p)
        h.update(f"{kind}:{Path(p).name}".encode())
        for name in IDENTITY_FILES[kind]:
            f = Path(p) / name
            h.update(f.read_bytes() if f.is_file() else b"-")
    return h.hexdigest()
