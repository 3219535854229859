"""Many runs, one map: build-map RUN1 RUN2, relocalize MAP RUN, refusals (rendered runs)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from slamsteer.analysis import evaluate_map
from slamsteer.errors import UserError
from slamsteer.mapping.build import build_map, relocalize_into_map
from slamsteer.mapping.store import load_map
from slamsteer.sim.record import RecordConfig, record


def _record(out: Path, **kw) -> list[Path]:
    cfg = RecordConfig(
        **{**dict(town="town1", runs=2, seconds=5.0, fps=10.0, size=256, seed=3), **kw}
    )
    return [r.path for r in record(cfg, out, progress=False)]


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> list[Path]:
    return _record(tmp_path_factory.mktemp("runs"))


@pytest.fixture(scope="module")
def shared_map(runs, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("maps") / "map"
    build_map(runs, out, progress=False)
    evaluate_map(out)
    return out


def _gt_poses(run: Path) -> np.ndarray:
    """(N, 4, 4) world_from_cam of the left camera from the run's gt/poses.txt (KITTI rows)."""
    rows = np.loadtxt(run / "gt" / "poses.txt").reshape(-1, 3, 4)
    out = np.tile(np.eye(4), (len(rows), 1, 1))
    out[:, :3, :] = rows
    return out


def test_second_run_lands_in_the_map_beside_the_first(shared_map, runs):
    m = load_map(shared_map)
    assert set(m.runs) == {"run_000", "run_001"}
    assert m.base_run == "run_000"
    added = m.stats["relocalized_runs"]["run_001"]
    assert added["relocalized"] and added["share"] >= 0.8
    metrics = m.metrics["relocalized_runs"]["run_001"]
    beside = metrics["frames_beside_map"]
    assert 0 < beside <= metrics["frames"]
    assert metrics["relocalized_share_beside_map"] >= metrics["relocalized_share"] * 0.99
    errors = metrics["relative_to_base"]
    assert errors["lateral_m"]["median"] < 0.05
    assert errors["heading_deg"]["median"] < 0.5
    # the lateral error recomputed here from gt/poses.txt, not from the library's metrics: for
    # each frame of run_001 the base run's frame nearest in GT position, the run's pose relative
    # to it in the estimate and in the truth, and their difference along the base camera's left
    # (-x of its OpenCV axes; the cameras are level, so this is the ground-plane lateral)
    gt_base = _gt_poses(runs[0])
    gt_run = _gt_poses(runs[1])
    est_base = m.runs["run_000"].world_from_cam
    est_run = m.runs["run_001"].world_from_cam
    keep = m.runs["run_001"].status != "lost"
    j = np.argmin(
        np.linalg.norm(gt_run[keep, None, :3, 3] - gt_base[None, :, :3, 3], axis=2), axis=1
    )
    rel_gt = np.linalg.inv(gt_base[j]) @ gt_run[keep]
    rel_est = np.linalg.inv(est_base[j]) @ est_run[keep]
    lateral = -(rel_est[:, 0, 3] - rel_gt[:, 0, 3])
    assert np.median(np.abs(lateral)) == pytest.approx(errors["lateral_m"]["median"], abs=0.005)
    assert np.median(np.abs(lateral)) < 0.05
    # ... and the drivers really are apart, so a run pasted onto the base path would fail it
    assert np.median(np.abs(rel_gt[:, 0, 3])) > 0.1
    status = (shared_map / "runs" / "run_001" / "status.csv").read_text()
    assert "relocalized" in status
    assert np.isfinite(m.runs["run_001"].world_from_cam).all()
    reference = json.loads((shared_map / "reference.json").read_text())
    assert reference["reference_run"] == m.reference_run and m.reference_run in m.runs
    assert set(reference["summed_lateral_distance_m"]) == {"run_000", "run_001"}


def test_beside_path_counts_frames_near_the_base_path():
    from slamsteer.analysis import beside_path

    path = np.tile(np.eye(4), (50, 1, 1))
    path[:, 0, 3] = np.arange(50.0)  # 0..49 m along x
    run = np.tile(np.eye(4), (60, 1, 1))
    run[:, 0, 3] = np.arange(60.0) - 10.0  # starts 10 m before the path
    run[:, 1, 3] = 1.0  # one metre to the side
    np.testing.assert_array_equal(beside_path(path, run), np.arange(60) >= 9)


def test_run_of_another_town_is_not_merged(runs, tmp_path):
    other = _record(tmp_path / "t2", town="town2", runs=1, seed=5)[0]
    report = build_map([runs[0], other], tmp_path / "map", progress=False)
    assert len(report.additions) == 1 and not report.additions[0].relocalized
    m = load_map(tmp_path / "map")
    assert list(m.runs) == ["run_000"]
    assert m.stats["relocalized_runs"]["t2-run_000"]["relocalized"] is False


def test_run_of_another_camera_is_refused(runs, shared_map, tmp_path):
    small = _record(tmp_path / "small", runs=1, size=128, seconds=1.0)[0]
    with pytest.raises(UserError, match="camera differs"):
        build_map([runs[0], small], tmp_path / "map", progress=False)
    before = (shared_map / "map.json").read_bytes()
    with pytest.raises(UserError, match="camera differs"):
        relocalize_into_map(shared_map, [small], progress=False)
    assert (shared_map / "map.json").read_bytes() == before


def test_relocalize_command_adds_a_run(runs, tmp_path):
    build_map([runs[0]], tmp_path / "map", progress=False)
    cli = [sys.executable, "-c", "from slamsteer.cli import main; main()"]
    done = subprocess.run(
        [*cli, "relocalize", str(tmp_path / "map"), str(runs[1]), "-q"],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    m = load_map(tmp_path / "map")
    assert set(m.runs) == {"run_000", "run_001"}
    metrics = json.loads((tmp_path / "map" / "metrics.json").read_text())
    assert set(metrics["relocalized_runs"]) == {"run_001"}  # evaluated anew by the command
    # graph.g2o: the base run's graph read back from the file, the new run's appended
    dt_base, dr_base, dt_other, dr_other = check_graph_g2o(tmp_path / "map")
    assert dt_base < 1e-8 and dr_base < 1e-9, (dt_base, dr_base)
    assert dt_other < 3e-4 and dr_other < 3e-6, (dt_other, dr_other)
    again = subprocess.run(
        [*cli, "relocalize", str(tmp_path / "map"), str(runs[1]), "-q"],
        capture_output=True,
        text=True,
    )
    assert again.returncode == 1 and "already in the map" in again.stderr
    assert len(again.stderr.strip().splitlines()) == 1


def test_demo_report_gives_the_share_beside_the_map():
    from slamsteer.cli.demo import _markdown

    errors = {
        "share": 0.959,
        "share_beside_map": 1.0,
        "beside_map_radius_m": 2.0,
        "lateral_median_m_vs_base": 0.005,
        "position_median_m_vs_base": 0.009,
        "heading_median_deg_vs_base": 0.014,
        "lateral_median_m_absolute": 0.024,
    }
    report = {
        "runs": [{"name": "run_000", "frames": 750}, {"name": "run_002", "frames": 750}],
        "map": {
            "base_run": "run_000",
            "reference_run": "run_000",
            "keyframes": 100,
            "landmarks": 1000,
            "loops_kept": 0,
            "base_run_ate_m": 0.05,
            "base_run_t_rel_pct": 0.15,
            "base_run_r_rel_deg_per_100m": 0.12,
            "relocalized": {
                "run_002": {"relocalized": True, "share": 0.959, "frames": 750, "fps": 20.0}
            },
            "relocalized_errors": {"run_002": errors},
        },
        "labels": {},
        "timings_s": {"record": 1.0},
    }
    text = _markdown(report)
    assert "95.9 % of 750 frames" in text
    assert "100.0 % of the frames within 2 m of the base run's path" in text


def check_graph_g2o(map_dir: Path) -> tuple[float, float, float, float]:
    """graph.g2o of a two-run map read with gtsam.readG2o: its nodes and its ties between the
    runs checked, then solved from perturbed poses. Returns the largest translation (m) and
    rotation (rad) errors against the map's keyframe poses of the base run and its frame poses
    of the relocalized run."""
    import gtsam

    from slamsteer.mapping.posegraph import (
        FRAME_NODES,
        KEYS_PER_RUN,
        MAP_ORIGIN_INDEX,
        pose_key,
    )

    m = load_map(map_dir)
    graph, values = gtsam.readG2o(str(map_dir / "graph.g2o"), True)
    assert f"FIX {MAP_ORIGIN_INDEX}" in (map_dir / "graph.g2o").read_text()
    base, other = m.runs["run_000"], m.runs["run_001"]
    nodes = {gtsam.Symbol(pose_key(kf.id, 0)).index(): kf.world_from_cam for kf in base.keyframes}
    frames = {KEYS_PER_RUN + FRAME_NODES + i: T for i, T in enumerate(other.world_from_cam)}
    assert sorted(values.keys()) == sorted([*nodes, *frames, MAP_ORIGIN_INDEX])
    ends = [tuple(graph.at(i).keys()) for i in range(graph.size())]
    from_origin = [b for a, b in ends if a == MAP_ORIGIN_INDEX]
    # the base run's prior on its first keyframe, one per relocalized (inlier) frame of the other
    assert gtsam.Symbol(pose_key(base.keyframes[0].id, 0)).index() in from_origin
    tied = [k for k in from_origin if k in frames]
    assert len(tied) == len(set(tied)) == int(np.sum(other.status == "relocalized")) > 10
    # the other run's VO chain: one edge per pair of consecutive frames
    chain = [(a, b) for a, b in ends if a in frames and b in frames]
    assert sorted(chain) == [(k, k + 1) for k in sorted(frames)[:-1]]

    graph.add(
        gtsam.PriorFactorPose3(MAP_ORIGIN_INDEX, gtsam.Pose3(), gtsam.noiseModel.Constrained.All(6))
    )
    rng = np.random.default_rng(0)
    start = gtsam.Values()
    for key in values.keys():
        pose = values.atPose3(key)
        if key != MAP_ORIGIN_INDEX:
            pose = pose.retract(np.r_[rng.normal(0, 0.01, 3), rng.normal(0, 0.2, 3)])
        start.insert(key, pose)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(200)
    params.setRelativeErrorTol(1e-14)
    params.setAbsoluteErrorTol(1e-14)
    result = gtsam.LevenbergMarquardtOptimizer(graph, start, params).optimize()

    def worst(poses: dict) -> tuple[float, float]:
        logs = np.array(
            [
                gtsam.Pose3.Logmap(gtsam.Pose3(T).between(result.atPose3(k)))
                for k, T in poses.items()
            ]
        )
        return float(np.abs(logs[:, 3:]).max()), float(np.abs(logs[:, :3]).max())

    return (*worst(nodes), *worst(frames))


def test_graph_g2o_is_the_joint_graph_and_reoptimises_to_the_saved_poses(shared_map):
    """Measured on this test's runs: base run 1.1e-9 m / 2.5e-11 rad, relocalized run
    1.9e-5 m / 3.1e-7 rad (the multi-session solve stops at LM's default relative tolerance,
    1e-5, so its saved poses are that close to the optimum of its own graph; with the 5 mm
    relocalization floor of session 9, a stiffer graph, up to 1.2e-4 m / 2.7e-6 rad in
    test_relocalize_command_adds_a_run)."""
    dt_base, dr_base, dt_other, dr_other = check_graph_g2o(shared_map)
    assert dt_base < 1e-8 and dr_base < 1e-9, (dt_base, dr_base)
    assert dt_other < 3e-4 and dr_other < 3e-6, (dt_other, dr_other)
