"""Keyframe pose graph in GTSAM: odometry and loop-closure ``BetweenFactorPose3``s, a prior on
the first keyframe, Levenberg-Marquardt.

Poses are 4x4 float64 ``world_from_cam`` (``gtsam.Pose3`` of the same matrix); an edge
``a_from_b`` is ``BetweenFactorPose3(key_a, key_b, a_from_b)``, i.e. ``world_from_a^-1 @
world_from_b``. Covariances are 6x6 in GTSAM's tangent order (rx, ry, rz, tx, ty, tz).

Keys: ``X(run_index * KEYS_PER_RUN + keyframe_id)`` (``gtsam.symbol_shorthand.X``), so the
graph of several runs (multi-session) has one key range per run and ``graph.g2o`` keeps them
apart (g2o holds the symbol's index). A relocalized run's multi-session graph has a node per
frame: ``X(run_index * KEYS_PER_RUN + FRAME_NODES + frame)`` (:func:`frame_key`). Road planes
(:func:`ground_factors`) are ``gtsam.OrientedPlane3`` values under
``G(run_index * KEYS_PER_RUN + node)``, in the world frame; a plane ``(n, d)`` holds the points
``x`` with ``n . x + d = 0``.

``graph.g2o`` of a map (:class:`MapGraph`, :func:`write_map_g2o`) is the joint graph that was
solved, in the only form g2o stores (Gaussian ``EDGE_SE3:QUAT`` between two poses):

- a prior (the base run's first keyframe; each accepted relocalization of another run, in the
  map frame) is an edge from the node ``MAP_ORIGIN_INDEX``, the map frame's origin (identity,
  marked ``FIX``; add a prior on it when optimising with GTSAM);
- a factor solved with a robust kernel (loops, VO edges across a tracking loss, relocalizations)
  is its Gaussian with the information scaled by the kernel's weight at the solution (the last
  reweighting of iteratively reweighted least squares): the same gradient there, so the saved
  poses are the optimum of the saved graph. Relocalizations the multi-session solve removed as
  outliers are not in it;
- road-plane factors (g2o has no plane vertex) are, per keyframe, one edge from the origin whose
  information is the Gauss-Newton information of that keyframe's plane factors at the solution
  (planes held at their solved values) and whose measurement gives the same gradient there.
"""

from __future__ import annotations

import os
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
#: Frame nodes (multi-session graph) of a run start at this offset in its key range.
FRAME_NODES = KEYS_PER_RUN // 2
#: Runs of one graph: fewer than this (the index above the last range is the map origin).
MAX_RUNS = 999
#: g2o index of the map frame's origin node (identity), the other end of every saved prior.
MAP_ORIGIN_INDEX = MAX_RUNS * KEYS_PER_RUN


def pose_key(keyframe_id: int, run_index: int = 0) -> int:
    """GTSAM key of a keyframe pose: ``X(run_index * KEYS_PER_RUN + keyframe_id)``."""
    if not 0 <= keyframe_id < FRAME_NODES:
        raise ValueError(f"keyframe id {keyframe_id} outside [0, {FRAME_NODES})")
    if not 0 <= run_index < MAX_RUNS:
        raise ValueError(f"run index {run_index} outside [0, {MAX_RUNS})")
    return X(run_index * KEYS_PER_RUN + keyframe_id)


def frame_key(frame: int, run_index: int) -> int:
    """GTSAM key of a frame node of a run's multi-session graph:
    ``X(run_index * KEYS_PER_RUN + FRAME_NODES + frame)``."""
    if not 0 <= frame < KEYS_PER_RUN - FRAME_NODES:
        raise ValueError(f"frame {frame} outside [0, {KEYS_PER_RUN - FRAME_NODES})")
    return pose_key(0, run_index) + FRAME_NODES + frame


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


# ------------------------------------------------------------------------- graph.g2o


def map_origin_key() -> int:
    """GTSAM key of the map frame's origin node: ``X(MAP_ORIGIN_INDEX)``."""
    return X(MAP_ORIGIN_INDEX)


def _weighted_gaussian(model: gtsam.noiseModel.Base, whitened_norm_of) -> gtsam.noiseModel.Base:
    """The Gaussian of a factor's model as g2o saves it: a robust model becomes its base with
    the information scaled by the kernel's weight at the residual ``whitened_norm_of(base)``."""
    if not isinstance(model, gtsam.noiseModel.Robust):
        return model
    base = model.noise()
    weight = float(model.robust().weight(whitened_norm_of(base)))
    r = np.asarray(base.R())
    return gtsam.noiseModel.Gaussian.Information(weight * (r.T @ r))


def _plane_stand_in(
    key: int, factors: list, values: gtsam.Values, origin: gtsam.Values
) -> gtsam.BetweenFactorPose3:
    """One origin -> pose edge with the Gauss-Newton information and the gradient at ``values``
    of the road-plane factors on the pose ``key`` (their planes held at ``values``)."""
    hessian, gradient = np.zeros((6, 6)), np.zeros(6)
    for factor in factors:
        lin = factor.linearize(values)
        assert list(lin.keys())[0] == key  # OrientedPlane3Factor: (pose, plane)
        a, b = lin.jacobian()
        a_pose = a[:, :6]
        hessian += a_pose.T @ a_pose
        gradient -= a_pose.T @ b
    # plane factors fix tilt and height only: 1e-3 of the mean eigenvalue on the diagonal keeps
    # the information invertible, so that a measurement with the gradient exists near the pose
    info = hessian + 1e-3 * max(np.trace(hessian) / 6, 1e-12) * np.eye(6)
    pose = values.atPose3(key)
    measured = pose
    model = gtsam.noiseModel.Gaussian.Information(info)
    both = gtsam.Values(origin)
    both.insert(key, pose)
    scale = max(float(np.linalg.norm(gradient)), 1e-300)

    def miss_at(m: gtsam.Pose3) -> np.ndarray:
        lin = gtsam.BetweenFactorPose3(map_origin_key(), key, m, model).linearize(both)
        a, b = lin.jacobian()
        return gradient + a[:, 6:].T @ b

    # Newton on ``measured`` (tangent steps), with the Jacobian of the miss by central
    # differences: the information alone is the Jacobian only near ``pose`` and oscillates
    # when the gradient is large against its smallest eigenvalue
    h = 1e-6
    for _ in range(50):  # measured such that the edge's gradient at pose is ``gradient``
        miss = miss_at(measured)
        if np.linalg.norm(miss) <= 1e-12 * scale:
            break
        jac = np.column_stack(
            [
                (miss_at(measured.retract(h * e)) - miss_at(measured.retract(-h * e))) / (2 * h)
                for e in np.eye(6)
            ]
        )
        measured = measured.retract(-np.linalg.solve(jac, miss))
    else:
        if np.linalg.norm(miss) > 1e-8 * scale:
            raise RuntimeError(f"graph.g2o: no road-plane stand-in for key {key}")
    return gtsam.BetweenFactorPose3(map_origin_key(), key, measured, model)


@dataclass
class MapGraph:
    """The joint pose graph of a map as ``graph.g2o`` holds it (module docstring): Gaussian
    ``BetweenFactorPose3`` factors only, and the solved ``world_from_cam`` (map frame) of every
    node, the origin (identity) included."""

    factors: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)
    values: gtsam.Values = field(default_factory=gtsam.Values)

    def __post_init__(self) -> None:
        if not self.values.exists(map_origin_key()):
            self.values.insert(map_origin_key(), gtsam.Pose3())

    def add_solved(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        rekey: dict[int, int] | None = None,
    ) -> None:
        """Append a solved graph (its optimised ``values``), in g2o form: priors become edges
        from the origin, robust factors their reweighted Gaussian, road-plane factors one
        stand-in edge per keyframe; ``rekey`` maps the graph's pose keys to the map's keys."""
        rekey = rekey or {}
        origin = gtsam.Values()
        origin.insert(map_origin_key(), gtsam.Pose3())
        planes: dict[int, list] = {}
        poses: set[int] = set()

        def key_of(k: int) -> int:
            return rekey.get(k, k)

        for i in range(graph.size()):
            factor = graph.at(i)
            if isinstance(factor, gtsam.OrientedPlane3Factor):
                planes.setdefault(factor.keys()[0], []).append(factor)
                continue
            model = factor.noiseModel()
            error = np.asarray(factor.unwhitenedError(values))
            gauss = _weighted_gaussian(model, lambda base, e=error: np.linalg.norm(base.whiten(e)))
            keys = list(factor.keys())
            poses.update(keys)
            if isinstance(factor, gtsam.PriorFactorPose3):
                edge = (map_origin_key(), key_of(keys[0]), factor.prior())
            elif isinstance(factor, gtsam.BetweenFactorPose3):
                edge = (key_of(keys[0]), key_of(keys[1]), factor.measured())
            else:
                raise TypeError(f"graph.g2o: no g2o form for {type(factor).__name__}")
            self.factors.add(gtsam.BetweenFactorPose3(*edge, gauss))
        for key, factors in planes.items():
            stand_in = _plane_stand_in(key, factors, values, origin)
            self.factors.add(
                gtsam.BetweenFactorPose3(
                    map_origin_key(), key_of(key), stand_in.measured(), stand_in.noiseModel()
                )
            )
            poses.add(key)
        for key in sorted(poses):
            if not self.values.exists(key_of(key)):
                self.values.insert(key_of(key), values.atPose3(key))


def _g2o_number(x: float) -> str:
    return repr(float(x))


def _g2o_pose_text(pose: gtsam.Pose3) -> str:
    q = pose.rotation().toQuaternion()
    numbers = [*pose.translation(), q.x(), q.y(), q.z(), q.w()]
    return " ".join(_g2o_number(v) for v in numbers)


def g2o_vertex_line(key: int, pose: gtsam.Pose3) -> str:
    """``VERTEX_SE3:QUAT index x y z qx qy qz qw`` of node ``key`` (no newline)."""
    return f"VERTEX_SE3:QUAT {gtsam.Symbol(key).index()} {_g2o_pose_text(pose)}"


def g2o_edge_line(factor: gtsam.BetweenFactorPose3) -> str:
    """``EDGE_SE3:QUAT a b x y z qx qy qz qw`` + the upper triangle of the 6x6 information in g2o
    order (translation first) of a Gaussian ``factor`` (no newline)."""
    a, b = (gtsam.Symbol(k).index() for k in factor.keys())
    r = np.asarray(factor.noiseModel().R())
    order = [3, 4, 5, 0, 1, 2]  # GTSAM tangent order is (rotation, translation)
    info = (r.T @ r)[np.ix_(order, order)]
    upper = " ".join(_g2o_number(info[j, k]) for j in range(6) for k in range(j, 6))
    return f"EDGE_SE3:QUAT {a} {b} {_g2o_pose_text(factor.measured())} {upper}"


#: The last line of a map's ``graph.g2o``: the map origin is fixed.
G2O_FIX_LINE = f"FIX {MAP_ORIGIN_INDEX}"


def write_map_g2o(graph: MapGraph, path: str | os.PathLike) -> None:
    """Write ``graph`` as g2o text atomically, numbers to full float64 precision (``writeG2o``
    rounds to 6 digits): :func:`g2o_vertex_line` per node in key order, :func:`g2o_edge_line` per
    factor, :data:`G2O_FIX_LINE` on the map origin. ``gtsam.readG2o(path, True)`` reads it."""
    from slamsteer.io.atomic import write_text

    lines = [g2o_vertex_line(key, graph.values.atPose3(key)) for key in sorted(graph.values.keys())]
    lines += [g2o_edge_line(graph.factors.at(i)) for i in range(graph.factors.size())]
    lines.append(G2O_FIX_LINE)
    write_text(Path(path), "\n".join(lines) + "\n")


def write_g2o(
    graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, path: str | os.PathLike
) -> None:
    """A solved ``graph`` at its optimised ``values`` as ``graph.g2o`` (one :class:`MapGraph`)."""
    out = MapGraph()
    out.add_solved(graph, values)
    write_map_g2o(out, path)


def read_map_g2o(path: str | os.PathLike) -> MapGraph:
    """A map's ``graph.g2o`` back as a :class:`MapGraph` (``gtsam.readG2o``; keys ``X(index)``)."""
    graph, values = gtsam.readG2o(str(path), True)
    out = MapGraph(gtsam.NonlinearFactorGraph(), gtsam.Values())
    for key in values.keys():
        if X(key) != map_origin_key():
            out.values.insert(X(key), values.atPose3(key))
    for i in range(graph.size()):
        factor = graph.at(i)
        a, b = factor.keys()
        out.factors.add(
            gtsam.BetweenFactorPose3(X(a), X(b), factor.measured(), factor.noiseModel())
        )
    return out
