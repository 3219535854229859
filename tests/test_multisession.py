"""Multi-session graph: covariance handed to GTSAM, robustness to a wrong relocalization,
interpolation between relocalized frames, refusal of a run without enough relocalizations."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from slamsteer.geometry import invert, make_pose, rot_z, rotation_angle
from slamsteer.mapping.multisession import (
    MultiSessionConfig,
    _solve,
    build_graph,
    optimize_multisession,
    reloc_noise,
    run_vo_sigma,
)
from slamsteer.mapping.relocalize import Relocalization
from slamsteer.vo.types import FrameEstimate, TrackStatus, VOResult


def gt_path(n: int = 100, step: float = 0.2) -> np.ndarray:
    """world_from_cam (n, 4, 4) of a gently curving drive; camera looks along the path."""
    cam_rot = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # vehicle_from_cam
    yaw = 0.3 * np.sin(np.arange(n) / 40.0)
    xy = np.cumsum(step * np.c_[np.cos(yaw), np.sin(yaw)], axis=0)
    return np.stack([make_pose(rot_z(a) @ cam_rot, (x, y, 1.5)) for (x, y), a in zip(xy, yaw)])


def vo_of(gt: np.ndarray, map_from_vo: np.ndarray, yaw_drift: float = 0.0) -> VOResult:
    """The run's VO: gt seen from another origin, optionally drifting in rotation each frame."""
    poses = [invert(map_from_vo) @ gt[0]]
    drift = make_pose(
        np.array(
            [
                [np.cos(yaw_drift), 0, np.sin(yaw_drift)],
                [0, 1, 0],
                [-np.sin(yaw_drift), 0, np.cos(yaw_drift)],
            ]
        ),
        np.zeros(3),
    )  # about cam y (vertical)
    for i in range(1, len(gt)):
        poses.append(poses[-1] @ invert(gt[i - 1]) @ gt[i] @ drift)
    frames = [
        FrameEstimate(i, 0.1 * i, p, TrackStatus.TRACKED, 100, 0, np.eye(4))
        for i, p in enumerate(poses)
    ]
    return VOResult(frames, [], [], np.zeros((0, 3)), np.zeros((0, 32), np.uint8))


def reloc_at(pose: np.ndarray, sigma_t: float = 0.02, sigma_r: float = 0.002) -> Relocalization:
    cov = np.diag([sigma_r**2] * 3 + [sigma_t**2] * 3)
    return Relocalization(pose.copy(), cov, inliers=120, matches=150, inlier_ratio=0.8)


def perturb(pose: np.ndarray, rng, sigma_t: float, sigma_r: float) -> np.ndarray:
    return (
        pose
        @ gtsam.Pose3.Expmap(np.r_[rng.normal(0, sigma_r, 3), rng.normal(0, sigma_t, 3)]).matrix()
    )


def errors(est: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pos = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    rot = np.degrees(rotation_angle(np.einsum("nji,njk->nik", est[:, :3, :3], gt[:, :3, :3])))
    return pos, rot


def test_single_prior_marginal_equals_the_covariance_passed():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(6, 6))
    cov = a @ a.T * 1e-4 + np.eye(6) * 1e-6  # full, correlated
    pose = gt_path(1)[0]
    config = MultiSessionConfig(reloc_floor_rot_deg=0.0, reloc_floor_trans_m=0.0)
    graph = build_graph(
        np.stack([pose]),
        np.zeros(1, bool),
        [Relocalization(pose, cov, 50, 60, 0.8)],
        config,
        np.ones(1, bool),
    )
    values = gtsam.Values()
    values.insert(gtsam.symbol(config.key_char, 0), gtsam.Pose3(pose))
    marginal = gtsam.Marginals(graph, values).marginalCovariance(gtsam.symbol(config.key_char, 0))
    assert np.allclose(marginal, cov, rtol=1e-6, atol=1e-12)
    # with the floor, the map's own error is added on the diagonal
    floored = MultiSessionConfig(reloc_floor_rot_deg=0.1, reloc_floor_trans_m=0.02)
    model = reloc_noise(Relocalization(pose, cov, 50, 60, 0.8), floored)
    info = model.noise().information() if hasattr(model, "noise") else model.information()
    expect = cov + np.diag([np.radians(0.1) ** 2] * 3 + [0.02**2] * 3)
    assert np.allclose(np.linalg.inv(info), expect, rtol=1e-6)


def test_relocalized_run_lands_on_gt_and_interpolates_between():
    rng = np.random.default_rng(1)
    gt = gt_path()
    map_from_vo = make_pose(rot_z(0.7), (12.0, -3.0, 0.4))
    run = vo_of(gt, map_from_vo, yaw_drift=np.radians(0.02))
    relocs = [
        reloc_at(perturb(gt[i], rng, 0.02, 0.002)) if i % 3 == 0 else None for i in range(len(gt))
    ]
    res = optimize_multisession(run, relocs)
    assert res.relocalized
    assert (
        res.statuses[0] == TrackStatus.RELOCALIZED and res.statuses[1] == TrackStatus.INTERPOLATED
    )
    pos, rot = errors(res.world_from_cam, gt)
    assert np.median(pos) < 0.02 and pos.max() < 0.05 and np.median(rot) < 0.2
    # VO alone, anchored at the first frame, drifts far more
    pos_vo, _ = errors(np.stack([map_from_vo @ f.world_from_cam for f in run.frames]), gt)
    assert pos_vo.max() > 5 * pos.max()


@pytest.mark.parametrize("kernel", ["cauchy", "huber"])
def test_one_wrong_relocalization_does_not_bend_the_run(kernel):
    rng = np.random.default_rng(2)
    gt = gt_path()
    run = vo_of(gt, np.eye(4))
    relocs = [
        reloc_at(perturb(gt[i], rng, 0.02, 0.002)) if i % 5 == 0 else None for i in range(len(gt))
    ]
    relocs[50] = reloc_at(
        gt[50] @ make_pose(np.eye(3), (3.0, 0.0, 0.0))
    )  # 3 m off (camera x: lateral)
    config = MultiSessionConfig(robust_kernel=kernel)
    res = optimize_multisession(run, relocs, config)
    assert res.relocalized
    assert res.report["outliers"] == 1 and res.report["outlier_frames"] == [50]
    assert res.statuses[50] == TrackStatus.INTERPOLATED and res.inliers[50] == 0
    pos, _ = errors(res.world_from_cam, gt)
    assert pos.max() < 0.05, pos.max()
    # the same factors without a robust kernel are bent by it (the check above can fail)
    plain = _solve(_plain_graph(run, relocs, config), gt.copy(), config)[0]
    assert np.linalg.norm(plain[50, :3, 3] - gt[50, :3, 3]) > 0.2


def _plain_graph(run, relocs, config):
    """The graph of build_graph with plain Gaussian priors (no kernel)."""
    graph = gtsam.NonlinearFactorGraph()
    vo = np.stack([f.world_from_cam for f in run.frames])
    full = build_graph(vo, np.zeros(len(vo), bool), relocs, config, np.zeros(len(vo), bool))
    for k in range(full.size()):
        graph.add(full.at(k))
    for i, r in enumerate(relocs):
        if r is not None:
            graph.add(
                gtsam.PriorFactorPose3(
                    gtsam.symbol(config.key_char, i),
                    gtsam.Pose3(r.world_from_cam),
                    gtsam.noiseModel.Gaussian.Covariance(r.covariance),
                )
            )
    return graph


def test_too_few_relocalizations_refuse_the_run():
    gt = gt_path(60)
    run = vo_of(gt, np.eye(4))
    relocs = [reloc_at(gt[i]) if i in (3, 30) else None for i in range(len(gt))]
    res = optimize_multisession(run, relocs)
    assert not res.relocalized and "2 of 60" in res.report["reason"]
    assert np.isnan(res.world_from_cam).all() and set(res.statuses) == {TrackStatus.LOST}


def test_lost_vo_frame_is_bridged_by_relocalizations():
    """Across a VO failure (LOST frame, its pose re-initialised) both halves still land right."""
    rng = np.random.default_rng(3)
    gt = gt_path(80)
    run = vo_of(gt, np.eye(4))
    jump = make_pose(rot_z(0.5), (4.0, 2.0, 0.0))
    for f in run.frames[40:]:
        f.world_from_cam = jump @ f.world_from_cam
    run.frames[40].status = TrackStatus.LOST
    relocs = [
        reloc_at(perturb(gt[i], rng, 0.01, 0.001)) if i % 4 == 1 else None for i in range(len(gt))
    ]
    res = optimize_multisession(run, relocs)
    pos, _ = errors(res.world_from_cam, gt)
    assert res.relocalized and pos.max() < 0.05


def test_run_vo_sigma_recovers_the_runs_own_noise():
    """A VO whose lateral step errs by 3 mm a frame (a random walk) and relocalizations 6 mm off
    laterally (white): the fit from the run's own data finds both within 25 %, for a noisier VO
    a larger sigma; the graph then uses it (in the report) unless told not to."""
    rng = np.random.default_rng(4)
    gt = gt_path(400)
    for s_vo, s_rel in ((0.003, 0.006), (0.012, 0.006)):
        poses = [gt[0].copy()]
        for i in range(1, len(gt)):
            step = invert(gt[i - 1]) @ gt[i]
            step[0, 3] += rng.normal(0, s_vo)  # camera x: lateral
            poses.append(poses[-1] @ step)
        vo = np.stack(poses)
        relocs = []
        for p in gt:
            q = p.copy()
            q[:3, 3] += p[:3, 0] * rng.normal(0, s_rel)
            relocs.append(reloc_at(q, sigma_t=s_rel))
        fit = run_vo_sigma(vo, np.zeros(len(gt), bool), relocs)
        assert fit is not None
        assert abs(fit[0] / s_vo - 1) < 0.25 and abs(fit[1] / s_rel - 1) < 0.25, (fit, s_vo, s_rel)
    run = vo_of(gt, np.eye(4))
    relocs = [reloc_at(p) for p in gt]
    assert "vo_sigma_fit_m" in optimize_multisession(run, relocs).report
    off = MultiSessionConfig(vo_sigma_from_run=False)
    assert "vo_sigma_fit_m" not in optimize_multisession(run, relocs, off).report
    # too few accepted pairs: no fit
    sparse = [r if i % 20 == 0 else None for i, r in enumerate(relocs)]
    assert run_vo_sigma(vo, np.zeros(len(gt), bool), sparse) is None
