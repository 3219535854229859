"""The studies' data, one resumable command (issue 13, "The data")::

    python -m eval.studies.data --out DIR [--quick] [--keep-images] [--set KEY=VALUE ...]
                                [--status]

Records and prepares everything the studies read, in this order (the oracle's data and town1
first): the oracle's drives (one whole lap of ``oracle_town`` in each of the 15 CARLA 0.8
weathers, one driver each) and their ground-truth labels (``slamsteer labels-gt``); then for
each of ``towns``, run by run: drive k of the whole route in ``town_weather`` (every driver
with its own lateral preference, up to +-0.6 m, and sway: ``meta.json`` ``driver``), at once
placed in the town's shared map (``slamsteer build-map`` of the base run ``run_000``, every
other run relocalized into it, as ``slamsteer relocalize`` does) and its right images dropped;
then the map's ``metrics.json`` against the ground truth, and the labels (``slamsteer
labels``); last the same oracle drives in each of ``extra_oracle_towns`` (town2: study (f)'s
town2 oracle; about 50 min of recording and 1.6 GB, as town1's).

Layout of ``DIR`` (paths relative to it; ``manifest.json`` lists every step's outputs)::

    manifest.json                  the steps in order: name, status (done / pending), config
                                   hash, outputs, seconds (wall), cpu_s, bytes (now on disk),
                                   finished_utc, info (counts, label accuracy); the config;
                                   ``datasets`` / ``maps`` / ``runs``: where each thing lies
    config.yaml                    the DataConfig of the last invocation
    steps/<step>.json              one record per finished step (the cache)
    oracle/rec/<NN>_<Weather>/run_000/   a recording (slamsteer record --runs 1), NN the
                                   weather's index in slamsteer.sim.weather.WEATHERS
    oracle/runs/<NN>_<Weather>     symlink to ../rec/<NN>_<Weather>/run_000 (unique run names)
    oracle/ds/                     labels-gt dataset of all of them (labels.parquet, images/
                                   <NN>_<Weather>.npy 128x128, report.json, config.yaml): the
                                   oracle's data (training/oracle.yaml)
    oracle_<town>/...              the same for each of ``extra_oracle_towns`` (after the towns)
    <town>/runs/run_000 ...        the town's drives (slamsteer record --runs town_runs)
    <town>/map/                    the shared map (build-map layout, map.json, metrics.json)
    <town>/ds/                     labels dataset (slamsteer labels layout, report.json holds
                                   dy vs gt_dy)

Step order of a town (``discard_images``; ``--keep-images`` keeps every PNG and drops nothing)::

    <town>/record/run_000  <town>/map/base           <town>/discard-right/run_000
    <town>/record/run_001  <town>/map/add-run_001    <town>/discard-right/run_001  ...
    <town>/map/metrics  <town>/labels  <town>/discard-images

A run's right images (``image_3/``) serve only stereo VO and relocalization, that is its own
map step: the map keeps its keyframes' features, against which the later runs relocalize, and
the labels and the training read the left images only (``image_2/``, downscaled to the
dataset's 128x128), so they are dropped as soon as the run is in the map. A run without
``image_3/`` opens *left-only* (:func:`slamsteer.io.sequence.open_sequence`: left images,
calibration, timestamps, ground truth for ``metrics.json``, the labels and labels-gt); a stage
that needs its stereo pairs (VO, ``build-map``, ``relocalize``, dense fusion for a replay world,
``slamsteer.mapping.dense``) refuses it in one line naming the run. Once the labels are
written the left images go too (``discard-images``); ``meta.json``, ``calib.txt``,
``times.txt`` and ``gt/`` stay.

Legacy order. A folder whose town was recorded by the first order (one ``<town>/record`` step
of all its runs, both cameras kept until the labels; :func:`legacy_town`: that step's record is
there with the same config hash) keeps that order with its step names and hashes, so nothing
finished is redone; only its ``discard-right`` steps are added after each map step (empty
where the images are gone already). A town killed inside the old record step has no record of
it and goes run by run: the recorder skips its complete runs and resumes the interrupted one.

Disk (the 25 GB of issue 13). A town1 lap of 512x512 PNG stereo is ~2.2 GB at 15 fps, half
of it the right images. Measured in the first order (town1, 10 laps at 15 fps: 22.44 GB of
images, map 0.92 GB, labels 2.22 GB, beside the oracle's 1.64 GB) the peak was 27.2 GB at the
end of town1's labels (the 10 laps' both cameras, map and labels). Run by run, from the same
measured step sizes (a computation, not a run): 16.0 GB for town1 (its 10 left halves, map and
labels; 15.7 GB while run_009 is relocalized with its own right images); town2 at 12 fps
(``town_fps_by_town``) about 17 GB, at 15 fps about 21 GB (its runs, map and labels scaled
from town2's measured 12 fps runs and town1's map; old order 27 and 33 GB). What it costs:
nothing in VO or label accuracy (the labels read the left images only; the labels parquet and
the map poses of the quick config are identical to the byte in both orders,
tests/test_studies_data.py); a step that must run again re-records what it needs (the recorder
is deterministic, byte-identical, and resumes), a run at a time: a map step both cameras of its
run, the labels the left images (each run's right ones dropped again at once); and a dense
fusion or replay world of these runs (``slamsteer densify``, the replay of issue 15) needs the
right images, so it needs ``--keep-images`` or a re-recording. The oracle's drives are recorded
at ``oracle_fps`` (7.5), half the frames (its target, the true steering, needs no VO; the 15
laps are ~1.1 GB each before their discard: peak ~18 GB). The town1 drives keep the 15 fps of
the reference laps (/tmp/lap3). What stays at the end is ~8 GB.

Cache and resume: every step has a config hash (its settings and the hashes of the steps it
reads); a step whose record in ``steps/`` has the same hash and whose outputs are there is
skipped. A killed run resumes at the step it was in: a recording at its last complete frame
(the recorder's own resume), a map at the run being relocalized (one step per run), labels
from the start of the labels step. Outputs are atomic (maps by the map store, datasets built
in a temp folder and renamed, records and the manifest by slamsteer.io.atomic). One process
at a time holds ``DIR/.lock``.
"""

from __future__ import annotations

import argparse
import datetime
import fcntl
import hashlib
import json
import os
import resource
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pydantic import Field

from slamsteer.config import StageConfig
from slamsteer.errors import UserError
from slamsteer.io.atomic import write_json
from slamsteer.sim.record import RecordConfig, folder_bytes

MANIFEST_FORMAT = 1
IMAGE_DIRS = ("image_2", "image_3")


class DataConfig(StageConfig):
    """Settings of the studies' data (``DIR/config.yaml``). ``None`` seconds: one whole lap."""

    towns: list[str] = Field(default_factory=lambda: ["town1", "town2"])
    town_runs: int = Field(10, ge=1, description="drives per town (each its own driver)")
    town_weather: str = "CloudyNoon"
    town_fps: float = Field(15.0, gt=0.0)
    town_fps_by_town: dict[str, float] = Field(
        default_factory=lambda: {"town2": 12.0},
        description="per-town frame rate overriding town_fps (town2's longer laps at 15 fps "
        "took the first step order's peak over 25 GB; run by run they would fit, ~21 GB, but a "
        "change re-records town2)",
    )
    town_seconds: float | None = Field(None, gt=0.0)
    town_seed: int = Field(0, ge=0)
    oracle_town: str = "town1"
    extra_oracle_towns: list[str] = Field(
        default_factory=lambda: ["town2"],
        description="more towns with an oracle (the same drives, weathers and seeds in each; "
        "folder oracle_<town>/): study (f) compares VO multi trained in town2 with town2's "
        "oracle",
    )
    oracle_weathers: list[str] | None = Field(None, description="null = all 15 weathers")
    oracle_fps: float = Field(7.5, gt=0.0)
    oracle_seconds: float | None = Field(None, gt=0.0)
    oracle_seed: int = Field(1000, ge=0, description="weather NN drives with seed oracle_seed+NN")
    oracle_noise_share: float = Field(
        0.2,
        ge=0.0,
        le=0.8,
        description="share of the oracle's drive time with a steering perturbation (the "
        "recorder's noise injection: the car executes it, labels-gt labels the autopilot's clean "
        "correction; the supervised baselines' way to put recovery into the data, Codevilla et "
        "al. 2018); 0 = none (the clean oracle learned no recovery: probe lateral gain -0.02)",
    )
    oracle_noise_mode: Literal["add", "drift"] = Field(
        "drift",
        description="how a perturbation reaches the wheels (RecordConfig.noise_mode): 'add' to "
        "the autopilot's command (it fights it at once: on the 15 oracle laps at share 0.2 and "
        "0.5-2 s, 0.1-0.4 rad at most 0.51 m off its path, 197 frames off the road), 'drift' "
        "with the autopilot's feedback off during it (the error builds up, then it recovers; "
        "with the defaults here per stretch median 0.41 m / 5.7 deg, 90th percentile 0.86 m / "
        "10.4 deg, max 1.69 m; 9 of 22,375 frames with 2 % of the box off the road: "
        "python -m eval.noise_coverage --studies --runs 15). Only used when "
        "oracle_noise_share > 0",
    )
    oracle_noise_duration_s: tuple[float, float] = Field(
        (1.5, 3.0), description="(min, max) length of a perturbation, s"
    )
    oracle_noise_amplitude_rad: tuple[float, float] = Field(
        (0.03, 0.08), description="(min, max) peak of a perturbation, rad of steering"
    )
    size: int = Field(512, ge=16, description="recorded image side (pixels)")
    discard_images: bool = Field(
        True,
        description="delete a run's right PNGs once it is in the map, its left ones once the "
        "labels are written",
    )

    @classmethod
    def quick(cls) -> DataConfig:
        """A tiny config for tests: short drives at a small image size, two weathers."""
        return cls(
            towns=["town1"],
            town_runs=2,
            town_fps=10.0,
            town_seconds=4.0,
            oracle_weathers=["CloudyNoon", "HardRainNoon"],
            oracle_fps=5.0,
            oracle_seconds=3.0,
            oracle_noise_share=0.0,  # 3 s drives: shorter than one 1.5-3 s stretch
            extra_oracle_towns=[],
            size=192,
        )


@dataclass
class Step:
    """One cached unit of work. ``outputs`` are relative to DIR; ``valid()`` says whether they
    are all there (default: they exist); ``work()`` does the work and returns its ``info``."""

    name: str
    config: dict
    outputs: list[str]
    work: Callable[[], dict]
    after: tuple[str, ...] = ()
    valid: Callable[[], bool] | None = None


def _hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def _replace_dir(tmp: Path, final: Path) -> None:
    """Move the finished folder ``tmp`` to ``final``, replacing an older one (two renames)."""
    old = final.with_name(f".{final.name}.old")
    if old.exists():
        shutil.rmtree(old)
    if final.exists():
        final.rename(old)
    tmp.rename(final)
    if old.exists():
        shutil.rmtree(old)


def _fresh_tmp(final: Path) -> Path:
    tmp = final.with_name(f".{final.name}.tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.parent.mkdir(parents=True, exist_ok=True)
    return tmp


def _meta(run: Path) -> dict | None:
    try:
        return json.loads((run / "meta.json").read_text())
    except (OSError, ValueError):
        return None


def _complete(run: Path) -> bool:
    m = _meta(run)
    return bool(m and m.get("complete") is True)


def _has_images(run: Path, dirs: tuple[str, ...] = IMAGE_DIRS) -> bool:
    """Whether ``run`` is complete with the last PNG of each of ``dirs`` on disk."""
    m = _meta(run)
    if not m or m.get("complete") is not True:
        return False
    n = int(m["frames"])
    return all((run / d / f"{n - 1:06d}.png").is_file() for d in dirs)


def _run_info(r) -> dict:
    """A recorded run's entry in a record step's ``info`` (from its RunResult and meta.json;
    ``record_seconds``: the run's own recording time, also from before a resume)."""
    meta = _meta(r.path) or {}
    return {
        "frames": r.frames,
        "rendered_now": r.rendered,
        "status": r.status,
        "record_seconds": meta.get("record_seconds"),
        "driver": meta.get("driver"),
    }


class Recording:
    """One ``slamsteer record`` folder: its config and run folders. ``drop_right``: delete a
    run's right images as soon as a re-recording made only for its left ones is done."""

    def __init__(self, folder: Path, config: RecordConfig, drop_right: bool = False) -> None:
        self.folder, self.config, self.drop_right = folder, config, drop_right
        self.runs = [folder / f"run_{i:03d}" for i in range(config.runs)]

    def record(self) -> dict:
        """Every run (the recorder skips the complete ones, resumes an interrupted one)."""
        from slamsteer.sim.record import record

        results = record(self.config, self.folder, overwrite=True, progress=False)
        return {"runs": {r.path.name: _run_info(r) for r in results}}

    def record_one(self, index: int) -> dict:
        """Run ``index`` alone (skipped when complete with both cameras' images, resumed when
        interrupted, re-recorded byte-identical when its images were discarded)."""
        from slamsteer.io.lock import run_lock
        from slamsteer.sim.record import prepare_record, record_run

        town = prepare_record(self.config, self.folder, overwrite=True)
        run_dir = self.runs[index]
        with run_lock(run_dir, f"record {run_dir.name}"):
            r = record_run(self.config, self.folder, index, progress=False, town=town)
        return {"runs": {run_dir.name: _run_info(r)}}

    def complete(self, runs: list[Path] | None = None) -> bool:
        return all(_complete(r) for r in (self.runs if runs is None else runs))

    def ensure_images(self, runs: list[Path] | None = None, stereo: bool = True) -> None:
        """Re-record (the recorder resumes, byte-identical) each of ``runs`` (default all) whose
        images a stage needs were discarded: both cameras' when ``stereo`` (VO, mapping), the
        left ones otherwise (labels), their right ones then dropped again at once when
        ``drop_right`` (the disk holds one run's right images at a time)."""
        need = IMAGE_DIRS if stereo else IMAGE_DIRS[:1]
        for run in self.runs if runs is None else runs:
            if _has_images(run, need):
                continue
            print(f"  re-recording the discarded images of {run}", flush=True)
            self.record_one(self.runs.index(run))
            if not stereo and self.drop_right:
                _discard([run], IMAGE_DIRS[1:])


def _discard(runs: list[Path], dirs: tuple[str, ...] = IMAGE_DIRS) -> dict:
    """Delete ``dirs`` of each run: renamed to ``.<dir>.discard`` first, so that a delete killed
    halfway leaves no partial image folder a reader could take for images, and the next call
    removes what is left of it."""
    freed = 0
    for run in runs:
        for d in dirs:
            trash = run / f".{d}.discard"
            if trash.exists():
                freed += folder_bytes(trash)
                shutil.rmtree(trash)
            if (run / d).is_dir():
                (run / d).rename(trash)
                freed += folder_bytes(trash)
                shutil.rmtree(trash)
    return {"freed_bytes": freed}


def _discarded(runs: list[Path], dirs: tuple[str, ...] = IMAGE_DIRS) -> bool:
    return all(not (r / x).exists() for r in runs for d in dirs for x in (d, f".{d}.discard"))


def _dataset_info(report: dict) -> dict:
    o = report.get("overall") or {}
    keep = ("frames_total", "frames_labelled", "reference_run", "alpha", "weathers", "commands")
    info = {k: report[k] for k in keep if k in report}
    for k in ("dy_mae_m", "dy_correlation", "sign_agreement_turning"):
        if k in o:
            info[k] = o[k]
    return info


def oracle_folder(cfg: DataConfig, town: str) -> str:
    """The data folder of ``town``'s oracle: ``oracle`` for ``oracle_town`` (the first; its
    step names are unchanged), ``oracle_<town>`` for each of ``extra_oracle_towns``."""
    return "oracle" if town == cfg.oracle_town else f"oracle_{town}"


def oracle_towns(cfg: DataConfig) -> list[str]:
    """``oracle_town`` then ``extra_oracle_towns`` (once each)."""
    return list(dict.fromkeys([cfg.oracle_town, *cfg.extra_oracle_towns]))


def oracle_steps(cfg: DataConfig, out: Path, town: str | None = None) -> list[Step]:
    """The oracle's drives in ``town`` (default ``oracle_town``; one step per weather), their
    labels-gt dataset, the discard; names and paths under :func:`oracle_folder`."""
    from slamsteer.sim.weather import WEATHERS

    town = town or cfg.oracle_town
    o = oracle_folder(cfg, town)

    names = list(WEATHERS)
    wanted = cfg.oracle_weathers or names
    unknown = [w for w in wanted if w not in WEATHERS]
    if unknown:
        raise UserError(f"oracle_weathers: unknown weather {', '.join(unknown)}")
    steps, recs, links = [], [], []
    for w in wanted:
        i = names.index(w)
        tag = f"{i:02d}_{w}"
        rc = RecordConfig(
            town=town,
            runs=1,
            weather=w,
            seed=cfg.oracle_seed + i,
            fps=cfg.oracle_fps,
            size=cfg.size,
            seconds=cfg.oracle_seconds,
            noise_share=cfg.oracle_noise_share,
            noise_mode=cfg.oracle_noise_mode,
            noise_duration_s=cfg.oracle_noise_duration_s,
            noise_amplitude_rad=cfg.oracle_noise_amplitude_rad,
        )
        rec = Recording(out / o / "rec" / tag, rc, drop_right=cfg.discard_images)
        recs.append(rec)
        links.append(out / o / "runs" / tag)
        steps.append(
            Step(
                f"{o}/record/{tag}",
                rc.model_dump(mode="json"),
                [f"{o}/rec/{tag}/run_000"],
                rec.record,
                valid=rec.complete,
            )
        )
    record_names = tuple(s.name for s in steps)
    ds = out / o / "ds"

    def labels() -> dict:
        from slamsteer.labels.config import LabelConfig
        from slamsteer.labels.gt_dataset import build_gt_dataset

        for rec, link in zip(recs, links):
            rec.ensure_images(stereo=False)  # labels-gt reads the left images only
            link.parent.mkdir(parents=True, exist_ok=True)
            target = Path("..") / "rec" / rec.folder.name / "run_000"
            if link.is_symlink() or link.exists():
                link.unlink()
            link.symlink_to(target)
        tmp = _fresh_tmp(ds)
        report = build_gt_dataset(links, tmp, LabelConfig(), progress=False)
        _replace_dir(tmp, ds)
        return _dataset_info(report)

    steps.append(
        Step(
            f"{o}/labels-gt",
            {"labels": "LabelConfig defaults", "runs": [p.name for p in links]},
            [f"{o}/ds"] + [f"{o}/runs/{p.name}" for p in links],
            labels,
            after=record_names,
            valid=lambda: (ds / "labels.parquet").is_file(),
        )
    )
    if cfg.discard_images:
        runs = [r for rec in recs for r in rec.runs]
        steps.append(
            Step(
                f"{o}/discard-images",
                {"dirs": list(IMAGE_DIRS)},
                [f"{o}/rec/{rec.folder.name}/run_000" for rec in recs],
                lambda: _discard(runs),
                after=(f"{o}/labels-gt",),
                valid=lambda: _discarded(runs),
            )
        )
    return steps


def town_record_config(cfg: DataConfig, town: str) -> RecordConfig:
    """The RecordConfig of a town's drives."""
    return RecordConfig(
        town=town,
        runs=cfg.town_runs,
        weather=cfg.town_weather,
        seed=cfg.town_seed,
        fps=cfg.town_fps_by_town.get(town, cfg.town_fps),
        size=cfg.size,
        seconds=cfg.town_seconds,
    )


def legacy_town(out: Path, town: str, rc: RecordConfig) -> bool:
    """Whether ``out`` holds this town's drives recorded in the first step order (format 1
    before the per-run order): one ``<town>/record`` step of all runs, finished with the same
    config. Such a town keeps that order and its step names and hashes, so nothing finished is
    redone (module docstring, "Step order")."""
    name = f"{town}/record"
    rec = _read_record(out, name)
    return rec is not None and rec.get("hash") == _step_hash(name, rc.model_dump(mode="json"), [])


def town_steps(cfg: DataConfig, out: Path, town: str) -> list[Step]:
    """A town's drives, its shared map (base, then a step per relocalized run), metrics,
    labels, the discard; per run (record run k, map it, drop its right images) unless the town
    was recorded in the legacy order (:func:`legacy_town`)."""
    rc = town_record_config(cfg, town)
    rec = Recording(out / town / "runs", rc, drop_right=cfg.discard_images)
    map_dir, ds = out / town / "map", out / town / "ds"
    rel = [f"{town}/runs/{r.name}" for r in rec.runs]
    legacy = legacy_town(out, town, rc)
    steps: list[Step] = []
    if legacy:
        steps.append(
            Step(f"{town}/record", rc.model_dump(mode="json"), rel, rec.record, valid=rec.complete)
        )

    def map_runs() -> set[str]:
        try:
            return {r["name"] for r in json.loads((map_dir / "map.json").read_text())["runs"]}
        except (OSError, ValueError, KeyError):
            return set()

    def base() -> dict:
        from slamsteer.mapping.build import build_map

        rec.ensure_images(rec.runs[:1])
        report = build_map([rec.runs[0]], map_dir, progress=False)
        return {
            "frames": report.frames,
            "keyframes": report.keyframes,
            "landmarks": report.landmarks,
            "loops_kept": report.loops_kept,
            "lost_frames": report.lost_frames,
        }

    def add(run: Path) -> dict:
        from slamsteer.mapping.build import relocalize_into_map

        if run.name in map_runs():  # killed after the map was written, before the record
            return {"note": "already in the map"}
        rec.ensure_images([run])
        added = relocalize_into_map(map_dir, [run], progress=False)[0]
        return {"relocalized": added.relocalized, "share": added.share, "reason": added.reason}

    prev_map: str | None = None
    for k, run in enumerate(rec.runs):
        record_name = f"{town}/record/{run.name}"
        if not legacy:
            steps.append(
                Step(
                    record_name,
                    rc.model_dump(mode="json"),
                    [f"{town}/runs/{run.name}"],
                    lambda k=k: rec.record_one(k),
                    valid=lambda run=run: rec.complete([run]),
                )
            )
        reads = (f"{town}/record",) if legacy else (record_name,)
        if k == 0:
            map_name = f"{town}/map/base"
            config = {"map": "MapConfig defaults", "base_run": run.name}
            work, after = base, reads
        else:  # the legacy order's add steps read only the map step before them
            map_name = f"{town}/map/add-{run.name}"
            config = {"relocalize": "the map's config", "run": run.name}
            work = lambda run=run: add(run)  # noqa: E731
            after = (prev_map,) if legacy else (prev_map, record_name)
        steps.append(
            Step(
                map_name,
                config,
                [f"{town}/map"],
                work,
                after=after,
                valid=lambda run=run: run.name in map_runs(),
            )
        )
        prev_map = map_name
        if cfg.discard_images:  # nothing after the run's map step reads its right images
            steps.append(
                Step(
                    f"{town}/discard-right/{run.name}",
                    {"dirs": list(IMAGE_DIRS[1:])},
                    [f"{town}/runs/{run.name}"],
                    lambda run=run: _discard([run], IMAGE_DIRS[1:]),
                    after=(map_name,),
                    valid=lambda run=run: _discarded([run], IMAGE_DIRS[1:]),
                )
            )

    def metrics() -> dict:
        from slamsteer.analysis import evaluate_map

        evaluate_map(map_dir)  # reads the runs' ground truth: a left-only run opens
        return {"metrics": f"{town}/map/metrics.json"}

    steps.append(
        Step(
            f"{town}/map/metrics",
            {"evaluate_map": 1},
            [f"{town}/map/metrics.json"],
            metrics,
            after=(prev_map,),
        )
    )

    def labels() -> dict:
        from slamsteer.labels.config import LabelConfig
        from slamsteer.labels.dataset import build_dataset

        rec.ensure_images(stereo=False)  # the labels read the left images only
        tmp = _fresh_tmp(ds)
        report = build_dataset(map_dir, tmp, LabelConfig(), progress=False)
        _replace_dir(tmp, ds)
        return _dataset_info(report)

    steps.append(
        Step(
            f"{town}/labels",
            {"labels": "LabelConfig defaults"},
            [f"{town}/ds"],
            labels,
            after=(f"{town}/map/metrics",),
            valid=lambda: (ds / "labels.parquet").is_file(),
        )
    )
    if cfg.discard_images:
        steps.append(
            Step(
                f"{town}/discard-images",
                {"dirs": list(IMAGE_DIRS)},
                rel,
                lambda: _discard(rec.runs),
                after=(f"{town}/labels",),
                valid=lambda: _discarded(rec.runs),
            )
        )
    return steps


def plan(cfg: DataConfig, out: Path) -> list[Step]:
    """Every step, in the order they run."""
    steps = oracle_steps(cfg, out)
    for town in cfg.towns:
        steps += town_steps(cfg, out, town)
    for town in oracle_towns(cfg)[1:]:  # after the towns: the studies' first data comes first
        steps += oracle_steps(cfg, out, town)
    return steps


def _record_path(out: Path, step: Step | str) -> Path:
    name = step if isinstance(step, str) else step.name
    return out / "steps" / (name.replace("/", "__") + ".json")


def _read_record(out: Path, step: Step | str) -> dict | None:
    """The record of ``step`` (a Step or a step name) in ``steps/``; None when absent."""
    try:
        return json.loads(_record_path(out, step).read_text())
    except (OSError, ValueError):
        return None


def _step_hash(name: str, config: dict, after: list[str]) -> str:
    return _hash({"name": name, "config": config, "after": after})


def hashes(steps: list[Step]) -> dict[str, str]:
    """Each step's config hash: its name, config and the hashes of the steps it reads."""
    h: dict[str, str] = {}
    for s in steps:
        h[s.name] = _step_hash(s.name, s.config, [h[a] for a in s.after])
    return h


def _is_done(out: Path, step: Step, h: str) -> bool:
    rec = _read_record(out, step)
    if rec is None or rec.get("hash") != h:
        return False
    if step.valid is not None:
        return bool(step.valid())
    return all((out / o).exists() for o in step.outputs)


def _bytes(out: Path, rel: str) -> int:
    p = out / rel
    if p.is_symlink():
        return 0
    if p.is_file():
        return p.stat().st_size
    return folder_bytes(p) if p.is_dir() else 0


def manifest(cfg: DataConfig, out: Path, steps: list[Step]) -> dict:
    """The manifest (layout in the module docstring); the same for the same state on disk."""
    h = hashes(steps)
    rows = []
    for s in steps:
        done = _is_done(out, s, h[s.name])
        rec = _read_record(out, s) if done else None
        rows.append(
            {
                "name": s.name,
                "status": "done" if done else "pending",
                "hash": h[s.name],
                "outputs": s.outputs,
                "bytes": sum(_bytes(out, o) for o in dict.fromkeys(s.outputs)),
                "seconds": rec["seconds"] if rec else None,
                "cpu_s": rec["cpu_s"] if rec else None,
                "finished_utc": rec["finished_utc"] if rec else None,
                "info": rec["info"] if rec else None,
            }
        )
    total = sum(
        _bytes(out, p.name)
        for p in out.iterdir()
        if p.name not in ("manifest.json", ".lock") and not p.name.startswith(".manifest")
    )
    return {
        "format": MANIFEST_FORMAT,
        "config": cfg.model_dump(mode="json"),
        "complete": all(r["status"] == "done" for r in rows),
        "total_bytes": total,
        "datasets": {
            **{oracle_folder(cfg, t): f"{oracle_folder(cfg, t)}/ds" for t in oracle_towns(cfg)},
            **{t: f"{t}/ds" for t in cfg.towns},
        },
        "maps": {t: f"{t}/map" for t in cfg.towns},
        "runs": {t: f"{t}/runs" for t in cfg.towns}
        | {oracle_folder(cfg, t): f"{oracle_folder(cfg, t)}/runs" for t in oracle_towns(cfg)},
        "steps": rows,
    }


def _cpu_s() -> float:
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def run(cfg: DataConfig, out: str | os.PathLike, log: Callable[[str], None] | None = None) -> dict:
    """Run every step not yet done (module docstring); returns the manifest."""
    log = log or (lambda s: print(s, flush=True))
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    lock = open(out / ".lock", "w")  # noqa: SIM115 (held for the whole run)
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise UserError(f"{out}: another eval.studies.data run holds {out / '.lock'}") from None
    try:
        cfg.save(out / "config.yaml")
        steps = plan(cfg, out)
        h = hashes(steps)
        write_json(out / "manifest.json", manifest(cfg, out, steps))
        for k, s in enumerate(steps, 1):
            if _is_done(out, s, h[s.name]):
                log(f"[{k}/{len(steps)}] {s.name}: cached")
                continue
            log(f"[{k}/{len(steps)}] {s.name}: running ({_now()})")
            t0, c0 = time.perf_counter(), _cpu_s()
            info = s.work()
            seconds, cpu = time.perf_counter() - t0, _cpu_s() - c0
            nbytes = sum(_bytes(out, o) for o in dict.fromkeys(s.outputs))
            write_json(
                _record_path(out, s),
                {
                    "name": s.name,
                    "hash": h[s.name],
                    "config": s.config,
                    "seconds": round(seconds, 1),
                    "cpu_s": round(cpu, 1),
                    "bytes_at_finish": nbytes,
                    "finished_utc": _now(),
                    "info": info,
                },
            )
            write_json(out / "manifest.json", manifest(cfg, out, steps))
            log(
                f"[{k}/{len(steps)}] {s.name}: done in {seconds:.0f} s (cpu {cpu:.0f} s), "
                f"outputs {nbytes / 1e9:.2f} GB, load {os.getloadavg()[0]:.1f}"
            )
        m = manifest(cfg, out, steps)
        write_json(out / "manifest.json", m)
        log(f"all {len(steps)} steps done; {out} holds {m['total_bytes'] / 1e9:.2f} GB")
        return m
    finally:
        fcntl.flock(lock, fcntl.LOCK_UN)
        lock.close()


def status(cfg: DataConfig, out: Path) -> dict:
    """The manifest of ``out`` as it stands (nothing runs)."""
    out = Path(out).resolve()
    m = manifest(cfg, out, plan(cfg, out)) if out.is_dir() else {"steps": []}
    for r in m["steps"]:
        t = "" if r["seconds"] is None else f" {r['seconds']:.0f} s"
        print(f"{r['status']:8s} {r['name']}{t} {r['bytes'] / 1e9:.2f} GB")
    return m


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m eval.studies.data", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--out", required=True, type=Path, help="data folder (DIR)")
    ap.add_argument("--quick", action="store_true", help="tiny config (tests)")
    ap.add_argument(
        "--keep-images",
        action="store_true",
        help="keep the 512x512 PNGs of both cameras (a dense fusion or replay world of the runs "
        "needs the right images; the peak disk is then the first order's)",
    )
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--status", action="store_true", help="print the steps' state, run nothing")
    args = ap.parse_args(argv)
    try:
        cfg = DataConfig.quick() if args.quick else DataConfig()
        if args.keep_images:
            cfg = cfg.model_copy(update={"discard_images": False})
        cfg = cfg.with_overrides(args.set)
        if args.status:
            status(cfg, args.out)
        else:
            run(cfg, args.out)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
