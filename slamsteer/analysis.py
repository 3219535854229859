"""Evaluation of a map against ground truth, from files: analysis, not mapping.

:func:`evaluate_map` reads a map folder (its exact per-frame poses, ``runs/<run>/frames.npz``,
through :func:`slamsteer.mapping.store.load_map`) and each run's ground truth (``gt/poses.txt``
of our runs, ``poses.txt`` of KITTI, through :func:`slamsteer.io.sequence.open_sequence`), and
writes ``metrics.json`` into the map folder. The runners (``slamsteer build-map``,
``slamsteer relocalize``, the demo, ``eval/bench_map.py``) call it after the map is written; the
mapping core never reads ground truth.

``metrics.json`` (JSON, metres, degrees)::

    {"run": base run, "vo": trajectory_metrics, "loop_closed": trajectory_metrics,
     "relocalized_runs": {run: {"frames", "status", "relocalized_share", "beside_map_radius_m",
                                "frames_beside_map", "relocalized_share_beside_map",
                                "absolute", "relative_to_base"}}}

``vo`` and ``loop_closed`` are the base run's VO-only and loop-closed trajectories
(:func:`slamsteer.metrics.trajectory_metrics`, SE(3)-aligned); ``relocalized_runs`` holds the
errors of every other run in the map frame with no alignment fitted (:func:`relocalized_metrics`),
present when the map was built from several runs. :class:`MapEvaluation` is the typed view of it
that the reports read.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slamsteer.errors import UserError
from slamsteer.geometry import invert

#: A run frame counts as beside the map when its GT position is this close to the base run's GT
#: path (metres): drivers of one road keep within about a metre of each other.
BESIDE_MAP_M = 2.0


# ---------------------------------------------------------------------------- typed view


@dataclass(frozen=True)
class TrajectoryScore:
    """Headline errors of one trajectory against ground truth: ATE RMSE (m), KITTI ``t_rel``
    (%) and ``r_rel`` (deg / 100 m); each None where the drive cannot give it (no KITTI segment
    fits a drive shorter than the shortest segment length)."""

    ate_rmse_m: float | None
    t_rel_pct: float | None
    r_rel_deg_per_100m: float | None

    @staticmethod
    def from_metrics(metrics: dict | None) -> TrajectoryScore | None:
        """From one :func:`slamsteer.metrics.trajectory_metrics` dict (None: None)."""
        if not metrics:
            return None
        kitti = metrics.get("kitti", {})
        return TrajectoryScore(
            metrics.get("ate", {}).get("rmse_m"),
            kitti.get("t_rel_pct"),
            kitti.get("r_rel_deg_per_100m"),
        )

    def text(self) -> str:
        """``0.067 m / 0.89 % / 1.763 deg/100m``, ``-`` for what is None."""
        return (
            f"{fmt(self.ate_rmse_m, '.3f')} m / {fmt(self.t_rel_pct, '.2f')} % / "
            f"{fmt(self.r_rel_deg_per_100m, '.3f')} deg/100m"
        )


@dataclass(frozen=True)
class RelocalizedScore:
    """Errors of one relocalized run: relocalized share of its frames, and of those within
    ``beside_map_radius_m`` (m) of the base run's GT path; medians of its lateral and position
    errors (m) and heading error (deg) relative to the base run beside it, and of its lateral
    error in the map frame (m)."""

    share: float | None
    share_beside_map: float | None
    beside_map_radius_m: float | None
    lateral_median_m_vs_base: float
    position_median_m_vs_base: float
    heading_median_deg_vs_base: float
    lateral_median_m_absolute: float

    @staticmethod
    def from_metrics(metrics: dict) -> RelocalizedScore:
        """From one entry of ``metrics.json``'s ``relocalized_runs``."""
        rel = metrics["relative_to_base"]
        return RelocalizedScore(
            metrics.get("relocalized_share"),
            metrics.get("relocalized_share_beside_map"),
            metrics.get("beside_map_radius_m"),
            rel["lateral_m"]["median"],
            rel["position_m"]["median"],
            rel["heading_deg"]["median"],
            metrics["absolute"]["lateral_m"]["median"],
        )


@dataclass(frozen=True)
class MapEvaluation:
    """``metrics.json`` of a map (``metrics``, as written) and its typed headline numbers: the
    base run's ``vo`` and ``loop_closed`` scores (None without ground truth) and one
    :class:`RelocalizedScore` per relocalized run with ground truth."""

    metrics: dict = field(default_factory=dict)
    vo: TrajectoryScore | None = None
    loop_closed: TrajectoryScore | None = None
    relocalized: dict[str, RelocalizedScore] = field(default_factory=dict)

    @staticmethod
    def from_metrics(metrics: dict) -> MapEvaluation:
        return MapEvaluation(
            metrics,
            TrajectoryScore.from_metrics(metrics.get("vo")),
            TrajectoryScore.from_metrics(metrics.get("loop_closed")),
            {
                name: RelocalizedScore.from_metrics(v)
                for name, v in metrics.get("relocalized_runs", {}).items()
            },
        )

    @staticmethod
    def load(map_dir: str | os.PathLike) -> MapEvaluation:
        """The evaluation saved in a map folder (empty when it has no ``metrics.json``)."""
        import json

        path = Path(map_dir) / "metrics.json"
        return MapEvaluation.from_metrics(json.loads(path.read_text()) if path.is_file() else {})


def fmt(value: float | None, spec: str = ".3f") -> str:
    """``value`` formatted with ``spec``, or ``-`` when None (a metric the data cannot give)."""
    return "-" if value is None else format(value, spec)


# ---------------------------------------------------------------------------- the metrics


def run_metrics(gt_world_from_cam: np.ndarray | None, run) -> dict:
    """``trajectory_metrics`` of a run's VO-only and loop-closed trajectories (a
    :class:`~slamsteer.mapping.store.RunMap`) against ground truth (empty without it)."""
    if gt_world_from_cam is None:
        return {}
    from slamsteer.metrics import trajectory_metrics

    return {
        "run": run.name,
        "vo": trajectory_metrics(gt_world_from_cam, run.vo_world_from_cam),
        "loop_closed": trajectory_metrics(gt_world_from_cam, run.world_from_cam),
    }


def gt_up(sequence) -> np.ndarray:
    """Up vector (3,) of a sequence's ground-truth world: +z for our simulator's runs (z-up
    world), else minus the first GT camera's y axis (KITTI's world is its first camera)."""
    if sequence.layout == "run":
        return np.array([0.0, 0.0, 1.0])
    return -np.asarray(sequence.gt_world_from_cam[0][:3, 1], np.float64)


def beside_path(gt_path: np.ndarray, gt: np.ndarray, radius_m: float = BESIDE_MAP_M) -> np.ndarray:
    """(N,) bool: which poses of ``gt`` (N, 4, 4) lie within ``radius_m`` metres of a position of
    ``gt_path`` (M, 4, 4), both in one frame."""
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(gt_path[:, :3, 3]).query(gt[:, :3, 3])
    return dist <= radius_m


def relocalized_metrics(m, sequences: dict) -> dict:
    """Errors against ground truth of every relocalized run of map ``m``, with no alignment
    fitted: the map frame is the base run's first left camera, so GT maps into it by that
    camera's GT pose. Both the absolute errors in the map and the errors relative to the base run
    beside each frame (what a lateral label sees) are given; frames marked lost are left out.
    ``sequences``: run name -> opened sequence (runs without one or without GT are left out)."""
    from slamsteer.metrics import map_frame_errors, relative_map_errors

    base = m.base_run
    base_seq = sequences.get(base)
    if base_seq is None or base_seq.gt_world_from_cam is None:
        return {}
    map_from_world = m.runs[base].world_from_cam[0] @ invert(base_seq.gt_world_from_cam[0])
    up = map_from_world[:3, :3] @ gt_up(base_seq)
    base_run = m.runs[base]
    gt_base = map_from_world @ base_seq.gt_world_from_cam
    out = {}
    for name, run in m.runs.items():
        seq = sequences.get(name)
        if name == base or seq is None or seq.gt_world_from_cam is None:
            continue
        keep = np.array([s != "lost" for s in run.status])
        gt = map_from_world @ seq.gt_world_from_cam
        counts = {s: int(np.sum(run.status == s)) for s in ("relocalized", "interpolated", "lost")}
        beside = beside_path(gt_base, gt)
        out[name] = {
            "frames": run.frames,
            "status": counts,
            "relocalized_share": counts["relocalized"] / max(run.frames, 1),
            # frames that the map covers at all (a run may start before the base run did)
            "beside_map_radius_m": BESIDE_MAP_M,
            "frames_beside_map": int(beside.sum()),
            "relocalized_share_beside_map": float(
                np.sum(beside & (run.status == "relocalized")) / max(int(beside.sum()), 1)
            ),
            "absolute": map_frame_errors(gt[keep], run.world_from_cam[keep], up),
            "relative_to_base": relative_map_errors(
                gt_base, base_run.world_from_cam, gt[keep], run.world_from_cam[keep], up
            ),
        }
    return out


def map_metrics(m, sequences: dict) -> dict:
    """The content of ``metrics.json`` for map ``m`` (module docstring); ``sequences``: run name
    -> opened sequence. Empty when the base run has no ground truth and no run was added."""
    base_seq = sequences.get(m.base_run)
    metrics = run_metrics(None if base_seq is None else base_seq.gt_world_from_cam, m.base)
    if m.stats.get("relocalized_runs"):
        metrics["relocalized_runs"] = relocalized_metrics(m, sequences)
    return metrics


def evaluate_map(map_dir: str | os.PathLike, write: bool = True) -> MapEvaluation:
    """Evaluate the map folder ``map_dir`` against its runs' ground truth and (``write``) save
    it as ``map_dir/metrics.json`` atomically (nothing is written when no run has ground truth).
    Run folders that cannot be opened any more (moved away) are left out."""
    from slamsteer.io.atomic import write_json
    from slamsteer.io.sequence import open_sequence
    from slamsteer.mapping.store import load_map

    map_dir = Path(map_dir)
    m = load_map(map_dir)
    sequences = {}
    for name, run in m.runs.items():
        try:
            sequences[name] = open_sequence(run.path)
        except UserError:
            pass
    metrics = map_metrics(m, sequences)
    if write and metrics:
        write_json(map_dir / "metrics.json", metrics)
    return MapEvaluation.from_metrics(metrics)
