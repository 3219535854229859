"""What every study shares: the cell cache, the study data, training and driving cells.

A **cell** is one unit of work of a study: ``(study, params)`` -> a JSON result. Its cache file
is ``CACHE/<study>/<name>-<key16>.json`` where ``name`` is readable (``k=3,yaw=5``) and the
key is the SHA-256 of the study, the parameters, the config the code runs with (the full
``DriveConfig`` / ``TrainConfig`` dump) and the identity of its inputs (the labels table's
SHA-256, a checkpoint file's SHA-256, a map's pose files). A second run finds the file and does
no work. Files are written atomically (:mod:`slamsteer.io.atomic`); a cell that needs files
(a training run's ``best.pt``, a labels dataset) gets the folder ``CACHE/<study>/<name>-<key16>/``,
and a training cell killed mid-run resumes from its ``last.pt`` (the trainer's ``--resume``).
Code changes that alter a cell's result without changing its config need ``CELL_FORMAT``
bumped (or a fresh cache).

Cells run in the order the studies call them (fixed loops over fixed parameter lists); each
records its wall time, so :meth:`Cache.report` says which cells dominate.

**Workers** (``python -m eval.studies.run --jobs N``): a cell is computed under an exclusive
``flock`` on ``CACHE/<study>/<name>-<key16>.lock``, and the cache file is looked for again once
the lock is held, so any number of processes may run studies on one cache: no cell is computed
twice, no two trainers write one folder, and a lock dies with its process (a killed worker
leaves no stale lock; the lock files stay, empty). ``Cache(wait=False)`` raises
:class:`CellBusy` instead of waiting, so a worker can turn to another study meanwhile.

**Study data** (``--data DIR``, :class:`StudyData`): ``DIR/manifest.json`` of the data step
(``eval/studies/data.py``): ``"datasets"`` {town: labels folder, "oracle": the ``labels-gt``
folder of the 15 weathers, "oracle_<town>": another town's (the data step's
``extra_oracle_towns``)}, ``"maps"`` {town: map folder} (relative to DIR or absolute), and
``config.oracle_town`` (the town the "oracle" drives are in). A folder not written yet counts
as missing (its studies are skipped with the reason). Without a manifest, a folder holding
``map/map.json`` and ``ds/labels.parquet`` (the layout of a ``record`` + ``build-map`` +
``labels`` session such as ``/tmp/lap3``) is read as town1's data.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from slamsteer.errors import UserError
from slamsteer.io.atomic import write_json

#: Bump when a cell's computation changes in a way its config does not show.
CELL_FORMAT = 1
#: The results folder of the studies (``eval/results/<study>.json`` and ``.png``).
RESULTS = Path(__file__).resolve().parents[1] / "results"


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 (hex) of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def map_identity(map_dir: str | os.PathLike) -> str:
    """SHA-256 over a map's ``map.json`` and every run's ``poses_kitti.txt`` and
    ``status.csv`` (what the labels stage reads)."""
    map_dir = Path(map_dir)
    digest = hashlib.sha256(file_sha256(map_dir / "map.json").encode())
    for run in sorted((map_dir / "runs").iterdir()):
        for name in ("poses_kitti.txt", "status.csv"):
            if (run / name).is_file():
                digest.update(f"{run.name}/{name}:{file_sha256(run / name)}".encode())
    return digest.hexdigest()


def labels_identity(data_dir: str | os.PathLike) -> str:
    """SHA-256 of a labels dataset's ``labels.parquet`` (the trainer's dataset identity)."""
    return file_sha256(Path(data_dir) / "labels.parquet")


def _slug(params: dict) -> str:
    parts = []
    for k, v in params.items():
        if isinstance(v, float):
            v = f"{v:g}"
        elif isinstance(v, (list, tuple, dict)):
            v = hashlib.sha256(json.dumps(v, sort_keys=True).encode()).hexdigest()[:6]
        parts.append(f"{k}={v}")
    text = ",".join(parts) or "cell"
    return "".join(c if c.isalnum() or c in "=,.+-_" else "_" for c in text)[:80]


@dataclass
class CellRecord:
    """One cell of this session: ``wall_s`` the seconds its work took (when it was computed,
    perhaps in an earlier session), ``cached`` whether this session found it done."""

    study: str
    name: str
    key: str
    wall_s: float
    cached: bool


class CellBusy(RuntimeError):
    """Another process is computing this cell (raised by a ``Cache(wait=False)``)."""


@contextmanager
def _cell_lock(lock: Path, wait: bool, name: str) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``lock`` (created if missing); released on exit or when
    the process dies. ``wait=False``: raise :class:`CellBusy` if another process holds it."""
    lock.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if not wait:
                raise CellBusy(name) from None
            print(f"waiting for another worker's cell {name}", file=sys.stderr, flush=True)
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


@dataclass
class Cache:
    """The cell cache under ``root`` (module docstring). ``log``: a line per cell (stderr).
    ``wait``: a cell another process is computing is waited for (True) or raises
    :class:`CellBusy` (False)."""

    root: Path
    quiet: bool = False
    records: list[CellRecord] = field(default_factory=list)
    wait: bool = True

    def __post_init__(self) -> None:
        self.root = Path(self.root)

    def key(self, study: str, params: dict, config: Any = None, inputs: Any = None) -> str:
        blob = json.dumps(
            {
                "format": CELL_FORMAT,
                "study": study,
                "params": params,
                "config": config,
                "inputs": inputs,
            },
            sort_keys=True,
            default=str,
        )
        return hashlib.sha256(blob.encode()).hexdigest()

    def paths(self, study: str, params: dict, key: str) -> tuple[Path, Path]:
        """(the cell's JSON file, the cell's folder for files)."""
        stem = f"{_slug(params)}-{key[:16]}"
        return self.root / study / f"{stem}.json", self.root / study / stem

    def cell(
        self,
        study: str,
        params: dict,
        work: Callable[[Path], dict],
        config: Any = None,
        inputs: Any = None,
        label: str | None = None,
    ) -> dict:
        """The result of ``work(folder)`` for this cell, computed once: a cached cell returns
        its stored result and does no work. ``config``/``inputs``: JSON-able, part of the key.
        ``study`` names the cache folder; ``label`` (default ``study``) the study the record's
        time is counted under (cells shared by studies live under one folder)."""
        key = self.key(study, params, config, inputs)
        path, folder = self.paths(study, params, key)
        name = _slug(params)
        label = label or study
        if path.is_file():
            return self._stored(path, label, name, key)
        with _cell_lock(path.with_suffix(".lock"), self.wait, f"{study}/{name}"):
            if path.is_file():  # another worker computed it while this one waited
                return self._stored(path, label, name, key)
            return self._compute(study, params, work, config, inputs, label, name, key)

    def _stored(self, path: Path, label: str, name: str, key: str) -> dict:
        stored = json.loads(path.read_text())
        self.records.append(CellRecord(label, name, key, float(stored["wall_s"]), True))
        return stored["result"]

    def _compute(self, study, params, work, config, inputs, label, name, key) -> dict:
        path, folder = self.paths(study, params, key)
        t0 = time.perf_counter()
        result = work(folder)
        wall = time.perf_counter() - t0
        record = {
            "study": study,
            "params": params,
            "key": key,
            "config": config,
            "inputs": inputs,
            "wall_s": wall,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "result": result,
        }
        write_json(path, record)
        self.records.append(CellRecord(label, name, key, wall, False))
        if not self.quiet:
            print(f"[{label}] {study}/{name}: {wall:.1f} s", file=sys.stderr, flush=True)
        # the stored result, not the in-memory one: a second run gives the same JSON
        return json.loads(path.read_text())["result"]

    def report(self, top: int = 10) -> dict:
        """Cells of this session, each counted once (where it was computed, else where it was
        first asked for: a cell several studies or workers ask for counts once): counts,
        computed and cached seconds, seconds per study, the ``top`` slowest."""
        unique: dict[str, CellRecord] = {}
        for r in self.records:
            if r.key not in unique or (unique[r.key].cached and not r.cached):
                unique[r.key] = r
        cells = list(unique.values())
        done = [r for r in cells if not r.cached]
        slow = sorted(cells, key=lambda r: -r.wall_s)[:top]
        by_study: dict[str, float] = {}
        for r in cells:
            by_study[r.study] = by_study.get(r.study, 0.0) + r.wall_s
        return {
            "cells": len(cells),
            "requests": len(self.records),
            "computed": len(done),
            "cached": len(cells) - len(done),
            "computed_s": sum(r.wall_s for r in done),
            "all_cells_s": sum(r.wall_s for r in cells),
            "by_study_s": by_study,
            "slowest": [
                {"study": r.study, "cell": r.name, "wall_s": r.wall_s, "cached": r.cached}
                for r in slow
            ],
        }


# ------------------------------------------------------------------------------ study data


@dataclass
class StudyData:
    """The data of the studies (module docstring): per town a map, a labels dataset and
    optionally an oracle (``labels-gt``) dataset."""

    root: Path
    towns: dict[str, dict[str, Path]]
    #: the recorded run folders (``town1``, ``town2``, ``oracle``): their ``gt/vehicle.csv``
    #: says which test episodes lie on the road the training drives covered
    run_dirs: dict[str, Path] = field(default_factory=dict)

    @classmethod
    def load(cls, root: str | os.PathLike) -> StudyData:
        root = Path(root)
        manifest = root / "manifest.json"
        if manifest.is_file():
            try:
                doc = json.loads(manifest.read_text())
            except json.JSONDecodeError as exc:
                raise UserError(f"{manifest}: not valid JSON ({exc.msg})") from None

            def path(v: str) -> Path:
                return Path(v) if Path(v).is_absolute() else root / v

            datasets, maps = doc.get("datasets") or {}, doc.get("maps") or {}
            towns: dict[str, dict[str, Path]] = {}
            oracles = {k for k in datasets if k == "oracle" or k.startswith("oracle_")}
            for town in sorted(set(maps) | (set(datasets) - oracles)):
                towns[town] = {}
                if town in maps:
                    towns[town]["map"] = path(maps[town])
                if town in datasets:
                    towns[town]["labels"] = path(datasets[town])
            oracle_town = (doc.get("config") or {}).get("oracle_town", "town1")
            for key in sorted(oracles):  # "oracle": oracle_town's; "oracle_<town>": <town>'s
                town = oracle_town if key == "oracle" else key.removeprefix("oracle_")
                towns.setdefault(town, {})["oracle"] = path(datasets[key])
            if not towns:
                raise UserError(f"{manifest}: no 'datasets' or 'maps'")
            runs = {k: path(v) for k, v in (doc.get("runs") or {}).items()}
            return cls(root, towns, runs)
        if (root / "map" / "map.json").is_file() and (root / "ds" / "labels.parquet").is_file():
            return cls(
                root,
                {"town1": {"map": root / "map", "labels": root / "ds"}},
                {"town1": root / "runs"},
            )
        raise UserError(
            f"{root}: no manifest.json (python -m eval.studies.data --out DIR) and no "
            "map/ + ds/ folders"
        )

    def get(self, town: str, what: str) -> Path | None:
        """The ``what`` ('map', 'labels' or 'oracle') folder of ``town``, or None when it is
        not there yet (a dataset without ``labels.parquet``, a map without ``map.json``)."""
        path = self.towns.get(town, {}).get(what)
        if path is None:
            return None
        return (
            path if (path / ("map.json" if what == "map" else "labels.parquet")).is_file() else None
        )

    def recorded_runs(self, source: str) -> list[Path]:
        """The run folders of ``source`` (a town, or ``oracle``) that hold ``gt/vehicle.csv``
        (the simulator's record of where the car drove); [] when there are none. Symlinked
        runs count (the data step links the oracle's runs; pathlib's ``**`` does not follow
        links in Python 3.11)."""
        folder = self.run_dirs.get(source)
        if folder is None or not folder.is_dir():
            return []
        runs = [
            Path(root).parent
            for root, _, files in os.walk(folder, followlinks=True)
            if Path(root).name == "gt" and "vehicle.csv" in files
        ]
        return sorted(set(runs))

    def runs(self, town: str) -> int:
        """Runs in ``town``'s labels dataset (0 without one)."""
        labels = self.get(town, "labels")
        if labels is None:
            return 0
        from slamsteer.learn.data import read_labels

        return len(set(read_labels(labels, ("run",))["run"].tolist()))


# ------------------------------------------------------------------------------ settings


@dataclass
class Settings:
    """How much of each study a run does: ``quick`` (fewer episodes and values, short
    training) or the full suite. ``episodes``: episodes of a headline drive (None: every
    episode of the town, 340 in town1: a model at in-lane 0.67 then gets ±0.034);
    ``grid_episodes``: of the other drives (68: one per town1 manoeuvre; a grid's points are
    read together, and (c) pools its camera positions); ``epochs``: training epochs (None:
    the config file's); ``seeds``: training seeds where a study has them (g); ``drive``:
    DriveConfig values of every drive (tests: a cheaper observation, shorter episodes);
    ``ks``: only these k values in the studies that run over k (b, c, e; None: each study's
    own list), so that a long suite can be computed k by k; ``threads``: torch threads of each
    training (None: the config's; not in a cell's key, see ``_NOT_IN_KEY``); ``gan``: a
    weather translation's checkpoint (``slamsteer train training/gan.yaml``), from which (a)
    trains its robust model (None: that model is not run); ``student_steps``: its steps per
    epoch (None: ``training/student.yaml``'s)."""

    quick: bool = False
    episodes: int | None = None
    grid_episodes: int | None = 68
    epochs: int | None = None
    seeds: int = 2
    drive: dict = field(default_factory=dict)
    ks: tuple[int, ...] | None = None
    threads: int | None = None
    gan: str | None = None
    student_steps: int | None = None

    def only_ks(self, ks) -> list[int]:
        """``ks`` (a study's k values, in its order) less those ``self.ks`` leaves out."""
        return [k for k in ks if self.ks is None or k in self.ks]

    @classmethod
    def make(cls, quick: bool, ks: tuple[int, ...] | None = None) -> Settings:
        if quick:
            return cls(
                quick=True, episodes=12, grid_episodes=12, epochs=3, seeds=1, ks=ks,
                student_steps=20,
            )  # fmt: skip
        return cls(ks=ks)


# ------------------------------------------------------------------------------ training cells

TRAINING = Path(__file__).resolve().parents[2] / "training"
#: Config keys that do not change a trained model.
_NOT_IN_KEY = ("progress", "threads", "data")


def train_config(model: str, data: Path, settings: Settings, **overrides):
    """The ``training/<model>.yaml`` config (``vo_k`` for a k model) on ``data`` with the
    settings' epochs and ``overrides``."""
    from slamsteer.learn.config import TrainConfig

    return stage_config(TrainConfig, model, data, settings, **overrides)


def stage_config(cls, name: str, data: Path, settings: Settings, **overrides):
    """``training/<name>.yaml`` as ``cls`` on ``data``, quiet, with the settings' epochs and
    threads where they are set, then ``overrides``."""
    update = {"data": str(data), "progress": False}
    if settings.epochs is not None:
        update["epochs"] = settings.epochs
    if settings.threads is not None:
        update["threads"] = settings.threads
    cfg = cls.load(TRAINING / f"{name}.yaml")
    return cls.model_validate({**cfg.model_dump(), **update, **overrides})


def train_cell(cache: Cache, study: str, params: dict, config, label: str | None = None) -> dict:
    """Train ``config`` once (cached): {"checkpoint": best.pt path (stored relative to the
    cache), "checkpoint_sha256",
    "val_mae_dy_m" (of best.pt), "val_std_dy_m", "epochs", "train_s"}. The key holds the
    config (less progress/threads/data) and the labels table's hash; a killed run resumes."""
    from slamsteer.learn.trainer import train

    cfg = {k: v for k, v in config.model_dump(mode="json").items() if k not in _NOT_IN_KEY}

    def figures(best: dict) -> dict:
        return {
            "val_mae_dy_m": best["val_mae_dy_m"],
            "val_mae_steering_deg": best["val_mae_steering_deg"],
            "val_std_dy_m": best["val_std_dy_m"],
        }

    inputs = {"labels": labels_identity(config.data)}
    return _training_cell(cache, study, params, config, cfg, inputs, train, figures, label)


def student_cell(cache: Cache, study: str, params: dict, config, label: str | None = None) -> dict:
    """Train the weather-robust student of ``config`` (a
    :class:`slamsteer.learn.student.StudentConfig`) once (cached): {"checkpoint" (best.pt),
    "checkpoint_sha256", "val_feature_mse" (of best.pt: the student's features of the
    translations against the teacher's of the source images), "val_dy_mae_vs_teacher_m",
    "val_by_weather" (best.pt's per-weather figures), "best_epoch", "epochs", "train_s"}. The
    key holds the config less its paths and the identities of what they name (the labels
    table, the teacher's and the GAN's bytes); a killed run resumes."""
    from slamsteer.learn.student import train_student

    drop = (*_NOT_IN_KEY, "teacher", "gan")
    cfg = {k: v for k, v in config.model_dump(mode="json").items() if k not in drop}
    inputs = {
        "labels": labels_identity(config.data),
        "teacher": file_sha256(config.teacher),
        "gan": file_sha256(config.gan),
    }

    def figures(best: dict) -> dict:
        return {
            "val_feature_mse": best["val_mae"],
            "val_dy_mae_vs_teacher_m": best["val_dy_mae_vs_teacher_m"],
            "val_by_weather": best["val"],
        }

    return _training_cell(cache, study, params, config, cfg, inputs, train_student, figures, label)


def _training_cell(cache, study, params, config, key_config, inputs, train, figures, label):
    """The cell of one training run ``train(config, folder, resume=...)`` (a killed run resumes
    from its ``last.pt``): best.pt (by ``val_mae``), its hash, ``figures(best epoch)``, the
    epochs and seconds; the checkpoint is stored relative to the cache (a cache moved or
    committed still finds it) and returned absolute."""

    def work(folder: Path) -> dict:
        resume = (folder / "last.pt").is_file()
        if not resume and folder.exists():
            for name in ("metrics.jsonl", "config.yaml"):
                (folder / name).unlink(missing_ok=True)
        t0 = time.perf_counter()
        train(config, folder, resume=resume)
        history = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
        best = min(history, key=lambda h: h["val_mae"])
        (folder / "last.pt").unlink(missing_ok=True)  # best.pt is what the studies drive
        return {
            "checkpoint": str((folder / "best.pt").relative_to(cache.root)),
            "checkpoint_sha256": file_sha256(folder / "best.pt"),
            **figures(best),
            "best_epoch": best["epoch"],
            "epochs": len(history),
            "train_s": time.perf_counter() - t0,
        }

    result = cache.cell(study, params, work, config=key_config, inputs=inputs, label=label)
    return {**result, "checkpoint": str(cache.root / result["checkpoint"])}


def checkpoint_cell(path: str | os.PathLike) -> dict:
    """A training cell's result for an existing checkpoint (``--checkpoint NAME=PATH``): its
    best epoch's validation figures from the history it holds."""
    import torch

    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    history = ckpt.get("history") or []
    if not history:
        raise UserError(f"{path}: a checkpoint without its training history")
    best = min(history, key=lambda h: h["val_mae"])
    return {
        "checkpoint": str(Path(path).resolve()),
        "checkpoint_sha256": file_sha256(path),
        "val_mae_dy_m": best["val_mae_dy_m"],
        "val_mae_steering_deg": best["val_mae_steering_deg"],
        "val_std_dy_m": best["val_std_dy_m"],
        "best_epoch": best["epoch"],
        "epochs": len(history),
        "given": True,
    }


# ------------------------------------------------------------------------------ driving cells

_TOWNS: dict[str, Any] = {}


def town(name: str):
    """The loaded town (kept for the session)."""
    if name not in _TOWNS:
        from slamsteer.sim.town import load_town

        _TOWNS[name] = load_town(name)
    return _TOWNS[name]


def drive_config(settings: Settings, main: bool | None = None, **kw):
    """A ``DriveConfig`` with the settings' ``drive`` values and ``kw`` (defaults otherwise: the
    control rate, observation path, throttle and alpha are DriveConfig's and the checkpoint's).

    Episodes: ``settings.episodes`` for a headline cell (``main``; None decides: CloudyNoon,
    the training camera, no perturbation, the default throttle and starts), else
    ``settings.grid_episodes`` (the grids around it: weathers, cameras, perturbations,
    throttles, recovery starts, label errors)."""
    from slamsteer.drive import DriveConfig

    base = DriveConfig(**{**settings.drive, **kw})
    if main is None:
        default = DriveConfig(**settings.drive).model_dump()
        changed = {k for k, v in base.model_dump().items() if v != default[k]} - {"town"}
        main = base.weather == "CloudyNoon" and not (changed - {"weather"})
    episodes = settings.episodes if main else settings.grid_episodes
    return base.model_copy(update={"episodes": episodes})


def controller_identity(spec: str) -> str:
    """A reference's name, or ``sha256:<hex>`` of a checkpoint file."""
    from slamsteer.drive import REFERENCES

    return spec if spec in REFERENCES else "sha256:" + file_sha256(spec)


def recovered_within(log: dict, dt: float, within_s: float, hold_s: float) -> bool:
    """True when the car's box is in its own lane from some step at or before ``within_s``
    seconds on for ``hold_s`` seconds (or to the episode's end), without leaving the road."""
    own = np.asarray(log["in_own_lane"], bool)
    hold = max(1, round(hold_s / dt))
    for k in range(min(len(own), int(within_s / dt) + 1)):
        window = own[k : k + hold]
        if len(window) and window.all() and (len(window) == hold or k + hold >= len(own)):
            return True
    return False


def summarise(result, config) -> dict:
    """The compact JSON of a drive: the in-lane ratio and a few other aggregates with their
    intervals, per manoeuvre, per episode (in-lane steps and counted steps, for pooling across
    cells), the mean speed and steps/s."""
    m = result.metrics
    agg = m["aggregate"]
    keys = ("in_lane", "left_road", "autonomy", "lateral_abs_p95_m", "off_road_share")
    from slamsteer.drive.metrics import episode_metrics

    speeds = [float(np.mean(r.log["speed"])) for r in result.results if len(r.log["speed"])]
    per = [
        episode_metrics(r, config.intervention_m, config.intervention_cost_s)
        for r in result.results
    ]
    return {
        **{k: agg[k] for k in keys if k in agg},
        "episodes": m["episodes"],
        "by_manoeuvre": m.get("by_manoeuvre", {}),
        "mean_speed_mps": float(np.mean(speeds)) if speeds else math.nan,
        "per_episode": {
            "name": [p["name"] for p in per],
            "in_lane_steps": [p["in_lane_steps"] for p in per],
            "counted_steps": [p["counted_steps"] for p in per],
            "status": [p["status"] for p in per],
            "recovered_3s": [recovered_within(r.log, r.dt, 3.0, 1.0) for r in result.results],
        },
        "steps": int(result.stats.steps),
        "steps_per_s": float(result.stats.steps_per_s),
    }


def drive_cell(
    cache: Cache,
    study: str,
    params: dict,
    controller: str,
    config,
    episodes: Callable[[list], list] | None = None,
    episodes_key: Any = None,
    label: str | None = None,
) -> dict:
    """Drive ``controller`` (a reference name or a checkpoint path) on the episodes of
    ``config`` (optionally transformed by ``episodes``, named by ``episodes_key`` in the key),
    once (cached); returns :func:`summarise`'s dict."""
    from slamsteer.drive import load_controller, make_episodes, run_episodes

    def work(folder: Path) -> dict:
        t = town(config.town)
        eps = make_episodes(t, config)
        if episodes is not None:
            eps = episodes(eps)
        ctl = load_controller(controller, t.lane_width)
        return summarise(run_episodes(ctl, eps, config, t), config)

    return cache.cell(
        study,
        params,
        work,
        config={"drive": config.model_dump(mode="json"), "episodes": episodes_key},
        inputs={"controller": controller_identity(controller)},
        label=label,
    )


# ------------------------------------------------------------------------------ the context

#: Cache folders of the cells several studies share (a model trained once, a drive run once).
MODELS, DRIVES = "models", "drives"
#: The models of the paper's comparison (the robust one joins with the weather issue, 10).
KINDS = ("oracle", "vo_multi", "vo_single", "gt_labels")


@dataclass
class Context:
    """What a study runs with: the cache, the data, the settings and the results folder."""

    cache: Cache
    data: StudyData
    settings: Settings
    results: Path = RESULTS
    #: model name (``vo_multi``, ``vo_k3``, ...) -> a checkpoint to use instead of training one
    checkpoints: dict[str, Path] = field(default_factory=dict)
    _recorded: dict[tuple[str, str], frozenset[str]] = field(default_factory=dict, repr=False)

    def model(
        self, kind: str, study: str, town: str = "town1", k: int | None = None, seed: int = 0
    ) -> dict | None:
        """The training cell of ``kind`` (``vo_k`` with ``k``) on ``town``'s labels (the
        oracle: its ``labels-gt`` data), ``seed``; None when that data is missing. Adds
        ``"model"`` (a readable name) to the cell's result."""
        name = kind if kind != "vo_k" else f"vo_k{k}"
        if town == "town1" and seed == 0 and name in self.checkpoints:
            return {"model": name, **checkpoint_cell(self.checkpoints[name])}
        data = self.data.get(town, "oracle" if kind == "oracle" else "labels")
        if data is None:
            return None
        same = self.same_as_vo_k(kind, town)
        if same is not None:  # the same runs in the same order: one training, not two
            cell = self.model("vo_k", study, town, k=same, seed=seed)
            return {**cell, "model": name, "same_as": cell["model"]}
        extra = {"seed": seed} if kind != "vo_k" else {"seed": seed, "k": k}
        cfg = train_config(kind, data, self.settings, **extra)
        params = {"model": name, "town": town, "seed": seed}
        return {"model": name, **train_cell(self.cache, MODELS, params, cfg, label=study)}

    def student(self, study: str, teacher: dict, town: str = "town1") -> dict | None:
        """The weather-robust student (``vo_multi_robust``, ``training/student.yaml``) of the
        training cell ``teacher`` on ``town``'s labels, with the translation
        ``settings.gan``; None without a GAN or labels."""
        data = self.data.get(town, "labels")
        if self.settings.gan is None or data is None:
            return None
        from slamsteer.learn.student import StudentConfig

        steps = self.settings.student_steps
        cfg = stage_config(
            StudentConfig, "student", data, self.settings,
            teacher=teacher["checkpoint"], gan=str(Path(self.settings.gan).resolve()),
            **({} if steps is None else {"steps_per_epoch": steps}),
        )  # fmt: skip
        name = "vo_multi_robust"
        params = {"model": name, "town": town, "teacher": teacher["model"]}
        return {"model": name, **student_cell(self.cache, MODELS, params, cfg, label=study)}

    def drive(
        self, study: str, model: str, controller: str, config, tag: dict | None = None, **kw
    ) -> dict:
        """A drive cell (shared across studies: the key, not the study, decides identity); its
        readable name holds the model and the config's values that differ from the defaults."""
        from slamsteer.drive import DriveConfig

        default = DriveConfig().model_dump(mode="json")
        changed = {
            k: v
            for k, v in config.model_dump(mode="json").items()
            if v != default[k] and k not in ("episodes", "town", "weather", *self.settings.drive)
        }
        params = {"model": model, "town": config.town, "weather": config.weather, **changed}
        params.update(tag or {})
        return drive_cell(self.cache, DRIVES, params, controller, config, label=study, **kw)

    def same_as_vo_k(self, kind: str, town: str = "town1") -> int | None:
        """The k whose ``vo_k`` model trains on exactly ``kind``'s runs in the same order
        (:func:`slamsteer.learn.data.select_runs`: vo_single = the reference = k 1, vo_multi =
        every run = k = all of them, when they are at most 10), else None. The two configs
        differ in nothing else that training reads, so the weights are the same (test)."""
        if kind == "vo_single":
            return 1
        runs = self.data.runs(town) if kind == "vo_multi" else 0
        return runs if 1 <= runs <= 10 else None

    def recorded_road(self, source: str, town: str = "town1") -> frozenset[str]:
        """Names of ``town``'s test episodes (the default :class:`DriveConfig`'s) whose lane
        stays within 3 m of where ``source``'s recorded drives went
        (:func:`slamsteer.drive.episodes.on_recorded_road`): the road a model trained on them
        has seen. Empty when ``source`` has no recorded runs with ground truth."""
        key = (source, town)
        if key not in self._recorded:
            from slamsteer.drive import DriveConfig, make_episodes
            from slamsteer.drive.episodes import on_recorded_road
            from slamsteer.sim.town import load_town

            runs = self.data.recorded_runs(source)
            names: frozenset[str] = frozenset()
            if runs:
                every = make_episodes(load_town(town), DriveConfig(town=town))
                keep = set(on_recorded_road(every, runs))
                names = frozenset(e.name for e in every if e.index in keep)
            self._recorded[key] = names
        return self._recorded[key]

    def max_k(self, town: str = "town1") -> int:
        return min(10, self.data.runs(town))


# ------------------------------------------------------------------------------ pooling


def pooled_in_lane(cells: list[dict], bootstrap: int = 2000, seed: int = 0) -> dict:
    """The in-lane ratio pooled over the episodes of several drive cells (the steps of all of
    them, as :func:`slamsteer.drive.metrics.aggregate` pools one drive) with the same 95 %
    percentile bootstrap over episodes (``bootstrap`` draws; with one cell and the drive's
    seed it reproduces that drive's interval)."""
    num = np.concatenate([np.asarray(c["per_episode"]["in_lane_steps"], float) for c in cells])
    den = np.concatenate([np.asarray(c["per_episode"]["counted_steps"], float) for c in cells])
    n = len(num)
    if n == 0:
        return {"value": math.nan, "low": math.nan, "high": math.nan, "episodes": 0}
    rng = np.random.default_rng(np.random.SeedSequence([seed, 95]))
    draws = np.empty(bootstrap)
    for b in range(bootstrap):
        w = np.bincount(rng.integers(0, n, n), minlength=n).astype(np.float64)
        draws[b] = (w @ num) / (w @ den)
    lo, hi = np.percentile(draws, [2.5, 97.5])
    return {
        "value": float(num.sum() / den.sum()),
        "low": float(lo),
        "high": float(hi),
        "episodes": n,
    }


def paired_change(cell: dict, base: dict, draws: int = 2000, seed: int = 0) -> dict:
    """The in-lane ratio of ``cell`` less ``base``'s over the episodes both drove (matched by
    name: a grid cell's 68 are the first 68 of a headline cell's 340), with its 95 % interval
    from resampling whole episodes, the same draw for both
    (:func:`eval.bench_replay.paired_difference`): a camera change against the training mount on
    the same episodes, not on another episode set. {"value", "low", "high", "episodes",
    "base"}: ``base`` is ``base``'s in-lane ratio on those episodes."""
    from eval.bench_replay import paired_difference

    def rows(c: dict) -> dict[str, tuple[float, float]]:
        per = c["per_episode"]
        return {
            n: (float(a), float(b))
            for n, a, b in zip(per["name"], per["in_lane_steps"], per["counted_steps"])
        }

    a, b = rows(cell), rows(base)
    names = [n for n in a if n in b]
    if not names:
        return {"value": math.nan, "low": math.nan, "high": math.nan, "episodes": 0}
    xa, xb = np.array([a[n] for n in names]), np.array([b[n] for n in names])
    value, low, high = paired_difference(xa, xb, draws, seed)
    base_ratio = float(xb[:, 0].sum() / xb[:, 1].sum())
    return {"value": value, "low": low, "high": high, "episodes": len(names), "base": base_ratio}


def split_by_road(cell: dict, on_road: set[str] | frozenset[str]) -> dict:
    """The pooled in-lane ratio (:func:`pooled_in_lane`) of a drive cell's episodes whose
    lane stays on the road the training drives covered (``on_road``: episode names, from
    :meth:`Context.recorded_road`) and of the others: {"on": ..., "off": ...}, each with its
    interval and episode count."""
    per = cell["per_episode"]
    names = per["name"]

    def part(keep: bool) -> dict:
        ix = [i for i, n in enumerate(names) if (n in on_road) == keep]
        sub = {k: [per[k][i] for i in ix] for k in ("in_lane_steps", "counted_steps")}
        return pooled_in_lane([{"per_episode": sub}])

    return {"on": part(True), "off": part(False)}


def episodes_for_halfwidth(cell: dict, target: float = 0.03, seed: int = 0, draws: int = 5) -> dict:
    """How many episodes distributed like ``cell``'s give a 95 % bootstrap interval of
    half-width ``target`` on the pooled in-lane ratio. The half-width of :func:`pooled_in_lane`
    falls as 1/sqrt(n): ``n = n0 (h0 / target)^2`` from the half-width ``h0`` of the cell's own
    n0 episodes; checked by the same bootstrap on ``draws`` synthetic cells of n episodes drawn
    (with replacement) from the cell's (``check_halfwidth``, their mean)."""
    base = pooled_in_lane([cell], seed=seed)
    n0 = base["episodes"]
    half0 = (base["high"] - base["low"]) / 2.0
    n = max(1, math.ceil(n0 * (half0 / target) ** 2))
    rng = np.random.default_rng(seed)
    per = cell["per_episode"]
    halves = []
    for _ in range(draws):
        pick = rng.integers(0, n0, n)
        synthetic = {
            "per_episode": {
                "in_lane_steps": np.asarray(per["in_lane_steps"])[pick].tolist(),
                "counted_steps": np.asarray(per["counted_steps"])[pick].tolist(),
            }
        }
        iv = pooled_in_lane([synthetic], seed=seed)
        halves.append((iv["high"] - iv["low"]) / 2.0)
    return {
        "episodes": n,
        "check_halfwidth": float(np.mean(halves)),
        "measured_halfwidth": half0,
        "n_measured": n0,
    }


def spearman(x: list[float], y: list[float]) -> float:
    """Spearman's rank correlation (average ranks for ties); NaN for fewer than 3 pairs."""
    from scipy.stats import spearmanr

    if len(x) < 3:
        return math.nan
    return float(spearmanr(x, y).statistic)


# ------------------------------------------------------------------------------ output


def interval(v: dict | None, digits: int = 3) -> str:
    """``0.912 [0.885, 0.938]`` of a {"value", "low", "high"} dict."""
    if not v or v.get("value") is None or not math.isfinite(v["value"]):
        return "n/a"
    return f"{v['value']:.{digits}f} [{v['low']:.{digits}f}, {v['high']:.{digits}f}]"


def write_result(study: str, doc: dict, out: Path = RESULTS) -> Path:
    """Write ``out/<study>.json`` atomically; returns the path."""
    path = Path(out) / f"{study}.json"
    write_json(path, doc)
    return path


def figure(out: Path, study: str):
    """A (fig, save) pair: ``save()`` writes ``out/<study>.png`` atomically and closes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from slamsteer.io.atomic import atomic_open

    def save(fig) -> Path:
        path = Path(out) / f"{study}.png"
        with atomic_open(path, "wb") as handle:
            fig.savefig(handle, format="png", dpi=110, bbox_inches="tight")
        plt.close(fig)
        return path

    return plt, save


def errorbar(ax, x, intervals: list[dict], **kw):
    """Plot {"value", "low", "high"} intervals at ``x`` with their 95 % bars."""
    v = [c["value"] for c in intervals]
    err = [[c["value"] - c["low"] for c in intervals], [c["high"] - c["value"] for c in intervals]]
    return ax.errorbar(x, v, yerr=err, capsize=2, **kw)


def skipped(study: str, reason: str, out: Path = RESULTS) -> dict:
    """The result of a study that cannot run on this data (``reason`` says which is missing)."""
    doc = {"study": study, "skipped": reason}
    write_result(study, doc, out)
    return doc
