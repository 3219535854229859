"""Stereo VO: front end pieces, local BA, synthetic known motion, failures, the real KITTI
excerpt."""

from __future__ import annotations

import itertools

import cv2
import gtsam
import numpy as np
import pytest

from slamsteer.geometry import invert, rotation_angle
from slamsteer.io.calib import StereoCalib
from slamsteer.io.sequence import StereoFrame, open_sequence
from slamsteer.vo.config import VOConfig
from slamsteer.vo.frontend import (
    Pyramid,
    describe,
    detect_features,
    orb_angles,
    stereo_match,
    track_features,
)
from slamsteer.vo.local_ba import StereoObservations, local_bundle_adjustment, stereo_residuals
from slamsteer.vo.odometry import StereoOdometry, run_odometry
from slamsteer.vo.synthetic import BoxWorld, forward_trajectory, random_texture
from slamsteer.vo.types import TrackStatus

CALIB = StereoCalib.from_intrinsics(
    fx=256.0, cx=159.5, cy=119.5, baseline=0.5, width=320, height=240
)


class ListSequence:
    """An in-memory stereo sequence (the StereoSequence protocol) of given frames."""

    def __init__(self, frames: list[StereoFrame], calib: StereoCalib = CALIB) -> None:
        self.frames, self.calib, self.name = frames, calib, "synthetic"

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> StereoFrame:
        return self.frames[i]


@pytest.fixture(scope="module")
def corridor() -> tuple[np.ndarray, list[StereoFrame]]:
    """10 rendered stereo frames moving 0.4 m a frame while turning left 0.5 deg a frame."""
    world = BoxWorld.corridor(seed=3)
    poses = forward_trajectory(10, 0.4, 0.5)
    return poses, [world.frame(i, 0.1 * i, p, CALIB) for i, p in enumerate(poses)]


def _textured(seed: int = 0) -> np.ndarray:
    """(240, 320) random texture (cropped from a periodic 320x320 one)."""
    return _shifted(random_texture(np.random.default_rng(seed), 320), 0.0, 0.0)


def _shifted(square: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """The periodic texture ``square`` moved by (dx, dy) px exactly (Fourier shift), cropped to
    240x320 (OpenCV's warps quantise sub-pixel shifts to 1/32 px)."""
    f = np.fft.fft2(square.astype(np.float64))
    ky, kx = np.fft.fftfreq(square.shape[0])[:, None], np.fft.fftfreq(square.shape[1])[None, :]
    moved = np.real(np.fft.ifft2(f * np.exp(-2j * np.pi * (kx * dx + ky * dy))))
    return np.ascontiguousarray(np.clip(moved, 0, 255).round().astype(np.uint8)[:240])


# ---------------------------------------------------------------- front end
def test_stereo_match_recovers_subpixel_disparity():
    tex = random_texture(np.random.default_rng(1), 320)
    shift = 7.3  # right image = left shifted left by 7.3 px: disparity 7.3 everywhere
    left, right = _shifted(tex, 0, 0), _shifted(tex, -shift, 0)
    cfg = VOConfig()
    pts = detect_features(left, np.zeros((0, 2)), cfg)
    assert len(pts) > 100
    disp, ok = stereo_match(Pyramid.build(left, 11, 4), Pyramid.build(right, 11, 4), pts, 0.0, cfg)
    inner = pts[:, 0] > 20
    assert ok[inner].mean() > 0.9
    assert np.median(np.abs(disp[ok & inner] - shift)) < 0.03


def test_stereo_match_rejects_vertical_offset():
    tex = random_texture(np.random.default_rng(2), 320)
    left, right = _shifted(tex, 0, 0), _shifted(tex, -5, 4)
    cfg = VOConfig()
    pts = detect_features(left, np.zeros((0, 2)), cfg)
    _, ok = stereo_match(Pyramid.build(left, 11, 4), Pyramid.build(right, 11, 4), pts, 0.0, cfg)
    assert ok.mean() < 0.05


def test_klt_tracks_a_translation():
    tex = random_texture(np.random.default_rng(4), 320)
    a, b = _shifted(tex, 0, 0), _shifted(tex, 3.6, -2.2)
    cfg = VOConfig()
    pts = detect_features(a, np.zeros((0, 2)), cfg)
    new, ok = track_features(Pyramid.build(a, 11, 3), Pyramid.build(b, 11, 3), pts, None, cfg)
    assert ok.mean() > 0.8
    assert np.median(np.linalg.norm(new[ok] - pts[ok] - [3.6, -2.2], axis=1)) < 0.03


def test_features_are_spread_over_the_grid():
    img = _textured(5)
    img[:, :160] = cv2.GaussianBlur(img[:, :160], (0, 0), 0.5)  # both halves textured
    cfg = VOConfig(max_features=200, grid_cell_px=40)
    pts = detect_features(img, np.zeros((0, 2)), cfg)
    cells = (pts[:, 1] // 40).astype(int) * 8 + (pts[:, 0] // 40).astype(int)
    counts = np.bincount(cells, minlength=48)
    quota = round(200 / 48)
    assert counts.max() <= quota
    assert (counts > 0).mean() > 0.9
    existing = pts[:50]
    more = detect_features(img, existing, cfg)
    assert (
        np.min(np.linalg.norm(more[:, None] - existing[None], axis=2))
        >= cfg.min_corner_distance_px - 1
    )


def test_features_on_a_flat_image_are_none():
    assert (
        len(detect_features(np.full((240, 320), 90, np.uint8), np.zeros((0, 2)), VOConfig())) == 0
    )


def test_orb_descriptors_match_opencv_orb():
    img = _textured(6)
    orb = cv2.ORB_create(nfeatures=300, nlevels=1, edgeThreshold=31)
    kps, ref = orb.detectAndCompute(img, None)
    pts = np.array([k.pt for k in kps], np.float32)
    ref_angles = np.array([k.angle for k in kps])
    angles = orb_angles(img, pts)
    diff = np.abs((angles - ref_angles + 180) % 360 - 180)
    assert np.median(diff) < 2.0
    ours = describe(img, pts)
    assert ours.shape == (len(pts), 32) and ours.dtype == np.uint8
    bits = np.unpackbits(ours ^ ref, axis=1).sum(axis=1)
    assert np.median(bits) <= 8  # same descriptor up to the angle's rounding
    border = describe(img, np.array([[1.0, 1.0], [318.0, 238.0]], np.float32))
    assert border.shape == (2, 32) and border.any(axis=1).all()


# ---------------------------------------------------------------- local BA
def _ba_problem(seed: int = 0, noise_px: float = 0.3):
    rng = np.random.default_rng(seed)
    cfg = VOConfig()
    poses = forward_trajectory(4, 0.5, 1.0)
    points = np.column_stack(
        [rng.uniform(-6, 6, 300), rng.uniform(-2, 1.5, 300), rng.uniform(5, 30, 300)]
    )
    obs = {}
    c = CALIB
    for k, pose in enumerate(poses):
        cam = points @ invert(pose)[:3, :3].T + invert(pose)[:3, 3]
        u = c.fx * cam[:, 0] / cam[:, 2] + c.cx
        v = c.fy * cam[:, 1] / cam[:, 2] + c.cy
        ur = u - c.fx * c.baseline / cam[:, 2]
        uv = np.column_stack([u, ur, v]) + rng.normal(0, noise_px, (len(points), 3))
        obs[k] = StereoObservations(np.arange(len(points), dtype=np.int64), uv)
    return cfg, poses, points, obs


def test_local_ba_reduces_error_and_recovers_poses():
    cfg, poses, points, obs = _ba_problem()
    rng = np.random.default_rng(1)
    init = {0: poses[0].copy()}
    for k in (1, 2, 3):
        init[k] = (
            poses[k]
            @ gtsam.Pose3.Expmap(np.r_[rng.normal(0, 0.01, 3), rng.normal(0, 0.1, 3)]).matrix()
        )
    pts0 = points + rng.normal(0, 0.2, points.shape)
    res = local_bundle_adjustment(CALIB, init, obs, pts0, cfg, covariances=True)
    assert res is not None and res.error_after < 0.2 * res.error_before
    for k in (1, 2, 3):
        before = np.linalg.norm(init[k][:3, 3] - poses[k][:3, 3])
        after = np.linalg.norm(res.poses[k][:3, 3] - poses[k][:3, 3])
        assert after < 0.02 < before
    np.testing.assert_allclose(res.poses[0], poses[0], atol=1e-6)  # the gauge stays put
    for (a, b), cov in res.relative_covariances.items():
        assert b == a + 1 and cov.shape == (6, 6)
        assert np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov).min() > 0
        assert np.sqrt(cov[3:, 3:].diagonal()).max() < 0.05  # centimetres, not metres


def _perturbed_start(poses, points, seed: int = 1):
    rng = np.random.default_rng(seed)
    init = {0: poses[0].copy()}
    for k in range(1, len(poses)):
        init[k] = (
            poses[k]
            @ gtsam.Pose3.Expmap(np.r_[rng.normal(0, 0.01, 3), rng.normal(0, 0.1, 3)]).matrix()
        )
    return init, points + rng.normal(0, 0.2, points.shape)


def test_stereo_residuals_flag_the_corrupted_measurements():
    _, poses, points, obs = _ba_problem(noise_px=0.0)
    uv = obs[2].uv.copy()
    uv[:5, 1] += 3.0  # a wrong disparity
    uv[5:10, 0] += 2.0  # a left point that slid sideways
    points = points.copy()
    points[10, 2] = -5.0 + poses[2][2, 3]  # behind the camera
    err = stereo_residuals(CALIB, poses[2], points, uv)
    np.testing.assert_allclose(err[:5], 3.0, atol=1e-6)
    np.testing.assert_allclose(err[5:10], 2.0, atol=1e-6)
    assert err[10] == np.inf and err[11:].max() < 1e-6


def test_odometry_drops_ba_outliers_from_later_windows(corridor):
    """A wrong disparity in one keyframe's observations is removed after that keyframe's first
    window, so the windows after it never see it."""
    _, frames = corridor
    vo = StereoOdometry(CALIB, VOConfig(kf_max_frames=3))
    for f in frames[:7]:
        vo.track(f)
    k = max(vo._kf_obs)
    obs = vo._kf_obs[k]
    corrupted = obs.landmark_ids[:10].copy()
    uv = obs.uv.copy()
    uv[:10, 1] -= 4.0
    vo._kf_obs[k] = StereoObservations(obs.landmark_ids, uv)
    before = vo.result().stats["ba_rejected_observations"]
    for f in frames[7:12]:
        vo.track(f)
    assert vo.result().stats["ba_rejected_observations"] >= before + 10
    assert k in vo._kf_obs  # still in the window
    assert not np.isin(corrupted, vo._kf_obs[k].landmark_ids).any()


def test_noisy_tracks_take_the_wider_pnp_threshold(corridor, monkeypatch):
    """Tracks with 1 px of noise: too few agree to the 1 px threshold, so PnP runs again at
    pnp_fallback_px and keeps more of them; without the fallback it keeps the few."""
    from slamsteer.vo import odometry

    _, frames = corridor
    track = odometry.track_features
    rng = np.random.default_rng(0)

    def noisy(*args, **kwargs):
        pts, ok = track(*args, **kwargs)
        return (pts + rng.normal(0.0, 1.0, pts.shape)).astype(np.float32), ok

    monkeypatch.setattr(odometry, "track_features", noisy)
    inliers, wide = {}, {}
    for fallback in (2.0, None):
        vo = StereoOdometry(CALIB, VOConfig(max_features=100, pnp_fallback_px=fallback))
        inliers[fallback] = np.mean([vo.track(f).inliers for f in frames[1:]])
        wide[fallback] = vo.result().stats["wide_pnp_frames"]
    assert wide[None] == 0 and wide[2.0] >= 5
    assert inliers[2.0] > 1.3 * inliers[None]


def test_local_ba_landmarks_come_back_in_id_order():
    """Exact measurements, exact poses, landmarks 20 cm off: BA puts every landmark back, so a
    mix-up of ids and rows would show as metres of error."""
    cfg, poses, points, obs = _ba_problem(noise_px=0.0)
    start = points + np.random.default_rng(2).normal(0, 0.2, points.shape)
    keep = np.arange(0, len(points), 3)  # a sparse id set, observed in reverse order
    sub = {
        k: StereoObservations(o.landmark_ids[keep][::-1].copy(), o.uv[keep][::-1].copy())
        for k, o in obs.items()
    }
    init = {k: p.copy() for k, p in enumerate(poses)}
    cfg = cfg.model_copy(update={"ba_iterations": 5})  # converged, not one step
    res = local_bundle_adjustment(CALIB, init, sub, start, cfg)
    assert res is not None
    np.testing.assert_array_equal(res.landmark_ids, keep)
    err = np.linalg.norm(res.landmarks_world - points[res.landmark_ids], axis=1)
    assert err.max() < 1e-3 < np.linalg.norm(start[keep] - points[keep], axis=1).min()


def test_local_ba_factor_cache_follows_the_keyframe_id():
    """The same observations re-used under another keyframe id get factors on that id."""
    cfg, poses, points, obs = _ba_problem()
    first = local_bundle_adjustment(CALIB, {0: poses[0], 1: poses[1]}, obs, points, cfg)
    shifted = {5: obs[0], 6: obs[1]}
    again = local_bundle_adjustment(CALIB, {5: poses[0], 6: poses[1]}, shifted, points, cfg)
    assert first is not None and again is not None
    np.testing.assert_allclose(again.poses[6], first.poses[1], atol=1e-9)


def test_observation_subset_keeps_its_cached_factors():
    """Dropping outliers keeps the factors already built for the rest, each still the factor of
    its own measurement and landmark."""
    from slamsteer.vo.local_ba import shared_measurement_noise, shared_stereo_calibration

    cfg, _, _, obs = _ba_problem()
    K, noise = shared_stereo_calibration(CALIB), shared_measurement_noise(cfg)
    built = obs[1].factors(1, K, noise)
    keep = np.ones(len(obs[1].landmark_ids), bool)
    keep[::3] = False
    sub = obs[1].subset(keep)
    factors = sub.factors(1, K, noise)
    assert len(factors) == keep.sum()
    assert all(a is b for a, b in zip(factors, [f for f, k in zip(built, keep) if k]))
    for f, lm, (ul, ur, v) in zip(factors, sub.landmark_ids, sub.uv):
        m = f.measured()
        assert f.keys()[1] == gtsam.symbol("l", int(lm))
        np.testing.assert_allclose([m.uL(), m.uR(), m.v()], [ul, ur, v])


@pytest.mark.parametrize("iterations", [1, 2, 3])
def test_local_ba_gauss_newton_matches_lm(iterations):
    """Gauss-Newton steps reach LM's optimum from a 10 cm / 0.6 deg start."""
    cfg, poses, points, obs = _ba_problem()
    init, pts0 = _perturbed_start(poses, points)
    lm_cfg = cfg.model_copy(update={"ba_iterations": iterations, "ba_solver": "lm"})
    gn_cfg = cfg.model_copy(update={"ba_iterations": iterations, "ba_solver": "gauss_newton"})
    lm = local_bundle_adjustment(CALIB, init, obs, pts0, lm_cfg)
    gn = local_bundle_adjustment(CALIB, init, obs, pts0, gn_cfg)
    assert lm is not None and gn is not None
    assert gn.error_after < 0.2 * gn.error_before
    assert gn.error_after <= 1.001 * lm.error_after
    assert 1 <= gn.iterations <= iterations
    for k in (1, 2, 3):
        assert np.linalg.norm(gn.poses[k][:3, 3] - lm.poses[k][:3, 3]) < 1e-3
        assert np.linalg.norm(gn.poses[k][:3, 3] - poses[k][:3, 3]) < 0.02
    np.testing.assert_allclose(gn.poses[0], poses[0], atol=1e-6)


def _marginal_relative_covariances(cfg, kf_poses, obs, points):
    """GTSAM Marginals of the window graph linearised at the given values, as relative pose
    covariances of consecutive keyframes (the reference for the Gauss-Newton covariances)."""
    from gtsam.symbol_shorthand import L, X

    from slamsteer.vo.local_ba import build_graph, relative_covariance, select_landmarks

    ids = sorted(kf_poses)
    lms = select_landmarks(ids, obs, cfg.ba_max_landmarks)
    graph = build_graph(CALIB, kf_poses, obs, lms, cfg)
    values = gtsam.Values()
    for k in ids:
        values.insert(X(k), gtsam.Pose3(kf_poses[k]))
    for j in lms.tolist():
        values.insert(L(j), np.asarray(points[j], np.float64))
    m = gtsam.Marginals(graph, values)
    out = {}
    for a, b in itertools.pairwise(ids):
        joint = m.jointMarginalCovariance(gtsam.KeyVector([X(a), X(b)]))
        out[(a, b)] = relative_covariance(
            values.atPose3(X(a)),
            values.atPose3(X(b)),
            joint.at(X(a), X(a)),
            joint.at(X(a), X(b)),
            joint.at(X(b), X(b)),
        )
    return out


def _worst_sigma_ratio(cov: dict, ref: dict) -> float:
    assert set(cov) == set(ref) == {(0, 1), (1, 2), (2, 3)}
    worst = 0.0
    for key, c in cov.items():
        assert np.allclose(c, c.T) and np.linalg.eigvalsh(c).min() > 0
        worst = max(worst, float(np.abs(np.sqrt(c.diagonal() / ref[key].diagonal()) - 1).max()))
    return worst


def test_local_ba_gauss_newton_covariances():
    """The Gauss-Newton covariances are GTSAM's Marginals at the point of the last
    linearisation: the start after one step (robust weights of a far start make them 30 %+ off
    the optimum's), within 5 % of the optimum's after two (a step from a 10 cm start)."""
    cfg, poses, points, obs = _ba_problem()
    init, start = _perturbed_start(poses, points)
    one = cfg.model_copy(update={"ba_iterations": 1, "ba_solver": "gauss_newton"})
    two = cfg.model_copy(update={"ba_iterations": 2, "ba_solver": "gauss_newton"})
    gn1 = local_bundle_adjustment(CALIB, init, obs, start, one, covariances=True)
    gn2 = local_bundle_adjustment(CALIB, init, obs, start, two, covariances=True)
    at_start = _marginal_relative_covariances(cfg, init, obs, start)
    full = points.copy()
    full[gn2.landmark_ids] = gn2.landmarks_world
    at_optimum = _marginal_relative_covariances(cfg, gn2.poses, obs, full)
    # relative_covariance uses the returned poses: same linearisation, nearly the same poses
    assert _worst_sigma_ratio(gn1.relative_covariances, at_start) < 0.02
    assert _worst_sigma_ratio(gn1.relative_covariances, at_optimum) > 0.3
    assert _worst_sigma_ratio(gn2.relative_covariances, at_optimum) < 0.05


def test_local_ba_gauss_newton_keeps_a_start_it_cannot_improve():
    cfg, poses, points, obs = _ba_problem(noise_px=0.0)
    exact = {k: p.copy() for k, p in enumerate(poses)}
    gn_cfg = cfg.model_copy(update={"ba_solver": "gauss_newton"})
    res = local_bundle_adjustment(CALIB, exact, obs, points, gn_cfg, covariances=True)
    assert res is not None and res.error_after <= res.error_before < 1e-12
    for k in exact:
        np.testing.assert_allclose(res.poses[k], poses[k], atol=1e-6)
    assert len(res.relative_covariances) == 3  # from the linearisation at the start


def test_local_ba_needs_two_keyframes():
    cfg, poses, points, obs = _ba_problem()
    assert local_bundle_adjustment(CALIB, {0: poses[0]}, obs, points, cfg) is None


# ---------------------------------------------------------------- odometry on synthetic stereo
def test_odometry_recovers_known_motion(corridor):
    poses, frames = corridor
    vo = StereoOdometry(CALIB, VOConfig())
    estimates = [vo.track(f) for f in frames]
    assert all(e.status == TrackStatus.TRACKED for e in estimates)
    res = vo.result()
    est = np.array([f.world_from_cam for f in res.frames])
    for i in range(1, len(poses)):
        err = invert(poses[i]) @ est[i]
        assert np.linalg.norm(err[:3, 3]) < 0.03, i
        assert np.degrees(rotation_angle(err[:3, :3])) < 0.1, i
    # the VOResult contract
    assert len(res.keyframes) >= 2 and len(res.edges) == len(res.keyframes) - 1
    kf_world = {k.id: k.world_from_cam for k in res.keyframes}
    for f in res.frames:
        np.testing.assert_allclose(
            f.world_from_cam, kf_world[f.keyframe_id] @ f.kf_from_cam, atol=1e-9
        )
    for kf in res.keyframes:
        n = len(kf.keypoints)
        assert n > 100 and kf.descriptors.shape == (n, 32) and kf.descriptors.dtype == np.uint8
        assert kf.points_cam.shape == (n, 3) and (kf.points_cam[:, 2] > 0).all()
        assert kf.landmark_ids.min() >= 0 and kf.landmark_ids.max() < len(res.landmarks_world)
        # stereo points re-project onto their keypoints
        proj = kf.points_cam @ CALIB.K.T
        np.testing.assert_allclose(proj[:, :2] / proj[:, 2:], kf.keypoints, atol=1e-3)
        # landmarks in the world sit where the keyframe's stereo saw them (after BA, within the
        # stereo depth noise: a few per cent of the depth)
        lm_cam = (
            res.landmarks_world[kf.landmark_ids] - kf.world_from_cam[:3, 3]
        ) @ kf.world_from_cam[:3, :3]
        rel = np.linalg.norm(lm_cam - kf.points_cam, axis=1) / kf.points_cam[:, 2]
        assert np.median(rel) < 0.03
    assert res.landmark_descriptors.shape == (len(res.landmarks_world), 32)
    for e in res.edges:
        np.testing.assert_allclose(e.a_from_b, invert(kf_world[e.a]) @ kf_world[e.b], atol=1e-9)
        assert np.linalg.eigvalsh(e.covariance).min() > 0
    assert (
        res.stats["ba_runs"] >= 1
        and res.stats["ba_error_after_mean"] < res.stats["ba_error_before_mean"]
    )


def test_black_and_textureless_frames_are_lost_then_recovered(corridor):
    _, frames = corridor
    black = np.zeros_like(frames[0].left)
    flat = np.full_like(frames[0].left, 120)
    seq = list(frames[:4])
    seq.append(StereoFrame(4, 0.4, black, black, CALIB))
    seq.append(StereoFrame(5, 0.5, flat, flat, CALIB))
    seq.extend(
        StereoFrame(i, f.timestamp, f.left, f.right, CALIB) for i, f in enumerate(frames[6:], 6)
    )
    res = run_odometry(ListSequence(seq), VOConfig(), progress=False)
    status = [f.status for f in res.frames]
    assert status[4] == status[5] == TrackStatus.LOST
    assert res.frames[4].inliers == 0 and res.frames[5].inliers == 0
    assert status[6] == TrackStatus.LOST  # re-initialised here: a guess, recorded as such
    assert all(s == TrackStatus.TRACKED for s in status[7:])
    assert res.stats["lost_frames"] == 3
    # the guesses continue the motion (constant velocity), not jump to the origin
    assert res.frames[5].world_from_cam[2, 3] > res.frames[3].world_from_cam[2, 3]
    # the edge across the loss is there, and says that it is barely known (decimetres or more)
    lost_kf = res.frames[6].keyframe_id
    across = [e for e in res.edges if e.b == lost_kf]
    assert len(across) == 1
    assert np.sqrt(np.diag(across[0].covariance)[3:]).min() > 0.3


def test_black_first_frame_and_single_frame():
    black = np.zeros((240, 320), np.uint8)
    res = run_odometry(ListSequence([StereoFrame(0, 0.0, black, black, CALIB)]), progress=False)
    assert len(res.frames) == 1 and res.frames[0].status == TrackStatus.LOST
    np.testing.assert_allclose(res.frames[0].world_from_cam, np.eye(4))
    assert len(res.keyframes) == 1 and len(res.edges) == 0


def test_single_good_frame(corridor):
    _, frames = corridor
    res = run_odometry(ListSequence(frames[:1]), progress=False)
    assert [f.status for f in res.frames] == [TrackStatus.TRACKED]
    assert len(res.keyframes) == 1 and len(res.keyframes[0].keypoints) > 100
    assert len(res.landmarks_world) == len(res.keyframes[0].keypoints)


def test_implausible_motion_is_lost(corridor):
    _, frames = corridor
    cfg = VOConfig(max_speed_mps=2.0)  # the corridor drive is 4 m/s
    res = run_odometry(ListSequence(frames[:4]), cfg, progress=False)
    assert all(f.status == TrackStatus.LOST for f in res.frames[1:])
    assert res.stats["lost_reasons"].get("implausible speed", 0) >= 1


# ---------------------------------------------------------------- real KITTI excerpt
def test_kitti_excerpt_tracked_with_low_drift(kitti_seq1):
    seq = open_sequence(kitti_seq1)
    res = run_odometry(seq, VOConfig(), progress=False)
    assert len(res.frames) == len(seq) == 51
    assert all(f.status == TrackStatus.TRACKED for f in res.frames)
    gt = seq.gt_world_from_cam
    est = np.array([f.world_from_cam for f in res.frames])
    path = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum()
    drift = np.linalg.norm(est[-1, :3, 3] - gt[-1, :3, 3]) / path
    assert drift < 0.01, f"final drift {100 * drift:.2f} % of {path:.1f} m"


# ---------------------------------------------------------------- config
def test_config_round_trip_and_bad_key(tmp_path):
    from slamsteer.errors import UserError

    cfg = VOConfig(prefilter_sigma_px=1.0, ba_robust="cauchy", ba_window=8)
    assert VOConfig.load(cfg.save(tmp_path)) == cfg
    (tmp_path / "bad.yaml").write_text("ba_window: 1\n")
    with pytest.raises(UserError, match="ba_window"):
        VOConfig.load(tmp_path / "bad.yaml")


def test_config_overrides_from_key_value_items():
    from slamsteer.errors import UserError

    cfg = VOConfig(ba_window=8).with_overrides(["ba_outlier_px=null", "pnp_reprojection_px=0.75"])
    assert cfg.ba_outlier_px is None and cfg.pnp_reprojection_px == 0.75 and cfg.ba_window == 8
    for bad, needle in (
        ("no_such_key=1", "no_such_key"),
        ("ba_window", "KEY=VALUE"),
        ("ba_window=1", "ba_window"),
    ):
        with pytest.raises(UserError, match=needle):
            VOConfig().with_overrides([bad])


def test_prefilter_keeps_tracking(corridor):
    poses, frames = corridor
    res = run_odometry(ListSequence(frames[:5]), VOConfig(prefilter_sigma_px=1.0), progress=False)
    assert all(f.status == TrackStatus.TRACKED for f in res.frames)
    err = invert(poses[4]) @ res.frames[4].world_from_cam
    assert np.linalg.norm(err[:3, 3]) < 0.03


def test_wrong_image_size_is_a_user_error():
    from slamsteer.errors import UserError

    small = np.zeros((100, 100), np.uint8)
    with pytest.raises(UserError, match="calibration is 320x240"):
        StereoOdometry(CALIB).track(StereoFrame(0, 0.0, small, small, CALIB))
