"""Pose graph: a loop closure fixes drift around a square; a wrong loop is down-weighted by the
robust kernel; keys, frame attachment and g2o output."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from slamsteer.geometry import invert, make_pose, rot_z
from slamsteer.mapping.config import PoseGraphConfig
from slamsteer.mapping.posegraph import (
    NoiseModels,
    build_graph,
    frame_poses,
    initial_values,
    key_to_run_keyframe,
    keyframe_poses,
    optimize,
    pose_key,
    write_g2o,
)
from slamsteer.vo.types import FrameEstimate, Keyframe, OdometryEdge, TrackStatus

SIGMA_ROT, SIGMA_TRANS = 0.01, 0.05
COV = np.diag([SIGMA_ROT**2] * 3 + [SIGMA_TRANS**2] * 3)


def square_truth(side: float = 10.0, per_side: int = 10) -> np.ndarray:
    """world_from_cam of keyframes driving once around a square (camera z forward along the
    road, y down), ending back at the start: (4 * per_side + 1, 4, 4)."""
    cam_in_vehicle = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    poses = []
    x, y, yaw = 0.0, 0.0, 0.0
    step = side / per_side
    for _ in range(4):
        for _ in range(per_side):
            poses.append(make_pose(rot_z(yaw) @ cam_in_vehicle, (x, y, 1.5)))
            x += step * np.cos(yaw)
            y += step * np.sin(yaw)
        yaw += np.pi / 2
    poses.append(make_pose(rot_z(yaw) @ cam_in_vehicle, (x, y, 1.5)))
    return np.array(poses)


def noisy_run(truth: np.ndarray, seed: int = 0) -> tuple[list[Keyframe], list[OdometryEdge]]:
    """Keyframes at dead-reckoned poses of biased, noisy odometry and the odometry edges."""
    rng = np.random.default_rng(seed)
    edges, poses = [], [truth[0]]
    for i in range(len(truth) - 1):
        rel = invert(truth[i]) @ truth[i + 1]
        noise = make_pose(
            gtsam.Rot3.Expmap(rng.normal(0, SIGMA_ROT / 2, 3) + np.array([0.0, 0.004, 0.0])).matrix(),
            rng.normal(0, SIGMA_TRANS / 2, 3),
        )
        meas = rel @ noise
        edges.append(OdometryEdge(i, i + 1, meas, COV.copy()))
        poses.append(poses[-1] @ meas)
    empty = np.zeros((0, 2), np.float32)
    kfs = [
        Keyframe(i, i, float(i), p, empty, np.zeros((0, 32), np.uint8), np.zeros((0, 3)), np.zeros(0, np.int64))
        for i, p in enumerate(poses)
    ]
    return kfs, edges


def solve(kfs, edges, config=None):
    config = config or PoseGraphConfig()
    noise = NoiseModels.from_config(config)
    graph = build_graph(edges, noise, prior_keyframe=kfs[0])
    values, report = optimize(graph, initial_values(kfs), config)
    return np.array([keyframe_poses(values, [k.id])[k.id] for k in kfs]), report, graph, values


def position_errors(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.linalg.norm(est[:, :3, 3] - truth[:, :3, 3], axis=1)


def loop_edge(truth, a, b, a_from_b=None) -> OdometryEdge:
    rel = invert(truth[a]) @ truth[b] if a_from_b is None else a_from_b
    return OdometryEdge(a, b, rel, np.eye(6), kind="loop")


def test_loop_closure_recovers_the_square():
    truth = square_truth()
    kfs, edges = noisy_run(truth)
    vo_only, report_vo, *_ = solve(kfs, edges)
    assert position_errors(vo_only, truth)[-1] > 1.5, "odometry should drift without a loop"
    closed, report, *_ = solve(kfs, edges + [loop_edge(truth, 0, len(truth) - 1)])
    err = position_errors(closed, truth)
    assert err[-1] < 0.15
    assert err.max() < 0.4
    assert report.iterations > 0 and np.isfinite(report.error_after)
    assert report.loop_whitened_residuals and report.loop_whitened_residuals[0] < 3.0
    single, report_single, *_ = solve(kfs, edges + [loop_edge(truth, 0, len(truth) - 1)],
                                      PoseGraphConfig(graduated_steps=1))
    assert report_single.loop_whitened_residuals[0] > 10.0, "a narrow kernel alone drops the drifted loop"


def test_wrong_loop_is_rejected_by_the_robust_kernel():
    truth = square_truth()
    kfs, edges = noisy_run(truth, seed=1)
    good = loop_edge(truth, 0, len(truth) - 1)
    wrong = loop_edge(truth, 10, 30, a_from_b=np.eye(4))  # opposite sides claimed to coincide
    est, report, *_ = solve(kfs, edges + [good, wrong])
    assert position_errors(est, truth).max() < 0.4
    assert report.loop_whitened_residuals[0] < 3.0
    assert report.loop_whitened_residuals[1] > 50.0  # the wrong loop is left unsatisfied
    plain, *_ = solve(kfs, edges + [good, wrong], PoseGraphConfig(robust_kernel="none"))
    assert position_errors(plain, truth).max() > 2.0, "without a kernel the wrong loop should pull"


def test_keys_per_run_and_frame_attachment(tmp_path):
    assert key_to_run_keyframe(pose_key(7, run_index=2)) == (2, 7)
    assert pose_key(7, 0) != pose_key(7, 1)
    with pytest.raises(ValueError):
        pose_key(-1)
    truth = square_truth(per_side=3)
    kfs, edges = noisy_run(truth)
    est, report, graph, values = solve(kfs, edges + [loop_edge(truth, 0, len(truth) - 1)])
    kf_from_cam = make_pose(rot_z(0.1), (0.2, 0.0, 1.0))
    frames = [FrameEstimate(0, 0.0, kfs[3].world_from_cam @ kf_from_cam, TrackStatus.TRACKED, 50, 3, kf_from_cam)]
    poses = frame_poses(frames, keyframe_poses(values, [k.id for k in kfs]))
    np.testing.assert_allclose(poses[0], est[3] @ kf_from_cam, atol=1e-12)
    path = tmp_path / "graph.g2o"
    write_g2o(graph, values, path)
    graph2, values2 = gtsam.readG2o(str(path), True)
    assert values2.size() == len(kfs)
    assert graph2.size() == len(edges) + 1  # between factors (the prior is not a g2o edge)
    np.testing.assert_allclose(values2.atPose3(3).matrix(), est[3], atol=1e-4)  # g2o text precision
