"""The closed loop (slamsteer.drive): lane metric on scripted drives, the bounds, batching,
seeds, failures and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slamsteer.drive import DriveConfig, load_controller, make_episodes, run_episodes
from slamsteer.drive.episodes import Episode, route_commands
from slamsteer.drive.loop import EpisodeResult, _Run, observe_runs
from slamsteer.drive.metrics import aggregate, episode_metrics
from slamsteer.errors import UserError
from slamsteer.labels.command import LEFT, RIGHT, STRAIGHT
from slamsteer.sim.town import load_town
from slamsteer.sim.vehicle import VehicleParams, VehicleState


@pytest.fixture(scope="module")
def town1():
    return load_town("town1")


@pytest.fixture(scope="module")
def town2():
    return load_town("town2")


def _straight_episode(town) -> Episode:
    """Episode along the straight south road of town1 (g -> h, heading +x)."""
    config = DriveConfig(kinds=["straight"], variants=["centre"])
    (ep,) = [e for e in make_episodes(town, config) if e.nodes == ["g", "h"]]
    return ep


def _scripted(town, ep: Episode, laterals: np.ndarray) -> EpisodeResult:
    """A drive whose box centre is put at ``laterals`` (m, left of the lane centre) along the
    road, heading along it, one control step each; logged by the loop's own lane queries."""
    params = VehicleParams()
    config = DriveConfig(leave_road_share=1.0)
    run = _Run(ep, config, params, 5.5)
    run.max_steps = 10**6
    s = ep.start_s + np.linspace(0.0, 20.0, len(laterals))
    for k, (sk, lat) in enumerate(zip(s, laterals)):
        x, y, yaw = (float(v) for v in ep.route.pose_at(sk))
        # box centre at (x, y) + lat * left normal; the rear axle behind it
        cx, cy = x - lat * math.sin(yaw), y + lat * math.cos(yaw)
        d = params.footprint_offset
        run.state = VehicleState(cx - d * math.cos(yaw), cy - d * math.sin(yaw), yaw, 5.5)
        run.k = k
        observe_runs([run], town, params, config)
        run.status = ""
    run.status = "completed"
    res = run.result()
    res.nominal_steps = len(laterals)
    return res


def test_lane_centre_scores_one(town1):
    ep = _straight_episode(town1)
    res = _scripted(town1, ep, np.zeros(30))
    m = episode_metrics(res)
    assert m["in_lane"] == 1.0
    assert m["other_lane_sum"] == 0.0 and m["off_road_sum"] == 0.0
    assert np.allclose(res.log["lateral_m"], 0.0, atol=1e-6)


def test_crossing_the_centre_line_scores_the_geometry(town1):
    """Lane width 3.5 m, car width 1.9 m: the box stays in its lane while its centre is at most
    1.75 - 0.95 = 0.8 m left of the lane centre. Driven from 0 to 3.5 m (the other lane's
    centre) in 36 equal steps (0.1 m each), steps 0..8 (laterals 0 .. 0.8 m) are in: 9 / 36.
    With the centre ON the centre line (1.75 m) the box's 5 sample rows sit at -0.95, -0.475,
    0, 0.475, 0.95 m of it: 2 of 5 rows on the other lane (0 counts as own): share 0.4."""
    ep = _straight_episode(town1)
    lat = np.linspace(0.0, 3.5, 36)
    res = _scripted(town1, ep, lat)
    m = episode_metrics(res)
    assert m["in_lane_steps"] == 9
    assert m["in_lane"] == pytest.approx(9 / 36)
    res2 = _scripted(town1, ep, np.array([1.75, 3.5]))
    assert res2.log["other_lane_share"][0] == pytest.approx(2 / 5)
    assert res2.log["other_lane_share"][1] == pytest.approx(1.0)
    assert (res2.log["off_road_share"] == 0).all()
    # to the right: 0.8 m keeps the box on the road; at 1.75 m its 2 right rows are off it
    res3 = _scripted(town1, ep, np.array([-0.8, -1.75]))
    assert res3.log["off_road_share"][0] == 0.0 and res3.log["in_own_lane"][0]
    assert res3.log["off_road_share"][1] == pytest.approx(2 / 5)


def test_commands_follow_the_labels_rule(town1):
    eps = make_episodes(town1, DriveConfig(variants=["centre"]))
    for ep in eps:
        if ep.kind == "straight":  # a curved road may turn 30 deg over 40 m, never over 15 m
            continue
        inside = (ep.route.s >= ep.start_s) & (ep.route.s <= ep.end_s)
        seen = set(ep.commands[inside].tolist())
        if ep.manoeuvre == "left":
            assert LEFT in seen and RIGHT not in seen
        elif ep.manoeuvre == "right":
            assert RIGHT in seen and LEFT not in seen
        else:
            assert seen <= {STRAIGHT, LEFT, RIGHT}
    assert np.array_equal(route_commands(eps[0].route), eps[0].commands)
    assert {e.manoeuvre for e in eps} == {"left", "right", "straight"}


def test_zero_leaves_the_lane_at_a_corner(town1):
    config = DriveConfig(kinds=["corner"], variants=["centre"])
    eps = make_episodes(town1, config)
    res = run_episodes(load_controller("zero"), eps, config, town1)
    for p in res.metrics["per_episode"]:
        assert p["in_lane"] < 0.8, p
        assert p["status"] == "left_road"
    assert res.metrics["aggregate"]["left_road"]["value"] == 1.0


@pytest.mark.slow
@pytest.mark.parametrize(
    "name",
    [
        "town1",
        pytest.param(
            "town2",
            marks=pytest.mark.xfail(
                strict=True,
                reason="25 of 340 town2 episodes through the sharp turns at nodes v, u, t, s "
                "(lane-centre radius ~4.6 m) put 2-7 % of the box outside the own-lane band; "
                "pure pursuit on the lane centre does not compensate the body's swing-out",
            ),
        ),
    ],
)
def test_pure_pursuit_stays_in_on_every_episode(name, request):
    town = request.getfixturevalue(name)
    config = DriveConfig(town=name, bootstrap=100)
    eps = make_episodes(town, config)
    assert len(eps) >= 300
    res = run_episodes(load_controller("pure-pursuit"), eps, config, town)
    bad = [p for p in res.metrics["per_episode"] if p["in_lane"] < 1.0]
    assert not bad, bad[:3]
    assert res.metrics["aggregate"]["in_lane"]["value"] == 1.0


def _logs_equal(a, b) -> None:
    assert len(a) == len(b)
    for ra, rb in zip(a, b):
        assert ra.episode.name == rb.episode.name and ra.status == rb.status
        for col in ("x", "y", "yaw", "steering_rad"):
            np.testing.assert_array_equal(ra.log[col], rb.log[col])


def test_batched_and_unbatched_stepping_agree(town1):
    # all 5 start variants of the 8 corners: batches hold several episodes of one route (their
    # lane queries are made together)
    config = DriveConfig(
        kinds=["corner"], before_m=16.0, after_m=8.0, perturb_pct=30.0, bootstrap=100
    )
    eps = make_episodes(town1, config)
    assert len(eps) == 40 and len({id(e.route) for e in eps}) == 8
    for name in ("pure-pursuit", "route-autopilot"):
        a = run_episodes(load_controller(name), eps, config.model_copy(update={"batch": 32}), town1)
        b = run_episodes(load_controller(name), eps, config.model_copy(update={"batch": 1}), town1)
        _logs_equal(a.results, b.results)
        assert a.stats.steps == b.stats.steps > 0


def test_same_seed_same_episode(town1):
    config = DriveConfig(episodes=6, perturb_pct=40.0, bootstrap=100)
    e1, e2 = make_episodes(town1, config), make_episodes(town1, config)
    assert [e.summary() for e in e1] == [e.summary() for e in e2]
    r1 = run_episodes(load_controller("pure-pursuit"), e1, config, town1)
    r2 = run_episodes(load_controller("pure-pursuit"), e2, config, town1)
    _logs_equal(r1.results, r2.results)
    other = config.model_copy(update={"seed": 1})
    e3 = make_episodes(town1, other)
    assert [e.seed for e in e3] != [e.seed for e in e1]
    r3 = run_episodes(load_controller("pure-pursuit"), e1, other, town1)
    # the perturbations are drawn from the episode's seed: the same episodes drive the same
    np.testing.assert_array_equal(r3.results[0].log["x"], r1.results[0].log["x"])


class _Failing:
    """A state controller that fails on one episode: NaN or an exception."""

    needs_images = False
    alpha = 0.3

    def __init__(self, victim: str, mode: str) -> None:
        self.victim, self.mode = victim, mode
        self.inner = load_controller("pure-pursuit")

    def act(self, step):
        out = self.inner.act(step)
        for b, ep in enumerate(step.episodes):
            if ep.name == self.victim and step.states[b].x is not None:
                if self.mode == "raise":
                    raise RuntimeError("boom on " + ep.name)
                out[b] = math.nan
        return out


@pytest.mark.parametrize("mode", ["nan", "raise"])
def test_failing_controller_is_a_failed_episode(town1, mode):
    config = DriveConfig(episodes=4, bootstrap=100)
    eps = make_episodes(town1, config)
    victim = eps[1].name
    res = run_episodes(_Failing(victim, mode), eps, config, town1)
    per = {p["name"]: p for p in res.metrics["per_episode"]}
    assert per[victim]["status"] == "failed"
    want = "boom on" if mode == "raise" else "non-finite"
    assert want in per[victim]["reason"]
    # failed on its first step: the one observed step is in lane, the rest of the nominal
    # steps count as out
    assert per[victim]["steps"] == 1
    assert per[victim]["in_lane"] == pytest.approx(1 / per[victim]["nominal_steps"])
    for name, p in per.items():
        if name != victim:
            assert p["status"] == "completed" and p["in_lane"] == 1.0


def test_bad_input(town1, tmp_path):
    with pytest.raises(UserError, match="unknown controller|no such checkpoint"):
        load_controller("nonesuch")
    with pytest.raises(UserError, match="no such checkpoint"):
        load_controller(str(tmp_path / "missing.pt"))
    with pytest.raises(UserError, match="off the road"):
        make_episodes(town1, DriveConfig(start_offset_m=1.2, variants=["right"]))
    with pytest.raises(UserError, match="unknown town"):
        load_town("town9")


def test_aggregate_intervals_bracket_the_value(town1):
    config = DriveConfig(kinds=["corner"], variants=["centre", "left"], bootstrap=200)
    eps = make_episodes(town1, config)
    res = run_episodes(load_controller("zero"), eps, config, town1)
    agg = res.metrics["aggregate"]
    for key in ("in_lane", "autonomy", "lateral_abs_mean_m"):
        assert agg[key]["low"] <= agg[key]["value"] <= agg[key]["high"]
    assert agg["in_lane"]["high"] < 1.0
    assert agg["autonomy"]["value"] < 1.0
    again = aggregate(res.results, bootstrap=200)
    assert again["aggregate"]["in_lane"] == agg["in_lane"]


class _ImageStandIn:
    """A stand-in image controller: dy a fixed linear function of image statistics (the
    brightness difference of the lower image halves, left minus right, in grey levels)."""

    target = "dy"
    alpha = 0.3

    def __init__(self) -> None:
        self.calls = 0
        self.shapes: list[tuple] = []

    def predict(self, images, commands):
        self.calls += 1
        self.shapes.append(images.shape)
        assert images.dtype == np.uint8 and images.shape[1:] == (128, 128, 3)
        assert commands.shape == (len(images),)
        low = images[:, 64:].astype(np.float64).mean(axis=3)
        return 0.004 * (low[:, :, :64].mean(axis=(1, 2)) - low[:, :, 64:].mean(axis=(1, 2)))

    def steering(self, images, commands):
        return np.arctan(self.alpha * self.predict(images, commands))


def test_image_controller_end_to_end_batched_and_unbatched(town1):
    """The image path: one render call per step for the whole batch, the controller's dy,
    atan(alpha dy) steering. The renderer's pixels differ by a grey level or two with a tile's
    place in its batch (sim.record), so batched and unbatched trajectories agree to 1 mm, not
    bit for bit."""
    config = DriveConfig(
        episodes=3,
        before_m=6.0,
        after_m=6.0,
        straight_m=12.0,
        bootstrap=100,
        observation="native128",
    )
    eps = make_episodes(town1, config)
    c1, c2 = _ImageStandIn(), _ImageStandIn()
    a = run_episodes(c1, eps, config.model_copy(update={"batch": 3}), town1)
    b = run_episodes(c2, eps, config.model_copy(update={"batch": 1}), town1)
    assert max(s[0] for s in c1.shapes) == 3 and max(s[0] for s in c2.shapes) == 1
    assert a.stats.render_calls < b.stats.render_calls
    for ra, rb in zip(a.results, b.results):
        assert ra.status == rb.status
        assert len(ra.log["x"]) == len(rb.log["x"]) > 10
        assert np.max(np.hypot(ra.log["x"] - rb.log["x"], ra.log["y"] - rb.log["y"])) < 1e-3
        dy = ra.log["dy_m"][:-1]
        assert np.isfinite(dy).all() and np.abs(dy).max() > 0
        np.testing.assert_allclose(ra.log["steering_rad"][:-1], np.arctan(0.3 * dy))


def _shift(a: np.ndarray, b: np.ndarray, axis: int, max_shift: int = 12) -> int:
    """The shift (pixels) along ``axis`` that best moves grey image ``a`` onto ``b``."""
    best, arg = -np.inf, 0
    m = max_shift
    core = (slice(m, -m), slice(m, -m))
    for d in range(-m, m + 1):
        r = np.roll(a, d, axis=axis)[core]
        c = np.corrcoef(r.ravel(), b[core].ravel())[0, 1]
        if c > best:
            best, arg = c, d
    return arg


def test_camera_changes_move_the_image_the_right_way(town1):
    """Turning the camera 5 deg left moves the content right by about fx tan(5 deg) = 5.6 px
    (fx = 64 px at 128 px, 90 deg field of view); tilting it 5 deg down moves the content up."""
    from slamsteer.drive.observe import Camera, camera_mount, observe
    from slamsteer.geometry import world_from_vehicle

    x, y, yaw = (float(v) for v in town1.route().pose_at(60.0))
    wfv = world_from_vehicle(x, y, yaw)[None]
    base = Camera("native128")
    renderer = base.renderer(town1)
    try:

        def grey(mount):
            cam = Camera("native128", mount)
            return observe(renderer, cam, wfv, "ClearNoon", 0, 0)[0].mean(axis=2)

        g0 = grey(camera_mount())
        assert np.array_equal(camera_mount(), base.vehicle_from_cam)
        assert 4 <= _shift(g0, grey(camera_mount(yaw_deg=5.0)), axis=1) <= 7
        assert -7 <= _shift(g0, grey(camera_mount(pitch_deg=5.0)), axis=0) <= -4
    finally:
        renderer.close()
