"""Stereo VO on a KITTI-like rig at 10 fps through a corner (issue 17), and the KITTI rig itself.

The drive is rendered with :mod:`slamsteer.vo.synthetic` (an exact box world, no simulator):
3 straight frames, 20 frames turning left 2.7 deg a frame (the real KITTI turn that issue 17
started from), 3 straight frames, 0.5 m a frame, 1241x376 images with fx 718.856 px and a
0.537 m baseline.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from eval.bench_vo import turn_report
from slamsteer.camera import StereoRig
from slamsteer.errors import UserError
from slamsteer.vo.config import VOConfig
from slamsteer.vo.odometry import StereoOdometry
from slamsteer.vo.synthetic import BoxWorld, random_texture
from slamsteer.vo.types import TrackStatus

FPS = 10.0
STEP_M = 0.5
TURN_DEG = 2.7


def corner_trajectory(n_in: int, n_turn: int, n_out: int) -> np.ndarray:
    """(N, 4, 4) world_from_cam (OpenCV axes): ``STEP_M`` forward a frame, turning left by
    ``TURN_DEG`` a frame during the ``n_turn`` frames after the first ``n_in``."""
    poses, pose = [], np.eye(4)
    for i in range(n_in + n_turn + n_out):
        poses.append(pose.copy())
        yaw = np.radians(TURN_DEG) if n_in <= i < n_in + n_turn else 0.0
        step = np.eye(4)
        step[:3, :3] = cv2.Rodrigues(np.array([0.0, -yaw, 0.0]))[0]
        step[:3, 3] = [0.0, 0.0, STEP_M]
        pose = pose @ step
    return np.array(poses)


@pytest.fixture(scope="module")
def corner():
    """The KITTI rig's calibration, the true poses and the rendered stereo frames."""
    calib = StereoRig.kitti().calib
    rng = np.random.default_rng(5)
    textures = np.stack([random_texture(rng, 512) for _ in range(6)])
    # 22 m wide, 5.15 m high (floor 1.65 m below the camera), 32 m long: room for the corner
    world = BoxWorld(np.array([-14.0, -3.5, -6.0]), np.array([8.0, 1.65, 26.0]), textures, 0.04)
    poses = corner_trajectory(3, 20, 3)
    frames = [world.frame(i, i / FPS, p, calib) for i, p in enumerate(poses)]
    return calib, poses, frames


def _track(corner, **overrides):
    calib, poses, frames = corner
    vo = StereoOdometry(calib, VOConfig(**overrides))
    estimates = [vo.track(f) for f in frames]
    return vo.result(), estimates


def test_kitti_rig_geometry():
    rig = StereoRig.kitti()
    c = rig.calib
    assert (c.width, c.height) == (1241, 376)
    assert c.fx == pytest.approx(718.856, abs=1e-6) and c.fy == pytest.approx(718.856, abs=1e-6)
    assert c.baseline == pytest.approx(0.537)
    left = rig.world_from_left(np.eye(4))
    right = rig.world_from_right(np.eye(4))
    assert left[2, 3] == pytest.approx(1.65) and right[2, 3] == pytest.approx(1.65)
    # centred on the car: left camera half a baseline to the left (vehicle +y), right to the right
    assert left[1, 3] == pytest.approx(0.2685) and right[1, 3] == pytest.approx(-0.2685)
    np.testing.assert_allclose(left[:3, 2], [1.0, 0.0, 0.0], atol=1e-12)  # looks forward


def test_record_config_kitti_rig_and_its_fixed_size():
    from slamsteer.sim.record import RecordConfig, make_rig

    rig = make_rig(RecordConfig(rig="kitti", fps=10.0))
    assert (rig.width, rig.height) == (1241, 376)
    assert make_rig(RecordConfig()).width == 512
    with pytest.raises(UserError, match="size"):
        make_rig(RecordConfig(rig="kitti", size=640))
    # settings at their defaults stay out of a recording's identity (old runs still resume)
    keys = RecordConfig().content_keys()
    assert "rig" not in keys and "start_m" not in keys
    assert RecordConfig(rig="kitti", start_m=120.0).content_keys()["start_m"] == 120.0


def test_corner_at_10_fps_tracks_within_the_scatter_bound(corner):
    _, poses, frames = corner
    res, estimates = _track(corner)
    assert all(e.status == TrackStatus.TRACKED for e in estimates)
    est = np.array([f.world_from_cam for f in res.frames])
    rep = turn_report(poses, est, np.array([f.timestamp for f in frames]))
    turn = rep["turn"]
    assert turn["steps"] == 20 and turn["max_rate_dps"] == pytest.approx(TURN_DEG * FPS)
    # measured 0.40 % scatter, mean 1.003 (0.97 % without refine_frames; issue 17: <= 2 %)
    assert turn["ratio_std"] <= 0.02
    assert abs(turn["ratio_mean"] - 1.0) <= 0.01
    assert turn["t_rel_pct"] <= 1.0


def test_landmarks_seen_by_one_keyframe_follow_its_adjusted_pose(corner):
    """With ``ba_move_unselected`` a landmark no window held (seen by its keyframe alone) sits
    where that keyframe's final pose puts its stereo point; without it, where the keyframe's
    pose before bundle adjustment did (centimetres off)."""

    def worst_offset_m(res) -> float:
        seen = np.concatenate([kf.landmark_ids for kf in res.keyframes])
        ids, counts = np.unique(seen, return_counts=True)
        single = set(ids[counts == 1].tolist())
        worst = 0.0
        for kf in res.keyframes[1:]:  # the first is the gauge prior of every window
            sel = np.array([i in single for i in kf.landmark_ids.tolist()])
            if not sel.any():
                continue
            T = kf.world_from_cam
            predicted = kf.points_cam[sel] @ T[:3, :3].T + T[:3, 3]
            off = np.linalg.norm(res.landmarks_world[kf.landmark_ids[sel]] - predicted, axis=1)
            worst = max(worst, float(off.max()))
        return worst

    moved, _ = _track(corner, ba_move_unselected=True)
    assert worst_offset_m(moved) < 1e-6
    kept, _ = _track(corner)
    assert worst_offset_m(kept) > 1e-4


def test_turn_report_splits_turns_from_straights():
    """Steps 5 % long in the turn only: the turn part shows it, the straights do not; each part's
    time per frame is the mean of its frames' times, its ATE grows only where the error is."""
    gt = corner_trajectory(3, 20, 3)
    steps = np.linalg.inv(gt[:-1]) @ gt[1:]
    est = [gt[0]]
    for i, step in enumerate(steps):
        step = step.copy()
        if 3 <= i < 23:  # the turning steps
            step[:3, 3] *= 1.05
        est.append(est[-1] @ step)
    times = np.arange(len(gt)) / FPS
    frame_ms = np.where((np.arange(len(gt)) >= 4) & (np.arange(len(gt)) <= 23), 30.0, 10.0)
    rep = turn_report(gt, np.array(est), times, frame_ms=frame_ms)
    turn, straight = rep["turn"], rep["straight"]
    assert (turn["steps"], straight["steps"]) == (20, 5)
    assert turn["ratio_mean"] == pytest.approx(1.05) and turn["ratio_std"] == pytest.approx(0.0)
    assert straight["ratio_mean"] == pytest.approx(1.0)
    assert (turn["ms_per_frame"], straight["ms_per_frame"]) == (30.0, 10.0)
    exact = turn_report(gt, gt, times)
    assert exact["turn"]["ate_m"] == pytest.approx(0.0, abs=1e-9)
    assert exact["turn"]["ms_per_frame"] is None
    assert turn["ate_m"] > 0.05


def test_frames_refined_against_the_adjusted_landmarks_keep_the_corner_steps_even(corner):
    """``refine_frames`` re-solves the frames between keyframes against the landmarks as bundle
    adjustment left them: the turn's step-length scatter falls (measured 0.97 % without, 0.40 %
    with), and nothing the tracking made changes (keyframes, their poses, the frame count)."""
    poses = corner[1]
    times = np.arange(len(poses)) / FPS
    plain, _ = _track(corner, refine_frames=False)
    refined, _ = _track(corner, refine_frames=True)
    assert len(refined.keyframes) == len(plain.keyframes) < len(poses)
    for a, b in zip(plain.keyframes, refined.keyframes):
        np.testing.assert_array_equal(a.world_from_cam, b.world_from_cam)
    est = np.array([f.world_from_cam for f in refined.frames])
    turn = turn_report(poses, est, times)["turn"]
    assert turn["ratio_std"] <= 0.006
    assert abs(turn["ratio_mean"] - 1.0) <= 0.01
    moved = [
        np.linalg.norm(a.world_from_cam[:3, 3] - b.world_from_cam[:3, 3])
        for a, b in zip(plain.frames, refined.frames)
    ]
    assert max(moved) > 1e-4  # the frames between keyframes did move
