"""Keyframe pose graph in GTSAM: odometry and loop-closure ``BetweenFactorPose3``s, a prior on
the first keyframe, Levenberg-Marquardt.

Poses are 4x4 float64 ``world_from_cam`` (``gtsam.Pose3`` of the same matrix); an edge
``a_from_b`` is ``BetweenFactorPose3(key_a, key_b, a_from_b)``, i.e. ``world_from_a^-1 @
world_from_b``. Covariances are 6x6 in GTSAM's tangent order (rx, ry, rz, tx, ty, tz).

Keys: ``X(run_index * KEYS_PER_RUN + keyframe_id)`` (``gtsam.symbol_shorthand.X``), so the
graph of several runs (multi-session) has one key range per run and ``graph.g2o`` keeps them
apart (``writeG2o`` writes the symbol's index). Road planes (:func:`ground_factors`) are
``gtsam.OrientedPlane3`` values under ``G(run_index * KEYS_PER_RUN + node)``, in the world
frame; a plane ``(n, d)`` holds the points ``x`` with ``n . x + d = 0``.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Collection, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import gtsam
import numpy as np
from gtsam.symbol_shorthand import G, X

from slamsteer.mapping.config import GroundPlaneConfig, PoseGraphConfig
from slamsteer.vo.types import FrameEstimate, Keyframe, OdometryEdge, TrackStatus

#: Keyframe ids of one run live in ``[run_index * KEYS_PER_RUN, (run_index + 1) * KEYS_PER_RUN)``.
KEYS_PER_RUN = 1_000_000


def pose_key(keyframe_id: int, run_index: int = 0) -> int:
    """GTSAM key of a keyframe pose: ``X(run_index * KEYS_PER_RUN + keyframe_id)``."""
    if not 0 <= keyframe_id < KEYS_PER_RUN:
        raise ValueError(f"keyframe id {keyframe_id} outside [0, {KEYS_PER_RUN})")
    return X(run_index * KEYS_PER_RUN + keyframe_id)


def key_to_run_keyframe(key: int) -> tuple[int, int]:
    """Inverse of :func:`pose_key`: ``(run_index, keyframe_id)``."""
    index = gtsam.Symbol(key).index()
    return int(index // KEYS_PER_RUN), int(index % KEYS_PER_RUN)


@dataclass(frozen=True)
class NoiseModels:
    """The graph's named noise models, made once from the config."""

    PRIOR: gtsam.noiseModel.Base
    LOOP: gtsam.noiseModel.Base
    LOOP_ROBUST: gtsam.noiseModel.Base
    odometry_floor: float
    config: PoseGraphConfig

    @staticmethod
    def from_config(config: PoseGraphConfig) -> NoiseModels:
        prior = gtsam.noiseModel.Diagonal.Sigmas(
            np.array([config.prior_sigma_rot_rad] * 3 + [config.prior_sigma_trans_m] * 3)
        )
        loop = gtsam.noiseModel.Diagonal.Sigmas(
            np.array([config.loop_sigma_rot_rad] * 3 + [config.loop_sigma_trans_m] * 3)
        )
        return NoiseModels(
            prior, loop, robust(loop, config), config.odometry_covariance_floor, config
        )

    def odometry(
        self, covariance: np.ndarray, robust_kernel: bool = False, length_m: float = 0.0
    ) -> gtsam.noiseModel.Base:
        """Gaussian of a VO edge's 6x6 covariance (symmetrised, diagonal floor added, plus the
        drift sigmas of config per metre of the edge's ``length_m``), wrapped in the robust
        kernel when ``robust_kernel`` (an edge across a tracking loss)."""
        cov = np.asarray(covariance, dtype=np.float64).reshape(6, 6)
        drift = np.r_[
            np.full(3, self.config.odometry_sigma_rot_per_m * length_m),
            np.full(3, self.config.odometry_sigma_trans_per_m * length_m),
        ]
        cov = 0.5 * (cov + cov.T) + self.odometry_floor * np.eye(6) + np.diag(drift**2)
        base = gtsam.noiseModel.Gaussian.Covariance(cov)
        return robust(base, self.config) if robust_kernel else base


def robust(
    base: gtsam.noiseModel.Base, config: PoseGraphConfig, k: float | None = None
) -> gtsam.noiseModel.Base:
    """``base`` wrapped in the configured M-estimator (Cauchy or Huber) of width ``k``
    (default ``config.robust_k``), in whitened units."""
    if config.robust_kernel == "none":
        return base
    kernel = {
        "cauchy": gtsam.noiseModel.mEstimator.Cauchy,
        "huber": gtsam.noiseModel.mEstimator.Huber,
    }[config.robust_kernel].Create(config.robust_k if k is None else k)
    return gtsam.noiseModel.Robust.Create(kernel, base)


def kernel_schedule(config: PoseGraphConfig) -> list[float]:
    """Kernel widths of the graduated LM runs: geometric from ``robust_k_start`` to ``robust_k``."""
    if config.robust_kernel == "none" or config.graduated_steps == 1:
        return [config.robust_k]
    start = max(config.robust_k_start, config.robust_k)
    return [float(k) for k in np.geomspace(start, config.robust_k, config.graduated_steps)]


def with_kernel_width(
    graph: gtsam.NonlinearFactorGraph, config: PoseGraphConfig, k: float
) -> gtsam.NonlinearFactorGraph:
    """A copy of ``graph`` whose robust factors use kernel width ``k``."""
    out = gtsam.NonlinearFactorGraph()
    for i in range(graph.size()):
        factor = graph.at(i)
        model = factor.noiseModel() if hasattr(factor, "noiseModel") else None
        if isinstance(model, gtsam.noiseModel.Robust):
            factor = factor.cloneWithNewNoiseModel(robust(model.noise(), config, k))
        out.add(factor)
    return out


def build_graph(
    edges: Iterable[OdometryEdge],
    noise: NoiseModels,
    prior_keyframe: Keyframe | None = None,
    run_index: int = 0,
    loop_run_indices: dict[int, tuple[int, int]] | None = None,
    robust_edges: Collection[tuple[int, int]] = (),
) -> gtsam.NonlinearFactorGraph:
    """Factor graph of one run: a prior on ``prior_keyframe`` (at its pose), an odometry
    between-factor per VO edge (its covariance), a robust between-factor per loop edge
    (``kind == "loop"``, noise ``LOOP_ROBUST``).

    ``loop_run_indices`` maps a loop edge's position in ``edges`` to the (run of a, run of b)
    when a loop joins two runs; by default both ends are in ``run_index``. VO edges whose
    ``(a, b)`` is in ``robust_edges`` (those across a tracking loss: a motion guess, see
    :func:`edges_across_losses`) get the robust kernel around their covariance.
    """
    robust_edges = set(robust_edges)
    graph = gtsam.NonlinearFactorGraph()
    if prior_keyframe is not None:
        graph.add(
            gtsam.PriorFactorPose3(
                pose_key(prior_keyframe.id, run_index),
                gtsam.Pose3(prior_keyframe.world_from_cam),
                noise.PRIOR,
            )
        )
    for i, edge in enumerate(edges):
        run_a, run_b = (loop_run_indices or {}).get(i, (run_index, run_index))
        if edge.kind == "loop":
            model = noise.LOOP_ROBUST
        else:
            model = noise.odometry(
                edge.covariance,
                (edge.a, edge.b) in robust_edges,
                float(np.linalg.norm(np.asarray(edge.a_from_b)[:3, 3])),
            )
        graph.add(
            gtsam.BetweenFactorPose3(
                pose_key(edge.a, run_a), pose_key(edge.b, run_b), gtsam.Pose3(edge.a_from_b), model
            )
        )
    return graph


# ------------------------------------------------------------------------------ road planes


@dataclass(frozen=True)
class GroundObservation:
    """The road plane seen from one keyframe, in its camera frame: ``normal_cam`` (3,) unit,
    pointing up (towards the camera), ``height_m`` the camera's distance to the plane, so road
    points ``x`` (camera frame, metres) satisfy ``normal_cam . x + height_m = 0``."""

    keyframe_id: int
    normal_cam: np.ndarray
    height_m: float
    inliers: int
    rms_m: float


def fit_ground_plane(
    points_cam: np.ndarray, config: GroundPlaneConfig, seed: int = 0
) -> tuple[np.ndarray, float, int, float] | None:
    """RANSAC plane through the stereo points (N, 3) of a keyframe (camera frame, metres) that lie
    below the camera (``y > min_below_m``) and nearer than ``max_depth_m``, refined by least
    squares on its inliers. Returns ``(normal_cam, height_m, inliers, rms_m)`` (normal pointing
    up, i.e. towards -y) or None when no plane within ``max_tilt_deg`` of level has
    ``min_inliers``."""
    pts = np.asarray(points_cam, np.float64).reshape(-1, 3)
    ok = np.isfinite(pts).all(1) & (pts[:, 2] > 0) & (pts[:, 2] < config.max_depth_m)
    pts = pts[ok & (pts[:, 1] > config.min_below_m)]
    if len(pts) < config.min_inliers:
        return None
    rng = np.random.default_rng(seed)
    samples = pts[rng.integers(0, len(pts), (config.ransac_iterations, 3))]
    normals = np.cross(samples[:, 1] - samples[:, 0], samples[:, 2] - samples[:, 0])
    norms = np.linalg.norm(normals, axis=1)
    keep = norms > 1e-9
    normals = normals[keep] / norms[keep, None]
    normals *= -np.sign(normals[:, 1:2] + 1e-300)  # up: negative y
    level = -normals[:, 1] >= np.cos(np.radians(config.max_tilt_deg))
    normals, origins = normals[level], samples[keep][level, 0]
    if not len(normals):
        return None
    distances = np.abs(pts @ normals.T - np.sum(normals * origins, axis=1))
    counts = (distances < config.inlier_m).sum(0)
    best = int(np.argmax(counts))
    if counts[best] < config.min_inliers:
        return None
    inliers = pts[distances[:, best] < config.inlier_m]
    centre = inliers.mean(0)
    normal = np.linalg.svd(inliers - centre)[2][2]
    if normal[1] > 0:
        normal = -normal
    if -normal[1] < np.cos(np.radians(config.max_tilt_deg)):
        return None
    height = float(-normal @ centre)
    rms = float(np.sqrt(np.mean((inliers @ normal + height) ** 2)))
    return normal, height, len(inliers), rms


def ground_observations(
    keyframes: Sequence[Keyframe], config: GroundPlaneConfig
) -> list[GroundObservation]:
    """The road plane of every keyframe where one is found (:func:`fit_ground_plane`), keeping
    those within ``gate_height_m`` and ``gate_tilt_deg`` of the run's median plane. The camera
    is fixed to the car, so the road's plane in the camera frame hardly changes, on hills too;
    a plane far from the median is a kerb, a sidewalk or the side of a car."""
    fits = []
    for kf in keyframes:
        fit = fit_ground_plane(kf.points_cam, config, seed=int(kf.id))
        if fit is not None:
            fits.append(GroundObservation(int(kf.id), *fit))
    if not fits:
        return []
    median_normal = np.median([o.normal_cam for o in fits], axis=0)
    median_normal /= np.linalg.norm(median_normal)
    median_height = float(np.median([o.height_m for o in fits]))
    cos_gate = np.cos(np.radians(config.gate_tilt_deg))
    return [
        o
        for o in fits
        if abs(o.height_m - median_height) <= config.gate_height_m
        and float(o.normal_cam @ median_normal) >= cos_gate
    ]


def ground_key(node: int, run_index: int = 0) -> int:
    """GTSAM key of road-plane node ``node`` of a run: ``G(run_index * KEYS_PER_RUN + node)``."""
    return G(run_index * KEYS_PER_RUN + node)


@dataclass
class GroundFactors:
    """Road-plane factors of one run (``gtsam.OrientedPlane3Factor``, keyframe pose and plane
    node), the planes' initial values (world frame) and the observations they use."""

    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    observations: list[GroundObservation]
    nodes: int


def ground_factors(
    keyframes: Sequence[Keyframe], config: GroundPlaneConfig, run_index: int = 0
) -> GroundFactors:
    """Factors that tie each keyframe to the road plane under it. Plane nodes sit every
    ``segment_m`` metres of the keyframes' path (their ``world_from_cam``, in order); a
    keyframe sees the two nodes around it, with weights that fall linearly with the distance
    and sum to one (sigmas over sqrt(weight): one measurement, shared), the sigmas also grown
    by the road's curvature over the distance to the node.
    With ``segment_m`` None, one plane for the whole run. Nodes start at the plane of their
    first keyframe in the world frame of ``keyframes``. Empty when disabled or no plane is
    found."""
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    if not config.enabled or not keyframes:
        return GroundFactors(graph, values, [], 0)
    observations = ground_observations(keyframes, config)
    positions = np.array([np.asarray(kf.world_from_cam)[:3, 3] for kf in keyframes])
    path = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))]
    by_id = {int(kf.id): (kf, s) for kf, s in zip(keyframes, path)}
    nodes: set[int] = set()
    for obs in observations:
        kf, s = by_id[obs.keyframe_id]
        if config.segment_m is None:
            seen = [(0, 0.0)]
        else:
            a = int(np.floor(s / config.segment_m))
            seen = [(a, s - a * config.segment_m), (a + 1, (a + 1) * config.segment_m - s)]
        world_from_cam = gtsam.Pose3(np.asarray(kf.world_from_cam, np.float64))
        for node, dist in seen:
            weight = 1.0 if config.segment_m is None else 1.0 - dist / config.segment_m
            if weight < 1e-3:
                continue
            key = ground_key(node, run_index)
            if node not in nodes:
                nodes.add(node)
                normal_w = world_from_cam.rotation().matrix() @ obs.normal_cam
                values.insert(
                    key,
                    gtsam.OrientedPlane3(
                        gtsam.Unit3(normal_w),
                        obs.height_m - normal_w @ world_from_cam.translation(),
                    ),
                )
            scale = 1.0 / np.sqrt(weight)
            k = config.curvature_per_m * dist
            tilt = float(np.hypot(config.sigma_tilt_rad * scale, k))
            height = float(np.hypot(config.sigma_height_m * scale, 0.5 * k * dist))
            graph.add(
                gtsam.OrientedPlane3Factor(
                    np.r_[obs.normal_cam, obs.height_m],
                    gtsam.noiseModel.Diagonal.Sigmas(np.array([tilt, tilt, height])),
                    pose_key(obs.keyframe_id, run_index),
                    key,
                )
            )
    return GroundFactors(graph, values, observations, len(nodes))


def edges_across_losses(
    edges: Iterable[OdometryEdge], keyframes: Iterable[Keyframe], status_by_frame: Sequence[str]
) -> list[tuple[int, int]]:
    """``(a, b)`` of the VO edges that end at a keyframe made on a LOST frame: the VO restarted
    there, and the edge is its motion guess across the gap (inflated covariance), not a
    measurement."""
    frame_of = {kf.id: kf.frame_index for kf in keyframes}
    lost = TrackStatus.LOST.value
    return [
        (e.a, e.b)
        for e in edges
        if e.kind != "loop"
        and e.b in frame_of
        and frame_of[e.b] < len(status_by_frame)
        and str(status_by_frame[frame_of[e.b]]) == lost
    ]


def initial_values(
    keyframes: Iterable[Keyframe], run_index: int = 0, values: gtsam.Values | None = None
) -> gtsam.Values:
    """Initial estimate: every keyframe at its VO pose (added to ``values`` when given)."""
    values = gtsam.Values() if values is None else values
    for kf in keyframes:
        values.insert(
            pose_key(kf.id, run_index), gtsam.Pose3(np.asarray(kf.world_from_cam, dtype=np.float64))
        )
    return values


@dataclass
class OptimizationReport:
    """``graph.error`` before and after LM (0.5 * sum of squared whitened residuals, robust
    factors through their kernel). The kernel caps what an unsatisfied loop costs, so when the
    initial guess violates loops by many sigmas (large drift) the error after closing them can be
    higher than before; ``loop_whitened_residuals`` (sigmas, one per robust factor, after LM)
    says whether each loop was satisfied."""

    error_before: float
    error_after: float
    iterations: int
    loop_whitened_residuals: list[float] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {
            "error_before": self.error_before,
            "error_after": self.error_after,
            "iterations": self.iterations,
            "loop_whitened_residuals": self.loop_whitened_residuals,
        }


def lm_params(config: PoseGraphConfig) -> gtsam.LevenbergMarquardtParams:
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(config.max_iterations)
    params.setRelativeErrorTol(config.relative_error_tol)
    params.setAbsoluteErrorTol(config.absolute_error_tol)
    return params


def optimize(
    graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    config: PoseGraphConfig,
    loop_factors: Sequence[int] | None = None,
) -> tuple[gtsam.Values, OptimizationReport]:
    """Levenberg-Marquardt on ``graph`` from ``initial``; returns the optimised values and the
    errors before/after plus, per loop factor (the factor indices ``loop_factors``; by default
    the robust between-factors), its whitened residual norm after.

    The robust kernels are graduated (:func:`kernel_schedule`): LM runs first with wide kernels,
    which admit a true loop however far the drift put its ends apart, then with narrower ones,
    each run starting from the last; the final run uses ``graph`` as given (width ``robust_k``).
    The errors are those of ``graph``.
    """
    error_before = float(graph.error(initial))
    result, iterations = initial, 0
    schedule = kernel_schedule(config)
    for step, k in enumerate(schedule):
        stage = graph if step == len(schedule) - 1 else with_kernel_width(graph, config, k)
        optimizer = gtsam.LevenbergMarquardtOptimizer(stage, result, lm_params(config))
        result = optimizer.optimize()
        iterations += int(optimizer.iterations())
    if loop_factors is None:
        loop_factors = [
            i
            for i in range(graph.size())
            if isinstance(graph.at(i), gtsam.BetweenFactorPose3)
            and isinstance(graph.at(i).noiseModel(), gtsam.noiseModel.Robust)
        ]
    residuals = [loop_residual(graph.at(i), result) for i in loop_factors]
    return result, OptimizationReport(
        error_before, float(graph.error(result)), iterations, residuals
    )


def loop_residual(factor: gtsam.BetweenFactorPose3, values: gtsam.Values) -> float:
    """Norm of a between-factor's whitened residual (in sigmas of its Gaussian base model)."""
    error = factor.unwhitenedError(values)
    base = factor.noiseModel()
    if isinstance(base, gtsam.noiseModel.Robust):
        base = base.noise()
    return float(np.linalg.norm(base.whiten(np.asarray(error))))


def keyframe_poses(
    values: gtsam.Values, keyframe_ids: Sequence[int], run_index: int = 0
) -> dict[int, np.ndarray]:
    """Optimised ``world_from_cam`` (4x4) of each keyframe id."""
    return {int(k): values.atPose3(pose_key(int(k), run_index)).matrix() for k in keyframe_ids}


def frame_poses(
    frames: Sequence[FrameEstimate], world_from_kf: dict[int, np.ndarray]
) -> np.ndarray:
    """Every frame's pose after optimisation: ``world_from_kf_optimised @ kf_from_cam``.

    A frame whose keyframe is not in ``world_from_kf`` keeps its VO pose. Returns (N, 4, 4).
    """
    out = np.empty((len(frames), 4, 4))
    for i, frame in enumerate(frames):
        kf_pose = world_from_kf.get(int(frame.keyframe_id))
        out[i] = frame.world_from_cam if kf_pose is None else kf_pose @ frame.kf_from_cam
    return out


def gaussian_copy(graph: gtsam.NonlinearFactorGraph) -> gtsam.NonlinearFactorGraph:
    """The same between/prior factors with robust models replaced by their Gaussian base (the
    g2o format has no kernels)."""
    out = gtsam.NonlinearFactorGraph()
    for i in range(graph.size()):
        factor = graph.at(i)
        model = factor.noiseModel()
        if isinstance(model, gtsam.noiseModel.Robust):
            model = model.noise()
        keys = factor.keys()
        if isinstance(factor, gtsam.BetweenFactorPose3):
            out.add(gtsam.BetweenFactorPose3(keys[0], keys[1], factor.measured(), model))
        elif isinstance(factor, gtsam.PriorFactorPose3):
            out.add(gtsam.PriorFactorPose3(keys[0], factor.prior(), model))
    return out


def write_g2o(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, path: str | os.PathLike
) -> None:
    """``gtsam.writeG2o`` of the graph's between and prior factors and its poses (robust
    kernels dropped: g2o has none; road planes left out) atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        gtsam.writeG2o(gaussian_copy(graph), gtsam.utilities.allPose3s(values), tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
