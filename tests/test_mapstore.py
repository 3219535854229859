"""Map folder: exact save/load round trip, COLMAP export read back by pycolmap, atomic replace,
one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest

from slamsteer.errors import UserError
from slamsteer.geometry import invert, make_pose, rot_z
from slamsteer.io.calib import StereoCalib
from slamsteer.io.poses import read_kitti_poses, read_tum_poses
from slamsteer.mapping import store
from slamsteer.mapping.store import Map, MapLoop, RunMap, load_map, save_map
from slamsteer.vo.types import Keyframe, OdometryEdge

CALIB = StereoCalib.from_intrinsics(500.0, 320.0, 240.0, 0.5, 640, 480)


def synthetic_run(name: str, tmp_path, n_kf: int = 5, seed: int = 0) -> RunMap:
    """Keyframes 2 m apart looking along +z at random landmarks; keypoints are the exact
    projections (OpenCV pixel convention), plus 3 features with no landmark per keyframe."""
    rng = np.random.default_rng(seed)
    landmarks = np.column_stack(
        [rng.uniform(-8, 8, 300), rng.uniform(-3, 3, 300), rng.uniform(4, 30, 300)]
    )
    lm_desc = rng.integers(0, 256, (300, 32), dtype=np.uint8)
    K = CALIB.K
    keyframes, edges = [], []
    for k in range(n_kf):
        world_from_cam = make_pose(rot_z(0.0), (0.1 * k, 0.0, 2.0 * k))
        cam = (landmarks - world_from_cam[:3, 3]) @ world_from_cam[:3, :3]
        uv = cam @ K.T
        uv = uv[:, :2] / uv[:, 2:]
        vis = np.flatnonzero(
            (cam[:, 2] > 1) & (uv[:, 0] > 0) & (uv[:, 0] < 640) & (uv[:, 1] > 0) & (uv[:, 1] < 480)
        )
        kp = np.vstack([uv[vis], rng.uniform(0, 480, (3, 2))]).astype(np.float32)
        desc = np.vstack([lm_desc[vis], rng.integers(0, 256, (3, 32), dtype=np.uint8)])
        pts = np.vstack([cam[vis], np.full((3, 3), np.nan)])
        lids = np.concatenate([vis, [-1, -1, -1]]).astype(np.int64)
        keyframes.append(Keyframe(k, 3 * k, 0.3 * k, world_from_cam, kp, desc, pts, lids))
        if k:
            rel = invert(keyframes[k - 1].world_from_cam) @ world_from_cam
            edges.append(OdometryEdge(k - 1, k, rel, np.diag(rng.uniform(1e-6, 1e-4, 6))))
    n = 3 * n_kf
    frame_kf = np.arange(n) // 3
    kf_from_cam = np.array([make_pose(np.eye(3), (0.0, 0.0, 0.6 * (i % 3))) for i in range(n)])
    poses = np.array([keyframes[frame_kf[i]].world_from_cam @ kf_from_cam[i] for i in range(n)])
    return RunMap(
        name=name,
        path=tmp_path / name,
        timestamps=0.1 * np.arange(n),
        world_from_cam=poses,
        vo_world_from_cam=poses + 1e-3,
        status=np.array(["tracked"] * (n - 1) + ["lost"]),
        inliers=rng.integers(0, 500, n),
        frame_keyframe=frame_kf,
        kf_from_cam=kf_from_cam,
        image_names=[f"image_2/{i:06d}.png" for i in range(n)],
        keyframes=keyframes,
        edges=edges,
        landmarks_world=landmarks,
        landmark_descriptors=lm_desc,
        layout="run",
    )


def synthetic_map(tmp_path) -> Map:
    run = synthetic_run("run_a", tmp_path)
    loop = MapLoop(
        "run_a",
        0,
        "run_a",
        4,
        invert(run.keyframes[0].world_from_cam) @ run.keyframes[4].world_from_cam,
        np.eye(6) * 1e-4,
        inliers=80,
        matches=120,
        score=0.4,
        residual_sigma=0.3,
    )
    return Map(
        calib=CALIB,
        runs={"run_a": run},
        reference_run="run_a",
        loops=[loop],
        vocabulary_words=np.arange(64 * 32, dtype=np.uint8).reshape(64, 32),
        stats={"frames": run.frames},
        metrics={"vo": {"ate": {"rmse_m": 0.1}}},
    )


def assert_maps_equal(a: Map, b: Map) -> None:
    np.testing.assert_array_equal(a.calib.P_left, b.calib.P_left)
    np.testing.assert_array_equal(a.calib.P_right, b.calib.P_right)
    assert (a.calib.width, a.calib.height, a.reference_run, a.created) == (
        b.calib.width,
        b.calib.height,
        b.reference_run,
        b.created,
    )
    assert list(a.runs) == list(b.runs) and a.base_run == b.base_run
    for name in a.runs:
        ra, rb = a.runs[name], b.runs[name]
        for attr in (
            "timestamps",
            "world_from_cam",
            "vo_world_from_cam",
            "status",
            "inliers",
            "frame_keyframe",
            "kf_from_cam",
            "landmarks_world",
            "landmark_descriptors",
        ):
            np.testing.assert_array_equal(getattr(ra, attr), getattr(rb, attr), err_msg=attr)
            assert (
                np.asarray(getattr(ra, attr)).dtype == np.asarray(getattr(rb, attr)).dtype
                or attr == "status"
            )
        assert ra.image_names == rb.image_names and ra.layout == rb.layout
        assert len(ra.keyframes) == len(rb.keyframes)
        for ka, kb in zip(ra.keyframes, rb.keyframes):
            assert (ka.id, ka.frame_index, ka.timestamp) == (kb.id, kb.frame_index, kb.timestamp)
            for attr in (
                "world_from_cam",
                "keypoints",
                "descriptors",
                "points_cam",
                "landmark_ids",
            ):
                np.testing.assert_array_equal(getattr(ka, attr), getattr(kb, attr), err_msg=attr)
                assert getattr(ka, attr).dtype == getattr(kb, attr).dtype, attr
        for ea, eb in zip(ra.edges, rb.edges, strict=True):
            assert (ea.a, ea.b, ea.kind) == (eb.a, eb.b, eb.kind)
            np.testing.assert_array_equal(ea.a_from_b, eb.a_from_b)
            np.testing.assert_array_equal(ea.covariance, eb.covariance)
    assert len(a.loops) == len(b.loops)
    for la, lb in zip(a.loops, b.loops):
        np.testing.assert_array_equal(la.a_from_b, lb.a_from_b)
        np.testing.assert_equal(  # residual_sigma may be NaN (never optimised)
            (la.run_a, la.a, la.run_b, la.b, la.inliers, la.matches, la.score, la.residual_sigma),
            (lb.run_a, lb.a, lb.run_b, lb.b, lb.inliers, lb.matches, lb.score, lb.residual_sigma),
        )
        np.testing.assert_array_equal(la.covariance, lb.covariance)
    np.testing.assert_array_equal(a.vocabulary_words, b.vocabulary_words)
    assert a.metrics == b.metrics


def test_save_load_round_trip_is_exact(tmp_path):
    m = synthetic_map(tmp_path)
    out = save_map(m, tmp_path / "map")
    assert_maps_equal(m, load_map(out))
    manifest = json.loads((out / "map.json").read_text())
    assert manifest["runs"][0]["path"] == str((tmp_path / "run_a").resolve())
    assert manifest["runs"][0]["frames"] == 15 and manifest["runs"][0]["keyframes"] == 5
    for f in (
        "graph.g2o",
        "loops.json",
        "vocabulary.npz",
        "metrics.json",
        "runs/run_a/poses_kitti.txt",
        "runs/run_a/poses_tum.txt",
        "runs/run_a/status.csv",
        "colmap/images.txt",
    ):
        assert (out / f).is_file(), f
    np.testing.assert_allclose(
        read_kitti_poses(out / "runs/run_a/poses_kitti.txt"),
        m.runs["run_a"].world_from_cam,
        atol=1e-7,
    )
    _times, tum = read_tum_poses(out / "runs/run_a/poses_tum.txt")
    np.testing.assert_allclose(tum, m.runs["run_a"].world_from_cam, atol=1e-7)
    lines = (out / "runs/run_a/status.csv").read_text().splitlines()
    assert lines[0] == "frame,status,inliers,keyframe" and lines[-1].startswith("14,lost,")
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".map.")], (
        "temp folders left behind"
    )


def test_colmap_export_reads_back(tmp_path):
    m = synthetic_map(tmp_path)
    out = save_map(m, tmp_path / "map")
    rec = pycolmap.Reconstruction(str(out / "colmap"))
    run = m.runs["run_a"]
    observed = np.unique(
        np.concatenate([kf.landmark_ids[kf.landmark_ids >= 0] for kf in run.keyframes])
    )
    assert rec.num_cameras() == 1 and rec.num_images() == 5 and rec.num_reg_images() == 5
    assert rec.num_points3D() == len(observed)
    assert rec.compute_num_observations() == sum(
        int((kf.landmark_ids >= 0).sum()) for kf in run.keyframes
    )
    # exact projections in, exact projections out: poses, intrinsics and the pixel offset agree
    assert rec.compute_mean_reprojection_error() < 1e-3
    image = rec.find_image_with_name("run_a/image_2/000006.png")
    np.testing.assert_allclose(
        image.cam_from_world().matrix(), invert(run.keyframes[2].world_from_cam)[:3], atol=1e-9
    )
    assert image.num_points2D() == len(run.keyframes[2].keypoints)
    pid = int(observed[0])
    np.testing.assert_allclose(rec.points3D[pid + 1].xyz, run.landmarks_world[pid])
    save_map(m, tmp_path / "map_bin", colmap_format="binary")
    assert (tmp_path / "map_bin/colmap/points3D.bin").is_file()
    assert pycolmap.Reconstruction(str(tmp_path / "map_bin/colmap")).num_points3D() == len(observed)


def test_replace_is_atomic_and_refuses_foreign_folders(tmp_path, monkeypatch):
    m = synthetic_map(tmp_path)
    out = save_map(m, tmp_path / "map")
    before = (out / "map.json").read_text()
    from slamsteer.mapping import colmap_export

    def boom(*args, **kwargs):
        raise RuntimeError("interrupted")

    monkeypatch.setattr(colmap_export, "export_colmap", boom)
    m.reference_run = "run_a"
    m.stats = {"changed": True}
    with pytest.raises(RuntimeError):
        save_map(m, out)
    assert (out / "map.json").read_text() == before  # the old map is untouched
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    monkeypatch.undo()
    save_map(m, out)
    assert load_map(out).stats == {"changed": True}

    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "holiday.jpg").write_bytes(b"x")
    with pytest.raises(UserError, match="not a map"):
        save_map(m, foreign)
    assert (foreign / "holiday.jpg").is_file()


def test_load_errors_are_one_line(tmp_path):
    with pytest.raises(UserError, match="no map.json"):
        load_map(tmp_path)
    out = save_map(synthetic_map(tmp_path), tmp_path / "map")
    (out / "runs/run_a/landmarks.npz").unlink()
    with pytest.raises(UserError, match="landmarks.npz: missing map file") as info:
        load_map(out)
    assert "\n" not in str(info.value)
    manifest = json.loads((out / "map.json").read_text())
    manifest["version"] = 99
    (out / "map.json").write_text(json.dumps(manifest))
    with pytest.raises(UserError, match="version 99"):
        load_map(out)
    assert store.MAP_VERSION == 1


def test_reference_json_and_stale_temps_of_killed_builds(tmp_path):
    m = synthetic_map(tmp_path)
    dead = tmp_path / ".map.tmp-999999999-abc"  # no such process: a killed build's leftovers
    dead.mkdir()
    (dead / "map.json").write_text("{}")
    alive = tmp_path / f".map.tmp-{__import__('os').getpid()}-xyz"  # a build still running
    alive.mkdir()
    out = save_map(m, tmp_path / "map")
    assert not dead.exists() and alive.exists()
    ref = json.loads((out / "reference.json").read_text())
    assert ref["reference_run"] == "run_a" and ref["summed_lateral_distance_m"] == {"run_a": 0.0}
    assert load_map(out).reference_choice == ref
    assert load_map(out).reference.name == "run_a"


def test_base_run_is_saved_and_old_manifests_fall_back(tmp_path):
    m = synthetic_map(tmp_path)
    assert m.base_run == "run_a"  # default: the first run
    out = save_map(m, tmp_path / "map")
    manifest = json.loads((out / "map.json").read_text())
    assert manifest["base_run"] == "run_a"
    del manifest["base_run"]  # written before base_run was a field: it was in stats
    manifest["stats"]["base_run"] = "run_a"
    (out / "map.json").write_text(json.dumps(manifest))
    assert load_map(out).base_run == "run_a"
    del manifest["stats"]["base_run"]  # older still: the reference run was the base run
    (out / "map.json").write_text(json.dumps(manifest))
    assert load_map(out).base_run == "run_a"
    manifest["base_run"] = "run_z"
    (out / "map.json").write_text(json.dumps(manifest))
    with pytest.raises(UserError, match="base_run 'run_z' is not among the runs"):
        load_map(out)


def test_two_runs_keep_their_own_keys_landmarks_and_colmap_ids(tmp_path):
    import gtsam

    from slamsteer.mapping.posegraph import KEYS_PER_RUN, MAP_ORIGIN_INDEX, key_to_run_keyframe

    a, b = (
        synthetic_run("run_a", tmp_path, n_kf=4, seed=1),
        synthetic_run("run_b", tmp_path, n_kf=3, seed=2),
    )
    cross = MapLoop(
        "run_a",
        1,
        "run_b",
        0,
        invert(a.keyframes[1].world_from_cam) @ b.keyframes[0].world_from_cam,
        np.eye(6) * 1e-4,
        inliers=50,
        matches=60,
        score=0.3,
    )
    m = Map(calib=CALIB, runs={"run_a": a, "run_b": b}, reference_run="run_a", loops=[cross])
    graph, values = store.map_graph(m)
    assert sorted(key_to_run_keyframe(k) for k in values.keys()) == [
        (0, 0),
        (0, 1),
        (0, 2),
        (0, 3),
        (1, 0),
        (1, 1),
        (1, 2),
    ]
    assert graph.size() == 1 + 3 + 2 + 1  # prior, odometry of both runs, the cross-run loop
    out = save_map(m, tmp_path / "map")
    assert_maps_equal(m, load_map(out))
    _, g2o_values = gtsam.readG2o(str(out / "graph.g2o"), True)
    assert sorted(g2o_values.keys()) == [
        0,
        1,
        2,
        3,
        KEYS_PER_RUN,
        KEYS_PER_RUN + 1,
        KEYS_PER_RUN + 2,
        MAP_ORIGIN_INDEX,
    ]
    rec = pycolmap.Reconstruction(str(out / "colmap"))
    observed = [
        np.unique(np.concatenate([k.landmark_ids[k.landmark_ids >= 0] for k in r.keyframes]))
        for r in (a, b)
    ]
    assert rec.num_images() == 7 and rec.num_points3D() == len(observed[0]) + len(observed[1])
    pid_b = int(observed[1][0])
    np.testing.assert_allclose(
        rec.points3D[1 + len(a.landmarks_world) + pid_b].xyz, b.landmarks_world[pid_b]
    )
    assert rec.compute_mean_reprojection_error() < 1e-3
    ref = json.loads((out / "reference.json").read_text())
    assert ref["reference_run"] == "run_a" and ref["summed_lateral_distance_m"] == {
        "run_a": None,
        "run_b": None,
    }
