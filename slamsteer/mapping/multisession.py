"""Multi-session pose graph (GTSAM): one run's own VO chain anchored in the map by its accepted
relocalizations, each behind a robust kernel so that one bad PnP cannot bend the run.

Variables: the run's frames, keys ``gtsam.symbol(key_char, i)`` (i = position in
``run.frames``), values ``world_from_cam`` in the MAP frame. Factors:

- ``BetweenFactorPose3(x_i, x_{i+1}, vo_cam_i_from_cam_{i+1})``: the run's VO motion, diagonal
  sigmas (rotation rad, translation ``vo_sigma_trans_m + vo_sigma_trans_frac * step``, raised
  with ``vo_sigma_from_run`` to the run's own per-frame sigma where that is larger,
  :func:`run_vo_sigma`: a hard rain's VO is not a clear day's), very loose across a frame the VO
  marked LOST;
- ``PriorFactorPose3(x_i, map_from_cam_i)``: each accepted relocalization, its PnP covariance
  (GTSAM order and right/body frame, see ``matching.py``) plus a floor for the map's own error,
  inside a Cauchy or Huber kernel.

The map's keyframes are fixed (the map is built from the base run, whose first left camera is
the map frame), so a prior on the frame
in the map frame is the same constraint as a between factor to a fixed keyframe. Optimised with
Levenberg-Marquardt; relocalizations whose optimised residual is still large are called outliers,
removed, and the graph is solved again. The last graph solved is the run's part of the map's
``graph.g2o`` (:class:`slamsteer.mapping.posegraph.MapGraph`: the priors as edges from the map
origin, each robust kernel as its weight at the solution).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from slamsteer.geometry import invert
from slamsteer.mapping.config import MultiSessionConfig
from slamsteer.mapping.relocalize import Relocalization, pose_disagreement
from slamsteer.vo.types import TrackStatus, VOResult


@dataclass
class MultiSessionResult:
    """Poses of every run frame in the map frame.

    ``world_from_cam`` (N, 4, 4) map frame (NaN when ``relocalized`` is False); ``statuses``
    RELOCALIZED (an accepted, non-outlier relocalization), INTERPOLATED (kept by the run's VO
    between or beyond relocalized frames) or LOST (run not relocalized); ``inliers`` (N,) PnP
    inliers (0 if none); ``report`` counts, graph errors and the reason of a refusal;
    ``graph`` the factor graph of the last solve (outliers removed; keys
    ``gtsam.symbol(key_char, i)``), whose optimum ``world_from_cam`` is; None when refused.
    """

    world_from_cam: np.ndarray
    statuses: list[TrackStatus]
    inliers: np.ndarray
    relocalized: bool
    report: dict = field(default_factory=dict)
    graph: object = None


def _robust(config: MultiSessionConfig, base):
    import gtsam

    kernel = (
        gtsam.noiseModel.mEstimator.Cauchy
        if config.robust_kernel == "cauchy"
        else gtsam.noiseModel.mEstimator.Huber
    )(config.robust_k)
    return gtsam.noiseModel.Robust.Create(kernel, base)


def reloc_noise(reloc: Relocalization, config: MultiSessionConfig):
    """Robust Gaussian noise model of one relocalization prior (GTSAM order, body frame)."""
    import gtsam

    floor = np.r_[
        np.full(3, np.radians(config.reloc_floor_rot_deg)), np.full(3, config.reloc_floor_trans_m)
    ]
    cov = reloc.covariance * config.reloc_cov_scale + np.diag(floor**2)
    return _robust(config, gtsam.noiseModel.Gaussian.Covariance(cov))


def run_vo_sigma(
    vo: np.ndarray,
    lost: np.ndarray,
    relocs: Sequence[Relocalization | None],
    max_lag: int = 8,
    min_pairs: int = 10,
) -> tuple[float, float] | None:
    """(per-frame VO sigma, relocalization sigma), metres, of one run's lateral (camera x)
    translation, from its own data: the relative motion of frames i and i + k by VO (``vo``
    (N, 4, 4) run VO frame) and by two accepted relocalizations differ in x by a variance of
    ``2 s_reloc^2 + k s_vo^2`` (independent placements, VO error a random walk), fitted (least
    squares) to the robust variance (median of squares / 0.455, chi-square of one degree) at the
    lags k = 1 .. ``max_lag`` without a LOST frame between. None when fewer than three lags
    have ``min_pairs`` pairs."""
    acc = np.array([r is not None for r in relocs], dtype=bool)
    lost_to = np.cumsum(lost)  # LOST frames up to and including each frame
    lags, var = [], []
    for k in range(1, max_lag + 1):
        i = np.flatnonzero(acc[:-k] & acc[k:] & (lost_to[k:] == lost_to[:-k]))
        if len(i) < min_pairs:
            continue
        e = np.array(
            [
                (invert(relocs[a].world_from_cam) @ relocs[a + k].world_from_cam)[0, 3]
                - (invert(vo[a]) @ vo[a + k])[0, 3]
                for a in i
            ]
        )
        lags.append(k)
        var.append(float(np.median(e * e)) / 0.4549)
    if len(lags) < 3:
        return None
    slope, intercept = np.polyfit(np.array(lags, float), np.array(var), 1)
    return float(np.sqrt(max(slope, 1e-10))), float(np.sqrt(max(intercept, 0.0) / 2.0))


def build_graph(
    vo: np.ndarray,
    lost: np.ndarray,
    relocs: Sequence[Relocalization | None],
    config: MultiSessionConfig,
    use: np.ndarray,
    vo_sigma_floor_m: float = 0.0,
):
    """The factor graph: VO between factors on consecutive frames (translation sigma at least
    ``vo_sigma_floor_m``, e.g. the run's own from :func:`run_vo_sigma`), robust priors on
    relocalized frames where ``use`` (N,) bool. ``vo`` (N, 4, 4) run VO frame. Returns
    ``gtsam.NonlinearFactorGraph``."""
    import gtsam

    graph = gtsam.NonlinearFactorGraph()

    def key(i: int) -> int:
        return gtsam.symbol(config.key_char, i)

    rot = np.radians(config.vo_sigma_rot_deg)
    for i in range(len(vo) - 1):
        rel = invert(vo[i]) @ vo[i + 1]
        step = float(np.linalg.norm(rel[:3, 3]))
        sig = np.r_[
            np.full(3, rot),
            np.full(
                3,
                max(config.vo_sigma_trans_m + config.vo_sigma_trans_frac * step, vo_sigma_floor_m),
            ),
        ]
        if lost[i + 1]:
            sig = sig * config.lost_sigma_scale
        graph.add(
            gtsam.BetweenFactorPose3(
                key(i), key(i + 1), gtsam.Pose3(rel), gtsam.noiseModel.Diagonal.Sigmas(sig)
            )
        )
    for i, r in enumerate(relocs):
        if r is not None and use[i]:
            graph.add(
                gtsam.PriorFactorPose3(
                    key(i), gtsam.Pose3(r.world_from_cam), reloc_noise(r, config)
                )
            )
    return graph


def initial_poses(
    vo: np.ndarray, relocs: Sequence[Relocalization | None], use: np.ndarray
) -> np.ndarray:
    """(N, 4, 4) map-frame start: each frame hangs by VO motion from the nearest used
    relocalization."""
    anchors = np.flatnonzero(use)
    nearest = anchors[np.abs(np.arange(len(vo))[:, None] - anchors[None, :]).argmin(axis=1)]
    return np.stack(
        [relocs[j].world_from_cam @ invert(vo[j]) @ vo[i] for i, j in enumerate(nearest)]
    )


def _solve(graph, init: np.ndarray, config: MultiSessionConfig) -> tuple[np.ndarray, dict]:
    import gtsam

    values = gtsam.Values()
    for i, pose in enumerate(init):
        values.insert(gtsam.symbol(config.key_char, i), gtsam.Pose3(pose))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(config.max_iterations)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    before = float(graph.error(values))
    result = optimizer.optimize()
    out = np.stack(
        [result.atPose3(gtsam.symbol(config.key_char, i)).matrix() for i in range(len(init))]
    )
    return out, {
        "error_before": before,
        "error_after": float(graph.error(result)),
        "iterations": int(optimizer.iterations()),
    }


def optimize_multisession(
    run: VOResult, relocs: Sequence[Relocalization | None], config: MultiSessionConfig | None = None
) -> MultiSessionResult:
    """Solve the multi-session graph of one run against the map.

    ``relocs`` has one entry per ``run.frames`` (None where no relocalization was accepted), e.g.
    ``relocalize_run(...).relocs``. A run with fewer than ``min_relocalized`` (or
    ``min_relocalized_fraction``) accepted, non-outlier relocalizations is not merged:
    ``relocalized`` False, poses NaN, statuses LOST.
    """
    config = config or MultiSessionConfig()
    n = len(run.frames)
    if len(relocs) != n:
        raise ValueError(f"optimize_multisession: {len(relocs)} relocalizations for {n} frames")
    vo = (
        np.stack([np.asarray(f.world_from_cam, dtype=np.float64) for f in run.frames])
        if n
        else np.zeros((0, 4, 4))
    )
    lost = np.array([f.status == TrackStatus.LOST for f in run.frames], dtype=bool)
    use = np.array([r is not None for r in relocs], dtype=bool)
    inliers = np.array([r.inliers if r is not None else 0 for r in relocs], dtype=np.int64)
    report: dict = {
        "frames": n,
        "relocalizations": int(use.sum()),
        "outliers": 0,
        "outlier_frames": [],
    }

    def refuse(reason: str) -> MultiSessionResult:
        report.update(
            relocalized=False, reason=reason, relocalized_frames=0, relocalized_fraction=0.0
        )
        return MultiSessionResult(
            np.full((n, 4, 4), np.nan), [TrackStatus.LOST] * n, inliers, False, report
        )

    def enough(count: int) -> str | None:
        if count < config.min_relocalized or count < config.min_relocalized_fraction * n:
            return (
                f"{count} of {n} frames relocalized (need {config.min_relocalized} and "
                f"{config.min_relocalized_fraction:.0%})"
            )
        return None

    if (why := enough(int(use.sum()))) is not None:
        return refuse(why)
    fitted = (
        run_vo_sigma(vo, lost, relocs, config.vo_fit_max_lag) if config.vo_sigma_from_run else None
    )
    floor = 0.0
    if fitted is not None:  # raised where the run's own VO is worse than the configured sigma
        report.update(vo_sigma_fit_m=fitted[0], reloc_sigma_fit_m=fitted[1])
        floor = fitted[0]
    graph = build_graph(vo, lost, relocs, config, use, floor)
    poses, solve1 = _solve(graph, initial_poses(vo, relocs, use), config)
    report["solve_1"] = solve1
    outliers = []
    for i in np.flatnonzero(use):
        dt, dr = pose_disagreement(poses[i], relocs[i].world_from_cam)
        if dt > config.outlier_trans_m or dr > config.outlier_rot_deg:
            outliers.append(int(i))
    if outliers:
        use[outliers] = False
        report.update(outliers=len(outliers), outlier_frames=outliers)
        if (why := enough(int(use.sum()))) is not None:
            return refuse(why + f" after removing {len(outliers)} outliers")
        graph = build_graph(vo, lost, relocs, config, use, floor)
        poses, report["solve_2"] = _solve(graph, poses, config)
    statuses = [TrackStatus.RELOCALIZED if u else TrackStatus.INTERPOLATED for u in use]
    residual = np.array(
        [pose_disagreement(poses[i], relocs[i].world_from_cam) for i in np.flatnonzero(use)]
    )
    report.update(
        relocalized=True,
        reason="",
        relocalized_frames=int(use.sum()),
        relocalized_fraction=float(use.mean()) if n else 0.0,
        reloc_residual_median_m=float(np.median(residual[:, 0])),
        reloc_residual_median_deg=float(np.median(residual[:, 1])),
    )
    inliers[~use] = 0
    return MultiSessionResult(poses, statuses, inliers, True, report, graph)


def merge_run(
    map_index,
    run: VOResult,
    calib,
    sequence=None,
    reloc_config=None,
    config: MultiSessionConfig | None = None,
    progress: bool = True,
):
    """Relocalize ``run`` into the map and solve its multi-session graph, in one call.

    ``map_index``: a :class:`slamsteer.mapping.map_index.MapIndex` (see ``map_index_from_map``)
    or the map's keyframes; ``sequence``: the run's stereo sequence, whose left images give ORB
    features to every frame (without it only the run's keyframes are relocalized). Returns
    ``(RunRelocalization, MultiSessionResult)``.
    """
    from slamsteer.mapping.relocalize import RelocalizeConfig, relocalize_run, sequence_features

    reloc_config = reloc_config or RelocalizeConfig()
    features = sequence_features(sequence, reloc_config) if sequence is not None else None
    out = relocalize_run(map_index, run, calib, reloc_config, features=features, progress=progress)
    result = optimize_multisession(run, out.relocs, config)
    result.report["relocalization"] = out.stats.as_dict()
    return out, result
