"""The recorder's ``drift`` noise mode (the autopilot's feedback off during a perturbation).

It takes the car farther off its path than the additive mode, the road guard hands a stretch
back before the box leaves the road, the log's clean command is what the autopilot steers from
the car's actual state, ``labels-gt`` labels that command and keeps the recovery's dy, and the
mode leaves noise-free and additive recordings as they were.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_noise_injection import OLD_HEADER, read_csv
from test_record import StandInRenderer, run_cli, small

from slamsteer.labels.config import LabelConfig
from slamsteer.labels.gt_dataset import build_gt_dataset
from slamsteer.sim.autopilot import (
    Autopilot,
    AutopilotConfig,
    Driver,
    DriverPath,
    SteeringNoise,
    box_lateral,
    simulate_drive,
    start_state,
)
from slamsteer.sim.record import NOISE_ROAD_MARGIN_M, RecordConfig, noise_band, record
from slamsteer.sim.vehicle import VehicleParams

SCHEDULE = {"share": 0.25, "duration_s": (1.5, 3.0), "amplitude_rad": (0.03, 0.08)}


@pytest.fixture(scope="module")
def town1():
    from slamsteer.sim.town import load_town

    return load_town("town1")


LEFT_DRIVER = Driver(0.3, 0.1, 60.0, 0.5)


def drive(town, noise=None, seconds=60.0, driver=LEFT_DRIVER):
    params, cfg = VehicleParams(), AutopilotConfig()
    path = DriverPath.build(town.route(), driver, town.lane_width, params, cfg)
    ap = Autopilot(path, params, cfg)
    log = simulate_drive(
        ap, start_state(path, 5.0, 5.0), 5.0, 7.5, n_frames=round(seconds * 7.5), noise=noise
    )
    return ap, log


def path_error(ap, log) -> np.ndarray:
    """(N,) rear-axle lateral error (m) from the driver's own path at each frame."""
    return log.lateral - ap.path.interp(ap.path.axle_offset, log.route_s)


def box_right(ap, log) -> np.ndarray:
    """(N,) right edge of the car box (m from the lane centre, positive left) at each frame."""
    out = []
    for k in range(len(log)):
        r = ap.path.sample(float(log.route_s[k]))
        h = float(log.yaw[k]) - np.arctan2(r[9], r[8])
        out.append(box_lateral(ap.params, float(log.lateral[k]), np.cos(h), np.sin(h))[0])
    return np.asarray(out)


def test_drift_takes_the_car_farther_off_its_path_than_adding(town1):
    ap, add = drive(town1, SteeringNoise(seed=3, mode="add", **SCHEDULE))
    _, drift = drive(town1, SteeringNoise(seed=3, mode="drift", **SCHEDULE))
    # the additive mode with its own (4x stronger) default peaks still stays closer
    _, strong = drive(town1, SteeringNoise(0.25, (0.5, 2.0), (0.1, 0.4), seed=3))
    e_add, e_drift, e_strong = (np.abs(path_error(ap, x)) for x in (add, drift, strong))
    assert e_drift.max() > 0.6
    assert e_drift.max() > 3.0 * e_add.max()
    assert e_drift.max() > 1.3 * e_strong.max()
    assert np.percentile(e_drift, 90) > 2.0 * np.percentile(e_add, 90)


def test_drift_executes_the_feed_forward_plus_the_perturbation(town1):
    noise = SteeringNoise(seed=3, mode="drift", **SCHEDULE)
    ap, log = drive(town1, noise, seconds=40.0)
    on = log.perturbation != 0
    assert 0.1 < on.mean() < 0.6
    for k in np.nonzero(on)[0][::5]:
        t, s = float(log.time[k]), float(log.route_s[k])
        assert noise.active(t)
        want = ap.bicycle.clamp_steering(ap.feed_forward(s) + noise(t))
        assert log.steering[k] == pytest.approx(want, abs=1e-12)
        # the feedback is off: the executed angle is not the autopilot's command plus the noise
        assert abs(log.steering[k] - (log.autopilot_steering[k] + noise(t))) > 1e-6
    assert np.array_equal(log.steering[~on], log.autopilot_steering[~on])
    np.testing.assert_allclose(log.steering, log.autopilot_steering + log.perturbation, atol=1e-12)


def test_the_clean_command_is_what_the_autopilot_steers_from_the_actual_state(town1):
    ap, log = drive(town1, SteeringNoise(seed=3, mode="drift", **SCHEDULE), seconds=40.0)
    err = path_error(ap, log)
    k_off = np.nonzero(np.abs(err) > 0.3)[0]
    assert len(k_off) > 5
    for k in k_off[::3]:
        steer, _ = ap.control(log.state(k), float(log.route_s[k]))
        assert log.autopilot_steering[k] == steer
    # off the path the clean command steers back toward it (positive = left)
    ff = np.array([ap.feed_forward(float(s)) for s in log.route_s])
    assert np.corrcoef((log.autopilot_steering - ff)[k_off], err[k_off])[0, 1] < -0.5


def test_road_guard_releases_a_stretch_before_the_box_leaves_the_road(town1):
    # a driver who keeps right: drifts to the right leave the road unless the guard stops them
    right = Driver(-0.6, 0.05, 60.0, 0.0)
    band = noise_band(town1.lane_width)
    kw = dict(SCHEDULE, share=0.4, amplitude_rad=(0.06, 0.1))
    ap, free = drive(town1, SteeringNoise(seed=5, mode="drift", **kw), driver=right)
    guard = SteeringNoise(seed=5, mode="drift", band_m=band, **kw)
    _, held = drive(town1, guard, driver=right)
    kerb = -town1.lane_width / 2.0
    assert box_right(ap, free).min() < kerb - 0.3  # without the guard: well over the kerb
    assert guard.releases
    assert box_right(ap, held).min() > kerb - 0.1
    assert band[0] == kerb + NOISE_ROAD_MARGIN_M
    for _, at in guard.releases:  # released stretches: the autopilot steers for the rest
        assert guard.active(at - 1e-9) and not guard.active(at + 1e-6)


def test_off_and_additive_recordings_keep_their_identity():
    old = list(small(runs=1).model_dump())
    assert "noise_mode" not in old
    assert list(small(runs=1, noise_mode="drift").model_dump()) == old  # noise off: no key
    add = small(runs=1, noise_share=0.2)
    assert "noise_mode" not in add.model_dump() and "noise_mode" not in add.content_keys()
    drift = small(runs=1, noise_share=0.2, noise_mode="drift")
    assert drift.model_dump()["noise_mode"] == "drift"
    assert drift.content_keys() != add.content_keys()
    with pytest.raises(ValueError, match="noise_mode"):
        small(runs=1, noise_share=0.2, noise_mode="hold")


@pytest.fixture(scope="module")
def drift_run(tmp_path_factory, town1):
    out = tmp_path_factory.mktemp("drift")
    cfg = small(
        runs=1,
        seconds=24.0,
        fps=7.5,
        noise_share=0.3,
        noise_mode="drift",
        noise_duration_s=(1.5, 3.0),
        noise_amplitude_rad=(0.03, 0.08),
    )
    record(cfg, out, town=town1, renderer_factory=StandInRenderer, progress=False)
    return out, cfg


def test_drift_recording_logs_and_labels_the_clean_command(drift_run, tmp_path):
    import pyarrow.parquet as pq

    out, cfg = drift_run
    run = out / "run_000"
    v = read_csv(run / "gt" / "vehicle.csv")
    assert (run / "gt" / "vehicle.csv").read_text().splitlines()[0] == (
        OLD_HEADER + ",autopilot_steering_rad,perturbation_rad"
    )
    meta = json.loads((run / "meta.json").read_text())
    assert meta["steering_noise"]["mode"] == "drift"
    assert meta["steering_noise"]["band_m"] == list(noise_band(3.5))
    assert "released" in meta["steering_noise"]
    assert RecordConfig.load(out / "config.yaml") == cfg
    on = v["perturbation_rad"] != 0
    assert on.any() and (~on).any()
    report = build_gt_dataset([run], tmp_path / "ds", LabelConfig(dx_m=3.0), progress=False)
    table = pq.read_table(tmp_path / "ds" / "labels.parquet").to_pydict()
    frames = np.asarray(table["frame"])
    np.testing.assert_allclose(table["steering_rad"], v["autopilot_steering_rad"][frames])
    np.testing.assert_allclose(table["executed_steering_rad"], v["steering_rad"][frames])
    assert np.any(np.asarray(table["steering_rad"]) != v["steering_rad"][frames])
    # dy: masked on perturbed frames and where the path ahead reaches one, kept on the recovery
    dy = np.asarray(table["dy"], dtype=float)
    pert = on[frames]
    assert np.all(np.isnan(dy[pert]))
    after = np.zeros(len(frames), bool)
    before = np.zeros(len(frames), bool)
    for j, k in enumerate(frames):
        # within ~2.7 m after a stretch, with none in the next ~5 m (the label's reach, 4 m)
        after[j] = not on[k] and on[max(k - 4, 0) : k].any() and not on[k : k + 8].any()
        before[j] = not on[k] and on[k + 1 : k + 3].any()  # within ~1.4 m before one
    assert after.any() and before.any()
    assert np.all(np.isfinite(dy[after]))
    assert np.all(np.isnan(dy[before]))
    assert report["per_run"]["run_000"]["dy_masked_by_noise"] == int(np.isnan(dy).sum())


def test_cli_noise_mode_reaches_the_recording_and_refuses_a_typo(tmp_path):
    args = ["--seconds", "1", "--fps", "7.5", "--size", "32", "--runs", "1"]
    noise = ["--noise-share", "0.5", "--noise-duration", "0.2", "0.3"]
    mode = ["--noise-mode", "drift"]
    proc = run_cli("record", "--out", str(tmp_path / "o"), *args, *noise, *mode, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert RecordConfig.load(tmp_path / "o" / "config.yaml").noise_mode == "drift"
    hold = ["--noise-mode", "hold"]
    bad = run_cli("record", "--out", str(tmp_path / "b"), *noise, *hold, cwd=tmp_path)
    lines = bad.stderr.strip().splitlines()
    assert bad.returncode == 1 and len(lines) == 1 and "noise_mode" in lines[0], bad.stderr
    assert not (tmp_path / "b").exists()


def test_studies_oracle_noise_settings_re_record_only_the_oracle(tmp_path):
    from eval.studies.data import DataConfig, hashes, plan

    base = DataConfig.quick()
    noisy = base.model_copy(
        update={
            "oracle_noise_share": 0.2,
            "oracle_noise_mode": "drift",
            "oracle_noise_duration_s": (1.5, 3.0),
            "oracle_noise_amplitude_rad": (0.03, 0.08),
        }
    )
    steps = {s.name: s for s in plan(noisy, tmp_path / "n")}
    h0, h1 = hashes(plan(base, tmp_path / "b")), hashes(list(steps.values()))
    assert h0.keys() == h1.keys()
    changed = {k for k in h0 if h0[k] != h1[k]}
    assert changed == {k for k in h0 if k.startswith("oracle/")}
    rc = steps["oracle/record/02_CloudyNoon"].config
    assert (rc["noise_mode"], rc["noise_duration_s"], rc["noise_amplitude_rad"]) == (
        "drift",
        [1.5, 3.0],
        [0.03, 0.08],
    )
    # the mode alone (noise off) changes nothing
    assert base.oracle_noise_share == 0.0
    off = base.model_copy(update={"oracle_noise_mode": "add", "oracle_noise_duration_s": (1, 2)})
    assert hashes(plan(off, tmp_path / "o")) == h0
