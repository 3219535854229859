"""Pose graph: a loop closure fixes drift around a square; a wrong loop is down-weighted by the
robust kernel; keys, frame attachment and g2o output. Loop detection on the real KITTI frames:
vocabulary + tf-idf ranking finds the nearby keyframe, PnP verification recovers the relative
pose of a true revisit and rejects a false one."""

from __future__ import annotations

import cv2
import gtsam
import numpy as np
import pytest

from slamsteer.geometry import invert, make_pose, rot_z, rotation_angle
from slamsteer.io.sequence import open_sequence
from slamsteer.mapping.config import LoopConfig, PoseGraphConfig
from slamsteer.mapping.loops import (
    BowDatabase,
    LoopCheck,
    Vocabulary,
    consistent_loops,
    detect_loops,
    loop_covariance,
    verify_loop,
)
from slamsteer.mapping.matching import match_descriptors
from slamsteer.mapping.posegraph import (
    NoiseModels,
    build_graph,
    edges_across_losses,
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
            gtsam.Rot3.Expmap(
                rng.normal(0, SIGMA_ROT / 2, 3) + np.array([0.0, 0.004, 0.0])
            ).matrix(),
            rng.normal(0, SIGMA_TRANS / 2, 3),
        )
        meas = rel @ noise
        edges.append(OdometryEdge(i, i + 1, meas, COV.copy()))
        poses.append(poses[-1] @ meas)
    kfs = [Keyframe.pose_only(i, p) for i, p in enumerate(poses)]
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
    vo_only, _report_vo, *_ = solve(kfs, edges)
    assert position_errors(vo_only, truth)[-1] > 1.5, "odometry should drift without a loop"
    closed, report, *_ = solve(kfs, edges + [loop_edge(truth, 0, len(truth) - 1)])
    err = position_errors(closed, truth)
    assert err[-1] < 0.15
    assert err.max() < 0.4
    assert report.iterations > 0 and np.isfinite(report.error_after)
    assert report.loop_whitened_residuals and report.loop_whitened_residuals[0] < 3.0
    _single, report_single, *_ = solve(
        kfs, edges + [loop_edge(truth, 0, len(truth) - 1)], PoseGraphConfig(graduated_steps=1)
    )
    assert report_single.loop_whitened_residuals[0] > 10.0, (
        "a narrow kernel alone drops the drifted loop"
    )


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
    plain_config = PoseGraphConfig(robust_kernel="none")
    graph = build_graph(edges + [good, wrong], NoiseModels.from_config(plain_config), kfs[0])
    n = graph.size()
    _, plain_report = optimize(
        graph, initial_values(kfs), plain_config, loop_factors=[n - 2, n - 1]
    )
    assert len(plain_report.loop_whitened_residuals) == 2  # Gaussian loops are reported too
    assert plain_report.loop_whitened_residuals[1] > 5.0


def test_keys_per_run_and_frame_attachment(tmp_path):
    assert key_to_run_keyframe(pose_key(7, run_index=2)) == (2, 7)
    assert pose_key(7, 0) != pose_key(7, 1)
    with pytest.raises(ValueError):
        pose_key(-1)
    truth = square_truth(per_side=3)
    kfs, edges = noisy_run(truth)
    est, _report, graph, values = solve(kfs, edges + [loop_edge(truth, 0, len(truth) - 1)])
    kf_from_cam = make_pose(rot_z(0.1), (0.2, 0.0, 1.0))
    frames = [
        FrameEstimate(
            0, 0.0, kfs[3].world_from_cam @ kf_from_cam, TrackStatus.TRACKED, 50, 3, kf_from_cam
        )
    ]
    poses = frame_poses(frames, keyframe_poses(values, [k.id for k in kfs]))
    np.testing.assert_allclose(poses[0], est[3] @ kf_from_cam, atol=1e-12)
    path = tmp_path / "graph.g2o"
    write_g2o(graph, values, path)
    graph2, values2 = gtsam.readG2o(str(path), True)
    assert values2.size() == len(kfs) + 1  # and the map origin
    assert graph2.size() == len(edges) + 2  # the loop, the prior as an edge from the origin
    np.testing.assert_allclose(values2.atPose3(3).matrix(), est[3], atol=1e-12)  # full precision


def stereo_keyframe(seq, index: int, kf_id: int) -> Keyframe:
    """A keyframe made with plain OpenCV (independent of the VO): ORB on both images, matches
    on the same row (|dv| < 1.5 px) with positive disparity, stereo triangulation."""
    frame = seq[index]
    left, right = frame.gray()
    orb = cv2.ORB_create(1500)
    kl, dl = orb.detectAndCompute(left, None)
    kr, dr = orb.detectAndCompute(right, None)
    pl = np.array([k.pt for k in kl], np.float32)
    pr = np.array([k.pt for k in kr], np.float32)
    pts_cam = np.full((len(kl), 3), np.nan)
    for m in cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(dl, dr):
        (ul, vl), (ur, vr) = pl[m.queryIdx], pr[m.trainIdx]
        disparity = ul - ur
        if m.distance < 50 and abs(vl - vr) < 1.5 and disparity > 1.0:
            z = frame.calib.fx * frame.calib.baseline / disparity
            pts_cam[m.queryIdx] = [
                (ul - frame.calib.cx) * z / frame.calib.fx,
                (vl - frame.calib.cy) * z / frame.calib.fy,
                z,
            ]
    return Keyframe(
        kf_id,
        index,
        frame.timestamp,
        seq.gt_world_from_cam[index],
        pl,
        dl,
        pts_cam,
        np.full(len(kl), -1, np.int64),
    )


@pytest.fixture(scope="module")
def keyframes(kitti_seq1):
    seq = open_sequence(kitti_seq1)
    return seq, {i: stereo_keyframe(seq, i, i) for i in (0, 3, 10, 20, 21, 30, 40, 50)}


def test_vocabulary_and_tfidf_rank_the_nearby_keyframe(keyframes):
    _seq, kfs = keyframes
    vocab = Vocabulary.train(
        np.concatenate([kfs[i].descriptors for i in (0, 10, 20, 30, 40, 50)]),
        words=512,
        iterations=5,
    )
    assert len(vocab) == 512 and vocab.words.dtype == np.uint8
    ids = vocab.transform(kfs[21].descriptors)
    assert ids.min() >= 0 and ids.max() < 512 and len(np.unique(ids)) > 100
    db = BowDatabase(vocab)
    for i in (0, 10, 20, 30, 40, 50):
        db.add(i, kfs[i].descriptors)
    ranked = db.query(kfs[21].descriptors, top_k=3)
    assert ranked[0][0] == 20
    assert ranked[0][1] > ranked[1][1]
    assert db.query(kfs[21].descriptors, top_k=3, allowed=lambda k: k != 20)[0][0] != 20


def test_verification_recovers_a_true_revisit_and_rejects_a_false_one(keyframes):
    seq, kfs = keyframes
    config = LoopConfig(min_inliers=30)
    good = verify_loop(kfs[3], kfs[0], seq.calib, config)
    assert good.accepted, good.reason
    truth = invert(seq.gt_world_from_cam[0]) @ seq.gt_world_from_cam[3]
    assert np.linalg.norm(good.old_from_new[:3, 3] - truth[:3, 3]) < 0.15
    assert np.degrees(rotation_angle(good.old_from_new[:3, :3].T @ truth[:3, :3])) < 1.0
    bad = verify_loop(kfs[50], kfs[0], seq.calib, config)
    assert not bad.accepted and bad.old_from_new is None


def test_match_descriptors_is_one_to_one():
    rng = np.random.default_rng(0)
    train = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    query = train[[3, 3, 7, 9]].copy()
    query[1, 0] ^= 1  # a near-duplicate of 3 competes for the same train descriptor
    qi, ti = match_descriptors(query, train)
    assert len(np.unique(ti)) == len(ti) and len(np.unique(qi)) == len(qi)
    assert set(zip(qi.tolist(), ti.tolist())) == {(0, 3), (2, 7), (3, 9)}


def test_detect_loops_skips_temporal_neighbours_and_accepts_a_revisit(keyframes):
    seq, kfs = keyframes
    # A run that "comes back": keyframe 5 is a second visit of frame 3's place.
    order = [kfs[0], kfs[10], kfs[20], kfs[30], kfs[40]]
    revisit = stereo_keyframe(seq, 3, 5)
    revisit.timestamp = 100.0
    run = [
        Keyframe(
            i,
            k.frame_index,
            float(10 * i),
            k.world_from_cam,
            k.keypoints,
            k.descriptors,
            k.points_cam,
            k.landmark_ids,
        )
        for i, k in enumerate(order)
    ] + [revisit]
    config = LoopConfig(
        vocabulary_words=512, min_keyframe_gap=2, min_time_gap_s=5.0, min_inliers=30, top_k=2
    )
    lone = detect_loops(run, seq.calib, config, loop_covariance(0.01, 0.05), progress=False)
    assert lone.accepted == 0  # one look at the old place: no neighbouring loop confirms it
    assert any("consistent" in c.reason for c in lone.checks)
    config.min_consistent = 0
    search = detect_loops(run, seq.calib, config, loop_covariance(0.01, 0.05), progress=False)
    assert search.accepted == 1
    edge = search.edges[0]
    assert (edge.a, edge.b, edge.kind) == (0, 5, "loop")
    truth = invert(seq.gt_world_from_cam[0]) @ seq.gt_world_from_cam[3]
    assert np.linalg.norm(edge.a_from_b[:3, 3] - truth[:3, 3]) < 0.15
    assert all(c.new - c.old >= 2 for c in search.checks)


def revisit_sequence(kitti, folder, order):
    """A stereo folder (``lr`` layout, symlinks to the KITTI frames) that drives ``order``:
    going back to frame 0 makes the VO lose track (a 'teleport'), a loop closure must fix it."""
    for side in ("image_l", "image_r"):
        (folder / side).mkdir(parents=True)
        for j, i in enumerate(order):
            (folder / side / f"{j:06d}.png").symlink_to(kitti / side / f"{i:06d}.png")
    (folder / "calib.txt").write_text((kitti / "calib.txt").read_text())
    np.savetxt(folder / "poses.txt", np.loadtxt(kitti / "poses.txt")[order])
    np.savetxt(folder / "times.txt", 0.1 * np.arange(len(order)))
    return folder


def test_build_map_closes_a_real_loop(kitti_seq1, tmp_path):
    from slamsteer.mapping.build import build_map
    from slamsteer.mapping.config import MapConfig

    order = list(range(25)) + list(range(10))
    seq = revisit_sequence(kitti_seq1, tmp_path / "revisit", order)
    config = MapConfig(
        loops=LoopConfig(vocabulary_words=256, min_keyframe_gap=5, min_time_gap_s=1.0)
    )
    report = build_map([seq], tmp_path / "map", config, progress=False)
    assert report.lost_frames >= 1  # the jump back to the start
    assert report.loops_accepted >= 1 and report.loops_kept == report.loops_accepted
    # the VO's guess across the loss is robust too, so closing the loops lowers the error
    assert report.optimization.error_after < 0.5 * report.optimization.error_before
    from slamsteer.analysis import evaluate_map

    metrics = evaluate_map(tmp_path / "map").metrics
    vo, closed = metrics["vo"], metrics["loop_closed"]
    assert vo["ate"]["rmse_m"] > 3.0
    assert closed["ate"]["rmse_m"] < 0.3
    loop = report.map.loops[0]
    frame_a = report.map.reference.keyframes[loop.a].frame_index
    frame_b = report.map.reference.keyframes[loop.b].frame_index
    assert order[frame_b] < 10 and frame_b >= 25 and frame_a < 25


def test_bow_database_grows_and_batches_agree():
    rng = np.random.default_rng(3)
    vocab = Vocabulary(rng.integers(0, 256, (200, 32), dtype=np.uint8))
    sets = [rng.integers(0, 256, (n, 32), dtype=np.uint8) for n in rng.integers(20, 80, 40)]
    batch = vocab.histograms(sets)
    db = BowDatabase(vocab)
    for i, (d, tf) in enumerate(zip(sets, batch)):
        np.testing.assert_allclose(tf, vocab.histogram(d))
        db.add(("run", i), tf=tf)
    assert len(db) == 40
    for i in (0, 17, 39):
        (key, score), *_ = db.query(sets[i], top_k=3)
        assert key == ("run", i) and score == pytest.approx(1.0)


def test_vocabulary_save_load(tmp_path):
    rng = np.random.default_rng(5)
    desc = rng.integers(0, 256, (400, 32), dtype=np.uint8)
    vocab = Vocabulary.train(desc, words=32, iterations=3)
    vocab.save(tmp_path / "vocabulary.npz")
    again = Vocabulary.load(tmp_path / "vocabulary.npz")
    np.testing.assert_array_equal(again.words, vocab.words)
    np.testing.assert_array_equal(again.transform(desc), vocab.transform(desc))
    # every descriptor goes to its nearest word
    dist = np.unpackbits(desc[:, None, :] ^ vocab.words[None], axis=2).sum(2)
    np.testing.assert_array_equal(dist[np.arange(400), vocab.transform(desc)], dist.min(1))


def test_consistent_loops_need_neighbouring_support():
    def check(old, new):
        return LoopCheck(old, new, 0.5, 100, 80, True, np.eye(4))

    run_of_loops = [check(0, 30), check(1, 31), check(3, 33)]
    stray = check(12, 60)  # a look-alike far from the others
    kept = consistent_loops(run_of_loops + [stray], min_support=1, window=3)
    assert kept == run_of_loops
    assert not stray.accepted and "0 consistent" in stray.reason
    assert consistent_loops([check(0, 30), check(1, 31)], min_support=2, window=3) == []
    assert len(consistent_loops([stray], min_support=0, window=3)) == 1


def test_edges_across_losses_are_robust():
    truth = square_truth(per_side=3)
    kfs, edges = noisy_run(truth)
    status = ["tracked"] * len(kfs)
    status[kfs[5].frame_index] = "lost"  # VO restarted at keyframe 5
    lost = edges_across_losses(edges, kfs, status)
    assert lost == [(4, 5)]
    config = PoseGraphConfig()
    graph = build_graph(edges, NoiseModels.from_config(config), kfs[0], robust_edges=lost)
    robust_factors = [
        i
        for i in range(graph.size())
        if isinstance(graph.at(i).noiseModel(), gtsam.noiseModel.Robust)
    ]
    assert robust_factors == [1 + 4]  # after the prior, the fifth VO edge


# ------------------------------------------------------------------------------ road planes


def road_points_cam(
    world_from_cam: np.ndarray, road_z, rng, n_road: int = 120, n_clutter: int = 80
) -> np.ndarray:
    """Stereo-like points in the camera frame: ``n_road`` on the road surface (world height
    ``road_z(x, y)``) 3-12 m ahead and up to 4 m aside, 1 cm noise, plus ``n_clutter`` on house
    fronts and a kerb-high sidewalk (which a fit must not take for the road)."""
    fwd, left = world_from_cam[:3, 2], -world_from_cam[:3, 0]
    c = world_from_cam[:3, 3]
    pts = []
    for i in range(n_road + n_clutter):
        ahead, aside = rng.uniform(3.0, 12.0), rng.uniform(-4.0, 4.0)
        xy = c[:2] + ahead * fwd[:2] + aside * left[:2]
        if i < n_road:
            z = road_z(*xy)
        elif i < n_road + n_clutter // 2:  # sidewalk, 0.15 m above the road, 4.5-6 m aside
            xy = c[:2] + ahead * fwd[:2] + rng.uniform(4.5, 6.0) * left[:2]
            z = road_z(*xy) + 0.15
        else:  # house fronts
            z = road_z(*xy) + rng.uniform(0.5, 6.0)
        pts.append((*xy, z))
    pts = np.array(pts) + rng.normal(0, 0.01, (len(pts), 3))
    cam_from_world = invert(world_from_cam)
    return pts @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]


def with_points(kf: Keyframe, points_cam: np.ndarray) -> Keyframe:
    n = len(points_cam)
    return Keyframe(
        kf.id,
        kf.frame_index,
        kf.timestamp,
        kf.world_from_cam,
        np.zeros((n, 2), np.float32),
        np.zeros((n, 32), np.uint8),
        points_cam,
        np.full(n, -1, np.int64),
    )


def test_ground_plane_fit_finds_the_road_not_the_sidewalk():
    from slamsteer.mapping.config import GroundPlaneConfig
    from slamsteer.mapping.posegraph import fit_ground_plane

    truth = square_truth(side=20.0, per_side=4)
    pitched = truth[1] @ make_pose(gtsam.Rot3.Rx(np.radians(2.0)).matrix(), (0, 0, 0))
    pts = road_points_cam(pitched, lambda x, y: 0.0, np.random.default_rng(0))
    normal, height, inliers, rms = fit_ground_plane(pts, GroundPlaneConfig())
    true_normal = invert(pitched)[:3, :3] @ np.array([0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(np.clip(normal @ true_normal, -1, 1))) < 0.5
    assert abs(height - 1.5) < 0.01  # the camera 1.5 m above the road, not 1.35 (sidewalk)
    assert inliers >= 100 and rms < 0.02
    assert fit_ground_plane(pts[:15], GroundPlaneConfig()) is None  # too few points


def pitch_drift_run(truth: np.ndarray, road_z, seed: int = 0, pitch_bias: float = 2e-4):
    """Keyframes at dead-reckoned poses of odometry with a pitch bias (the height drifts) and
    road points seen from the TRUE poses, with the odometry edges."""
    rng = np.random.default_rng(seed)
    edges, poses = [], [truth[0]]
    for i in range(len(truth) - 1):
        rel = invert(truth[i]) @ truth[i + 1]
        noise = make_pose(
            gtsam.Rot3.Expmap(rng.normal(0, 2e-4, 3) + [pitch_bias, 0, 0]).matrix(),
            rng.normal(0, 0.005, 3),
        )
        meas = rel @ noise
        edges.append(OdometryEdge(i, i + 1, meas, np.diag([1e-6] * 3 + [1e-4] * 3)))
        poses.append(poses[-1] @ meas)
    kfs = [
        with_points(Keyframe.pose_only(i, p), road_points_cam(t, road_z, rng))
        for i, (p, t) in enumerate(zip(poses, truth))
    ]
    return kfs, edges


def solve_with_ground(kfs, edges, config: PoseGraphConfig, g2o_path=None):
    from slamsteer.mapping.posegraph import ground_factors

    noise = NoiseModels.from_config(config)
    graph = build_graph(edges, noise, prior_keyframe=kfs[0])
    ground = ground_factors(kfs, config.ground)
    graph.push_back(ground.graph)
    values = initial_values(kfs)
    values.insert(ground.values)
    result, report = optimize(graph, values, config)
    if g2o_path is not None:
        write_g2o(graph, result, g2o_path)
    return np.array([keyframe_poses(result, [k.id])[k.id] for k in kfs]), ground, report


def test_road_planes_remove_the_height_drift_a_loop_cannot(tmp_path):
    from slamsteer.mapping.config import GroundPlaneConfig

    truth = square_truth(side=100.0, per_side=50)
    kfs, edges = pitch_drift_run(truth, lambda x, y: 0.0, pitch_bias=2e-4)
    loop = loop_edge(truth, 0, len(truth) - 1)
    loop.covariance = np.diag([1e-4] * 3 + [2.5e-3] * 3)
    off = PoseGraphConfig(ground=GroundPlaneConfig(enabled=False))
    closed, ground_off, _ = solve_with_ground(kfs, edges + [loop], off)
    assert ground_off.nodes == 0 and ground_off.graph.size() == 0
    on = PoseGraphConfig()
    planar, ground, report = solve_with_ground(kfs, edges + [loop], on, tmp_path / "g.g2o")
    graph2, values2 = gtsam.readG2o(str(tmp_path / "g.g2o"), True)
    # the loop, the prior and a stand-in edge from the origin per keyframe for its plane factors
    assert values2.size() == len(kfs) + 1 and graph2.size() == len(edges) + 2 + len(kfs)
    assert len(ground.observations) == len(kfs) and ground.nodes == 5  # 400 m: a node per 100 m
    dz_closed = np.abs(closed[:, 2, 3] - truth[:, 2, 3])
    dz_planar = np.abs(planar[:, 2, 3] - truth[:, 2, 3])
    assert dz_closed.max() > 0.7, "a loop at the start leaves the height drift of the lap"
    # 0.8 is not derived, and no tighter bound follows from the defaults: the graph's own height
    # sigma (gtsam.Marginals) halfway round the lap is 1.07 m without planes and 0.99 m with them
    # (the default tilt sigma, 0.1 rad, lets a plane tilt with the VO's pitch drift; the planes
    # add ~17 % to the height information there). Measured 0.908 -> 0.633 m. With
    # sigma_tilt_rad=0.01 (what these 1 cm fits support): 0.197 m, sigma 0.57 m; on a recorded
    # town1 run that tilt sigma makes the ATE worse (0.294 -> 0.316 m), so the default stays.
    assert dz_planar.max() < 0.8 * dz_closed.max()
    assert position_errors(planar, truth).mean() < position_errors(closed, truth).mean()
    assert report.loop_whitened_residuals[0] < 3.0


def test_road_plane_segments_follow_a_climbing_road():
    """A road that starts to climb (4 % after 60 m, the car pitching with it): short plane
    segments with a road curvature allowance (a hilly site's settings) bend with it, where one
    plane for the whole run (a level site) pulls the climb down."""
    from slamsteer.mapping.config import GroundPlaneConfig

    grade = 0.04

    def road_z(x, y):
        return grade * max(x - 60.0, 0.0)

    def pose_at(x):
        pitch = np.arctan(grade) if x > 60.0 else 0.0
        rotation = gtsam.Rot3.Ry(-pitch).matrix() @ square_truth()[0][:3, :3]
        return make_pose(rotation, (x, 0.0, road_z(x, 0.0) + 1.5 / np.cos(pitch)))

    truth = np.array([pose_at(x) for x in np.linspace(0.0, 180.0, 120)])
    kfs, edges = pitch_drift_run(truth, road_z, pitch_bias=0.0)
    hilly = GroundPlaneConfig(segment_m=30.0, curvature_per_m=1e-3)
    segmented, ground, _ = solve_with_ground(kfs, edges, PoseGraphConfig(ground=hilly))
    level, _, _ = solve_with_ground(
        kfs, edges, PoseGraphConfig(ground=GroundPlaneConfig(segment_m=None))
    )
    dz_segmented = np.abs(segmented[:, 2, 3] - truth[:, 2, 3]).max()
    dz_level = np.abs(level[:, 2, 3] - truth[:, 2, 3]).max()
    assert ground.nodes >= 7 and len(ground.observations) > 100  # a node per 30 m
    assert dz_level > 2.0
    assert dz_segmented < 0.5
