"""Trajectory metrics: evo as the oracle for ATE/RPE, hand-computed and literal devkit cases."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import typer
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from slamsteer import metrics as M
from slamsteer.errors import UserError
from slamsteer.geometry import make_pose, rotation_angle
from slamsteer.io.poses import read_kitti_poses, write_kitti_poses, write_tum_poses

TOL = 1e-6


def random_trajectory(n: int, seed: int) -> np.ndarray:
    """A smooth random walk of (n, 4, 4) world_from_cam poses."""
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(
        np.cumsum(rng.normal(0, 0.05, (n, 3)), axis=0)
    ).as_matrix()
    poses[:, :3, 3] = np.cumsum(rng.normal(0, 1.0, (n, 3)) + [0.0, 0.0, 1.0], axis=0)
    return poses


def perturb(
    gt: np.ndarray, seed: int, scale: float = 1.0, noise_m: float = 0.1, noise_rad: float = 0.01
) -> np.ndarray:
    """``gt`` moved into another world frame, scaled and noisy (an 'estimate')."""
    rng = np.random.default_rng(seed)
    world = make_pose(Rotation.random(random_state=seed).as_matrix(), rng.normal(0, 10, 3))
    est = gt.copy()
    est[:, :3, 3] = scale * est[:, :3, 3] + rng.normal(0, noise_m, (len(gt), 3))
    est[:, :3, :3] = (
        Rotation.from_rotvec(rng.normal(0, noise_rad, (len(gt), 3))).as_matrix() @ est[:, :3, :3]
    )
    return world @ est


@pytest.fixture(scope="module")
def kitti_gt(kitti_seq1) -> np.ndarray:
    return read_kitti_poses(kitti_seq1 / "poses.txt")


def _evo():
    """evo's metrics module and PosePath3D; only the tests that compare with evo skip without
    it (evo is in the ``test`` extra, so a CI machine from pyproject.toml has it)."""
    evo_metrics = pytest.importorskip("evo.core.metrics")
    from evo.core.trajectory import PosePath3D

    return evo_metrics, PosePath3D


def evo_ape(gt, est, mode):
    evo_metrics, PosePath3D = _evo()
    ref, e = PosePath3D(poses_se3=list(gt)), PosePath3D(poses_se3=list(est))
    if mode != "none":
        e.align(ref, correct_scale=mode == "sim3")
    out = {}
    for name, relation in (
        ("t", evo_metrics.PoseRelation.translation_part),
        ("r", evo_metrics.PoseRelation.rotation_angle_deg),
    ):
        ape = evo_metrics.APE(relation)
        ape.process_data((ref, e))
        out[name] = ape.get_all_statistics()
    return out


def evo_rpe(gt, est, delta, unit, all_pairs):
    evo_metrics, PosePath3D = _evo()
    ref, e = PosePath3D(poses_se3=list(gt)), PosePath3D(poses_se3=list(est))
    evo_unit = evo_metrics.Unit.frames if unit == "frames" else evo_metrics.Unit.meters
    out = {}
    for name, relation in (
        ("t", evo_metrics.PoseRelation.translation_part),
        ("r", evo_metrics.PoseRelation.rotation_angle_deg),
    ):
        rpe = evo_metrics.RPE(relation, delta, evo_unit, 0.1, all_pairs, pairs_from_reference=True)
        rpe.process_data((ref, e))
        out[name] = (rpe.get_all_statistics(), len(rpe.error))
    return out


def assert_stats_close(ours: dict, theirs: dict) -> None:
    for key in ("rmse", "mean", "median", "std", "min", "max"):
        assert ours[key] == pytest.approx(theirs[key], abs=TOL), key


# ------------------------------------------------------------------------- rotation angle


def test_rotation_angle_is_accurate_near_zero_and_matches_scipy(kitti_gt):
    # arccos of the trace returns 0 below ~1e-8 rad; the skew part keeps every digit
    for angle in (1e-10, 1e-7, 1e-4, 0.5, 3.0):
        axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
        got = rotation_angle(Rotation.from_rotvec(angle * axis).as_matrix())
        assert got == pytest.approx(angle, rel=1e-9), angle
    # KITTI's 7-digit matrices are not exactly orthonormal: the angle of the nearest rotation,
    # as SciPy (and evo) give it, on relative motions (near 0) and across a rotated world (~90 deg)
    world = Rotation.random(random_state=3).as_matrix()
    for other in (kitti_gt[5:, :3, :3], world @ kitti_gt[:, :3, :3]):
        n = len(other)
        rel = np.swapaxes(kitti_gt[:n, :3, :3], 1, 2) @ other
        want = Rotation.from_matrix(rel).magnitude()
        assert np.abs(rotation_angle(rel) - want).max() < 1e-12
    assert rotation_angle(np.stack([np.eye(3), np.full((3, 3), np.nan)])) == pytest.approx(
        [0.0, np.nan], nan_ok=True
    )


# ---------------------------------------------------------------------------------- ATE


@pytest.mark.parametrize("mode", ["se3", "sim3", "none"])
@pytest.mark.parametrize("seed", [0, 1])
def test_ate_matches_evo_on_random(mode, seed):
    gt = random_trajectory(150, seed)
    est = perturb(gt, seed + 10, scale=0.9)
    ours = M.ate(gt, est, mode)
    theirs = evo_ape(gt, est, mode)
    assert_stats_close(ours.trans_m, theirs["t"])
    assert_stats_close(ours.rot_deg, theirs["r"])
    assert ours.rmse_m > 0.05  # the perturbation is visible, the test can fail


@pytest.mark.parametrize("mode", ["se3", "sim3", "none"])
def test_ate_matches_evo_on_kitti(kitti_gt, mode):
    gt = kitti_gt  # as read from the file (7 digits: not exactly orthonormal)
    est = perturb(gt, 3, scale=1.03, noise_m=0.05, noise_rad=0.002)
    ours = M.ate(gt, est, mode)
    theirs = evo_ape(gt, est, mode)
    assert_stats_close(ours.trans_m, theirs["t"])
    assert_stats_close(ours.rot_deg, theirs["r"])


def test_ate_alignment_recovers_world_and_scale():
    gt = random_trajectory(80, 5)
    world = make_pose(
        Rotation.from_euler("zyx", [40, -10, 5], degrees=True).as_matrix(), [3.0, -2.0, 1.0]
    )
    est = gt.copy()
    est[:, :3, 3] *= 0.5
    est = world @ est
    sim3 = M.ate(gt, est, "sim3")
    assert sim3.rmse_m < 1e-9
    assert sim3.alignment.scale == pytest.approx(2.0, rel=1e-9)
    assert sim3.rot_deg["max"] < 1e-6
    assert M.ate(gt, est, "se3").rmse_m > 1.0  # SE(3) cannot undo the scale
    assert M.ate(gt, world @ gt, "se3").rmse_m < 1e-9
    assert M.ate(gt, world @ gt, "none").rmse_m > 1.0


def test_ate_on_a_straight_drive_is_defined():
    # Collinear positions: evo refuses to align; the ATE is still well defined (minimal).
    gt = straight_line(30, 1.0)
    world = make_pose(Rotation.from_euler("z", 30, degrees=True).as_matrix(), [5.0, 1.0, 0.0])
    est = world @ straight_line(30, 1.0, scale=0.8)
    res = M.ate(gt, est, "sim3")
    assert res.alignment.degenerate and res.rmse_m < 1e-9
    assert res.alignment.scale == pytest.approx(1.25)
    se3 = M.ate(gt, est, "se3")
    # Best rigid fit of a 0.8-scaled line: errors 0.2 * |k - 14.5| m.
    assert se3.rmse_m == pytest.approx(0.2 * np.sqrt(np.mean((np.arange(30) - 14.5) ** 2)))
    still = M.ate(gt, np.tile(np.eye(4), (30, 1, 1)), "sim3")  # an estimate that never moved
    assert still.alignment.scale == 1.0 and np.isfinite(still.rmse_m)


def test_ate_needs_three_poses_and_rejects_bad_shapes():
    gt = random_trajectory(2, 0)
    with pytest.raises(ValueError, match="at least 3"):
        M.ate(gt, gt, "se3")
    assert M.ate(gt, gt, "none").rmse_m == 0.0
    with pytest.raises(ValueError, match="poses but est has"):
        M.ate(random_trajectory(5, 0), random_trajectory(6, 0))
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        M.ate(np.zeros((5, 3, 4)), np.zeros((5, 3, 4)))


# ---------------------------------------------------------------------------------- RPE


@pytest.mark.parametrize(
    "delta,unit,all_pairs",
    [
        (1, "frames", False),
        (7, "frames", False),
        (7, "frames", True),
        (10.0, "m", False),
        (10.0, "m", True),
        (3.5, "m", True),
    ],
)
def test_rpe_matches_evo_on_random(delta, unit, all_pairs):
    gt = random_trajectory(120, 2)
    est = perturb(gt, 4, scale=1.1)
    ours = M.rpe(gt, est, delta, unit, all_pairs)
    theirs = evo_rpe(gt, est, delta, unit, all_pairs)
    assert ours.num_pairs == theirs["t"][1] > 3
    assert_stats_close(ours.trans_m, theirs["t"][0])
    assert_stats_close(ours.rot_deg, theirs["r"][0])


@pytest.mark.parametrize(
    "delta,unit,all_pairs", [(1, "frames", False), (5, "frames", True), (10.0, "m", False)]
)
def test_rpe_matches_evo_on_kitti(kitti_gt, delta, unit, all_pairs):
    gt = kitti_gt
    est = perturb(gt, 6, scale=0.98, noise_m=0.03, noise_rad=0.001)
    ours = M.rpe(gt, est, delta, unit, all_pairs)
    theirs = evo_rpe(gt, est, delta, unit, all_pairs)
    assert ours.num_pairs == theirs["t"][1] > 3
    assert_stats_close(ours.trans_m, theirs["t"][0])
    assert_stats_close(ours.rot_deg, theirs["r"][0])


def test_rpe_pairs_rules():
    gt = straight_line(11, step_m=1.0)
    assert M.rpe_pairs(gt, 3) == [(0, 3), (3, 6), (6, 9)]
    assert M.rpe_pairs(gt, 3, all_pairs=True)[-1] == (7, 10)
    assert M.rpe_pairs(gt, 2.0, "m") == [(0, 2), (2, 4), (4, 6), (6, 8), (8, 10)]
    with pytest.raises(ValueError):
        M.rpe_pairs(gt, 1.5, "frames")
    empty = M.rpe(gt, gt, 50)
    assert empty.num_pairs == 0 and math.isnan(empty.trans_m["rmse"])


# ---------------------------------------------------------------------------------- devkit


def straight_line(n: int, step_m: float, scale: float = 1.0) -> np.ndarray:
    """Camera driving along its +z axis, ``step_m`` (times ``scale``) a frame."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = np.arange(n) * step_m * scale
    return poses


def test_devkit_distances_and_last_frame():
    dist = M.path_distances(straight_line(6, 2.0))
    np.testing.assert_allclose(dist, [0, 2, 4, 6, 8, 10])
    assert M.last_frame_from_segment_length(dist, 0, 4.0) == 3  # strictly longer than 4 m
    assert M.last_frame_from_segment_length(dist, 1, 3.9) == 3
    assert M.last_frame_from_segment_length(dist, 2, 6.0) == -1


def test_devkit_one_percent_scale_by_hand():
    # 101 frames 1 m apart (100 m); the estimate moves 1.01 m a frame.
    gt, est = straight_line(101, 1.0), straight_line(101, 1.0, scale=1.01)
    res = M.kitti_errors(gt, est, lengths=(10.0, 20.0), step_frames=10)
    # A segment of nominal length L ends at the first frame strictly beyond L m: L + 1 frames,
    # so its error is 0.01 (L + 1) m over L m. L = 10 m starts at frames 0..80 (9 segments),
    # L = 20 m at 0..70 (8 segments).
    expected = 100.0 * (9 * 0.01 * 11 / 10 + 8 * 0.01 * 21 / 20) / 17
    assert res.num_segments == 17
    assert res.t_rel_pct == pytest.approx(expected, abs=1e-9)
    assert res.per_length[10.0]["t_rel_pct"] == pytest.approx(1.1, abs=1e-9)
    assert res.per_length[20.0]["num_segments"] == 8
    assert res.r_rel_deg_per_100m == pytest.approx(0.0, abs=1e-6)
    # With many long segments the nominal-length effect vanishes: t_rel -> 1 %.
    long = M.kitti_errors(straight_line(2001, 1.0), straight_line(2001, 1.0, 1.01), M.KITTI_LENGTHS)
    assert long.t_rel_pct == pytest.approx(1.0, abs=0.01)


def test_devkit_rotation_rate_by_hand():
    # The estimate yaws 0.001 rad a frame more than the straight GT: a segment of L + 1 frames
    # has a rotation error of (L + 1) * 0.001 rad over L m.
    omega = 1e-3
    gt = straight_line(61, 1.0)
    est = gt.copy()
    est[:, :3, :3] = Rotation.from_rotvec(np.outer(np.arange(61) * omega, [0, 1, 0])).as_matrix()
    res = M.kitti_errors(gt, est, lengths=(10.0,), step_frames=10)
    assert res.num_segments == 5  # starts 0, 10, .., 40
    assert res.r_rel_deg_per_100m == pytest.approx(math.degrees(11 * omega / 10) * 100, rel=1e-6)


def devkit_literal(
    poses_gt: np.ndarray, poses_result: np.ndarray, lengths, step_size=10
) -> tuple[float, float]:
    """Line-by-line port of calcSequenceErrors of evaluate_odometry.cpp (float32 like the C++)."""
    f32 = np.float32
    dist = [f32(0)]
    for i in range(1, len(poses_gt)):
        d = poses_gt[i - 1][:3, 3].astype(f32) - poses_gt[i][:3, 3].astype(f32)
        dist.append(f32(dist[i - 1] + np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])))
    errs = []
    for first_frame in range(0, len(poses_gt), step_size):
        for length in lengths:
            last_frame = -1
            for i in range(first_frame, len(dist)):
                if dist[i] > dist[first_frame] + f32(length):
                    last_frame = i
                    break
            if last_frame == -1:
                continue
            delta_gt = np.linalg.inv(poses_gt[first_frame]) @ poses_gt[last_frame]
            delta_res = np.linalg.inv(poses_result[first_frame]) @ poses_result[last_frame]
            e = (np.linalg.inv(delta_res) @ delta_gt).astype(f32)
            d = f32(0.5) * (e[0, 0] + e[1, 1] + e[2, 2] - f32(1.0))
            r_err = np.arccos(max(min(d, f32(1.0)), f32(-1.0)))
            t_err = np.sqrt(e[0, 3] ** 2 + e[1, 3] ** 2 + e[2, 3] ** 2)
            errs.append((r_err / length, t_err / length))
    errs = np.array(errs, dtype=np.float64)
    return 100.0 * errs[:, 1].mean(), math.degrees(errs[:, 0].mean()) * 100.0


def test_devkit_matches_literal_port_on_kitti(kitti_gt):
    est = perturb(kitti_gt, 8, scale=1.02, noise_m=0.05, noise_rad=0.01)
    ours = M.kitti_errors(kitti_gt, est, M.SHORT_LENGTHS)
    t_ref, r_ref = devkit_literal(kitti_gt, est, M.SHORT_LENGTHS)
    assert ours.num_segments > 20
    assert ours.t_rel_pct == pytest.approx(t_ref, rel=1e-4)
    assert ours.r_rel_deg_per_100m == pytest.approx(r_ref, rel=1e-3)
    assert ours.t_rel_pct > 1.0 and ours.r_rel_deg_per_100m > 1.0


def test_devkit_frame_independent_and_empty_when_too_short():
    gt = random_trajectory(200, 9)
    est = perturb(gt, 1, noise_m=0.2)
    world = make_pose(Rotation.random(random_state=2).as_matrix(), [100.0, 5.0, -3.0])
    a = M.kitti_errors(gt, est, (20.0, 40.0))
    b = M.kitti_errors(gt, world @ est, (20.0, 40.0))
    assert a.t_rel_pct == pytest.approx(b.t_rel_pct, rel=1e-9)
    assert a.r_rel_deg_per_100m == pytest.approx(b.r_rel_deg_per_100m, rel=1e-6)
    dist = M.path_distances(gt)
    for seg in a.segments:
        assert seg.last_frame == M.last_frame_from_segment_length(
            dist, seg.first_frame, seg.length_m
        )
    assert len(a.segments) == sum(
        M.last_frame_from_segment_length(dist, f, s) != -1
        for f in range(0, 200, 10)
        for s in (20.0, 40.0)
    )
    short = M.kitti_errors(straight_line(20, 1.0), straight_line(20, 1.0), M.KITTI_LENGTHS)
    assert short.num_segments == 0 and math.isnan(short.t_rel_pct)


def test_parse_and_auto_segments(kitti_gt):
    assert M.parse_segments("kitti") == M.KITTI_LENGTHS
    assert M.parse_segments("short") == M.SHORT_LENGTHS
    assert M.parse_segments("5, 10,20") == (5.0, 10.0, 20.0)
    for bad in ("abc", "10,-5", ""):
        with pytest.raises(UserError, match="--segments"):
            M.parse_segments(bad)
    assert M.auto_lengths(kitti_gt) == M.SHORT_LENGTHS  # the excerpt is 60 m
    assert M.auto_lengths(straight_line(300, 1.0)) == M.KITTI_LENGTHS


# ---------------------------------------------------------------------------------- drift, all


def test_final_drift_by_hand():
    gt = straight_line(51, 2.0)  # 100 m
    est = gt.copy()
    est[-1, 0, 3] += 3.0  # 3 m sideways at the end
    world = make_pose(Rotation.random(random_state=4).as_matrix(), [1.0, 2.0, 3.0])
    drift = M.final_drift(gt, world @ est)
    assert drift.trans_m == pytest.approx(3.0, abs=1e-9)
    assert drift.trans_pct == pytest.approx(3.0, abs=1e-9)
    assert drift.path_m == pytest.approx(100.0)
    assert drift.rot_deg == pytest.approx(0.0, abs=1e-6)


def test_trajectory_metrics_dict_is_strict_json(kitti_gt):
    est = perturb(kitti_gt, 2, scale=1.01, noise_m=0.02, noise_rad=0.001)
    out = M.trajectory_metrics(kitti_gt, est)
    text = json.dumps(out, allow_nan=False)
    assert json.loads(text) == out
    assert out["num_poses"] == 51
    assert out["kitti"]["lengths_m"] == list(M.SHORT_LENGTHS)
    assert out["kitti"]["t_rel_pct"] == pytest.approx(
        M.kitti_errors(kitti_gt, est, M.SHORT_LENGTHS).t_rel_pct
    )
    assert out["ate"]["rmse_m"] == pytest.approx(M.ate(kitti_gt, est).rmse_m)
    assert out["rpe"]["trans_m"]["rmse"] == pytest.approx(M.rpe(kitti_gt, est).trans_m["rmse"])
    assert out["drift"]["trans_pct"] == pytest.approx(M.final_drift(kitti_gt, est).trans_pct)
    lost = est.copy()
    lost[[3, 20]] = np.nan  # frames the estimator lost are dropped, and counted
    mask = np.ones(51, bool)
    mask[7] = False
    dropped = M.trajectory_metrics(kitti_gt, lost, valid=mask)
    assert dropped["num_poses"] == 48 and dropped["num_dropped"] == 3
    keep = np.setdiff1d(np.arange(51), [3, 7, 20])
    assert dropped["ate"]["rmse_m"] == pytest.approx(M.ate(kitti_gt[keep], est[keep]).rmse_m)
    kitti_lengths = M.trajectory_metrics(kitti_gt, est, segments="kitti", align="none")
    assert kitti_lengths["kitti"]["t_rel_pct"] is None  # no 100 m segment in 60 m: null, not NaN
    assert kitti_lengths["kitti"]["num_segments"] == 0


# ---------------------------------------------------------------------------------- files


def test_associate_by_time():
    a = np.array([0.0, 0.1, 0.2, 0.3, 0.4])
    b = np.array([0.003, 0.098, 0.25, 0.302, 0.305, 0.9])
    ia, ib = M.associate_by_time(a, b, max_diff=0.01)
    assert ia.tolist() == [0, 1, 3] and ib.tolist() == [0, 1, 3]
    ia, ib = M.associate_by_time(a, b[::-1], max_diff=0.01)  # unsorted b
    assert ia.tolist() == [0, 1, 3] and ib.tolist() == [5, 4, 2]
    ia, ib = M.associate_by_time(np.array([0.0, 0.004]), np.array([0.003]), max_diff=0.01)
    assert ia.tolist() == [1] and ib.tolist() == [0]  # one b stamp used once, by the closer


def test_load_pose_pair(tmp_path, kitti_gt):
    est = perturb(kitti_gt, 1)
    write_kitti_poses(tmp_path / "gt.txt", kitti_gt)
    write_kitti_poses(tmp_path / "short.txt", est[:40])
    with pytest.raises(UserError) as err:
        M.load_pose_pair(tmp_path / "gt.txt", tmp_path / "short.txt")
    assert (
        "gt.txt" in str(err.value) and "short.txt" in str(err.value) and "\n" not in str(err.value)
    )
    times = np.arange(51) * 0.1
    write_tum_poses(tmp_path / "gt_tum.txt", times, kitti_gt)
    write_tum_poses(tmp_path / "est_tum.txt", times[5:] + 0.004, est[5:])
    pair = M.load_pose_pair(tmp_path / "gt_tum.txt", tmp_path / "est_tum.txt")
    assert len(pair.gt) == 46 and pair.gt_count == 51 and pair.est_count == 46
    np.testing.assert_allclose(pair.gt[:, :3, 3], kitti_gt[5:, :3, 3], atol=1e-8)
    np.testing.assert_allclose(pair.est[:, :3, 3], est[5:, :3, 3], atol=1e-8)
    write_tum_poses(tmp_path / "late.txt", times + 100.0, est)
    with pytest.raises(UserError, match="match in time"):
        M.load_pose_pair(tmp_path / "gt_tum.txt", tmp_path / "late.txt")
    mixed = M.load_pose_pair(
        tmp_path / "gt.txt", tmp_path / "gt_tum.txt"
    )  # KITTI + TUM, same count
    assert len(mixed.gt) == 51


def cli_app() -> typer.Typer:
    """The metrics command inside a group (as in the full ``slamsteer`` app)."""
    from slamsteer.cli.metrics import metrics_command

    group = typer.Typer()
    group.callback()(lambda: None)
    group.command("metrics")(metrics_command)
    return group


def test_cli_prints_table_and_writes_json(tmp_path, kitti_gt):
    est = kitti_gt.copy()
    est[:, :3, 3] *= 1.02
    write_kitti_poses(tmp_path / "gt.txt", kitti_gt)
    write_kitti_poses(tmp_path / "est.txt", est)
    out_json = tmp_path / "out" / "metrics.json"
    result = CliRunner().invoke(
        cli_app(),
        [
            "metrics",
            str(tmp_path / "gt.txt"),
            str(tmp_path / "est.txt"),
            "--align",
            "sim3",
            "--segments",
            "10,20",
            "--json",
            str(out_json),
        ],
    )
    assert result.exit_code == 0, result.output
    assert "t_rel" in result.output and "ATE RMSE (sim3)" in result.output
    data = json.loads(out_json.read_text())
    assert data["kitti"]["lengths_m"] == [10.0, 20.0]
    assert data["ate"]["alignment"]["scale"] == pytest.approx(1 / 1.02, rel=1e-6)
    assert data["ate"]["rmse_m"] < 1e-5
    assert data["drift"]["trans_pct"] == pytest.approx(2.0, rel=1e-4)
    assert f"{data['kitti']['t_rel_pct']:.4f}" in result.output


def test_cli_user_errors(tmp_path, kitti_gt):
    write_kitti_poses(tmp_path / "gt.txt", kitti_gt)
    write_kitti_poses(tmp_path / "est.txt", kitti_gt[:10])
    runner = CliRunner()
    result = runner.invoke(
        cli_app(), ["metrics", str(tmp_path / "gt.txt"), str(tmp_path / "est.txt")]
    )
    assert isinstance(result.exception, UserError) and "est.txt" in str(result.exception)
    result = runner.invoke(
        cli_app(),
        ["metrics", str(tmp_path / "gt.txt"), str(tmp_path / "gt.txt"), "--segments", "ten"],
    )
    assert isinstance(result.exception, UserError) and "--segments" in str(result.exception)
    result = runner.invoke(
        cli_app(), ["metrics", str(tmp_path / "gt.txt"), str(tmp_path / "nope.txt")]
    )
    assert isinstance(result.exception, UserError) and "nope.txt" in str(result.exception)


def test_slamsteer_entry_point(tmp_path, kitti_gt):
    """The installed ``slamsteer`` entry: a table on success, one stderr line and exit 1 on a user
    error."""
    write_kitti_poses(tmp_path / "gt.txt", kitti_gt)
    write_kitti_poses(tmp_path / "est.txt", kitti_gt[:-1])
    cmd = [
        sys.executable,
        "-c",
        "from slamsteer.cli import main; main()",
        "metrics",
        str(tmp_path / "gt.txt"),
    ]
    bad = subprocess.run(
        cmd + [str(tmp_path / "est.txt")], capture_output=True, text=True, timeout=60
    )
    assert bad.returncode == 1
    assert bad.stderr.count("\n") == 1 and "est.txt" in bad.stderr and "Traceback" not in bad.stderr
    good = subprocess.run(
        cmd + [str(tmp_path / "gt.txt"), "--align", "none"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert good.returncode == 0, good.stderr
    assert "ATE RMSE (none)" in good.stdout and "0.0000" in good.stdout


def test_tum_association_matches_evo(tmp_path):
    """Two TUM files with different rates and a time offset: our association + ATE equals evo's."""
    evo_metrics, _ = _evo()
    from evo.core import sync
    from evo.tools import file_interface

    gt = random_trajectory(120, 11)
    est = perturb(gt, 12, noise_m=0.05)
    gt_times = np.arange(120) * 0.05
    keep = np.arange(0, 120, 3)  # the estimate at a third of the rate, 2 ms late
    write_tum_poses(tmp_path / "gt.txt", gt_times, gt)
    write_tum_poses(tmp_path / "est.txt", gt_times[keep] + 0.002, est[keep])
    pair = M.load_pose_pair(tmp_path / "gt.txt", tmp_path / "est.txt", max_time_diff=0.01)
    assert len(pair.gt) == len(keep)
    ours = M.ate(pair.gt, pair.est, "se3")
    ref = file_interface.read_tum_trajectory_file(str(tmp_path / "gt.txt"))
    est_traj = file_interface.read_tum_trajectory_file(str(tmp_path / "est.txt"))
    ref, est_traj = sync.associate_trajectories(ref, est_traj, max_diff=0.01)
    est_traj.align(ref)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, est_traj))
    assert ours.rmse_m == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.rmse), abs=TOL)
    assert ours.rmse_m > 0.01
