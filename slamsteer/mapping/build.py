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

import numpy as np

from slamsteer.errors import UserError
from slamsteer.geometry import invert
from slamsteer.io.sequence import open_sequence
from slamsteer.mapping.config import MapConfig
from slamsteer.mapping.loops import LoopSearch, detect_loops, loop_covariance
from slamsteer.mapping.posegraph import (
    NoiseModels,
    OptimizationReport,
    build_graph,
    edges_across_losses,
    frame_poses,
    initial_values,
    keyframe_poses,
    optimize,
)
from slamsteer.mapping.store import (
    Map,
    MapLoop,
    RunMap,
    check_map_destination,
    frame_status_counts,
    save_map,
)
from slamsteer.vo.types import VOResult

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
    metrics: dict = field(default_factory=dict)
    rerun: Path | None = None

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
    move the landmarks with their keyframes. Poses end up in the map frame (this run's VO frame)."""
    timings = {} if timings is None else timings
    if not vo.keyframes:
        raise UserError(f"{path}: visual odometry produced no keyframe (no stereo features?)")
    t0 = time.perf_counter()
    search = detect_loops(
        vo.keyframes,
        sequence.calib,
        config.loops,
        loop_covariance(config.graph.loop_sigma_rot_rad, config.graph.loop_sigma_trans_m),
        progress=progress,
    )
    timings["loops"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    noise = NoiseModels.from_config(config.graph)
    status = [f.status.value for f in vo.frames]
    graph = build_graph(
        list(vo.edges) + search.edges,
        noise,
        prior_keyframe=vo.keyframes[0],
        run_index=run_index,
        robust_edges=edges_across_losses(vo.edges, vo.keyframes, status),
    )
    first_loop = 1 + len(vo.edges)  # after the prior and the odometry factors
    loop_factors = range(first_loop, first_loop + len(search.edges))
    values, report = optimize(
        graph, initial_values(vo.keyframes, run_index), config.graph, loop_factors
    )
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

    n = len(vo.frames)
    left_paths = getattr(sequence, "left_paths", None)
    image_names = (
        [str(Path(p).relative_to(sequence.path)) for p in left_paths]
        if left_paths
        else [f"{i:06d}" for i in range(n)]
    )
    run = RunMap(
        name=name,
        path=Path(path).resolve(),
        timestamps=np.array([f.timestamp for f in vo.frames], np.float64),
        world_from_cam=frame_poses(vo.frames, world_from_kf),
        vo_world_from_cam=np.array([f.world_from_cam for f in vo.frames], np.float64).reshape(
            -1, 4, 4
        ),
        status=np.array([f.status.value for f in vo.frames], dtype=str),
        inliers=np.array([f.inliers for f in vo.frames], np.int64),
        frame_keyframe=np.array([f.keyframe_id for f in vo.frames], np.int64),
        kf_from_cam=np.array([f.kf_from_cam for f in vo.frames], np.float64).reshape(-1, 4, 4),
        image_names=[
            image_names[f.index] if f.index < len(image_names) else f"{f.index:06d}"
            for f in vo.frames
        ],
        keyframes=[
            dataclasses.replace(kf, world_from_cam=world_from_kf[kf.id]) for kf in vo.keyframes
        ],
        edges=list(vo.edges),
        landmarks_world=correct_landmarks(vo, world_from_kf),
        landmark_descriptors=np.asarray(vo.landmark_descriptors, np.uint8).reshape(-1, 32),
        layout=getattr(sequence, "layout", ""),
    )
    return RunMapping(run, search, map_loops, graph, values, report)


def run_metrics(gt_world_from_cam: np.ndarray | None, run: RunMap) -> dict:
    """``trajectory_metrics`` of the VO-only and the loop-closed trajectories against ground
    truth (empty without ground truth)."""
    if gt_world_from_cam is None:
        return {}
    from slamsteer.metrics import trajectory_metrics

    return {
        "run": run.name,
        "vo": trajectory_metrics(gt_world_from_cam, run.vo_world_from_cam),
        "loop_closed": trajectory_metrics(gt_world_from_cam, run.world_from_cam),
    }


def build_map(
    runs: Sequence[str | os.PathLike],
    out: str | os.PathLike,
    config: MapConfig | None = None,
    rerun: str | os.PathLike | None = None,
    progress: bool = True,
) -> BuildReport:
    """Build a map from one run folder (any layout :func:`open_sequence` reads) into ``out``.

    Runs VO, loop detection and the pose graph, then writes the map folder atomically (see
    :mod:`slamsteer.mapping.store`); with ``rerun`` also a ``.rrd`` recording.
    """
    config = config or MapConfig()
    paths = [Path(p) for p in runs]
    if not paths:
        raise UserError("build-map: give a run folder")
    if len(paths) > 1:
        raise UserError(
            f"build-map: {len(paths)} runs given; a map is built from one run here "
            "(other runs are added by relocalization)"
        )
    path = paths[0]
    check_map_destination(out)
    t_start = time.perf_counter()
    sequence = open_sequence(path)
    if len(sequence) < 2:
        raise UserError(f"{path}: {len(sequence)} frame(s); a map needs at least 2")
    from slamsteer.vo.odometry import run_odometry

    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    vo = run_odometry(sequence, config.vo, progress=progress)
    timings["vo"] = time.perf_counter() - t0
    mapped = map_run(sequence.name, path, vo, sequence, config, 0, progress, timings)
    run = mapped.run

    t0 = time.perf_counter()
    metrics = run_metrics(sequence.gt_world_from_cam, run)
    timings["metrics"] = time.perf_counter() - t0
    lost = frame_status_counts(run)["lost"]
    kept = sum(1 for lp in mapped.map_loops if lp.residual_sigma < LOOP_KEPT_SIGMA)
    timings["total_before_write"] = time.perf_counter() - t_start
    m = Map(
        calib=sequence.calib,
        runs={run.name: run},
        reference_run=run.name,
        loops=mapped.map_loops,
        vocabulary_words=None if mapped.loops.vocabulary is None else mapped.loops.vocabulary.words,
        metrics=metrics,
        stats={
            "frames": run.frames,
            "keyframes": len(run.keyframes),
            "landmarks": len(run.landmarks_world),
            "loop_candidates": mapped.loops.candidates,
            "loops_accepted": mapped.loops.accepted,
            "loops_kept": kept,
            "lost_frames": lost,
            "graph": mapped.report.as_dict(),
            "vo": {k: v for k, v in vo.stats.items() if k != "timing_s"},
            "timings_s": dict(timings),
        },
    )
    t0 = time.perf_counter()
    out = save_map(m, out, config, mapped.graph, mapped.values, config.colmap_format)
    timings["write"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    rrd = None
    if rerun is not None:
        from slamsteer.viz import log_map

        t0 = time.perf_counter()
        rrd = log_map(m, rerun)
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
        metrics=metrics,
        rerun=rrd,
    )
