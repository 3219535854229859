"""The kinematic bicycle against closed forms, and the autopilot on synthetic routes and town1."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from slamsteer.sim.autopilot import (
    Autopilot,
    AutopilotConfig,
    Driver,
    DriverPath,
    project_local,
    simulate_drive,
    start_state,
    swept_band,
)
from slamsteer.sim.vehicle import Bicycle, VehicleParams, VehicleState


@dataclass
class LineRoute:
    """A straight open route along +x (stand-in with the Route fields the autopilot reads)."""

    length: float = 200.0
    step: float = 0.25
    closed: bool = False

    def __post_init__(self) -> None:
        self.s = np.arange(0.0, self.length + 1e-9, self.step)
        self.points = np.stack([self.s, np.zeros_like(self.s)], axis=1)
        self.heading = np.zeros_like(self.s)
        self.curvature = np.zeros_like(self.s)


@dataclass
class CircleRoute:
    """A closed circle of radius ``radius`` driven counter-clockwise (left turn) or clockwise."""

    radius: float = 30.0
    left: bool = True
    step: float = 0.2
    closed: bool = True

    def __post_init__(self) -> None:
        self.length = 2 * math.pi * self.radius
        n = round(self.length / self.step)
        self.s = np.arange(n) * self.length / n
        sign = 1 if self.left else -1
        a = self.s / self.radius
        self.points = np.stack([self.radius * np.sin(a), sign * self.radius * (1 - np.cos(a))], 1)
        self.heading = np.mod(sign * a + np.pi, 2 * np.pi) - np.pi
        self.curvature = np.full(n, (1 if self.left else -1) / self.radius)


@pytest.mark.parametrize("steering_deg", [10.0, -25.0, 69.0, 85.0, -120.0])
def test_constant_steering_drives_the_closed_form_circle(steering_deg):
    params = VehicleParams()
    car = Bicycle(params)
    delta = math.radians(steering_deg)
    applied = float(np.clip(delta, -params.max_steer, params.max_steer))
    radius = params.wheelbase / math.tan(applied)  # signed: positive = centre on the left
    x0, y0, yaw0 = 3.0, -2.0, 0.7
    centre = np.array([x0 - radius * math.sin(yaw0), y0 + radius * math.cos(yaw0)])
    state = VehicleState(x0, y0, yaw0, speed=5.0)
    yaws = [yaw0]
    for k in range(1, 301):
        state = car.step(state, delta, throttle=5.0 / params.max_speed, dt=1 / 30)
        dist = math.hypot(state.x - centre[0], state.y - centre[1])
        assert dist == pytest.approx(abs(radius), abs=1e-9)
        # at 5 m/s the car has travelled 5 k / 30 m, and the closed form puts the rear axle at
        # the angle yaw0 + s / R about the centre (forwards, in the turning direction)
        s = 5.0 * k / 30.0
        assert state.distance == pytest.approx(s, abs=1e-9)
        phi = yaw0 + s / radius
        assert state.x == pytest.approx(centre[0] + radius * math.sin(phi), abs=1e-9)
        assert state.y == pytest.approx(centre[1] - radius * math.cos(phi), abs=1e-9)
        assert math.remainder(state.yaw - phi, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
        yaws.append(state.yaw)
    # Counter-clockwise (yaw grows) for a left (positive) steering angle, and the heading turned
    # by exactly the travelled distance over the radius.
    turned = np.unwrap(yaws)[-1] - yaw0
    assert np.sign(turned) == np.sign(delta)
    assert turned == pytest.approx(state.distance / radius, rel=1e-9)


def test_step_is_exact_for_speed_changes_too():
    car = Bicycle()
    a = VehicleState(0.0, 0.0, 0.3, speed=1.0)
    one = car.step(a, 0.2, 0.8, 0.2)
    two = car.step(car.step(a, 0.2, 0.8, 0.1), 0.2, 0.8, 0.1)
    for field in ("x", "y", "yaw", "speed", "distance"):
        assert getattr(one, field) == pytest.approx(getattr(two, field), abs=1e-12)


def test_speed_follows_throttle_to_first_order():
    params = VehicleParams()
    car = Bicycle(params)
    state = VehicleState(0.0, 0.0, 0.0, speed=0.0)
    state = car.step(state, 0.0, 0.5, params.speed_tau)
    assert state.speed == pytest.approx(5.5 * (1 - math.exp(-1.0)), rel=1e-12)
    for _ in range(200):
        state = car.step(state, 0.0, 0.5, 0.1)
    assert state.speed == pytest.approx(5.5, abs=1e-6)
    # Straight line: moved along the heading only.
    assert state.y == pytest.approx(0.0, abs=1e-12)
    assert state.x == pytest.approx(state.distance, rel=1e-12)


def test_footprint_centre_is_ahead_of_the_rear_axle():
    params = VehicleParams()
    state = VehicleState(10.0, 5.0, math.pi / 2)
    cx, cy, yaw = state.footprint_center(params)
    assert (cx, cy) == pytest.approx((10.0, 5.0 + params.length / 2 - params.rear_overhang))
    assert yaw == state.yaw
    assert np.allclose(state.world_from_vehicle()[:3, 3], [10.0, 5.0, 0.0])


def test_swept_band_grows_in_turns_and_shifts_outward():
    params = VehicleParams()
    shift0, width0 = swept_band(0.0, params)
    assert shift0 == 0.0 and width0 == pytest.approx(params.width)
    r = 10.0
    shift, width = swept_band(1 / r, params)
    f = params.length - params.rear_overhang
    outer = math.hypot(r + params.width / 2, f)
    assert width == pytest.approx(outer - (r - params.width / 2))
    assert shift == pytest.approx(
        -((outer + r - params.width / 2) / 2 - r)
    )  # left turn: outward = right
    assert swept_band(-1 / r, params)[0] == pytest.approx(-shift)


def test_pure_pursuit_converges_to_its_path_on_a_straight():
    route = LineRoute()
    params = VehicleParams()
    driver = Driver(preference=0.3)
    path = DriverPath.build(route, driver, 3.5, params, AutopilotConfig())
    ap = Autopilot(path, params)
    start = VehicleState(0.0, -0.2, 0.0, speed=5.0)  # 0.5 m right of its wanted line
    log = simulate_drive(ap, start, 0.0, fps=30, distance=150.0)
    err = log.lateral - 0.3
    assert abs(err[0]) == pytest.approx(0.5, abs=1e-6)
    later = log.route_s > 40.0
    assert np.abs(err[later]).max() < 0.02
    assert np.abs(err[log.route_s > 80.0]).max() < 0.005
    assert np.all(np.abs(log.speed - 5.0) < 1e-6)


@pytest.mark.parametrize("left", [True, False])
def test_autopilot_holds_a_circle_with_the_right_steering(left):
    route = CircleRoute(radius=25.0, left=left)
    params = VehicleParams()
    path = DriverPath.build(route, Driver(), 3.5, params, AutopilotConfig())
    ap = Autopilot(path, params)
    log = simulate_drive(ap, start_state(path, 0.0, 5.0), 0.0, fps=30, distance=route.length)
    shift, _ = swept_band(route.curvature[0], params)
    # The rear axle drives inside the lane centre by the half swing-out; steering is the
    # bicycle's closed form for that radius.
    axle_radius = 25.0 - abs(shift)
    steady = log.route_s > 20.0
    assert np.abs(log.lateral[steady] + shift).max() < 0.01
    want = math.atan(params.wheelbase / axle_radius) * (1 if left else -1)
    assert np.abs(log.steering[steady] - want).max() < math.radians(0.3)


def test_project_local_prefers_the_nearby_branch():
    route = CircleRoute(radius=20.0)
    s, lat = project_local(route, np.array([0.0, -0.5]), s_guess=1.0)
    assert s == pytest.approx(0.0, abs=1e-6) and lat == pytest.approx(-0.5, abs=1e-6)
    # Near the end of the loop the same point is at s = length (unwrapped near the guess).
    s, _ = project_local(route, np.array([0.0, -0.5]), s_guess=route.length - 1.0)
    assert s == pytest.approx(route.length, abs=1e-6)


def test_drivers_from_seed_are_reproducible_and_differ():
    a, b = Driver.from_seed(3), Driver.from_seed(3)
    c = Driver.from_seed(4)
    assert a == b and a != c
    prefs = [Driver.from_seed(i).preference for i in range(200)]
    assert max(prefs) <= 0.6 and min(prefs) >= -0.6 and np.std(prefs) > 0.25


@pytest.fixture(scope="module")
def town1():
    from slamsteer.sim.town import load_town

    return load_town("town1")


@pytest.mark.parametrize("preference", [0.6, -0.6])
def test_autopilot_stays_in_its_lane_on_town1(town1, preference):
    """A whole lap at the extreme preferences: the car box never leaves its own lane, and the
    preference shows in the lateral offsets where the lane leaves room for it."""
    route = town1.route()
    params = VehicleParams()
    driver = Driver(preference=preference, sway_amplitude=0.15, sway_wavelength=60.0)
    path = DriverPath.build(route, driver, town1.lane_width, params, AutopilotConfig())
    log = simulate_drive(
        Autopilot(path, params), start_state(path, 0.0, 5.0), 0.0, fps=30, distance=route.length
    )
    assert log.route_s[-1] == pytest.approx(route.length, abs=0.5)
    for k in range(0, len(log), 4):
        fp = town1.footprint(
            *log.state(k).footprint_center(params), route, length=params.length, width=params.width
        )
        assert fp.in_own_lane, (k, log.route_s[k], fp)
    straight = np.abs(path.interp(path.curvature, log.route_s)) < 1e-3
    assert straight.mean() > 0.5
    offset = log.lateral[straight]
    assert np.mean(offset) == pytest.approx(preference, abs=0.12)
    assert np.sign(np.mean(offset)) == np.sign(preference)
    # the sway is there too (amplitude 0.15 m, partly clipped by the lane limit)
    assert 0.03 < np.std(offset) < 0.2
    assert np.all(np.abs(log.steering) <= params.max_steer)
    assert 4.0 < log.speed.min() and log.speed.max() <= 5.0 + 1e-9


def test_an_open_route_ends_before_its_last_lookahead():
    route = LineRoute(length=60.0)
    params = VehicleParams()
    path = DriverPath.build(route, Driver(), 3.5, params, AutopilotConfig())
    ap = Autopilot(path, params)
    log = simulate_drive(ap, start_state(path, 0.0, 5.0), 0.0, fps=30, n_frames=100_000)
    assert 60.0 - ap.lookahead(5.0) - 0.7 < log.route_s[-1] < 60.0 - ap.lookahead(5.0)
    assert np.abs(log.lateral).max() < 1e-9
