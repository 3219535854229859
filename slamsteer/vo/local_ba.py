"""Sliding-window stereo bundle adjustment with GTSAM.

Keyframe poses are ``X(k)`` (gtsam.Pose3, ``world_from_cam`` of the left camera), landmarks
``L(j)`` (gtsam.Point3, world metres). Each stereo observation (uL, uR, v) in pixels is a
``GenericStereoFactor3D`` with a robust (Huber or Cauchy) isotropic noise model; the oldest
keyframe of the window is held by a tight prior (the gauge). Optimised in batch over the
window, which on windows of 5-10 keyframes is faster in Python than an incremental smoother:
by default with Gauss-Newton steps (``ba_solver="gauss_newton"``, one per window) whose
elimination, landmarks first, also yields the joint covariance of the window's poses; or with
GTSAM's Levenberg-Marquardt followed by a ``Marginals`` factorisation. A keyframe's factors are
built once and reused by every window it is in.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from slamsteer.geometry import invert
from slamsteer.io.calib import StereoCalib
from slamsteer.vo.config import VOConfig

#: Sigma of the gauge prior on the oldest window keyframe (rad, m).
GAUGE_SIGMA = 1e-6
#: ``L(j) == _L0 + j`` (gtsam.Symbol: the character in the top byte), for keys made in bulk.
_L0 = np.int64(L(0))


@dataclass
class StereoObservations:
    """The stereo measurements of one keyframe: ``landmark_ids`` (n,) int64 and ``uv`` (n, 3)
    float64 columns uL, uR, v in pixels. The measurements are fixed once made, so their GTSAM
    factors are built once (:meth:`factors`) and reused by every window the keyframe is in."""

    landmark_ids: np.ndarray
    uv: np.ndarray
    _factors: tuple | None = field(default=None, init=False, repr=False, compare=False)

    def factors(
        self, keyframe_id: int, K: gtsam.Cal3_S2Stereo, noise: gtsam.noiseModel.Base
    ) -> list[gtsam.GenericStereoFactor3D]:
        """The ``GenericStereoFactor3D`` of every measurement (between ``X(keyframe_id)`` and
        ``L(landmark_id)``), in the order of ``landmark_ids``; cached for this (id, K, noise)."""
        key = (keyframe_id, id(K), id(noise))
        if self._factors is None or self._factors[0] != key:
            xk = X(keyframe_id)
            lkeys = (self.landmark_ids + _L0).tolist()
            made = [
                gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(ul, ur, v), noise, xk, lk, K)
                for lk, (ul, ur, v) in zip(lkeys, self.uv.tolist())
            ]
            # K and noise are held with the key so that their ids stay theirs
            self._factors = (key, made, K, noise)
        return self._factors[1]

    def subset(self, keep: np.ndarray) -> StereoObservations:
        """The measurements where ``keep`` (n,) bool is set, with their cached factors."""
        out = StereoObservations(self.landmark_ids[keep], self.uv[keep])
        if self._factors is not None:
            key, made, K, noise = self._factors
            out._factors = (key, [f for f, k in zip(made, keep.tolist()) if k], K, noise)
        return out


@dataclass
class BAResult:
    """Optimised window. ``poses`` keyframe id -> 4x4 world_from_cam; ``landmarks`` id -> (3,)
    world metres; ``relative_covariances`` (a, b) -> 6x6 covariance of ``a_from_b`` in GTSAM
    tangent order (rx, ry, rz, tx, ty, tz) for consecutive window keyframes (when asked)."""

    poses: dict[int, np.ndarray]
    landmark_ids: np.ndarray
    landmarks_world: np.ndarray
    error_before: float
    error_after: float
    iterations: int
    factors: int
    relative_covariances: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)
    #: wall seconds of "build", "optimize", "marginals"; process CPU seconds as "NAME_cpu"
    timing_s: dict[str, float] = field(default_factory=dict)


def stereo_calibration(calib: StereoCalib) -> gtsam.Cal3_S2Stereo:
    """GTSAM stereo calibration (fx, fy, skew 0, cx, cy, baseline metres)."""
    return gtsam.Cal3_S2Stereo(calib.fx, calib.fy, 0.0, calib.cx, calib.cy, calib.baseline)


def stereo_residuals(
    calib: StereoCalib, world_from_cam: np.ndarray, points_world: np.ndarray, uv: np.ndarray
) -> np.ndarray:
    """Reprojection error (N,) in pixels, the norm over (uL, uR, v), of landmarks
    ``points_world`` (N, 3) metres against their stereo measurements ``uv`` (N, 3) px in the
    keyframe at ``world_from_cam`` (4x4, left camera); inf for a landmark behind the camera."""
    cam_from_world = invert(world_from_cam)
    p = points_world @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = np.where(p[:, 2] > 1e-9, p[:, 2], np.nan)
    u_left = calib.fx * p[:, 0] / z + calib.cx
    predicted = np.stack(
        [u_left, u_left - calib.fx * calib.baseline / z, calib.fy * p[:, 1] / z + calib.cy], 1
    )
    err = np.linalg.norm(predicted - uv, axis=1)
    return np.where(np.isfinite(err), err, np.inf)


_SHARED: dict[tuple, object] = {}


def _shared(key: tuple, make):
    """One object per ``key`` (calibrations and noise models are reused across windows, which
    also keeps the factor caches of :class:`StereoObservations` valid)."""
    if key not in _SHARED:
        if len(_SHARED) > 64:
            _SHARED.clear()
        _SHARED[key] = make()
    return _SHARED[key]


def shared_stereo_calibration(calib: StereoCalib) -> gtsam.Cal3_S2Stereo:
    """:func:`stereo_calibration`, one object per distinct calibration."""
    key = ("K", calib.fx, calib.fy, calib.cx, calib.cy, calib.baseline)
    return _shared(key, lambda: stereo_calibration(calib))


def shared_measurement_noise(config: VOConfig) -> gtsam.noiseModel.Base:
    """:func:`measurement_noise`, one object per distinct (sigma, kernel, width)."""
    key = ("noise", config.ba_sigma_px, config.ba_robust, config.ba_robust_k)
    return _shared(key, lambda: measurement_noise(config))


def measurement_noise(config: VOConfig) -> gtsam.noiseModel.Base:
    """Robust isotropic 3-D stereo measurement noise (pixels) from the config."""
    base = gtsam.noiseModel.Isotropic.Sigma(3, config.ba_sigma_px)
    kernel = (
        gtsam.noiseModel.mEstimator.Huber
        if config.ba_robust == "huber"
        else gtsam.noiseModel.mEstimator.Cauchy
    ).Create(config.ba_robust_k)
    return gtsam.noiseModel.Robust.Create(kernel, base)


def build_graph(
    calib: StereoCalib,
    kf_poses: dict[int, np.ndarray],
    observations: dict[int, StereoObservations],
    landmark_ids: np.ndarray,
    config: VOConfig,
) -> gtsam.NonlinearFactorGraph:
    """Factor graph of the window: stereo factors of the selected landmarks seen by the
    keyframes of ``kf_poses``, plus a tight gauge prior on the oldest keyframe."""
    kf_ids = sorted(kf_poses)
    K = shared_stereo_calibration(calib)
    noise = shared_measurement_noise(config)
    graph = gtsam.NonlinearFactorGraph()
    top = max(int(landmark_ids.max()) if len(landmark_ids) else -1, 0)
    for k in kf_ids:
        top = max(top, int(observations[k].landmark_ids.max(initial=-1)))
    selected = np.zeros(top + 1, bool)  # a look-up table by landmark id (np.isin sorts)
    selected[landmark_ids] = True
    for k in kf_ids:
        obs = observations[k]
        factors = obs.factors(k, K, noise)
        # in measurement order, as the loop over the selected indices added them
        for _ in map(graph.add, itertools.compress(factors, selected[obs.landmark_ids].tolist())):
            pass
    prior = gtsam.noiseModel.Isotropic.Sigma(6, GAUGE_SIGMA)
    graph.add(gtsam.PriorFactorPose3(X(kf_ids[0]), gtsam.Pose3(kf_poses[kf_ids[0]]), prior))
    return graph


def select_landmarks(
    kf_ids: list[int], observations: dict[int, StereoObservations], max_landmarks: int
) -> np.ndarray:
    """Landmarks seen by at least two window keyframes (the ones that constrain poses), the most
    observed first, at most ``max_landmarks``. Returns (M,) int64 ids."""
    if not kf_ids:
        return np.zeros(0, np.int64)
    ids = np.concatenate([observations[k].landmark_ids for k in kf_ids])
    uniq, counts = np.unique(ids, return_counts=True)
    multi = counts >= 2
    uniq, counts = uniq[multi], counts[multi]
    if len(uniq) > max_landmarks:
        keep = np.argsort(-counts, kind="stable")[:max_landmarks]
        uniq = np.sort(uniq[keep])
    return uniq.astype(np.int64)


def relative_covariance(
    a_pose: gtsam.Pose3,
    b_pose: gtsam.Pose3,
    cov_aa: np.ndarray,
    cov_ab: np.ndarray,
    cov_bb: np.ndarray,
) -> np.ndarray:
    """6x6 covariance of ``a_from_b = a^-1 b`` from the joint marginal of (a, b).

    With right perturbations ``a Exp(da)``, ``b Exp(db)``: ``d(a_from_b) = db - Ad(b^-1 a) da``.
    """
    rel = a_pose.between(b_pose)
    Ha = -rel.inverse().AdjointMap()
    J = np.hstack([Ha, np.eye(6)])
    joint = np.block([[cov_aa, cov_ab], [cov_ab.T, cov_bb]])
    cov = J @ joint @ J.T
    return 0.5 * (cov + cov.T)


def _gauss_newton(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    landmark_ids: np.ndarray,
    pose_keys: gtsam.KeyVector,
    config: VOConfig,
    error: float,
) -> tuple[gtsam.Values, float, int, gtsam.GaussianBayesTree | None]:
    """At most ``ba_iterations`` Gauss-Newton steps, each kept only if it lowers the robust
    error. Landmarks are eliminated first (the Schur complement), so the poses end up in the
    root clique of the Bayes tree and their joint marginal is read off the same elimination that
    solved the step: no second factorisation as with ``gtsam.Marginals``. Returns the values,
    their error, the steps taken and the Bayes tree of the last linearisation (at the values
    before the last kept step: the covariance is that of the linearisation point, within a few
    percent of the one at the optimum)."""
    ordering = gtsam.Ordering()
    for lk in (landmark_ids + _L0).tolist():
        ordering.push_back(lk)
    for xk in pose_keys:
        ordering.push_back(xk)
    bayes_tree = None
    steps = 0
    for _ in range(config.ba_iterations):
        tree = graph.linearize(values).eliminateMultifrontal(ordering)
        candidate = values.retract(tree.optimize())
        new_error = graph.error(candidate)
        bayes_tree = tree  # linearised at ``values``
        if not new_error < error:
            break
        steps += 1
        relative = (error - new_error) / max(error, 1e-300)
        values, error = candidate, new_error
        if relative < 1e-4 or error < 1e-6:
            break
    return values, error, steps, bayes_tree


def local_bundle_adjustment(
    calib: StereoCalib,
    kf_poses: dict[int, np.ndarray],
    observations: dict[int, StereoObservations],
    landmarks_world: np.ndarray,
    config: VOConfig,
    covariances: bool = False,
) -> BAResult | None:
    """Bundle-adjust the keyframes of ``kf_poses`` (id -> 4x4 world_from_cam, oldest first held
    fixed) and the landmarks they share; ``landmarks_world`` (M_all, 3) is the landmark table
    indexed by landmark id (initial values). Returns None when the window has fewer than two
    keyframes or no shared landmark. With ``covariances``, also the marginal covariances of the
    relative poses of consecutive keyframes. ``config.ba_solver`` picks GTSAM's
    Levenberg-Marquardt (then one ``Marginals`` elimination for the covariances) or Gauss-Newton
    steps whose last elimination also gives the covariances (see :func:`_gauss_newton`)."""
    t0, c0 = time.perf_counter(), time.process_time()
    kf_ids = sorted(kf_poses)
    if len(kf_ids) < 2:
        return None
    landmark_ids = select_landmarks(kf_ids, observations, config.ba_max_landmarks)
    if len(landmark_ids) < 3:
        return None
    graph = build_graph(calib, kf_poses, observations, landmark_ids, config)
    values = gtsam.Values()
    for k in kf_ids:
        values.insert(X(k), gtsam.Pose3(kf_poses[k]))
    for lk, p in zip((landmark_ids + _L0).tolist(), landmarks_world[landmark_ids]):
        values.insertPoint3(lk, p)
    error_before = graph.error(values)
    t1, c1 = time.perf_counter(), time.process_time()
    pose_keys = gtsam.KeyVector([X(k) for k in kf_ids])
    joint = None
    solved = None
    if config.ba_solver == "gauss_newton":
        try:
            solved = _gauss_newton(graph, values, landmark_ids, pose_keys, config, error_before)
        except RuntimeError:
            solved = None  # indeterminant system: LM's damping copes with it
    if solved is not None:
        result, error_after, iterations, bayes_tree = solved
        t2, c2 = time.perf_counter(), time.process_time()
        if covariances and bayes_tree is not None:
            try:
                joint = bayes_tree.jointMarginalCovariance(pose_keys)
            except RuntimeError:
                joint = None
    else:
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(config.ba_iterations)
        params.setRelativeErrorTol(1e-4)
        params.setAbsoluteErrorTol(1e-6)
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        result = optimizer.optimize()
        error_after = graph.error(result)
        iterations = int(optimizer.iterations())
        t2, c2 = time.perf_counter(), time.process_time()
        if covariances:
            try:
                # one joint marginal over the whole window instead of one per pair
                joint = gtsam.Marginals(graph, result).jointMarginalCovariance(pose_keys)
            except RuntimeError:
                joint = None  # indeterminant system: the caller falls back to the model
    poses = {k: result.atPose3(X(k)).matrix() for k in kf_ids}
    # extractPoint3 gives every Point3 value in key order, i.e. by landmark id (sorted)
    points = np.asarray(gtsam.utilities.extractPoint3(result), dtype=np.float64)
    out = BAResult(
        poses,
        landmark_ids,
        points.reshape(-1, 3),
        float(error_before),
        float(error_after),
        iterations,
        int(graph.size()),
    )
    if joint is not None:
        for a, b in itertools.pairwise(kf_ids):
            out.relative_covariances[(a, b)] = relative_covariance(
                result.atPose3(X(a)),
                result.atPose3(X(b)),
                joint.at(X(a), X(a)),
                joint.at(X(a), X(b)),
                joint.at(X(b), X(b)),
            )
    t3, c3 = time.perf_counter(), time.process_time()
    out.timing_s = {"build": t1 - t0, "optimize": t2 - t1, "marginals": t3 - t2}
    out.timing_s.update({"build_cpu": c1 - c0, "optimize_cpu": c2 - c1, "marginals_cpu": c3 - c2})
    return out
