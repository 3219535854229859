"""``slamsteer record``: run layout read back by ``open_sequence``, refusal, resume, CLI errors.

Most tests draw with a tiny stand-in renderer (pixels a pure function of pose, seed, frame and
eye, like the real one) so they are fast; one test records with the real renderer at 64x64.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from slamsteer.errors import UserError
from slamsteer.geometry import world_from_vehicle
from slamsteer.io.sequence import open_sequence
from slamsteer.sim.autopilot import AutopilotConfig, Driver, DriverPath
from slamsteer.sim.record import RecordConfig, complete_prefix, png_complete, record
from slamsteer.sim.vehicle import VehicleParams

SLAMSTEER = Path(sys.executable).with_name("slamsteer")


class StandInRenderer:
    """Deterministic images from the pose, seed, frame and eye (the Renderer.render contract)."""

    def __init__(self, town, width, height, K):
        self.calls = 0
        self.closed = False

    def render(
        self,
        world_from_cam,
        weather="ClearNoon",
        seed=0,
        frame=0,
        *,
        K=None,
        width=None,
        height=None,
        eye=0,
    ):
        poses = np.asarray(world_from_cam)
        B = len(poses)
        frames = np.broadcast_to(np.asarray(frame), (B,))
        eyes = np.broadcast_to(np.asarray(eye), (B,))
        rgb = np.empty((B, height, width, 3), np.uint8)
        for b in range(B):
            key = [int(seed), int(frames[b]), int(eyes[b])] + [
                int(v * 1000) % 2**31 for v in poses[b, :3, 3]
            ]
            rgb[b] = np.random.default_rng(key).integers(0, 256, (height, width, 3), dtype=np.uint8)
        self.calls += 1
        return SimpleNamespace(rgb=rgb)

    def close(self):
        self.closed = True


@pytest.fixture(scope="module")
def town1():
    from slamsteer.sim.town import load_town

    return load_town("town1")


def small(**kw) -> RecordConfig:
    base = {
        "town": "town1",
        "runs": 2,
        "seconds": 0.3,
        "size": 32,
        "fps": 30.0,
        "batch": 2,
        "workers": 2,
    }
    base.update(kw)
    return RecordConfig(**base)


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` except meta.json's timing fields, by relative path."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file():
            data = p.read_bytes()
            if p.name == "meta.json":
                meta = json.loads(data)
                meta.pop("record_seconds", None)
                meta.pop("record_fps", None)
                data = json.dumps(meta, sort_keys=True).encode()
            out[str(p.relative_to(root))] = data
    return out


def test_real_render_run_reads_back_with_calibration_times_and_gt(tmp_path, town1):
    from slamsteer.sim.record import default_renderer

    kept = {}

    def keep_open(town, w, h, K):  # the real renderer, kept open for the check at the end
        kept["r"] = default_renderer(town, w, h, K)
        return SimpleNamespace(render=kept["r"].render, close=lambda: None)

    cfg = RecordConfig(town="town1", runs=1, seconds=3 / 30, size=64, batch=2, seed=7)
    [res] = record(cfg, tmp_path / "rec", town=town1, renderer_factory=keep_open)
    assert res.status == "recorded" and res.frames == 3
    seq = open_sequence(tmp_path / "rec" / "run_000")
    assert seq.layout == "run" and len(seq) == 3
    assert (seq.calib.width, seq.calib.height) == (64, 64)
    assert seq.calib.fx == pytest.approx(32.0)  # hfov 90 deg: fx = W / 2
    assert seq.calib.baseline == pytest.approx(0.5)
    assert np.allclose(seq.timestamps, np.arange(3) / 30.0, atol=1e-6)
    frame = seq[1]
    assert frame.left.shape == (64, 64, 3) and frame.left.std() > 5
    assert not np.array_equal(frame.left, frame.right)

    # gt poses = rig mount on the vehicle poses of vehicle.csv (rear axle on the ground)
    meta = seq.meta
    assert meta["complete"] is True and meta["frames"] == 3 and meta["weather"] == "CloudyNoon"
    # the car of the recording, with units in the keys (labels read the wheelbase from here)
    assert meta["vehicle"]["wheelbase_m"] == 2.7 and meta["vehicle"]["length_m"] == 4.5
    assert VehicleParams.from_dict(meta["vehicle"]) == VehicleParams()
    assert VehicleParams.from_dict(VehicleParams(wheelbase=3.1).to_dict()).wheelbase == 3.1
    mount = np.array(meta["camera_rig"]["vehicle_from_cam"])
    rows = np.loadtxt(
        tmp_path / "rec" / "run_000" / "gt" / "vehicle.csv", delimiter=",", skiprows=1
    )
    for k in range(3):
        expect = world_from_vehicle(rows[k, 2], rows[k, 3], rows[k, 4]) @ mount
        assert np.allclose(seq.gt_world_from_cam[k], expect, atol=1e-6)
    cam_z = seq.gt_world_from_cam[:, :3, 2]  # optical axis in the world: level, along the heading
    assert np.allclose(cam_z[:, 2], 0.0, atol=1e-9)
    assert np.allclose(np.arctan2(cam_z[:, 1], cam_z[:, 0]), rows[:, 4], atol=1e-9)
    step = np.linalg.norm(np.diff(seq.gt_world_from_cam[:, :3, 3], axis=0), axis=1)
    assert np.allclose(step, 5.0 / 30.0, rtol=0.02)  # cruising at 5 m/s

    # the recorder hands the renderer the rig's poses, the run seed, frame and eye: frame 2 (alone
    # in the second batch of two) is what render_stereo draws for the car's pose at frame 2
    from slamsteer.sim.record import make_rig, plan_run

    rig = make_rig(cfg)
    plan = plan_run(cfg, 0, town1, town1.route(), rig)
    assert np.allclose(plan.world_from_left, seq.gt_world_from_cam, atol=1e-6)
    with kept["r"] as r:
        left, right = r.render_stereo(
            rig, plan.world_from_vehicle[2], "CloudyNoon", meta["seed"], 2
        )
    assert np.array_equal(seq[2].left, left) and np.array_equal(seq[2].right, right)


def test_run_layout_and_driver_preferences_differ(tmp_path, town1):
    results = record(
        small(runs=3, seconds=1.0), tmp_path, town=town1, renderer_factory=StandInRenderer
    )
    assert [r.status for r in results] == ["recorded"] * 3
    prefs, starts = [], []
    for r in results:
        for name in (
            "calib.txt",
            "times.txt",
            "meta.json",
            "gt/poses.txt",
            "gt/vehicle.csv",
            "gt/poses_tum.txt",
            "image_2/000029.png",
            "image_3/000029.png",
        ):
            assert (r.path / name).is_file(), name
        meta = json.loads((r.path / "meta.json").read_text())
        prefs.append(meta["driver"]["preference_m"])
        starts.append(meta["route"]["start_s_m"])
        rows = np.loadtxt(r.path / "gt" / "vehicle.csv", delimiter=",", skiprows=1)
        # the lateral offsets follow the line of the driver in meta.json (preference + sway,
        # within the lane limits) to a centimetre
        d = meta["driver"]
        driver = Driver(
            d["preference_m"], d["sway_amplitude_m"], d["sway_wavelength_m"], d["sway_phase_rad"]
        )
        path = DriverPath.build(
            town1.route(), driver, town1.lane_width, VehicleParams(), AutopilotConfig()
        )
        assert path.driver == driver  # the stored wavelength is the one driven
        want = path.interp(path.axle_offset, rows[:, 8])
        assert np.abs(rows[:, 7] - want).max() < 0.01
        assert np.ptp(want) > 0.0
    assert len(set(prefs)) == 3 and len(set(starts)) == 3
    assert max(starts) - min(starts) <= 10.0  # all runs drive the same road section
    assert RecordConfig.load(tmp_path / "config.yaml") == small(runs=3, seconds=1.0)
    seq = open_sequence(results[0].path)
    assert len(seq) == 30 and seq.calib.fx == pytest.approx(16.0)


def test_other_config_is_refused_and_overwrite_replaces(tmp_path, town1):
    record(small(), tmp_path, town=town1, renderer_factory=StandInRenderer)
    before = tree_bytes(tmp_path)
    with pytest.raises(
        UserError, match=r"run_000.*weather 'CloudyNoon' -> 'HardRainNoon'.*--overwrite"
    ):
        record(
            small(weather="HardRainNoon"), tmp_path, town=town1, renderer_factory=StandInRenderer
        )
    with pytest.raises(UserError, match="seed 0 -> 1"):
        record(small(seed=1, runs=1), tmp_path, town=town1, renderer_factory=StandInRenderer)
    assert tree_bytes(tmp_path) == before  # refused before writing anything

    # the same config again: nothing to do
    res = record(small(), tmp_path, town=town1, renderer_factory=StandInRenderer)
    assert [r.status for r in res] == ["skipped", "skipped"]

    res = record(
        small(weather="HardRainNoon", runs=1),
        tmp_path,
        overwrite=True,
        town=town1,
        renderer_factory=StandInRenderer,
    )
    assert res[0].status == "recorded"
    assert open_sequence(tmp_path / "run_000").meta["weather"] == "HardRainNoon"
    assert not (tmp_path / "run_001").exists()  # the other recording's run went with it

    (tmp_path / "run_005").mkdir()
    (tmp_path / "run_005" / "notes.txt").write_text("mine")
    with pytest.raises(UserError, match="run_005: holds files but no meta.json"):
        record(
            small(weather="HardRainNoon", runs=1),
            tmp_path,
            town=town1,
            renderer_factory=StandInRenderer,
        )


def test_interrupted_recording_is_marked_and_resumes_to_identical_output(tmp_path, town1):
    cfg = small(runs=2, seconds=0.5)  # 15 frames a run
    ref = tmp_path / "ref"
    record(cfg, ref, town=town1, renderer_factory=StandInRenderer)

    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        record(cfg, out, town=town1, renderer_factory=StandInRenderer, stop_after=20)
    meta = json.loads((out / "run_001" / "meta.json").read_text())
    assert meta["complete"] is False
    assert json.loads((out / "run_000" / "meta.json").read_text())["complete"] is True
    assert complete_prefix(out / "run_001", 15) == 5  # every frame drawn before the stop is kept
    with pytest.raises(UserError, match="incomplete"):
        open_sequence(out / "run_001")

    res = record(cfg, out, town=town1, renderer_factory=StandInRenderer)
    assert [r.status for r in res] == ["skipped", "resumed"]
    assert res[1].rendered == 11  # from frame 4: batches of 2 start at even frames
    assert tree_bytes(out) == tree_bytes(ref)

    # a truncated frame (a crash mid-write without the rename) is found and redrawn
    victim = out / "run_000" / "image_3" / "000007.png"
    victim.write_bytes(victim.read_bytes()[:100])
    meta_path = out / "run_000" / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["complete"] = False
    meta_path.write_text(json.dumps(meta))
    assert not png_complete(victim)
    res = record(cfg, out, town=town1, renderer_factory=StandInRenderer)
    assert res[0].status == "resumed" and res[0].rendered == 15 - 6
    assert tree_bytes(out) == tree_bytes(ref)


def test_speed_settings_do_not_change_pixels(tmp_path, town1):
    a, b = tmp_path / "a", tmp_path / "b"
    record(small(runs=1), a, town=town1, renderer_factory=StandInRenderer)
    record(
        small(runs=1, workers=1, png_compression=6), b, town=town1, renderer_factory=StandInRenderer
    )
    sa, sb = open_sequence(a / "run_000"), open_sequence(b / "run_000")
    for k in range(len(sa)):
        assert np.array_equal(sa[k].left, sb[k].left) and np.array_equal(sa[k].right, sb[k].right)
    # and a folder recorded with other speed settings counts as the same recording
    assert (
        record(small(runs=1, workers=1), a, town=town1, renderer_factory=StandInRenderer)[0].status
        == "skipped"
    )
    with pytest.raises(UserError, match="batch 2 -> 3"):
        record(small(runs=1, batch=3), a, town=town1, renderer_factory=StandInRenderer)


def run_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, COLUMNS="200")
    return subprocess.run(
        [str(SLAMSTEER), *args],
        check=False,
        capture_output=True,
        text=True,
        cwd=cwd,
        env=env,
        timeout=120,
    )


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--weather", "Sunny"], "unknown weather 'Sunny'; valid names: Default, ClearNoon"),
        (["--town", "atlantis"], "unknown town 'atlantis'; valid towns: "),
        (["--size", "4"], "size"),
        (["--png-compression", "12"], "png_compression"),
    ],
)
def test_cli_errors_are_one_line_and_exit_1(tmp_path, args, needle):
    proc = run_cli("record", "--out", str(tmp_path / "o"), *args, cwd=tmp_path)
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "o").exists()


def test_cli_refuses_a_folder_of_another_recording(tmp_path, town1):
    record(small(runs=1, seconds=0.1), tmp_path / "o", town=town1, renderer_factory=StandInRenderer)
    proc = run_cli(
        "record",
        "--out",
        str(tmp_path / "o"),
        "--runs",
        "1",
        "--seconds",
        "0.1",
        "--size",
        "32",
        "--weather",
        "WetNoon",
        cwd=tmp_path,
    )
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert (
        len(lines) == 1 and "holds a different recording" in lines[0] and "--overwrite" in lines[0]
    )


def test_cli_towns_lists_town1(tmp_path):
    proc = run_cli("towns", cwd=tmp_path)
    assert proc.returncode == 0
    assert any(
        line.startswith("town1: route ") and " m (loop" in line for line in proc.stdout.splitlines()
    )


def test_lower_fps_keeps_the_drive_and_spaces_the_frames(tmp_path, town1):
    record(
        small(runs=1, fps=10.0, seconds=1.0),
        tmp_path / "f10",
        town=town1,
        renderer_factory=StandInRenderer,
    )
    record(
        small(runs=1, fps=30.0, seconds=1.0),
        tmp_path / "f30",
        town=town1,
        renderer_factory=StandInRenderer,
    )
    s10, s30 = (
        open_sequence(tmp_path / "f10" / "run_000"),
        open_sequence(tmp_path / "f30" / "run_000"),
    )
    assert len(s10) == 10 and len(s30) == 30
    assert np.allclose(np.diff(s10.timestamps), 0.1, atol=1e-6)
    # control runs at 60 Hz for both, so the car is in the same place at the same time
    assert np.allclose(s10.gt_world_from_cam, s30.gt_world_from_cam[::3], atol=1e-6)


def test_real_renderer_is_deterministic_across_processes_and_worker_counts(tmp_path):
    """The real renderer, in two separate processes with 1 and 3 PNG writer threads: every
    file of the two recordings is the same, byte for byte (meta.json's timings aside)."""
    # a rain weather: its streaks and noise come from the seed, frame and eye (the random part)
    tiny = ["--runs", "2", "--seconds", "0.2", "--size", "48", "--batch", "2", "--seed", "3"]
    tiny += ["--weather", "MidRainyNoon"]
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    for name, workers in (("a", "1"), ("b", "3")):
        proc = subprocess.run(
            [str(SLAMSTEER), "record", "--out", str(tmp_path / name), *tiny, "--workers", workers],
            capture_output=True,
            text=True,
            env=env,
            timeout=300,
        )
        assert proc.returncode == 0, proc.stderr[-2000:]
    a, b = tree_bytes(tmp_path / "a"), tree_bytes(tmp_path / "b")
    pngs = [k for k in a if k.endswith(".png")]
    assert len(pngs) == 2 * 2 * 6  # 2 runs, 2 eyes, 6 frames
    assert sorted(a) == sorted(b)
    different = [k for k in a if a[k] != b[k]]
    assert different in ([], ["config.yaml"]), different
    ca, cb = (
        RecordConfig.load(tmp_path / "a" / "config.yaml"),
        RecordConfig.load(tmp_path / "b" / "config.yaml"),
    )
    assert (ca.workers, cb.workers) == (1, 3)
    assert ca.model_copy(update={"workers": 3}) == cb  # the workers are all that differ
    # ... and the frames are real pictures, not blank ones that would be equal anyway
    frames = [open_sequence(tmp_path / "a" / "run_000")[k].left for k in (0, 5)]
    assert frames[0].std() > 5 and not np.array_equal(frames[0], frames[1])
