"""The VO's stage timers (wall and CPU) and eval.bench_vo's CPU breakdown and pose output."""

from __future__ import annotations

import numpy as np
import pytest

from eval.bench_vo import STAGES, fmt_stages, run_case
from slamsteer.io.calib import StereoCalib
from slamsteer.io.poses import read_kitti_poses
from slamsteer.vo.config import VOConfig
from slamsteer.vo.odometry import StereoOdometry
from slamsteer.vo.synthetic import BoxWorld, forward_trajectory

CALIB = StereoCalib.from_intrinsics(
    fx=256.0, cx=159.5, cy=119.5, baseline=0.5, width=320, height=240
)
#: The stages timed inside ``track()`` (result()'s own refine_frames is outside "total").
TRACK_STAGES = ("convert", "klt", "pnp", "detect", "stereo", "describe", "ba", "outliers")


@pytest.fixture(scope="module")
def drive():
    world = BoxWorld.corridor(seed=3)
    poses = forward_trajectory(12, 0.4, 0.5)
    return poses, [world.frame(i, 0.1 * i, p, CALIB) for i, p in enumerate(poses)]


def test_every_stage_has_wall_and_cpu_seconds_within_the_total(drive):
    _, frames = drive
    vo = StereoOdometry(CALIB, VOConfig())
    for f in frames:
        vo.track(f)
    stages = vo.result().stats["stage_s"]
    for name in (*TRACK_STAGES, "refine", "total", "ba_build", "ba_optimize", "ba_marginals"):
        assert name in stages and f"{name}_cpu" in stages, name
        assert stages[name] >= 0 and stages[f"{name}_cpu"] >= 0, name
    # the stages do not overlap: inside track() they add up to at most its total, in both clocks
    for suffix in ("", "_cpu"):
        inside = sum(stages[f"{k}{suffix}"] for k in TRACK_STAGES)
        assert inside <= stages[f"total{suffix}"] + 1e-6, suffix
        parts = sum(stages[f"ba_{k}{suffix}"] for k in ("build", "optimize", "marginals"))
        assert parts <= stages[f"ba{suffix}"] + 1e-6, suffix


def test_bench_case_writes_its_poses_and_a_cpu_breakdown(drive, tmp_path):
    poses, frames = drive
    out = tmp_path / "poses.txt"
    row = run_case("corridor", frames, CALIB, poses, VOConfig(), repeat=1, poses_out=out)
    written = read_kitti_poses(out)
    assert written.shape == (len(frames), 4, 4)
    # the estimate, not the ground truth: within the VO's error of it, and not equal to it
    assert np.abs(written[:, :3, 3] - poses[:, :3, 3]).max() < 0.05
    assert not np.allclose(written, poses, atol=1e-9)
    cpu = row["cpu_ms_per_frame_by_stage"]
    assert set(cpu) >= set(STAGES) and "total" not in cpu
    assert sum(v for k, v in cpu.items() if not k.startswith("ba_")) <= row["cpu_ms_per_frame"]
    line = fmt_stages(row)
    assert all(f"{k} " in line for k in STAGES) and "untimed" in line
