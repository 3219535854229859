"""``slamsteer build-map`` on the real KITTI excerpt: every file of the map layout, metrics
against ground truth, COLMAP and rerun outputs; bad input is a one-line UserError."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from slamsteer.analysis import evaluate_map
from slamsteer.errors import UserError
from slamsteer.io.poses import read_kitti_poses, read_tum_poses
from slamsteer.mapping.build import build_map
from slamsteer.mapping.config import GroundPlaneConfig, LoopConfig, MapConfig, PoseGraphConfig
from slamsteer.mapping.store import load_map
from slamsteer.metrics import trajectory_metrics
from slamsteer.view import open_logger

LAYOUT = (
    "map.json",
    "graph.g2o",
    "loops.json",
    "vocabulary.npz",
    "metrics.json",
    "config.yaml",
    "colmap/cameras.txt",
    "colmap/images.txt",
    "colmap/points3D.txt",
    "runs/kitti_seq1/poses_kitti.txt",
    "runs/kitti_seq1/poses_tum.txt",
    "runs/kitti_seq1/status.csv",
    "runs/kitti_seq1/frames.npz",
    "runs/kitti_seq1/keyframes.npz",
    "runs/kitti_seq1/landmarks.npz",
)


@pytest.fixture(scope="module")
def built(kitti_seq1, tmp_path_factory):
    out = tmp_path_factory.mktemp("maps") / "kitti_map"
    config = MapConfig(
        loops=LoopConfig(vocabulary_words=256)
    )  # a smaller vocabulary keeps it quick
    with open_logger(save=out.parent / "kitti.rrd") as logger:
        report = build_map([kitti_seq1], out, config, progress=False, logger=logger)
    evaluate_map(out)
    return kitti_seq1, out, report, config


def test_build_map_writes_the_whole_layout(built):
    kitti, out, report, config = built
    for name in LAYOUT:
        assert (out / name).is_file(), name
    manifest = json.loads((out / "map.json").read_text())
    assert manifest["reference_run"] == "kitti_seq1"
    assert manifest["runs"][0] == {
        **manifest["runs"][0],
        "name": "kitti_seq1",
        "path": str(kitti.resolve()),
        "frames": 51,
        "keyframes": report.keyframes,
    }
    assert (
        manifest["calibration"]["width"] == 1226
        and abs(manifest["calibration"]["baseline_m"] - 0.537) < 1e-3
    )
    poses = read_kitti_poses(out / "runs/kitti_seq1/poses_kitti.txt")
    times, tum = read_tum_poses(out / "runs/kitti_seq1/poses_tum.txt")
    assert poses.shape == (51, 4, 4) and len(times) == 51
    np.testing.assert_allclose(tum, poses, atol=1e-6)
    status = (out / "runs/kitti_seq1/status.csv").read_text().splitlines()
    assert status[0] == "frame,status,inliers,keyframe" and len(status) == 52
    assert {ln.split(",")[1] for ln in status[1:]} <= {
        "tracked",
        "relocalized",
        "interpolated",
        "lost",
    }
    m = load_map(out)
    run = m.runs["kitti_seq1"]
    assert len(run.keyframes) == report.keyframes >= 5 and report.frames == 51
    np.testing.assert_array_equal(run.world_from_cam, report.map.runs["kitti_seq1"].world_from_cam)
    # every frame hangs off its optimised keyframe
    kf = {k.id: k.world_from_cam for k in run.keyframes}
    for i in (0, 17, 50):
        np.testing.assert_allclose(
            run.world_from_cam[i], kf[run.frame_keyframe[i]] @ run.kf_from_cam[i], atol=1e-9
        )
    assert MapConfig.load(out / "config.yaml") == config


def test_metrics_are_against_ground_truth(built):
    kitti, out, report, _config = built
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) >= {"vo", "loop_closed"}
    gt = read_kitti_poses(kitti / "poses.txt")
    est = read_kitti_poses(out / "runs/kitti_seq1/poses_kitti.txt")
    expected = trajectory_metrics(gt, est)
    assert metrics["loop_closed"]["ate"]["rmse_m"] == pytest.approx(
        expected["ate"]["rmse_m"], rel=1e-4, abs=1e-6
    )
    # about 60 m of real driving with no loop: measured 0.067 m for VO alone and for the graph
    # (on this machine, 2026-12). A graph that made the VO worse, or VO twice as bad, fails.
    vo, closed = metrics["vo"]["ate"], metrics["loop_closed"]["ate"]
    assert closed["rmse_m"] < 0.1 and vo["rmse_m"] < 0.1
    assert closed["rmse_m"] <= 1.05 * vo["rmse_m"]
    # 2.34 deg (VO 0.45; 1.43 and 0.68 before the VO's refine_frames, whose unaligned errors
    # are lower): the alignment's roll, ill-posed on this drive; the unaligned test is below
    assert closed["rot_deg"]["rmse"] < 3.0
    assert metrics["loop_closed"]["kitti"]["t_rel_pct"] < 1.5  # measured 0.90 %
    assert report.lost_frames == 0


def test_the_pose_graph_keeps_the_rotation_of_the_vo_without_loops(built):
    """Rotation errors in the map frame (the first left camera, which is KITTI's GT world: no
    alignment fitted). The SE(3)-aligned rotation ATE of metrics.json cannot judge this drive:
    60 m nearly straight (GT positions' singular values 126, 0.32, 0.16 m), so the alignment's
    roll about the road is fixed by centimetres of height and lateral error, and the graph's
    2.6 cm of height change turn it by 1.9 deg (VO 0.68 deg -> graph 1.43 deg aligned, where
    the unaligned errors are 0.814 and 0.809 deg)."""
    kitti, out, _report, _config = built
    from slamsteer.metrics import ate

    gt = read_kitti_poses(kitti / "poses.txt")
    np.testing.assert_allclose(gt[0], np.eye(4), atol=1e-9)
    run = load_map(out).runs["kitti_seq1"]
    vo, closed = ate(gt, run.vo_world_from_cam, "none"), ate(gt, run.world_from_cam, "none")
    assert closed.rot_deg["rmse"] <= 1.05 * vo.rot_deg["rmse"], (vo.rot_deg, closed.rot_deg)
    assert closed.trans_m["rmse"] <= 1.1 * vo.trans_m["rmse"], (vo.trans_m, closed.trans_m)


def test_road_planes_as_tight_as_the_fits_improve_the_rotation(kitti_seq1, tmp_path):
    """With a tilt sigma the road fits support (their normals scatter by about 0.7 deg in the
    GT world on this drive), the plane factors must correct the VO's rotation, not only keep
    it: a plane factor with a wrong geometry (e.g. its tilt mirrored) makes it worse."""
    from slamsteer.metrics import ate

    graph = PoseGraphConfig(ground=GroundPlaneConfig(sigma_tilt_rad=0.01))
    config = MapConfig(loops=LoopConfig(vocabulary_words=256), graph=graph)
    build_map([kitti_seq1], tmp_path / "map", config, progress=False)
    gt = read_kitti_poses(kitti_seq1 / "poses.txt")
    run = load_map(tmp_path / "map").runs["kitti_seq1"]
    vo, closed = ate(gt, run.vo_world_from_cam, "none"), ate(gt, run.world_from_cam, "none")
    # measured 0.814 -> 0.678 deg, 0.330 -> 0.346 m (2026-12); the SE(3)-aligned rotation ATE
    # of the same poses reads 6.96 deg (VO 0.68): the alignment, not the graph
    assert closed.rot_deg["rmse"] < 0.9 * vo.rot_deg["rmse"], (vo.rot_deg, closed.rot_deg)
    assert closed.trans_m["rmse"] <= 1.1 * vo.trans_m["rmse"], (vo.trans_m, closed.trans_m)


def test_colmap_and_rerun_outputs(built):
    _kitti, out, report, _config = built
    rec = pycolmap.Reconstruction(str(out / "colmap"))
    m = load_map(out)
    run = m.runs["kitti_seq1"]
    observed = np.unique(
        np.concatenate([k.landmark_ids[k.landmark_ids >= 0] for k in run.keyframes])
    )
    assert (rec.num_cameras(), rec.num_images(), rec.num_points3D()) == (
        1,
        len(run.keyframes),
        len(observed),
    )
    assert rec.find_image_with_name("kitti_seq1/image_l/000000.png") is not None
    assert (
        rec.compute_mean_reprojection_error() < 2.0
    )  # landmarks are BA-refined, keypoints measured
    rrd = out.parent / "kitti.rrd"
    assert report.rerun == rrd and rrd.stat().st_size > 10_000
    import rerun as rr

    summary = str(rr.chunk.RrdReader(str(rrd)).store().summary())
    for entity in (
        "/world/map/kitti_seq1/cam ",
        "/world/map/kitti_seq1/landmarks",
        "/world/map/kitti_seq1/trajectory",
        "/world/map/kitti_seq1/keyframes",
        "/plots/map/kitti_seq1/reprojection_px",
    ):
        assert entity in summary, entity
    assert "Pinhole:image_from_camera" in summary and "EncodedImage:blob" in summary
    # a camera pose per frame; rerun's batcher may split them over chunks when the machine is busy
    rows = [
        int(n) for n in re.findall(r"/world/map/kitti_seq1/cam rows=(\d+) static=False", summary)
    ]
    assert sum(rows) == 51, summary


def test_bad_input_is_one_line_user_error(tmp_path, kitti_seq1):
    (tmp_path / "notes").mkdir()
    with pytest.raises(UserError, match="no stereo layout recognised") as info:
        build_map([tmp_path / "notes"], tmp_path / "m", progress=False)
    assert "\n" not in str(info.value)
    broken = tmp_path / "broken"
    shutil.copytree(kitti_seq1 / "image_l", broken / "image_l")
    shutil.copytree(kitti_seq1 / "image_r", broken / "image_r")
    with pytest.raises(UserError, match="calib.txt: calibration file not found"):
        build_map([broken], tmp_path / "m", progress=False)
    assert not (tmp_path / "m").exists()
    cli = subprocess.run(
        [
            sys.executable,
            "-c",
            "from slamsteer.cli import main; main()",
            "build-map",
            str(broken),
            "--out",
            str(tmp_path / "m"),
        ],
        capture_output=True,
        check=False,
        text=True,
    )
    assert cli.returncode == 1
    assert cli.stderr.strip().count("\n") == 0 and "calibration file not found" in cli.stderr


def test_bad_config_and_a_repeated_run_are_user_errors(tmp_path, kitti_seq1):
    bad = tmp_path / "map.yaml"
    bad.write_text("loops:\n  min_inliers: 3\n")
    cli = subprocess.run(
        [
            sys.executable,
            "-c",
            "from slamsteer.cli import main; main()",
            "build-map",
            str(kitti_seq1),
            "--out",
            str(tmp_path / "m"),
            "--config",
            str(bad),
        ],
        capture_output=True,
        check=False,
        text=True,
    )
    assert cli.returncode == 1 and cli.stderr.count("\n") == 1
    assert "map.yaml: key 'loops.min_inliers'" in cli.stderr
    with pytest.raises(UserError, match="given twice"):
        build_map([kitti_seq1, kitti_seq1], tmp_path / "m", progress=False)
    assert not (tmp_path / "m").exists()


def test_mapping_keeps_its_walls():
    code = (
        "import sys, slamsteer.mapping.build, slamsteer.mapping.store, slamsteer.mapping.loops, "
        "slamsteer.mapping.colmap_export, slamsteer.view, slamsteer.view.config, "
        "slamsteer.cli.mapping\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'rerun') "
        "or m.startswith('slamsteer.sim')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_mapping_imports_nothing_above_it():
    """No module of slamsteer/mapping imports the labels or the analysis of ground truth, not
    even inside a function (the reference choice is the map's; evaluation reads the map)."""
    import ast

    import slamsteer.mapping

    above = ("slamsteer.labels", "slamsteer.analysis", "slamsteer.cli", "slamsteer.sim")
    for path in sorted(Path(slamsteer.mapping.__file__).parent.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module or ""]
                if isinstance(node, ast.ImportFrom)
                else []
            )
            bad = [n for n in names if n.startswith(above)]
            assert not bad, f"{path.name}:{node.lineno} imports {bad}"


def test_refuses_to_write_over_a_foreign_folder_before_working(tmp_path, kitti_seq1, monkeypatch):
    import slamsteer.vo.odometry as odometry

    def no_vo(*args, **kwargs):
        raise AssertionError("VO ran although the output folder was refused")

    monkeypatch.setattr(odometry, "run_odometry", no_vo)
    with pytest.raises(UserError, match="is not a map"):
        build_map([kitti_seq1], kitti_seq1, progress=False)


def test_build_map_command_on_a_drive_too_short_for_kitti_segments(kitti_seq1, tmp_path):
    """4 frames (about 4 m, shorter than the 5 m KITTI segment): the map and metrics.json are
    written, the report prints '-' for t_rel and r_rel instead of crashing (issue 19)."""
    import shutil
    import subprocess
    import sys

    short = tmp_path / "short"
    for side in ("image_l", "image_r"):
        (short / side).mkdir(parents=True)
        for i in range(4):
            shutil.copy(kitti_seq1 / side / f"{i:06d}.png", short / side)
    shutil.copy(kitti_seq1 / "calib.txt", short)
    poses = (kitti_seq1 / "poses.txt").read_text().splitlines()[:4]
    (short / "poses.txt").write_text("\n".join(poses) + "\n")
    cli = [sys.executable, "-c", "from slamsteer.cli import main; main()"]
    done = subprocess.run(
        [*cli, "build-map", str(short), "--out", str(tmp_path / "map"), "-q"],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    metrics = json.loads((tmp_path / "map" / "metrics.json").read_text())
    assert metrics["loop_closed"]["kitti"]["t_rel_pct"] is None
    line = next(ln for ln in done.stdout.splitlines() if "loop closed: ATE" in ln)
    assert " m / - % / - deg/100m" in line, line
