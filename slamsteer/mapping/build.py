"""``slamsteer build-map``: stereo VO -> loop detection -> GTSAM pose graph -> map folder.

The runner owns the I/O; the steps are small functions so the multi-session build (other runs
relocalized into this map) can reuse them: :func:`map_run` turns one run's
:class:`~slamsteer.vo.types.VOResult` into a loop-closed :class:`~slamsteer.mapping.store.RunMap`,
keyed in the graph by its run index.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from slamsteer.errors import UserError
from slamsteer.geometry import invert
from slamsteer.io.sequence import open_sequence
from slamsteer.mapping.config import MapConfig
from slamsteer.mapping.loops import LoopSearch, detect_loops, loop_covariance
from slamsteer.mapping.posegraph import (
    MapGraph,
    NoiseModels,
    OptimizationReport,
    build_graph,
    edges_across_losses,
    frame_poses,
    ground_factors,
    initial_values,
    keyframe_poses,
    optimize,
    read_map_g2o,
)
from slamsteer.mapping.store import (
    Map,
    MapLoop,
    MapStats,
    RelocalizedRunSummary,
    RunMap,
    check_map_destination,
    frame_status_counts,
    save_map,
)
from slamsteer.vo.types import TrackStatus, VOResult

if TYPE_CHECKING:  # the logger's module is imported only by whoever makes one
    from slamsteer.view import Logger

#: A loop whose whitened residual after optimisation is below this (sigmas) counts as kept.
LOOP_KEPT_SIGMA = 3.0


@dataclass
class BuildReport:
    """What one build did and measured (seconds are wall-clock on this machine)."""

    out: Path
    map: Map
    frames: int
    keyframes: int
    landmarks: int
    loop_candidates: int
    loops_accepted: int
    loops_kept: int
    lost_frames: int
    optimization: OptimizationReport
    timings_s: dict[str, float] = field(default_factory=dict)
    rerun: Path | None = None
    additions: list = field(default_factory=list)

    @property
    def fps(self) -> float:
        total = self.timings_s.get("total", 0.0)
        return self.frames / total if total > 0 else float("nan")

    def as_dict(self) -> dict:
        return {
            "frames": self.frames,
            "keyframes": self.keyframes,
            "landmarks": self.landmarks,
            "loop_candidates": self.loop_candidates,
            "loops_accepted": self.loops_accepted,
            "loops_kept": self.loops_kept,
            "lost_frames": self.lost_frames,
            "fps": self.fps,
            "timings_s": self.timings_s,
            "graph": self.optimization.as_dict(),
        }


def correct_landmarks(vo: VOResult, world_from_kf: dict[int, np.ndarray]) -> np.ndarray:
    """Move each landmark (M, 3) rigidly with the first keyframe that observes it:
    ``world_from_kf_optimised @ inv(world_from_kf_vo) @ p``. Landmarks no keyframe observes keep
    their VO position."""
    points = np.asarray(vo.landmarks_world, np.float64).reshape(-1, 3).copy()
    anchor = np.full(len(points), -1, np.int64)
    for kf in vo.keyframes:
        ids = np.asarray(kf.landmark_ids, np.int64)
        ids = ids[(ids >= 0) & (ids < len(points))]
        fresh = ids[anchor[ids] < 0]
        anchor[fresh] = kf.id
    vo_pose = {kf.id: kf.world_from_cam for kf in vo.keyframes}
    for kf_id in np.unique(anchor[anchor >= 0]):
        sel = anchor == kf_id
        correction = world_from_kf[int(kf_id)] @ invert(vo_pose[int(kf_id)])
        points[sel] = points[sel] @ correction[:3, :3].T + correction[:3, 3]
    return points


@dataclass
class RunMapping:
    """One run mapped: the RunMap, its loops, the graph pieces and the optimiser's report."""

    run: RunMap
    loops: LoopSearch
    map_loops: list[MapLoop]
    graph: object
    values: object
    report: OptimizationReport


def map_run(
    name: str,
    path: Path,
    vo: VOResult,
    sequence,
    config: MapConfig,
    run_index: int = 0,
    progress: bool = True,
    timings: dict[str, float] | None = None,
) -> RunMapping:
    """Loop-close one run: detect loops among its keyframes, optimise its pose graph (prior on
    its first keyframe, keys of ``run_index``), attach every frame to its optimised keyframe and
    move the landmarks with their keyframes. Poses end up in this run's VO frame, its first left
    camera: the map frame when this run is the map's base run."""
    timings = {} if timings is None else timings
    if not vo.keyframes:
        raise UserError(f"{path}: visual odometry produced no keyframe (no stereo features?)")
    t0 = time.perf_counter()
    status = [f.status.value for f in vo.frames]
    across_losses = edges_across_losses(vo.edges, vo.keyframes, status)
    search = detect_loops(
        vo.keyframes,
        sequence.calib,
        config.loops,
        loop_covariance(config.graph.loop_sigma_rot_rad, config.graph.loop_sigma_trans_m),
        progress=progress,
        restarts={b for _, b in across_losses},
    )
    timings["loops"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    noise = NoiseModels.from_config(config.graph)
    graph = build_graph(
        list(vo.edges) + search.edges,
        noise,
        prior_keyframe=vo.keyframes[0],
        run_index=run_index,
        robust_edges=across_losses,
    )
    first_loop = 1 + len(vo.edges)  # after the prior and the odometry factors
    loop_factors = range(first_loop, first_loop + len(search.edges))
    ground = ground_factors(vo.keyframes, config.graph.ground, run_index)  # road planes
    graph.push_back(ground.graph)
    initial = initial_values(vo.keyframes, run_index)
    initial.insert(ground.values)
    values, report = optimize(graph, initial, config.graph, loop_factors)
    world_from_kf = keyframe_poses(values, [kf.id for kf in vo.keyframes], run_index)
    timings["graph"] = time.perf_counter() - t0

    checks = {(c.old, c.new): c for c in search.checks if c.accepted}
    map_loops = []
    for edge, residual in zip(search.edges, report.loop_whitened_residuals):
        c = checks[(edge.a, edge.b)]
        map_loops.append(
            MapLoop(
                name,
                edge.a,
                name,
                edge.b,
                edge.a_from_b,
                edge.covariance,
                c.inliers,
                c.matches,
                c.score,
                residual,
            )
        )

    run = run_map_from_vo(
        name,
        path,
        vo,
        sequence,
        frame_poses(vo.frames, world_from_kf),
        world_from_kf,
        status=[f.status.value for f in vo.frames],
        inliers=[f.inliers for f in vo.frames],
    )
    return RunMapping(run, search, map_loops, graph, values, report)


def unique_run_name(path: Path, taken: Sequence[str]) -> str:
    """The map name of a run: its folder's name, prefixed by the parent folder's name when
    another run of the map already has that name (``wet/run_000`` -> ``wet-run_000``)."""
    path = Path(path).resolve()
    name = path.name
    if name in taken:
        name = f"{path.parent.name}-{path.name}"
    k = 2
    base = name
    while name in taken:
        name, k = f"{base}-{k}", k + 1
    return name


def relocalized_run(name: str, path: Path, vo: VOResult, sequence, merged) -> RunMap:
    """A :class:`RunMap` of a run placed in the map by the multi-session graph (``merged``: a
    :class:`~slamsteer.mapping.multisession.MultiSessionResult` with ``relocalized`` True).
    Keyframes and landmarks move with their frames into the map frame; frames the run's VO lost
    and no relocalization fixed stay marked ``lost``."""
    poses = np.asarray(merged.world_from_cam, np.float64)
    by_index = {f.index: i for i, f in enumerate(vo.frames)}
    world_from_kf = {kf.id: poses[by_index[kf.frame_index]] for kf in vo.keyframes}
    status = [
        TrackStatus.LOST.value
        if (f.status == TrackStatus.LOST and s != TrackStatus.RELOCALIZED)
        else s.value
        for f, s in zip(vo.frames, merged.statuses)
    ]
    return run_map_from_vo(name, path, vo, sequence, poses, world_from_kf, status, merged.inliers)


def run_map_from_vo(
    name: str,
    path: Path,
    vo: VOResult,
    sequence,
    world_from_cam: np.ndarray,
    world_from_kf: dict[int, np.ndarray],
    status,
    inliers,
) -> RunMap:
    """The :class:`RunMap` of a run's VO once its frames have map poses ``world_from_cam``
    (N, 4, 4) and its keyframes ``world_from_kf`` (id -> 4x4): keyframes and landmarks move
    rigidly with their keyframes; ``status`` (N,) strings and ``inliers`` (N,) per frame.
    Pose arrays are kept in C order (GTSAM gives Fortran-ordered matrices), as a map read back
    from its files has them: what is computed from a map then does not depend on whether it was
    built in this process or read (``slamsteer.fleet`` merges maps from files)."""
    left_paths = sequence.left_paths
    return RunMap(
        name=name,
        path=Path(path).resolve(),
        timestamps=np.array([f.timestamp for f in vo.frames], np.float64),
        world_from_cam=np.ascontiguousarray(world_from_cam, np.float64),
        vo_world_from_cam=np.array([f.world_from_cam for f in vo.frames], np.float64).reshape(
            -1, 4, 4
        ),
        status=np.array(status, dtype=str),
        inliers=np.asarray(inliers, np.int64),
        frame_keyframe=np.array([f.keyframe_id for f in vo.frames], np.int64),
        kf_from_cam=np.array([f.kf_from_cam for f in vo.frames], np.float64).reshape(-1, 4, 4),
        image_names=[
            str(Path(left_paths[f.index]).relative_to(sequence.path))
            if f.index < len(left_paths)
            else f"{f.index:06d}"
            for f in vo.frames
        ],
        keyframes=[
            dataclasses.replace(kf, world_from_cam=np.ascontiguousarray(world_from_kf[kf.id]))
            for kf in vo.keyframes
        ],
        edges=list(vo.edges),
        landmarks_world=correct_landmarks(vo, world_from_kf),
        landmark_descriptors=np.asarray(vo.landmark_descriptors, np.uint8).reshape(-1, 32),
        layout=sequence.layout,
    )


@dataclass
class RunAddition:
    """What relocalizing one run into a map gave: ``relocalized`` False means the run was not
    merged (``reason`` says why); ``report`` holds the relocalization and graph numbers."""

    name: str
    path: Path
    relocalized: bool
    frames: int
    relocalized_frames: int
    reason: str
    seconds: float
    report: dict = field(default_factory=dict)

    @property
    def share(self) -> float:
        return self.relocalized_frames / self.frames if self.frames else 0.0


@dataclass
class PlacedRun:
    """One run relocalized against a map's index but not merged into a map yet: its opened
    ``sequence``, its ``vo`` (:class:`VOResult`), ``merged`` (a
    :class:`~slamsteer.mapping.multisession.MultiSessionResult`, poses in the map frame when
    ``merged.relocalized``)."""

    path: Path
    sequence: object
    vo: VOResult
    merged: object

    def run_map(self, name: str) -> RunMap:
        """The run's :class:`RunMap` named ``name`` (only when ``merged.relocalized``)."""
        return relocalized_run(name, self.path, self.vo, self.sequence, self.merged)


def place_run(
    calib,
    path: str | os.PathLike,
    config: MapConfig,
    map_index,
    progress: bool = True,
    sequence=None,
) -> PlacedRun:
    """The per-run part of :func:`add_run`, which reads nothing of the map but its camera
    ``calib`` and ``map_index`` (the base run's keyframes): the run's own VO, PnP-RANSAC against
    the index, the multi-session GTSAM graph. A run whose camera differs from the map's is
    refused (UserError)."""
    from slamsteer.mapping.multisession import merge_run
    from slamsteer.vo.odometry import run_odometry

    path = Path(path)
    sequence = sequence if sequence is not None else open_sequence(path)
    if not sequence.calib.same_camera(calib):
        raise UserError(
            f"{path}: camera differs from the map's "
            f"(fx {sequence.calib.fx:.3f} vs {calib.fx:.3f}, "
            f"baseline {sequence.calib.baseline:.4f} vs {calib.baseline:.4f} m, "
            f"{sequence.calib.width}x{sequence.calib.height} vs {calib.width}x{calib.height}); "
            "a map serves one camera rig"
        )
    vo = run_odometry(sequence, config.vo, progress=progress)
    _, merged = merge_run(
        map_index,
        vo,
        sequence.calib,
        sequence,
        config.relocalize,
        config.multisession,
        progress=progress,
    )
    return PlacedRun(path, sequence, vo, merged)


def run_addition(path: Path, name: str, merged, frames: int, seconds: float) -> RunAddition:
    """The :class:`RunAddition` of run ``path`` named ``name`` from its multi-session result."""
    report = dict(merged.report)
    return RunAddition(
        name=name,
        path=Path(path).resolve(),
        relocalized=merged.relocalized,
        frames=frames,
        relocalized_frames=int(report.get("relocalized_frames", 0)),
        reason=str(report.get("reason", "")),
        seconds=seconds,
        report=report,
    )


def add_run(
    m: Map,
    path: str | os.PathLike,
    config: MapConfig,
    map_index=None,
    progress: bool = True,
    sequence=None,
) -> RunAddition:
    """Relocalize run ``path`` into map ``m`` (in place): its own VO, PnP-RANSAC against the
    base run's keyframes, the multi-session GTSAM graph (:func:`place_run`). A run whose camera
    differs from the map's is refused (UserError); a run that does not relocalize is reported,
    not merged. ``sequence``: the run already opened (``open_sequence(path)`` otherwise)."""
    from slamsteer.mapping.map_index import map_index_from_map

    path = Path(path)
    t0 = time.perf_counter()
    if map_index is None:
        map_index = map_index_from_map(m, config.relocalize, runs=[m.base_run])
    placed = place_run(m.calib, path, config, map_index, progress, sequence)
    name = unique_run_name(path, list(m.runs))
    if placed.merged.relocalized:
        m.runs[name] = placed.run_map(name)
        add_multisession_graph(m, name, placed.merged, config.multisession.key_char)
    return run_addition(path, name, placed.merged, len(placed.vo.frames), time.perf_counter() - t0)


def add_multisession_graph(m: Map, name: str, merged, key_char: str) -> None:
    """Append the multi-session graph that placed run ``name`` (``merged``, a relocalized
    :class:`~slamsteer.mapping.multisession.MultiSessionResult`) to the map's joint graph, its
    frames keyed :func:`~slamsteer.mapping.posegraph.frame_key` of the run's index."""
    if m.graph is None:
        m.graph = MapGraph()
    add_run_graph(m.graph, m.run_index(name), merged.graph, merged.world_from_cam, key_char)


def add_run_graph(
    graph: MapGraph, index: int, run_graph, world_from_cam: np.ndarray, key_char: str
) -> None:
    """Append a run's multi-session graph ``run_graph`` (keys ``gtsam.symbol(key_char, frame)``,
    solved at the frames' ``world_from_cam`` (N, 4, 4), map frame) to ``graph`` as run ``index``
    of the map (keys :func:`~slamsteer.mapping.posegraph.frame_key`)."""
    import gtsam

    from slamsteer.mapping.posegraph import frame_key

    values, rekey = gtsam.Values(), {}
    for i, pose in enumerate(np.asarray(world_from_cam, np.float64)):
        key = gtsam.symbol(key_char, i)
        values.insert(key, gtsam.Pose3(pose))
        rekey[key] = frame_key(i, index)
    graph.add_solved(run_graph, values, rekey)


def usable_poses(run: RunMap) -> np.ndarray:
    """The poses ``world_from_cam`` (K, 4, 4) of a run's frames that the reference choice uses:
    not lost, finite (a copy)."""
    keep = np.array([s != TrackStatus.LOST.value for s in run.status], bool).reshape(-1)
    keep &= np.isfinite(run.world_from_cam).all(axis=(1, 2))
    return run.world_from_cam[keep]


def reference_choice(usable: dict[str, np.ndarray], base_run: str, **screen) -> tuple[str, dict]:
    """The centermost of two or more runs (their :func:`usable_poses`, map order) and
    ``reference.json``'s table behind the choice. ``screen``: keywords of
    :func:`slamsteer.mapping.reference.choose_reference` (a benchmark's ``exhaustive_max_runs``)."""
    from slamsteer.mapping.reference import choose_reference

    name, table = choose_reference(usable, **screen)
    return name, {
        "reference_run": name,
        "summed_lateral_distance_m": table.get("sum_m", {}),
        "method": "centermost run: smallest sum of mean lateral distances to the runs it lies "
        "alongside",
        "base_run": base_run,
        "table": table,
    }


def choose_map_reference(m: Map) -> None:
    """Set the map's reference run to the centermost of its runs (DESIGN.md section 3: the
    smallest summed lateral distance to all others) and record the table as ``reference.json``."""
    if len(m.runs) < 2:
        m.reference_choice = {}
        return
    usable = {name: usable_poses(run) for name, run in m.runs.items()}
    m.reference_run, m.reference_choice = reference_choice(usable, m.base_run)


def build_map(
    runs: Sequence[str | os.PathLike],
    out: str | os.PathLike,
    config: MapConfig | None = None,
    progress: bool = True,
    logger: Logger | None = None,
) -> BuildReport:
    """Build a map from run folders (any layout :func:`open_sequence` reads) into ``out``.

    The first run is the base: VO, loop detection and its pose graph make the map (its first
    left camera is the map frame). Every other run is relocalized into it (:func:`add_run`); the
    centermost run becomes the reference. The map folder is written atomically (see
    :mod:`slamsteer.mapping.store`); ``logger`` (a :class:`slamsteer.view.Logger`, the no-op one
    by default) receives the map once it is written. Ground truth is not read here:
    :func:`slamsteer.analysis.evaluate_map` writes ``metrics.json`` afterwards.
    """
    config = config or MapConfig()
    paths = [Path(p) for p in runs]
    if not paths:
        raise UserError("build-map: give a run folder")
    if len({p.resolve() for p in paths}) != len(paths):
        raise UserError("build-map: a run folder is given twice")
    path = paths[0]
    check_map_destination(out)
    t_start = time.perf_counter()
    sequence = open_sequence(path)
    if len(sequence) < 2:
        raise UserError(f"{path}: {len(sequence)} frame(s); a map needs at least 2")
    others = {other: open_sequence(other) for other in paths[1:]}
    for other, seq in others.items():  # refuse a bad run before hours of work
        if not seq.calib.same_camera(sequence.calib):
            raise UserError(
                f"{other}: camera differs from the first run's ({path}); "
                "a map serves one camera rig"
            )
    from slamsteer.vo.odometry import run_odometry

    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    vo = run_odometry(sequence, config.vo, progress=progress)
    timings["vo"] = time.perf_counter() - t0
    mapped = map_run(sequence.name, path, vo, sequence, config, 0, progress, timings)
    run = mapped.run

    lost = frame_status_counts(run)[TrackStatus.LOST.value]
    kept = sum(1 for lp in mapped.map_loops if lp.residual_sigma < LOOP_KEPT_SIGMA)
    m = Map(
        calib=sequence.calib,
        runs={run.name: run},
        reference_run=run.name,
        base_run=run.name,
        loops=mapped.map_loops,
        vocabulary_words=None if mapped.loops.vocabulary is None else mapped.loops.vocabulary.words,
        stats={
            **MapStats(
                frames=run.frames,
                keyframes=len(run.keyframes),
                landmarks=len(run.landmarks_world),
                loop_candidates=mapped.loops.candidates,
                loops_accepted=mapped.loops.accepted,
                loops_kept=kept,
                lost_frames=lost,
            ).as_stats(),
            "graph": mapped.report.as_dict(),
            "vo": {k: v for k, v in vo.stats.items() if k != "timing_s"},
        },
    )
    m.graph = MapGraph()
    m.graph.add_solved(mapped.graph, mapped.values)
    additions = []
    if len(paths) > 1:
        from slamsteer.mapping.map_index import map_index_from_map

        t0 = time.perf_counter()
        index = map_index_from_map(m, config.relocalize, runs=[run.name])
        for other, seq in others.items():
            added = add_run(m, other, config, index, progress, sequence=seq)
            additions.append(added)
        timings["relocalize"] = time.perf_counter() - t0
        choose_map_reference(m)
    m.stats["relocalized_runs"] = {a.name: relocalization_summary(a) for a in additions}
    timings["total_before_write"] = time.perf_counter() - t_start
    m.stats["timings_s"] = dict(timings)
    t0 = time.perf_counter()
    out = save_map(m, out, config, config.colmap_format)
    timings["write"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    if logger is not None and logger.enabled:
        t0 = time.perf_counter()
        logger.log_map(out, m)
        timings["rerun"] = time.perf_counter() - t0
    return BuildReport(
        out=Path(out),
        map=m,
        frames=run.frames,
        keyframes=len(run.keyframes),
        landmarks=len(run.landmarks_world),
        loop_candidates=mapped.loops.candidates,
        loops_accepted=mapped.loops.accepted,
        loops_kept=kept,
        lost_frames=lost,
        optimization=mapped.report,
        timings_s=timings,
        rerun=getattr(logger, "target", None),
        additions=additions,
    )


def relocalization_summary(added: RunAddition) -> dict:
    """The manifest's line about one relocalized (or refused) run (:class:`RelocalizedRunSummary`
    as a dict)."""
    return dataclasses.asdict(
        RelocalizedRunSummary(
            path=str(added.path),
            relocalized=added.relocalized,
            frames=added.frames,
            relocalized_frames=added.relocalized_frames,
            share=added.share,
            reason=added.reason,
            seconds=added.seconds,
            fps=added.frames / added.seconds if added.seconds > 0 else float("nan"),
        )
    )


def open_map_for_update(
    map_dir: str | os.PathLike, config: MapConfig | None = None
) -> tuple[Map, MapConfig]:
    """Load a map folder to add runs to: the map with its solved graph (``graph.g2o``) and the
    config (``config`` or, when None, the map's own ``config.yaml``)."""
    from slamsteer.mapping.store import load_map

    map_dir = Path(map_dir)
    m = load_map(map_dir)
    if (map_dir / "graph.g2o").is_file():
        m.graph = read_map_g2o(map_dir / "graph.g2o")
    if config is None:
        cfg_path = map_dir / "config.yaml"
        config = MapConfig.load(cfg_path) if cfg_path.is_file() else MapConfig()
    return m, config


def refuse_runs_in_map(m: Map, map_dir: str | os.PathLike, runs: Sequence) -> None:
    """UserError when one of ``runs`` (folders) is already a run of map ``m``."""
    for path in runs:
        resolved = Path(path).resolve()
        if any(Path(r.path).resolve() == resolved for r in m.runs.values()):
            raise UserError(f"{path}: this run is already in the map {map_dir}")


def finish_map_update(
    m: Map, map_dir: str | os.PathLike, config: MapConfig, additions: Sequence[RunAddition]
) -> None:
    """After runs were added to ``m``: re-choose the reference, record the additions in the
    stats, drop the stale metrics and write the map folder back atomically, once."""
    choose_map_reference(m)
    summary = dict(m.stats.get("relocalized_runs", {}))
    summary.update({a.name: relocalization_summary(a) for a in additions})
    m.stats["relocalized_runs"] = summary
    m.metrics = {}  # the map changed: slamsteer.analysis.evaluate_map writes metrics.json anew
    save_map(m, map_dir, config, colmap_format=config.colmap_format)


def relocalize_into_map(
    map_dir: str | os.PathLike,
    runs: Sequence[str | os.PathLike],
    config: MapConfig | None = None,
    progress: bool = True,
) -> list[RunAddition]:
    """Add runs to an existing map folder: relocalize each, re-choose the reference, and write
    the map back atomically (an interrupted call leaves the old map intact), without
    ``metrics.json`` (:func:`slamsteer.analysis.evaluate_map` writes it anew). ``config``
    defaults to the map's own ``config.yaml``. :func:`slamsteer.fleet.relocalize_fleet` does
    the same with one task per run."""
    from slamsteer.mapping.map_index import map_index_from_map

    m, config = open_map_for_update(map_dir, config)
    index = map_index_from_map(m, config.relocalize, runs=[m.base_run])
    additions = []
    for path in runs:
        refuse_runs_in_map(m, map_dir, [path])
        additions.append(add_run(m, path, config, index, progress))
    finish_map_update(m, map_dir, config, additions)
    return additions
