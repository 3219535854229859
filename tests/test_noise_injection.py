"""Noise injection (``slamsteer record --noise-share``) and its labels (``labels-gt``).

Off by default: a noise-free recording keeps the old vehicle.csv header, config.yaml and
identity; a zero-amplitude noise schedule drives exactly the noise-free drive. On: the executed
steering is the clean command plus a triangular perturbation inside the configured ranges, and
``labels-gt`` labels the clean command (not the executed one) and masks dy near perturbations.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from test_record import StandInRenderer, run_cli, small

from slamsteer.labels.config import LabelConfig
from slamsteer.labels.gt_dataset import build_gt_dataset, noise_window
from slamsteer.sim.autopilot import (
    Autopilot,
    AutopilotConfig,
    Driver,
    DriverPath,
    SteeringNoise,
    simulate_drive,
    start_state,
)
from slamsteer.sim.record import RecordConfig, record
from slamsteer.sim.vehicle import VehicleParams

OLD_HEADER = "frame,time,x,y,yaw,speed,steering_rad,lateral_offset_m,route_s_m"


@pytest.fixture(scope="module")
def town1():
    from slamsteer.sim.town import load_town

    return load_town("town1")


def read_csv(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def drive(town, noise=None, seconds=40.0):
    params, cfg = VehicleParams(), AutopilotConfig()
    route = town.route()
    path = DriverPath.build(route, Driver(0.3, 0.1, 60.0, 0.5), town.lane_width, params, cfg)
    ap = Autopilot(path, params, cfg)
    return simulate_drive(
        ap, start_state(path, 5.0, 5.0), 5.0, 7.5, n_frames=round(seconds * 7.5), noise=noise
    )


def test_schedule_is_triangular_within_its_ranges_and_seeded():
    noise = SteeringNoise(0.2, (0.3, 1.5), (0.05, 0.2), seed=7)
    ev = noise.events(3000.0)
    assert len(ev) > 300
    assert ev[0, 0] > 0.0  # starts with a quiet gap
    assert np.all((ev[:, 1] >= 0.3) & (ev[:, 1] <= 1.5))
    assert np.all((np.abs(ev[:, 2]) >= 0.05) & (np.abs(ev[:, 2]) <= 0.2))
    assert 0.35 < np.mean(ev[:, 2] > 0) < 0.65
    assert np.all(ev[1:, 0] >= ev[:-1, 0] + ev[:-1, 1])  # stretches never overlap
    share = ev[:, 1].sum() / (ev[-1, 0] + ev[-1, 1])
    assert abs(share - 0.2) < 0.02
    start, dur, peak = ev[3]
    assert noise(start + dur / 2) == pytest.approx(peak)
    assert noise(start + dur / 4) == pytest.approx(peak / 2)
    assert noise(start - 1e-9) == 0.0 and noise(start + dur) == 0.0
    # the same seed gives the same schedule however it is queried (lazily, in any order)
    other = SteeringNoise(0.2, (0.3, 1.5), (0.05, 0.2), seed=7)
    t = np.linspace(0, 200, 777)[::-1]
    assert [other(x) for x in t] == [noise(x) for x in t]
    assert not np.array_equal(SteeringNoise(0.2, (0.3, 1.5), (0.05, 0.2), 8).events(200), ev[:5])


def test_zero_perturbation_drives_exactly_the_noise_free_drive(town1):
    clean = drive(town1)
    zero = drive(town1, SteeringNoise(0.3, (0.3, 1.5), (0.0, 0.0), seed=1))
    assert clean.autopilot_steering is None and clean.perturbation is None
    for name in ("x", "y", "yaw", "speed", "steering", "lateral", "route_s"):
        assert np.array_equal(getattr(clean, name), getattr(zero, name)), name
    assert np.array_equal(zero.autopilot_steering, zero.steering)


def test_noise_makes_the_car_wander_and_the_autopilot_steer_back(town1):
    clean = drive(town1)
    noisy = drive(town1, SteeringNoise(0.2, (0.5, 2.0), (0.1, 0.4), seed=1))
    on = noisy.perturbation != 0
    assert 0.1 < on.mean() < 0.35
    executed = (noisy.autopilot_steering + noisy.perturbation)[on]
    np.testing.assert_allclose(noisy.steering[on], executed)
    assert np.array_equal(noisy.steering[~on], noisy.autopilot_steering[~on])
    # deviation from the noise-free drive of the same driver, at the same route distance
    dlat = noisy.lateral - np.interp(noisy.route_s, clean.route_s, clean.lateral)
    assert np.std(dlat) > 0.04
    # the clean command's correction (against the noise-free command at the same place) opposes
    # the lateral deviation and the perturbation: the autopilot steers back (positive = left)
    correction = noisy.autopilot_steering - np.interp(noisy.route_s, clean.route_s, clean.steering)
    assert np.corrcoef(correction, dlat)[0, 1] < -0.4
    assert np.corrcoef(correction[on], noisy.perturbation[on])[0, 1] < -0.4


def test_default_recording_keeps_the_old_files_and_identity(tmp_path, town1):
    cfg = small(runs=1, seconds=1.0, fps=7.5)
    assert RecordConfig(**{**cfg.model_dump(), "noise_share": 0.0}) == cfg
    record(cfg, tmp_path, town=town1, renderer_factory=StandInRenderer, progress=False)
    run = tmp_path / "run_000"
    assert (run / "gt" / "vehicle.csv").read_text().splitlines()[0] == OLD_HEADER
    saved = yaml.safe_load((tmp_path / "config.yaml").read_text())
    assert not any(k.startswith("noise") for k in saved)
    meta = json.loads((run / "meta.json").read_text())
    assert "steering_noise" not in meta
    assert not any(k.startswith("noise") for k in meta["identity"]["config"])
    assert RecordConfig.load(tmp_path / "config.yaml") == cfg
    # every dump is the old one (eval/studies/data.py hashes model_dump for its step cache)
    old_keys = (
        "town runs weather seconds seed fps size hfov_deg baseline cruise_speed max_preference "
        "start_spread_m png_compression workers batch rig start_m"
    ).split()
    assert list(cfg.model_dump()) == old_keys
    assert list(json.loads(cfg.model_dump_json())) == old_keys


@pytest.fixture(scope="module")
def noisy_run(tmp_path_factory, town1):
    out = tmp_path_factory.mktemp("noisy")
    cfg = small(runs=1, seconds=16.0, fps=7.5, noise_share=0.3, noise_duration_s=(0.4, 1.2))
    record(cfg, out, town=town1, renderer_factory=StandInRenderer, progress=False)
    return out, cfg


def test_noisy_recording_logs_clean_command_and_perturbation(noisy_run):
    out, cfg = noisy_run
    run = out / "run_000"
    v = read_csv(run / "gt" / "vehicle.csv")
    assert {"autopilot_steering_rad", "perturbation_rad"} <= set(v)
    on = v["perturbation_rad"] != 0
    assert on.any() and (~on).any()
    differs = v["autopilot_steering_rad"] != v["steering_rad"]
    assert np.array_equal(differs, on)
    np.testing.assert_allclose(
        v["steering_rad"][on], (v["autopilot_steering_rad"] + v["perturbation_rad"])[on], atol=2e-9
    )
    meta = json.loads((run / "meta.json").read_text())
    ev = np.asarray(meta["steering_noise"]["stretches"])
    assert np.all((ev[:, 1] >= 0.4) & (ev[:, 1] <= 1.2))
    assert np.all((np.abs(ev[:, 2]) >= 0.1) & (np.abs(ev[:, 2]) <= 0.4))
    assert np.all(np.abs(v["perturbation_rad"]) <= np.abs(ev[:, 2]).max() + 1e-9)
    # perturbed frames = the frames strictly inside a stretch
    t = v["time"]
    inside = np.zeros(len(t), bool)
    for start, dur, _ in ev:
        inside |= (t > start) & (t < start + dur)
    assert np.array_equal(inside, on)
    assert meta["identity"]["config"]["noise_share"] == 0.3
    assert RecordConfig.load(out / "config.yaml") == cfg


def test_labels_gt_labels_the_clean_command_and_masks_dy_near_noise(noisy_run, tmp_path):
    import pyarrow.parquet as pq

    out, _ = noisy_run
    run = out / "run_000"
    report = build_gt_dataset([run], tmp_path / "ds", LabelConfig(dx_m=3.0), progress=False)
    table = pq.read_table(tmp_path / "ds" / "labels.parquet").to_pydict()
    v = read_csv(run / "gt" / "vehicle.csv")
    frames = np.asarray(table["frame"])
    steer = np.asarray(table["steering_rad"])
    np.testing.assert_allclose(steer, v["autopilot_steering_rad"][frames], atol=1e-12)
    np.testing.assert_allclose(table["gt_steering_rad"], steer)
    np.testing.assert_allclose(table["executed_steering_rad"], v["steering_rad"][frames])
    perturbed = v["perturbation_rad"][frames] != 0
    assert perturbed.any() and np.any(steer[perturbed] != v["steering_rad"][frames][perturbed])
    dy = np.asarray(table["dy"], dtype=float)
    assert np.all(np.isnan(dy[perturbed]))
    assert np.isfinite(dy).sum() > 10
    gt_dy = np.array([np.nan if x is None else x for x in table["gt_dy"]])
    assert np.array_equal(np.isnan(gt_dy), np.isnan(dy))
    assert report["per_run"]["run_000"]["dy_masked_by_noise"] == int(np.isnan(dy).sum())


def test_noise_window_reaches_along_the_path():
    poses = np.tile(np.eye(4), (11, 1, 1))
    poses[:, 0, 3] = np.arange(11.0)  # 1 m apart
    pert = np.zeros(11)
    pert[5] = 0.1
    assert noise_window(poses, pert, 2.0).tolist() == [abs(i - 5) <= 2 for i in range(11)]
    # ahead only (the label's reach): frames up to 2 m before the perturbed one, and itself
    assert noise_window(poses, pert, 2.0, 0.0).tolist() == [3 <= i <= 5 for i in range(11)]
    assert noise_window(poses, pert, 1.0, 3.0).tolist() == [4 <= i <= 8 for i in range(11)]
    assert not noise_window(poses, np.zeros(11), 2.0).any()


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--noise-share", "0.9"], "noise_share"),
        (["--noise-share", "0.2", "--noise-duration", "2", "1"], "noise_duration_s"),
        (["--noise-share", "0.2", "--noise-amplitude", "0.1", "0.9"], "noise_amplitude_rad"),
    ],
)
def test_cli_noise_errors_are_one_line(tmp_path, args, needle):
    proc = run_cli("record", "--out", str(tmp_path / "o"), *args, cwd=tmp_path)
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], proc.stderr
    assert not (tmp_path / "o").exists()


def test_cli_noise_options_reach_the_recording(tmp_path):
    out = tmp_path / "o"
    args = ["--seconds", "1", "--fps", "7.5", "--size", "32", "--runs", "1"]
    noise = ["--noise-share", "0.5", "--noise-duration", "0.2", "0.3"]
    proc = run_cli(
        "record", "--out", str(out), *args, *noise, "--noise-amplitude", "0.3", "0.3", cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr
    cfg = RecordConfig.load(out / "config.yaml")
    assert (cfg.noise_share, cfg.noise_duration_s, cfg.noise_amplitude_rad) == (
        0.5,
        (0.2, 0.3),
        (0.3, 0.3),
    )
    ev = np.asarray(
        json.loads((out / "run_000" / "meta.json").read_text())["steering_noise"]["stretches"]
    )
    assert len(ev) and np.all(np.abs(ev[:, 2]) == 0.3)
