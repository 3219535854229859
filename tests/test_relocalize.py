"""Relocalization: PnP pose and covariance conversion, and whole synthetic runs into a map.

Synthetic world: a straight road along world +x (z up) between two textured walls; every 3D
point has its own random 32-byte descriptor. The map's keyframes see these points from a
reference drive; the other run sees the same points (same descriptors, a few bits flipped) from a
path offset to the left, plus clutter keypoints with random descriptors.
"""

from __future__ import annotations

import numpy as np
import pytest

from slamsteer.geometry import (
    invert,
    make_pose,
    rot_z,
    rotation_angle,
    vehicle_from_cam,
    world_from_vehicle,
)
from slamsteer.io.calib import StereoCalib
from slamsteer.mapping.colmap_export import colmap_camera
from slamsteer.mapping.multisession import MultiSessionConfig, merge_run, optimize_multisession
from slamsteer.mapping.relocalize import (
    MapIndex,
    RelocalizeConfig,
    gtsam_covariance_from_colmap,
    relocalize_frame,
    relocalize_run,
)
from slamsteer.vo.types import FrameEstimate, Keyframe, TrackStatus, VOResult

CALIB = StereoCalib.from_intrinsics(
    fx=400.0, cx=320.0, cy=240.0, baseline=0.5, width=640, height=480
)
VEHICLE_FROM_CAM = vehicle_from_cam(1.5, 0.0, 1.5)


def make_world(seed: int, n: int = 3000, wall_y: float = 7.0) -> tuple[np.ndarray, np.ndarray]:
    """Points (n, 3) on two walls and the ground along x in [-10, 120], descriptors (n, 32)."""
    rng = np.random.default_rng(seed)
    side = rng.choice([-1.0, 1.0], n)
    pts = np.c_[
        rng.uniform(-10, 120, n), side * wall_y + rng.normal(0, 0.3, n), rng.uniform(0.0, 6.0, n)
    ]
    return pts, rng.integers(0, 256, (n, 32), dtype=np.uint8)


def cam_pose(x: float, y: float, yaw: float) -> np.ndarray:
    """world_from_cam of the left camera of a car at (x, y) heading ``yaw``."""
    return world_from_vehicle(x, y, yaw) @ VEHICLE_FROM_CAM


def visible(points: np.ndarray, world_from_cam: np.ndarray, max_depth: float = 35.0):
    cam_from_world = invert(world_from_cam)
    pc = points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = np.maximum(pc[:, 2], 1e-9)
    uv = np.c_[CALIB.fx * pc[:, 0] / z + CALIB.cx, CALIB.fy * pc[:, 1] / z + CALIB.cy]
    ok = (
        (pc[:, 2] > 1.0)
        & (pc[:, 2] < max_depth)
        & (uv[:, 0] >= 0)
        & (uv[:, 0] < CALIB.width)
        & (uv[:, 1] >= 0)
        & (uv[:, 1] < CALIB.height)
    )
    return ok, pc, uv


def flip_bits(desc: np.ndarray, rng: np.random.Generator, n_bits: int = 3) -> np.ndarray:
    out = desc.copy()
    rows = np.repeat(np.arange(len(out)), n_bits)
    bits = rng.integers(0, 256, len(rows))
    np.bitwise_xor.at(out, (rows, bits // 8), (1 << (bits % 8)).astype(np.uint8))
    return out


def make_map(points: np.ndarray, descs: np.ndarray, xs: np.ndarray, rng) -> list[Keyframe]:
    kfs = []
    for k, x in enumerate(xs):
        wc = cam_pose(x, 0.2 * np.sin(x / 15.0), 0.02 * np.cos(x / 15.0))
        ok, pc, uv = visible(points, wc)
        idx = np.flatnonzero(ok)
        # stereo triangulation error of the map: a few mm at 10 m
        noise = rng.normal(0, 1, (len(idx), 3)) * (0.0005 * pc[idx, 2:3] ** 2 / 5.0)
        kfs.append(
            Keyframe(
                id=k,
                frame_index=k,
                timestamp=float(k),
                world_from_cam=wc,
                keypoints=uv[idx].astype(np.float32),
                descriptors=descs[idx],
                points_cam=pc[idx] + noise,
                landmark_ids=idx.astype(np.int64),
            )
        )
    return kfs


def make_run(
    points,
    descs,
    gt_world_from_cam: np.ndarray,
    rng,
    yaw_drift_per_frame: float = 2e-4,
    clutter: int = 150,
):
    """A run's VOResult (own VO frame, drifting in yaw) and its per-frame features."""
    n = len(gt_world_from_cam)
    vo = [np.eye(4)]
    for i in range(1, n):
        rel = invert(gt_world_from_cam[i - 1]) @ gt_world_from_cam[i]
        drift = make_pose(rot_z(yaw_drift_per_frame), (0.0, 0.0, 0.0))
        vo.append(vo[-1] @ rel @ invert(VEHICLE_FROM_CAM) @ drift @ VEHICLE_FROM_CAM)
    frames = [
        FrameEstimate(i, i / 10.0, vo[i], TrackStatus.TRACKED, 200, 0, np.eye(4)) for i in range(n)
    ]
    feats = []
    for wc in gt_world_from_cam:
        ok, _, uv = visible(points, wc)
        idx = np.flatnonzero(ok)
        kp = uv[idx] + rng.normal(0, 0.5, (len(idx), 2))
        d = flip_bits(descs[idx], rng)
        kp = np.r_[kp, rng.uniform([0, 0], [CALIB.width, CALIB.height], (clutter, 2))]
        d = np.r_[d, rng.integers(0, 256, (clutter, 32), dtype=np.uint8)]
        perm = rng.permutation(len(kp))
        feats.append((kp[perm].astype(np.float32), d[perm]))
    return VOResult(
        frames=frames,
        keyframes=[],
        edges=[],
        landmarks_world=np.zeros((0, 3)),
        landmark_descriptors=np.zeros((0, 32), np.uint8),
    ), feats


def lateral_error(est: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """|error| along world y (the lateral direction of this straight road), metres."""
    return np.abs(est[:, 1, 3] - gt[:, 1, 3])


# ---------------------------------------------------------------------------- PnP and covariance


def test_pnp_recovers_pose_and_covariance_matches_reprojection_jacobian():
    import gtsam
    import pycolmap

    rng = np.random.default_rng(1)
    points, descs = make_world(1)
    wc = cam_pose(20.0, 0.4, 0.05)
    ok, _, uv = visible(points, wc)
    idx = np.flatnonzero(ok)
    uv_noisy = uv[idx] + rng.normal(0, 1e-3, (len(idx), 2))
    kf = Keyframe(
        0,
        0,
        0.0,
        np.eye(4),
        uv_noisy.astype(np.float32),
        descs[idx],
        points[idx],
        idx.astype(np.int64),
    )
    index = MapIndex.from_keyframes([kf])
    config = RelocalizeConfig(max_pnp_points=100_000)  # the covariance of all points
    reloc = relocalize_frame(uv_noisy, descs[idx], index, CALIB, config, candidates=[0])
    assert reloc is not None and reloc.inliers == len(idx)
    dt = np.linalg.norm(reloc.world_from_cam[:3, 3] - wc[:3, 3])
    dr = np.degrees(rotation_angle(reloc.world_from_cam[:3, :3].T @ wc[:3, :3]))
    assert dt < 1e-3 and dr < 1e-3

    # covariance of a right perturbation of world_from_cam (GTSAM order) = (J^T J)^-1 of the
    # reprojection residuals, J by finite differences through gtsam.Pose3 retract.
    pw = points[idx]
    pose = gtsam.Pose3(reloc.world_from_cam)

    def residuals(p):
        cw = invert(p.matrix())
        pc = pw @ cw[:3, :3].T + cw[:3, 3]
        return (
            np.c_[
                CALIB.fx * pc[:, 0] / pc[:, 2] + CALIB.cx, CALIB.fy * pc[:, 1] / pc[:, 2] + CALIB.cy
            ]
            - uv_noisy
        ).ravel()

    jac = np.zeros((2 * len(idx), 6))
    h = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        jac[:, k] = (residuals(pose.retract(d)) - residuals(pose.retract(-d))) / (2 * h)
    expected = np.linalg.inv(jac.T @ jac)
    assert np.allclose(reloc.covariance, expected, rtol=1e-3, atol=1e-3 * np.abs(expected).max())
    # and pixel_sigma scales it by sigma^2
    reloc2 = relocalize_frame(
        uv_noisy,
        descs[idx],
        index,
        CALIB,
        RelocalizeConfig(pixel_sigma=2.0, max_pnp_points=100_000),
        candidates=[0],
    )
    assert np.allclose(reloc2.covariance, 4.0 * reloc.covariance, rtol=1e-6)

    # the conversion alone, on pycolmap's raw output
    raw = pycolmap.estimate_and_refine_absolute_pose(
        uv_noisy, pw, colmap_camera(CALIB), return_covariance=True
    )
    cfw = np.eye(4)
    cfw[:3, :] = raw["cam_from_world"].matrix()
    wrong = raw["covariance"]  # taken as is, the rotation block is 4x too small
    assert not np.allclose(wrong[:3, :3], expected[:3, :3], rtol=0.1)
    assert np.allclose(
        gtsam_covariance_from_colmap(raw["covariance"], cfw),
        expected,
        rtol=1e-3,
        atol=1e-3 * np.abs(expected).max(),
    )


def test_relocalize_frame_rejects_unrelated_descriptors():
    points, descs = make_world(2)
    other_points, other_descs = make_world(99)
    wc = cam_pose(30.0, 0.0, 0.0)
    ok, _, uv = visible(points, wc)
    idx = np.flatnonzero(ok)
    kf = Keyframe(
        0,
        0,
        0.0,
        np.eye(4),
        uv[idx].astype(np.float32),
        descs[idx],
        points[idx],
        idx.astype(np.int64),
    )
    index = MapIndex.from_keyframes([kf])
    ok2, _, uv2 = visible(other_points, wc)
    assert relocalize_frame(uv2[ok2], other_descs[ok2], index, CALIB, candidates=[0]) is None


# ---------------------------------------------------------------------------- whole runs


@pytest.fixture(scope="module")
def world():
    rng = np.random.default_rng(3)
    points, descs = make_world(3)
    kfs = make_map(points, descs, np.arange(0.0, 90.0, 3.0), rng)
    return points, descs, MapIndex.from_keyframes(kfs)


def run_gt(
    n: int = 80, offset_left: float = 0.45, start: float = 2.0, step: float = 0.5, reverse=False
):
    xs = start + step * np.arange(n)
    if reverse:
        xs = xs[::-1]
    ys = 0.2 * np.sin(xs / 15.0) + offset_left + 0.1 * np.sin(xs / 7.0)
    yaw = 0.02 * np.cos(xs / 15.0) + (np.pi if reverse else 0.0)
    return np.stack([cam_pose(x, y, a) for x, y, a in zip(xs, ys, yaw)])


def test_second_run_lands_at_its_offset(world):
    points, descs, index = world
    rng = np.random.default_rng(4)
    gt = run_gt()
    run, feats = make_run(points, descs, gt, rng)
    out = relocalize_run(index, run, CALIB, RelocalizeConfig(), features=feats, progress=False)
    assert out.accepted.mean() >= 0.95, out.stats
    res = optimize_multisession(run, out.relocs, MultiSessionConfig())
    assert res.relocalized, res.report
    assert res.statuses.count(TrackStatus.RELOCALIZED) == out.accepted.sum()
    lat = lateral_error(res.world_from_cam, gt)
    pos = np.linalg.norm(res.world_from_cam[:, :3, 3] - gt[:, :3, 3], axis=1)
    heading = np.degrees(
        rotation_angle(np.einsum("nji,njk->nik", res.world_from_cam[:, :3, :3], gt[:, :3, :3]))
    )
    assert np.median(lat) < 0.02 and np.median(pos) < 0.03 and np.median(heading) < 0.1
    assert pos.max() < 0.15
    # the 0.45 m lateral offset of the drive is recovered, not the map's own path
    assert np.allclose(
        res.world_from_cam[:, 1, 3] - (0.2 * np.sin(gt[:, 0, 3] / 15.0)),
        gt[:, 1, 3] - (0.2 * np.sin(gt[:, 0, 3] / 15.0)),
        atol=0.1,
    )


def test_keyframes_only_when_no_features(world):
    """Without per-frame features the run's keyframes are relocalized with their own features."""
    points, descs, index = world
    rng = np.random.default_rng(5)
    gt = run_gt(n=60)
    run, feats = make_run(points, descs, gt, rng)
    kf_frames = list(range(0, 60, 4))
    run.keyframes = [
        Keyframe(
            k,
            i,
            i / 10.0,
            run.frames[i].world_from_cam,
            feats[i][0],
            feats[i][1],
            np.zeros((len(feats[i][0]), 3)),
            np.full(len(feats[i][0]), -1),
        )
        for k, i in enumerate(kf_frames)
    ]
    out, res = merge_run(index, run, CALIB, sequence=None, progress=False)
    assert set(np.flatnonzero(out.accepted)) <= set(kf_frames)
    assert out.accepted.sum() >= 0.9 * len(kf_frames)
    assert res.relocalized
    assert res.statuses[1] == TrackStatus.INTERPOLATED
    assert np.median(np.linalg.norm(res.world_from_cam[:, :3, 3] - gt[:, :3, 3], axis=1)) < 0.05


def test_run_of_another_road_is_not_merged(world):
    _, _, index = world
    rng = np.random.default_rng(6)
    other_points, other_descs = make_world(77)
    gt = run_gt(n=25)
    run, feats = make_run(other_points, other_descs, gt, rng)
    out = relocalize_run(index, run, CALIB, features=feats, progress=False)
    res = optimize_multisession(run, out.relocs)
    assert not res.relocalized
    assert out.accepted.sum() == 0, out.stats
    assert all(s == TrackStatus.LOST for s in res.statuses)


# ---------------------------------------------------------------------------- real KITTI frames


def _kitti_keyframe(seq, i: int, kf_id: int) -> Keyframe:
    """A map keyframe of KITTI frame i with its GT pose: the VO front end's FAST corners,
    stereo KLT disparities, level-0 ORB descriptors."""
    from slamsteer.vo.config import VOConfig
    from slamsteer.vo.frontend import Pyramid, describe, detect_features, stereo_match, triangulate

    cfg, c = VOConfig(max_features=1500), seq.calib
    left, right = seq[i].gray()
    pts = detect_features(left, np.zeros((0, 2), np.float32), cfg)
    disp, ok = stereo_match(
        Pyramid.build(left, cfg.stereo_window, cfg.stereo_levels),
        Pyramid.build(right, cfg.stereo_window, cfg.stereo_levels),
        pts,
        0.0,
        cfg,
    )
    pts, disp = pts[ok], disp[ok]
    return Keyframe(
        kf_id,
        i,
        float(seq.timestamps[i]),
        seq.gt_world_from_cam[i],
        pts.astype(np.float32),
        describe(left, pts),
        triangulate(pts, disp, c.fx, c.fy, c.cx, c.cy, c.baseline),
        np.arange(len(pts), dtype=np.int64) + 100_000 * kf_id,
    )


def test_real_kitti_frames_relocalize_against_keyframes_of_other_frames(kitti_seq1):
    """Keyframes of frames 0, 4, .., 24 (GT poses); frames between them relocalized by appearance
    (2, 10, 22 here) and, guided, from a prior 30 cm and 1 deg off. KITTI's GT (GPS/IMU) is itself
    good to a few cm."""
    from slamsteer.io.sequence import open_sequence
    from slamsteer.mapping.relocalize import sequence_features

    seq = open_sequence(kitti_seq1)
    index = MapIndex.from_keyframes(
        [_kitti_keyframe(seq, i, k) for k, i in enumerate(range(0, 25, 4))]
    )
    features = sequence_features(seq, RelocalizeConfig())
    gt = seq.gt_world_from_cam
    errors = []
    for i in (2, 10, 22):
        prior = gt[i] @ make_pose(rot_z(np.radians(1.0)), (0.3, 0.0, 0.0))
        for kwargs in ({}, {"prior_world_from_cam": prior}):
            reloc = relocalize_frame(*features(i), index, seq.calib, **kwargs)
            assert reloc is not None, (i, kwargs)
            dt = np.linalg.norm(reloc.world_from_cam[:3, 3] - gt[i][:3, 3])
            dr = np.degrees(rotation_angle(reloc.world_from_cam[:3, :3].T @ gt[i][:3, :3]))
            errors.append((dt, dr))
            assert reloc.inliers >= 40 and 0.0 < np.sqrt(reloc.covariance[3, 3]) < 0.2
    errors = np.array(errors)
    assert np.median(errors[:, 0]) < 0.1 and errors[:, 0].max() < 0.35, errors
    assert np.median(errors[:, 1]) < 0.3 and errors[:, 1].max() < 1.0, errors


def _guided_errors(kitti_seq1, config: RelocalizeConfig) -> np.ndarray:
    """(frame, prior error m, prior error deg, guided error m, guided error deg) of KITTI frames
    2, 10, 22 relocalized against keyframes of frames 0, 4, .., 24 from a prior 30 cm to the
    camera's right and 1 deg of yaw off."""
    from slamsteer.io.sequence import open_sequence
    from slamsteer.mapping.relocalize import sequence_features

    seq = open_sequence(kitti_seq1)
    index = MapIndex.from_keyframes(
        [_kitti_keyframe(seq, i, k) for k, i in enumerate(range(0, 25, 4))]
    )
    features = sequence_features(seq, config)
    gt = seq.gt_world_from_cam
    rows = []
    for i in (2, 10, 22):
        prior = gt[i] @ make_pose(rot_z(np.radians(1.0)), (0.3, 0.0, 0.0))
        reloc = relocalize_frame(*features(i), index, seq.calib, config, prior_world_from_cam=prior)
        assert reloc is not None, i
        err = []
        for pose in (prior, reloc.world_from_cam):
            err.append(np.linalg.norm(pose[:3, 3] - gt[i][:3, 3]))
            err.append(np.degrees(rotation_angle(pose[:3, :3].T @ gt[i][:3, :3])))
        rows.append((i, *err))
    return np.array(rows)


def test_guided_relocalization_improves_on_its_prior_in_every_frame(kitti_seq1):
    """A guided relocalization must do clearly better than the prior it was given (at most half
    its error, per frame), or it could return the prior unchanged and pass. The guided window
    must hold the prior's error: 0.3 m at the nearest landmarks (about 5 m) is fx 707 px x 0.3 /
    5 = 42 px on KITTI, so the window here is 45 px."""
    rows = _guided_errors(kitti_seq1, RelocalizeConfig(guided_window_px=45.0))
    # (KITTI GT rotations are orthonormal to 1e-4)
    assert np.allclose(rows[:, 1], 0.3, atol=1e-3) and np.allclose(rows[:, 2], 1.0, atol=1e-3)
    for i, prior_m, prior_deg, m, deg in rows:
        assert m < 0.5 * prior_m and deg < 0.5 * prior_deg, (int(i), m, deg)
    assert np.median(rows[:, 3]) < 0.1 and np.median(rows[:, 4]) < 0.3, rows


def test_guided_relocalization_with_the_default_window_improves_on_a_30_cm_prior(kitti_seq1):
    """A prior given without its uncertainty is searched in windows that hold the agreement
    gates' error (0.4 m, 2 deg), then again from the PnP pose in windows of its covariance.
    With the fixed 12 px window alone (the prior declared exact and no second search), frame 2
    lands 0.30 m off: the matches near the prior's projections are those that agree with it."""
    rows = _guided_errors(kitti_seq1, RelocalizeConfig())
    for i, prior_m, prior_deg, m, deg in rows:
        assert m < 0.5 * prior_m and deg < 0.5 * prior_deg, (int(i), m, deg)
    exact = RelocalizeConfig(guided_prior_trans_m=0.0, guided_prior_rot_deg=0.0, guided_sigmas=0)
    stuck = _guided_errors(kitti_seq1, exact)
    assert stuck[0, 3] > 0.8 * stuck[0, 1], stuck  # the defect this guards against


def test_guided_windows_hold_every_shift_of_the_bounded_pose_error():
    """The window of each point in view is at least the pixel shift of every pose error within
    the bound (sampled; to first order, so 5 % is left for the second), and not much more than
    the worst of them."""
    import cv2

    from slamsteer.mapping.matching import guided_windows, project

    rng = np.random.default_rng(3)
    z = rng.uniform(3.0, 40.0, 200)  # points in view, 3-40 m deep
    u, v = rng.uniform(0, CALIB.width, 200), rng.uniform(0, CALIB.height, 200)
    points_cam = np.c_[(u - CALIB.cx) / CALIB.fx * z, (v - CALIB.cy) / CALIB.fy * z, z]
    trans, rot = 0.3, np.radians(1.5)
    windows = guided_windows(points_cam, CALIB, trans, rot, floor_px=0.0)
    uv0, _ = project(points_cam, np.eye(4), CALIB)
    worst = np.zeros(len(points_cam))
    for _ in range(400):
        w, v = rng.normal(size=3), rng.normal(size=3)
        w *= rot / np.linalg.norm(w)
        v *= trans / np.linalg.norm(v)
        perturbed = np.eye(4)
        perturbed[:3, :3] = cv2.Rodrigues(w)[0]
        perturbed[:3, 3] = v
        uv, _ = project(points_cam, perturbed, CALIB)
        worst = np.maximum(worst, np.linalg.norm(uv - uv0, axis=1))
    assert np.all(worst <= 1.05 * windows + 0.05), np.max(worst / windows)
    assert np.median(worst / windows) > 0.6


def test_prefetched_features_give_the_same_result(world):
    """Features computed ahead in threads (a callable) = the same features given as a list."""
    points, descs, index = world
    run, feats = make_run(points, descs, run_gt(n=20), np.random.default_rng(8))
    calls = []

    def features(i):
        calls.append(i)
        return feats[i]

    a = relocalize_run(
        index, run, CALIB, RelocalizeConfig(feature_workers=2), features=features, progress=False
    )
    b = relocalize_run(
        index, run, CALIB, RelocalizeConfig(feature_workers=0), features=feats, progress=False
    )
    assert sorted(calls) == list(range(20))
    assert np.array_equal(a.accepted, b.accepted) and a.accepted.sum() >= 18
    for ra, rb in zip(a.relocs, b.relocs):
        if ra is not None:
            assert np.allclose(ra.world_from_cam, rb.world_from_cam)


def _thinned(points, descs, gt_world_from_cam, rng, first: int, keep: int = 25, clutter=150):
    """Features of a drive whose frames from ``first`` on see only ``keep`` of their visible map
    points (as rain leaves them), among ``clutter`` random keypoints."""
    run, feats = make_run(points, descs, gt_world_from_cam, rng, clutter=clutter)
    for i in range(first, len(gt_world_from_cam)):
        ok, _, uv = visible(points, gt_world_from_cam[i])
        idx = rng.choice(np.flatnonzero(ok), keep, replace=False)
        kp = np.r_[uv[idx] + rng.normal(0, 0.5, (keep, 2)), rng.uniform(0, 480, (clutter, 2))]
        d = np.r_[flip_bits(descs[idx], rng), rng.integers(0, 256, (clutter, 32), np.uint8)]
        feats[i] = (kp.astype(np.float32), d)
    return run, feats


def test_locked_on_frames_take_the_looser_gates_and_a_lock_on_does_not(world):
    """25 true matches a frame: accepted while locked on (locked_min_inliers 20), not with the
    lock-on's gates (min_inliers 30), and no lock-on happens on such frames alone."""
    points, descs, index = world
    gt = run_gt(n=40)
    run, feats = _thinned(points, descs, gt, np.random.default_rng(11), first=10)
    out = relocalize_run(index, run, CALIB, RelocalizeConfig(), features=feats, progress=False)
    assert out.accepted[:10].all() and out.accepted[10:].mean() >= 0.9, out.stats
    pos = [
        np.linalg.norm(r.world_from_cam[:3, 3] - gt[i][:3, 3])
        for i, r in enumerate(out.relocs)
        if r
    ]
    assert max(pos) < 0.3
    strict = RelocalizeConfig(locked_min_inliers=30, locked_min_inlier_ratio=0.2)
    out = relocalize_run(index, run, CALIB, strict, features=feats, progress=False)
    assert out.accepted[:10].all() and out.accepted[10:].mean() < 0.1, out.stats
    run, feats = _thinned(points, descs, gt, np.random.default_rng(12), first=0)
    out = relocalize_run(index, run, CALIB, RelocalizeConfig(), features=feats, progress=False)
    assert not out.accepted.any(), out.stats
