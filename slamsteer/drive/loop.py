"""The control loop: each step renders the camera image the network expects, asks the
controller for its steering, clips it to ±``max_steer_deg`` and moves the car one kinematic
bicycle step (:class:`slamsteer.sim.vehicle.Bicycle`, the recording's vehicle parameters) at
a fixed throttle.

Episodes are stepped in batches: up to ``DriveConfig.batch`` episodes run side by side and the
images of all of them are drawn in ONE renderer call per control step (an episode that ends
makes room for the next). A controller that returns a non-finite dy or raises ends that
episode with its reason recorded (a batch that raises is retried one episode at a time, so
only the episodes that raise on their own fail); the evaluation goes on.

Every step is logged BEFORE the action (the car's state at step k, its lane state, the command,
and the dy and steering the controller then chose; NaN on the last row of an episode, which
ends on that observation). Frames: world xy metres, yaw rad counter-clockwise; ``x``, ``y``,
``yaw`` of the rear axle; ``lateral_m`` the signed offset (positive LEFT) of the centre of the
car's box from the route's lane centre, ``heading_error_rad`` its heading minus the route's.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from slamsteer.drive.config import DriveConfig
from slamsteer.drive.controllers import StepInput, needs_images
from slamsteer.drive.episodes import Episode
from slamsteer.sim.vehicle import Bicycle, VehicleParams

#: Columns of the per-step log (:attr:`EpisodeResult.log`).
LOG_COLUMNS = (
    "step",
    "time",
    "x",
    "y",
    "yaw",
    "speed",
    "steering_rad",
    "dy_m",
    "lateral_m",
    "heading_error_rad",
    "in_own_lane",
    "other_lane_share",
    "off_road_share",
    "command",
    "route_s",
)


@dataclass
class EpisodeResult:
    """How one episode went. ``status``: 'completed' (reached its end), 'left_road' (the box
    went ``leave_road_share`` off the road), 'failed' (the controller; ``reason`` says why) or
    'timeout'. ``nominal_steps``: steps the episode takes at the fixed speed; an episode that
    ends early counts its missing steps as out of lane. ``log``: per-step arrays
    (:data:`LOG_COLUMNS`)."""

    episode: Episode
    status: str
    reason: str
    nominal_steps: int
    dt: float
    log: dict[str, np.ndarray] = field(repr=False)

    @property
    def steps(self) -> int:
        return len(self.log["step"])


class _Run:
    """One episode in flight."""

    def __init__(self, ep: Episode, config: DriveConfig, params: VehicleParams, speed: float):
        self.ep = ep
        self.state = ep.start_state(speed)
        self.dt = 1.0 / config.control_hz
        self.nominal = max(1, math.ceil(ep.length_m / max(speed, 1e-6) / self.dt))
        self.max_steps = math.ceil(config.max_time_factor * self.nominal)
        self.k = 0
        self.rows: dict[str, list] = {c: [] for c in LOG_COLUMNS}
        self.status = ""
        self.reason = ""
        self.s_rear = 0.0
        self.command = 1
        # Perturbation: windows of ``burst`` steps, each perturbed with probability pct/100.
        self.burst = max(1, round(config.perturb_burst_s * config.control_hz))
        n_win = self.max_steps // self.burst + 2
        rng = np.random.default_rng(np.random.SeedSequence([ep.seed, 7]))
        on = rng.random(n_win) < config.perturb_pct / 100.0
        sign = np.where(rng.random(n_win) < 0.5, -1.0, 1.0)
        self.perturb = np.where(on, sign * math.radians(config.perturb_deg), 0.0)

    def record(
        self,
        s_body: float,
        s_rear: float,
        lateral: float,
        own: bool,
        other: float,
        off: float,
        config: DriveConfig,
    ) -> None:
        """Log the state of step k (its lane queries already made) and decide whether the
        episode ends here."""
        st = self.state
        route = self.ep.route
        self.s_rear = s_rear
        i = min(int(np.searchsorted(route.s, s_body)), len(route.s) - 1)
        heading_error = math.remainder(st.yaw - float(route.heading[i]), 2 * math.pi)
        self.command = int(self.ep.command_at(s_body))
        r = self.rows
        for name, value in (
            ("step", self.k),
            ("time", self.k * self.dt),
            ("x", st.x),
            ("y", st.y),
            ("yaw", st.yaw),
            ("speed", st.speed),
            ("steering_rad", math.nan),
            ("dy_m", math.nan),
            ("lateral_m", lateral),
            ("heading_error_rad", heading_error),
            ("in_own_lane", own),
            ("other_lane_share", other),
            ("off_road_share", off),
            ("command", self.command),
            ("route_s", s_body),
        ):
            r[name].append(value)
        if off >= config.leave_road_share:
            self.status = "left_road"
        elif s_body >= self.ep.end_s:
            self.status = "completed"
        elif self.k >= self.max_steps:
            self.status = "timeout"

    def fail(self, reason: str) -> None:
        self.status, self.reason = "failed", reason[:300].replace("\n", " ")

    def act(self, bicycle: Bicycle, dy: float, steering: float, throttle: float, max_steer: float):
        steering = steering + self.perturb[self.k // self.burst]
        steering = float(min(max(steering, -max_steer), max_steer))
        self.rows["steering_rad"][-1] = steering
        self.rows["dy_m"][-1] = dy
        self.state = bicycle.step(self.state, steering, throttle, self.dt)
        self.k += 1

    def result(self) -> EpisodeResult:
        log = {c: np.asarray(v) for c, v in self.rows.items()}
        return EpisodeResult(self.ep, self.status, self.reason, self.nominal, self.dt, log)


def observe_runs(runs: list[_Run], town, params: VehicleParams, config: DriveConfig) -> None:
    """Lane queries of every run's current state, vectorised over the runs that share a route
    (the variants of one manoeuvre), then logged (:meth:`_Run.record`)."""
    groups: dict[int, list[_Run]] = {}
    for r in runs:
        groups.setdefault(id(r.ep.route), []).append(r)
    d = params.footprint_offset
    for group in groups.values():
        route = group[0].ep.route
        x = np.array([r.state.x for r in group])
        y = np.array([r.state.y for r in group])
        yaw = np.array([r.state.yaw for r in group])
        cx, cy = x + d * np.cos(yaw), y + d * np.sin(yaw)
        s_body, lateral = route.project(np.stack([cx, cy], axis=1))
        s_rear, _ = route.project(np.stack([x, y], axis=1))
        own, other, off = town.footprints(cx, cy, yaw, route, params.length, params.width)
        for j, r in enumerate(group):
            r.record(
                float(s_body[j]),
                float(s_rear[j]),
                float(lateral[j]),
                bool(own[j]),
                float(other[j]),
                float(off[j]),
                config,
            )


def _by_route(episodes: list[Episode]) -> list[int]:
    """Indices of ``episodes`` with the episodes of one route next to each other (first
    appearance order), so a batch shares lane queries."""
    keys: dict[int, list[int]] = {}
    for i, ep in enumerate(episodes):
        keys.setdefault(id(ep.route), []).append(i)
    return [i for idx in keys.values() for i in idx]


def _call(fn, *args) -> tuple[np.ndarray | None, str]:
    try:
        return np.asarray(fn(*args), np.float64).reshape(-1), ""
    except Exception as exc:  # a controller's failure ends its episode, never the evaluation
        return None, f"controller raised {type(exc).__name__}: {exc}"


def _decide(
    controller, runs: list[_Run], images: np.ndarray | None
) -> list[tuple[float, float, str]]:
    """(dy m, steering rad, failure reason or '') for each run. A batch that raises or returns
    the wrong shape is retried one run at a time."""
    commands = np.array([r.command for r in runs], np.int64)
    if images is None:

        def once(idx: list[int]):
            step = StepInput(
                [runs[i].ep for i in idx],
                [runs[i].state for i in idx],
                np.array([runs[i].s_rear for i in idx]),
                commands[idx],
            )
            return _call(controller.act, step)
    else:

        def once(idx: list[int]):
            return _call(controller.predict, images[idx], commands[idx])

    alpha = float(controller.alpha)
    idx = list(range(len(runs)))
    values, reason = once(idx)
    if values is None or len(values) != len(runs):
        values = np.empty(len(runs))
        reasons = []
        for i in idx:
            v, why = once([i])
            if v is not None and len(v) != 1:
                v, why = None, f"controller returned {len(v)} values for one image"
            values[i] = v[0] if v is not None else math.nan
            reasons.append(why)
    else:
        reasons = [""] * len(runs)
    out = []
    for v, why in zip(values, reasons):
        if why:
            out.append((math.nan, math.nan, why))
        elif not math.isfinite(v):
            what = "steering" if images is None else "dy"
            out.append((math.nan, math.nan, f"controller returned a non-finite {what} ({v})"))
        elif images is None:
            out.append((math.tan(v) / alpha, float(v), ""))
        else:
            out.append((float(v), math.atan(alpha * v), ""))
    return out


@dataclass
class LoopStats:
    """Wall time of a loop run: ``seconds`` total, ``steps`` control steps taken (actions),
    ``render_calls`` and the seconds in rendering, the controller and the rest."""

    seconds: float = 0.0
    steps: int = 0
    render_calls: int = 0
    render_s: float = 0.0
    controller_s: float = 0.0
    lane_s: float = 0.0

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.seconds if self.seconds > 0 else 0.0

    def as_dict(self) -> dict:
        return {
            "seconds": self.seconds,
            "steps": self.steps,
            "steps_per_s": self.steps_per_s,
            "render_calls": self.render_calls,
            "render_s": self.render_s,
            "controller_s": self.controller_s,
            "lane_s": self.lane_s,
        }


def step_episodes(
    controller,
    episodes: list[Episode],
    config: DriveConfig,
    town,
    renderer=None,
    camera=None,
    params: VehicleParams | None = None,
    progress=None,
) -> tuple[list[EpisodeResult], LoopStats]:
    """Run ``episodes`` with ``controller`` in batches of ``config.batch``; results in the order
    of ``episodes``. ``renderer``/``camera``: reuse a renderer (one is made and closed here
    otherwise, only for an image controller). ``progress(done, total)`` is called per episode."""
    from slamsteer.drive.observe import Camera, camera_mount, observe
    from slamsteer.sim.weather import get_weather

    params = params or VehicleParams()
    bicycle = Bicycle(params)
    throttle = config.target_throttle(params.max_speed)
    speed = params.speed_for_throttle(throttle)
    max_steer = math.radians(config.max_steer_deg)
    if config.alpha is not None:
        controller.alpha = config.alpha
    images_needed = needs_images(controller)
    weather = get_weather(config.weather)
    own_renderer = False
    if images_needed:
        if camera is None:
            mount = camera_mount(config.camera_yaw_deg, config.camera_pitch_deg, config.camera_y_m)
            camera = Camera(config.observation, mount)
        if renderer is None:
            renderer, own_renderer = camera.renderer(town), True
    stats = LoopStats()
    pending = deque((i, episodes[i]) for i in _by_route(episodes))
    active: list[tuple[int, _Run]] = []
    results: dict[int, EpisodeResult] = {}
    t0 = time.perf_counter()
    try:
        while pending or active:
            while pending and len(active) < config.batch:
                i, ep = pending.popleft()
                active.append((i, _Run(ep, config, params, speed)))
            t1 = time.perf_counter()
            observe_runs([r for _, r in active], town, params, config)
            stats.lane_s += time.perf_counter() - t1
            for i, run in [a for a in active if a[1].status]:
                results[i] = run.result()
                if progress:
                    progress(len(results), len(episodes))
            active = [a for a in active if not a[1].status]
            if not active:
                continue
            runs = [r for _, r in active]
            images = None
            if images_needed:
                t1 = time.perf_counter()
                wfv = np.stack([r.state.world_from_vehicle() for r in runs])
                images = observe(
                    renderer,
                    camera,
                    wfv,
                    weather,
                    np.array([r.ep.seed for r in runs], np.int64),
                    np.array([r.k for r in runs], np.int64),
                )
                stats.render_s += time.perf_counter() - t1
                stats.render_calls += 1
            t1 = time.perf_counter()
            decisions = _decide(controller, runs, images)
            stats.controller_s += time.perf_counter() - t1
            for run, (dy, steering, reason) in zip(runs, decisions):
                if reason:
                    run.fail(reason)
                else:
                    run.act(bicycle, dy, steering, throttle, max_steer)
                    stats.steps += 1
            for i, run in [a for a in active if a[1].status]:
                results[i] = run.result()
                if progress:
                    progress(len(results), len(episodes))
            active = [a for a in active if not a[1].status]
    finally:
        if own_renderer:
            renderer.close()
    stats.seconds = time.perf_counter() - t0
    return [results[i] for i in range(len(episodes))], stats
