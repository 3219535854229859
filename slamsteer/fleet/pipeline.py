"""The fleet runners: per-run tasks on an executor, then the all-runs steps once, in the driver,
from what the tasks wrote (DESIGN.md section 5 formats).

- :func:`relocalize_fleet`: one relocalization task per run into a fixed map (its base run's
  index), then the multi-session graph of the map, the reference choice and one atomic write of
  the map folder. Same files as :func:`slamsteer.mapping.build.relocalize_into_map`, except that
  a run failing for a reason of its own is reported in ``map.json`` (stats.relocalized_runs,
  ``relocalized: false`` and the reason) instead of stopping the call.
- :func:`build_map_fleet`: the base run's VO + loop closure as one task, then as above: same
  files as :func:`slamsteer.mapping.build.build_map`.
- :func:`label_images_fleet`: the per-run image export of ``slamsteer labels``.
- :func:`record_fleet`: one recording task per drive of ``slamsteer record``.
- :func:`densify_fleet`: one depth task per run of ``slamsteer densify`` (stereo, road fill), then
  the TSDF integration of the parts in map order in the driver: the same mesh, byte for byte.

The parts the tasks write go to a staging folder ``.<map>.parts-<pid>-*`` beside the map
(shared storage on a cluster), removed once the map is written. The driver reads them one run
at a time (:mod:`slamsteer.fleet.merge`): its memory does not hold every run's keyframes,
landmarks and graph, only each run's usable poses for the reference choice and a manifest line.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from slamsteer.errors import UserError
from slamsteer.fleet import tasks
from slamsteer.fleet.executor import LocalExecutor, Outcome
from slamsteer.fleet.merge import RunSource, write_merged_map


def _staging(beside: Path) -> Path:
    beside.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{beside.name}.parts-{os.getpid()}-", dir=beside.parent))


def plan_parts(
    taken: Sequence[str], runs: Sequence[Path], outcomes: Sequence[Outcome], parts: Sequence[Path]
):
    """The relocalization parts in the order of ``runs``, named as
    :func:`~slamsteer.mapping.build.add_run` names them after the map's runs ``taken``: the
    :class:`~slamsteer.mapping.build.RunAddition` of every run (a failed task is a refused run
    whose reason is the task's error) and the :class:`~slamsteer.fleet.merge.RunSource` of each
    relocalized one. Reads only the parts' ``part.json``."""
    from slamsteer.mapping.build import RunAddition, unique_run_name

    taken = list(taken)
    additions, sources = [], []
    for path, outcome, part in zip(runs, outcomes, parts):
        name = unique_run_name(Path(path), taken)
        if not outcome.ok:
            reason = f"task failed: {outcome.error}"
            additions.append(RunAddition(name, Path(path).resolve(), False, 0, 0, reason, 0.0))
            continue
        info = tasks.read_part(part)
        if info["relocalized"]:
            taken.append(name)
            sources.append(
                RunSource(name, Path(part) / "run", info["path"], info["layout"], Path(part))
            )
        report = info["report"]
        additions.append(
            RunAddition(
                name=name,
                path=Path(info["path"]),
                relocalized=info["relocalized"],
                frames=info["frames"],
                relocalized_frames=int(report.get("relocalized_frames", 0)),
                reason=str(report.get("reason", "")),
                seconds=info["seconds"],
                report=report,
            )
        )
    return additions, sources


def _relocalize_parts(
    map_dir: Path, taken: Sequence[str], runs: Sequence[Path], config, executor, staging: Path, task
):
    parts = [staging / f"{i:05d}" for i in range(len(runs))]
    calls = [
        (str(map_dir.resolve()), str(Path(r).resolve()), str(p), config)
        for r, p in zip(runs, parts)
    ]
    outcomes = executor.map(task, calls, [str(r) for r in runs])
    return plan_parts(taken, runs, outcomes, parts)


def _open_manifest(map_dir: Path, config):
    """``(map, its manifest's runs, config)`` of a map folder, the map without its runs' arrays
    (:func:`~slamsteer.mapping.store.load_map` with ``runs=[]``); ``config``: the map's own
    ``config.yaml`` when None."""
    from slamsteer.mapping.config import MapConfig
    from slamsteer.mapping.store import load_map

    m = load_map(map_dir, runs=[])
    entries = json.loads((map_dir / "map.json").read_text())["runs"]
    if config is None:
        cfg_path = map_dir / "config.yaml"
        config = MapConfig.load(cfg_path) if cfg_path.is_file() else MapConfig()
    return m, entries, config


def _check_runs(runs: Sequence[str | os.PathLike], what: str) -> list[Path]:
    paths = [Path(p) for p in runs]
    if not paths:
        raise UserError(f"{what}: give a run folder")
    if len({p.resolve() for p in paths}) != len(paths):
        raise UserError(f"{what}: a run folder is given twice")
    missing = [p for p in paths if not p.is_dir()]
    if missing:
        raise UserError(f"{missing[0]}: no such run folder")
    return paths


def relocalize_fleet(
    map_dir: str | os.PathLike,
    runs: Sequence[str | os.PathLike],
    config=None,
    executor=None,
    task: Callable = tasks.relocalize_task,
):
    """Add runs to a map folder as :func:`~slamsteer.mapping.build.relocalize_into_map` does,
    with one ``task`` per run on ``executor`` (default :class:`LocalExecutor`); the map is
    written once, atomically, after all tasks, streamed run by run
    (:func:`~slamsteer.fleet.merge.write_merged_map`: the driver never holds every run).
    Returns the RunAdditions, in the order of ``runs``."""
    executor = executor or LocalExecutor()
    map_dir = Path(map_dir)
    paths = _check_runs(runs, "relocalize")
    m, entries, config = _open_manifest(map_dir, config)
    held = {Path(e["path"]).resolve() for e in entries}
    for path in paths:
        if path.resolve() in held:
            raise UserError(f"{path}: this run is already in the map {map_dir}")
    staging = _staging(map_dir)
    try:
        taken = [e["name"] for e in entries]
        additions, added = _relocalize_parts(map_dir, taken, paths, config, executor, staging, task)
        write_merged_map(m, map_dir, map_dir, entries, added, additions, config, reread_graph=True)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return additions


def build_map_fleet(
    runs: Sequence[str | os.PathLike],
    out: str | os.PathLike,
    config=None,
    executor=None,
    task: Callable = tasks.relocalize_task,
):
    """:func:`~slamsteer.mapping.build.build_map` with tasks: the first run's map as one task
    (:func:`~slamsteer.fleet.tasks.map_base_task`), every other run relocalized into it as a
    task each, then the reference choice and one atomic write of ``out``. Returns the
    :class:`~slamsteer.mapping.build.BuildReport` (its timings: the driver's wall-clock)."""
    from slamsteer.io.sequence import open_sequence
    from slamsteer.mapping.build import BuildReport
    from slamsteer.mapping.config import MapConfig
    from slamsteer.mapping.posegraph import OptimizationReport
    from slamsteer.mapping.store import MapStats, check_map_destination

    config = config or MapConfig()
    executor = executor or LocalExecutor()
    paths = _check_runs(runs, "build-map")
    out = check_map_destination(out)
    t0 = time.perf_counter()
    sequence = open_sequence(paths[0])
    if len(sequence) < 2:
        raise UserError(f"{paths[0]}: {len(sequence)} frame(s); a map needs at least 2")
    for other in paths[1:]:  # refuse a bad camera before hours of work, as build_map does
        if not open_sequence(other).calib.same_camera(sequence.calib):
            raise UserError(
                f"{other}: camera differs from the first run's ({paths[0]}); "
                "a map serves one camera rig"
            )
    staging = _staging(out)
    try:
        base_dir = staging / "base"
        (base,) = executor.map(
            tasks.map_base_task, [(str(paths[0].resolve()), str(base_dir), config)], [paths[0]]
        )
        if not base.ok:
            raise UserError(f"{paths[0]}: the base run's map failed ({base.error})")
        m, entries, _ = _open_manifest(base_dir, config)
        additions, added = [], []
        if len(paths) > 1:
            t1 = time.perf_counter()
            taken = [e["name"] for e in entries]
            additions, added = _relocalize_parts(
                base_dir, taken, paths[1:], config, executor, staging, task
            )
            m.stats["timings_s"]["relocalize"] = time.perf_counter() - t1
        timings = m.stats["timings_s"]
        timings["total_before_write"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        # the base map's graph.g2o was written from its solved graph: its lines are copied
        write_merged_map(m, out, base_dir, entries, added, additions, config, reread_graph=False)
        timings["write"] = time.perf_counter() - t1
        timings["total"] = time.perf_counter() - t0
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    stats = MapStats.from_stats(m.stats)
    return BuildReport(
        out=out,
        map=m,
        frames=stats.frames,
        keyframes=stats.keyframes,
        landmarks=stats.landmarks,
        loop_candidates=stats.loop_candidates,
        loops_accepted=stats.loops_accepted,
        loops_kept=stats.loops_kept,
        lost_frames=stats.lost_frames,
        optimization=OptimizationReport(**m.stats["graph"]),
        timings_s=timings,
        additions=additions,
    )


def label_images_fleet(executor) -> Callable:
    """An ``images_writer`` for :func:`slamsteer.labels.dataset.build_dataset` that writes each
    run's images as one task on ``executor``; a failed run is a UserError (a dataset is
    written whole or not at all)."""

    def write(jobs: dict, out_dir: Path, config, progress: bool) -> dict[str, list[str]]:
        names = list(jobs)
        calls = [(n, str(jobs[n][0]), jobs[n][1], str(out_dir), config) for n in names]
        outcomes = executor.map(tasks.label_images_task, calls, names)
        failed = [o for o in outcomes if not o.ok]
        if failed:
            raise UserError(f"labels: images of run {failed[0].name} failed ({failed[0].error})")
        return {o.name: o.value for o in outcomes}

    return write


def record_fleet(config, out: str | os.PathLike, executor, overwrite: bool = False):
    """``slamsteer record`` with one task per drive: the folders are checked (and refused or
    removed) first, as :func:`slamsteer.sim.record.record` does, then each drive is recorded
    by a task holding its folder's lock. Returns one result dict per drive, failures with an
    ``error``."""
    from slamsteer.sim.record import prepare_record

    prepare_record(config, Path(out), overwrite=overwrite)
    calls = [(config, str(out), i) for i in range(config.runs)]
    names = [f"run {i}" for i in range(config.runs)]
    outcomes = executor.map(tasks.record_task, calls, names)
    return [o.value if o.ok else {"error": o.error, "name": o.name} for o in outcomes]


def densify_fleet(
    map_dir: str | os.PathLike,
    config=None,
    executor=None,
    progress: bool = False,
    task: Callable = tasks.dense_depth_task,
):
    """:func:`slamsteer.mapping.dense.densify` with the per-run depth step (stereo matching, road
    fill, backdrop sums: no grid) as one ``task`` (:func:`tasks.dense_depth_task`) per run on
    ``executor`` (default :class:`LocalExecutor`), each writing its run's depths to a staging
    folder beside the map; the driver then integrates them into one grid in map order, holding
    the grid and one keyframe at a time: the same files as ``densify``. A run whose task fails
    is a UserError naming it (the mesh needs every run), with nothing written. Returns the
    DenseReport."""
    from slamsteer.mapping.dense import DenseConfig, densify

    executor = executor or LocalExecutor()
    config = config or DenseConfig()
    map_dir = Path(map_dir)
    if not (map_dir / "map.json").is_file():
        raise UserError(f"{map_dir}: not a map folder (no map.json)")
    names = [e["name"] for e in json.loads((map_dir / "map.json").read_text())["runs"]]
    staging = _staging(map_dir)
    try:
        parts = {name: staging / name for name in names}
        calls = [(str(map_dir), name, str(parts[name]), config) for name in names]
        outcomes = executor.map(task, calls, names)
        failed = [o for o in outcomes if not o.ok]
        if failed:
            raise UserError(
                f"densify {map_dir}: the depth task failed for "
                + "; ".join(f"{o.name}: {o.error}" for o in failed)
            )
        return densify(map_dir, config, progress=progress, parts=parts)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
