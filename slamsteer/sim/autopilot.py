"""The autopilot: pure pursuit along a driver-specific path inside the right-hand lane.

A :class:`Driver` has a constant lateral preference (m, positive LEFT of the lane centre) plus a
slow sinusoidal sway along the route; both are drawn from a seed (:meth:`Driver.from_seed`).
The wanted lateral offset of the car BODY (the centre of its footprint box) is that preference,
clipped to the room the lane leaves for the body: on a straight ``(lane_width - car width) / 2``
minus a margin; in a turn less, because a car on an arc sweeps a wider band than its width (the
outer front corner swings out). The rear axle, the point pure pursuit steers, is then shifted
toward the inside of the turn by half the swing-out, so the swept band stays centred where the
driver wants the body (:func:`swept_band`).

Pure pursuit (Coulter 1992) on the rear axle: the goal is the path point ``lookahead`` metres
ahead (along the route) of the car's projection, and ``delta = atan(2 L sin(alpha) / d)`` with
``alpha`` the angle of the goal in the vehicle frame and ``d`` its distance. On a circle of
constant curvature pure pursuit is exact in steady state; on straights it converges to the path.
Where the curvature changes (turn entries and exits) plain pure pursuit cuts the corner, so the
commanded curvature gets a feed-forward correction: the path's own curvature minus what pure
pursuit would command from the path point itself (zero error when on the path). Lookahead
``max(3 m, 0.6 s * speed)``. Measured on whole laps of town1 (preferences -0.6, 0, +0.6 m,
sway 0.15 m): the rear axle tracks its path with median 0.1 mm and max 11 mm on straights,
max 14 mm in turns (``tests/test_vehicle.py`` checks the lane with ``town.footprint``).

Speed: a cruise speed (default 5 m/s) lowered before sharp turns so the lateral acceleration
stays under ``max_lateral_accel`` (2.5 m/s^2: a lane-centre radius of 10 m allows 5 m/s, 6 m
allows 3.9 m/s); the curvature is previewed ``preview_s`` seconds ahead so the car has slowed
by the time it enters the turn. Throttle is the feed-forward throttle of the wanted speed plus
a proportional term.

Noise injection (:class:`SteeringNoise`, off unless given to :func:`simulate_drive`), as in the
data collection of Codevilla et al. 2018 (conditional imitation learning): for short stretches
a triangular perturbation (rises linearly from 0 to a signed peak at mid-stretch and back to 0)
changes what the car executes, in one of two modes:

- ``add``: the perturbation is ADDED to the autopilot's steering, the car executes
  ``clamp(autopilot + perturbation)``. The 60 Hz autopilot fights it at once: on town1 at
  5 m/s the car leaves its path by 0.45 m at most.
- ``drift``: during a stretch the autopilot's feedback is switched off, as if the driver let go
  of the wheel: the car executes ``clamp(feed-forward + perturbation)``, the feed-forward being
  the steering of the path's own curvature at the car's projection (``atan(L * kappa_path)``,
  what the autopilot steers when exactly on its path). Nothing pulls the car back until the
  stretch ends, so the heading error grows to about ``(v / L) * peak * duration / 2`` rad and
  the lateral error with it; then the autopilot recovers.

In both modes the autopilot's own (clean) command from the state the car is in is computed at
every step: during and after a stretch it is a correction toward its path, the label a recovery
policy needs. The log keeps both (:class:`DriveLog` ``steering`` executed, ``autopilot_steering``
clean, ``perturbation``: in mode ``add`` the perturbation added, in mode ``drift`` executed -
clean; non-zero inside a stretch only).

Frames and units: world xy metres, yaw rad counter-clockwise, steering rad positive LEFT.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from slamsteer.sim.vehicle import Bicycle, VehicleParams, VehicleState


class RouteLike(Protocol):
    """What the autopilot needs of ``slamsteer.sim.town.Route`` (lane-centre samples)."""

    points: np.ndarray  # (N, 2) lane-centre xy, m
    s: np.ndarray  # (N,) arc length, m
    heading: np.ndarray  # (N,) rad
    curvature: np.ndarray  # (N,) 1/m, positive = left turn
    length: float
    closed: bool


@dataclass(frozen=True)
class Driver:
    """A driver's lateral habit: body offset ``preference + sway_amplitude * sin(2 pi s /
    sway_wavelength + sway_phase)`` metres LEFT of the lane centre at route arc length ``s``."""

    preference: float = 0.0
    sway_amplitude: float = 0.0
    sway_wavelength: float = 80.0
    sway_phase: float = 0.0

    def offset(self, s: np.ndarray | float) -> np.ndarray:
        """Wanted body offset (m, positive left) at arc length(s) ``s`` (m), before lane limits."""
        s = np.asarray(s, dtype=np.float64)
        return self.preference + self.sway_amplitude * np.sin(
            2.0 * np.pi * s / self.sway_wavelength + self.sway_phase
        )

    @staticmethod
    def from_seed(
        seed: int | np.random.SeedSequence,
        max_preference: float = 0.6,
        sway_amplitude: tuple[float, float] = (0.05, 0.15),
        sway_wavelength: tuple[float, float] = (40.0, 120.0),
    ) -> Driver:
        """A driver drawn from a seed: preference uniform in ``±max_preference`` m, sway amplitude
        and wavelength (m) uniform in the given ranges, phase uniform."""
        rng = np.random.default_rng(seed)
        return Driver(
            preference=float(rng.uniform(-max_preference, max_preference)),
            sway_amplitude=float(rng.uniform(*sway_amplitude)),
            sway_wavelength=float(rng.uniform(*sway_wavelength)),
            sway_phase=float(rng.uniform(0.0, 2.0 * np.pi)),
        )

    def as_dict(self) -> dict[str, float]:
        return {
            "preference_m": self.preference,
            "sway_amplitude_m": self.sway_amplitude,
            "sway_wavelength_m": self.sway_wavelength,
            "sway_phase_rad": self.sway_phase,
        }


def swept_band(
    curvature: np.ndarray | float, params: VehicleParams
) -> tuple[np.ndarray, np.ndarray]:
    """Band swept by the car body when its rear axle drives a circle of signed ``curvature`` (1/m).

    Returns ``(shift, width)`` in metres: ``width`` of the band (the car's width on a straight)
    and ``shift``, how far the band's centre lies toward the OUTSIDE of the turn from the rear
    axle path, signed like a lateral offset (positive left, so negative in a left turn).
    The band spans radii ``R - w/2`` (inner side at the axle) to ``hypot(R + w/2, f)`` (outer
    front corner, ``f`` = body length ahead of the rear axle).
    """
    k = np.abs(np.asarray(curvature, dtype=np.float64))
    w = params.width
    f = params.length - params.rear_overhang
    u = 1.0 + k * w / 2.0
    # (hypot(R + w/2, f) - (R + w/2)) / 2 written without dividing by k.
    half_swing = f * f * k / (2.0 * (np.sqrt(u * u + (f * k) ** 2) + u))
    return -np.sign(curvature) * half_swing, w + 2.0 * half_swing


class AutopilotConfig:
    """Plain holder of the autopilot's tunables (see the module docstring for their meaning)."""

    def __init__(
        self,
        cruise_speed: float = 5.0,
        max_lateral_accel: float = 2.5,
        lookahead_min: float = 3.0,
        lookahead_time: float = 0.6,
        preview_s: float = 2.0,
        lane_margin: float = 0.15,
        curvature_smoothing: float = 2.0,
        speed_gain: float = 0.5,
        feed_forward: bool = True,
    ) -> None:
        self.cruise_speed = cruise_speed
        self.max_lateral_accel = max_lateral_accel
        self.lookahead_min = lookahead_min
        self.lookahead_time = lookahead_time
        self.preview_s = preview_s
        self.lane_margin = lane_margin
        self.curvature_smoothing = curvature_smoothing
        self.speed_gain = speed_gain
        self.feed_forward = feed_forward

    def as_dict(self) -> dict[str, float]:
        return dict(vars(self))


class SteeringNoise:
    """A seeded schedule of triangular steering perturbations (rad, positive LEFT) in time.

    Stretches alternate with quiet gaps, starting with a gap: each stretch lasts a duration
    uniform in ``duration_s`` (s) and peaks at ``sign * amplitude`` with ``amplitude`` uniform in
    ``amplitude_rad`` (rad) and the sign + or - with probability 1/2; each gap is exponential with
    mean ``mean_duration * (1 - share) / share``, so the long-run share of time perturbed is
    ``share``. ``noise(t)`` is the perturbation at time ``t`` (s since the drive's start),
    ``peak * (1 - |2 (t - t0) / d - 1|)`` inside a stretch ``[t0, t0 + d)``, else 0. The schedule
    is drawn lazily in time order from ``seed`` alone, so it is the same however it is queried.
    """

    #: How a perturbation reaches the wheels (module docstring): ``add`` to the autopilot's
    #: command, or ``drift``: replace the autopilot by its feed-forward during a stretch.
    MODES = ("add", "drift")

    def __init__(
        self,
        share: float,
        duration_s: tuple[float, float],
        amplitude_rad: tuple[float, float],
        seed: int | np.random.SeedSequence,
        mode: str = "add",
        band_m: tuple[float, float] | None = None,
    ) -> None:
        if mode not in self.MODES:
            raise ValueError(f"mode must be one of {', '.join(self.MODES)}")
        if band_m is not None and not band_m[0] < band_m[1]:
            raise ValueError("band_m must be (right, left) with right < left")
        if not 0.0 < share < 1.0:
            raise ValueError("share must be in (0, 1)")
        if not 0.0 < duration_s[0] <= duration_s[1]:
            raise ValueError("duration_s must be 0 < min <= max")
        if not 0.0 <= amplitude_rad[0] <= amplitude_rad[1]:
            raise ValueError("amplitude_rad must be 0 <= min <= max")
        self.share = float(share)
        self.duration_s = (float(duration_s[0]), float(duration_s[1]))
        self.amplitude_rad = (float(amplitude_rad[0]), float(amplitude_rad[1]))
        self.mode = mode
        self.band_m = None if band_m is None else (float(band_m[0]), float(band_m[1]))
        self.releases: list[tuple[float, float]] = []  # (stretch start s, release time s)
        self._released: dict[float, float] = {}  # stretch start s -> release time s
        self.mean_gap_s = 0.5 * sum(self.duration_s) * (1.0 - self.share) / self.share
        self._rng = np.random.default_rng(seed)
        self._starts: list[float] = []
        self._events: list[tuple[float, float, float]] = []  # (start s, duration s, peak rad)
        self._end = 0.0  # the schedule is drawn up to here (end of the last stretch)

    def _extend(self, t: float) -> None:
        while self._end <= t:
            start = self._end + float(self._rng.exponential(self.mean_gap_s))
            duration = float(self._rng.uniform(*self.duration_s))
            peak = float(self._rng.uniform(*self.amplitude_rad))
            peak = peak if self._rng.random() < 0.5 else -peak
            self._starts.append(start)
            self._events.append((start, duration, peak))
            self._end = start + duration

    def _event(self, t: float) -> tuple[float, float, float] | None:
        """The stretch (start s, duration s, peak rad) that holds time ``t`` (s), else None."""
        self._extend(t)
        i = bisect.bisect_right(self._starts, t) - 1
        if i < 0:
            return None
        event = self._events[i]
        return event if t < event[0] + event[1] else None

    def __call__(self, t: float) -> float:
        """The perturbation (rad, positive left) at time ``t`` (s)."""
        event = self._event(t)
        if event is None:
            return 0.0
        start, duration, peak = event
        u = (t - start) / duration
        return peak * max(1.0 - abs(2.0 * u - 1.0), 0.0)

    def active(self, t: float) -> bool:
        """Whether time ``t`` (s) lies strictly inside a stretch (where the ``drift`` mode
        switches the autopilot's feedback off) that the road guard has not released."""
        event = self._event(t)
        if event is None or t <= event[0]:
            return False
        return t < self._released.get(event[0], math.inf)

    def guard(self, t: float, box_right: float, box_left: float) -> None:
        """The road guard of mode ``drift``: when the car box's lateral extremes ``box_right``,
        ``box_left`` (m from the lane centre, positive left) leave ``band_m`` during a stretch,
        the stretch is released at ``t`` (s): the autopilot steers for the rest of it."""
        if self.band_m is None or not self.active(t):
            return
        if box_right < self.band_m[0] or box_left > self.band_m[1]:
            start = self._event(t)[0]
            self._released[start] = float(t)
            self.releases.append((start, float(t)))

    def executed(self, clean: float, feed_forward: float, t: float) -> float:
        """The steering (rad, before the clamp) the car executes at time ``t`` (s) when the
        autopilot commands ``clean`` and its path's feed-forward is ``feed_forward`` (rad)."""
        if self.mode == "add":
            return clean + self(t)
        return feed_forward + self(t) if self.active(t) else clean

    def events(self, until: float) -> np.ndarray:
        """(M, 3) stretches starting before ``until`` (s): start s, duration s, peak rad."""
        self._extend(until)
        return np.asarray([e for e in self._events if e[0] < until], np.float64).reshape(-1, 3)

    def as_dict(self) -> dict[str, object]:
        return {
            "share": self.share,
            "duration_s": list(self.duration_s),
            "amplitude_rad": list(self.amplitude_rad),
            "shape": "triangular, added to the autopilot's steering"
            if self.mode == "add"
            else "triangular, added to the path's feed-forward steering; the autopilot's "
            "feedback is off during a stretch (mode drift)",
            **({"mode": self.mode} if self.mode != "add" else {}),
            **({"band_m": list(self.band_m)} if self.band_m is not None else {}),
        }


def _smooth(values: np.ndarray, s: np.ndarray, half_width: float, closed: bool) -> np.ndarray:
    """Moving average of ``values`` sampled at arc lengths ``s`` over ``±half_width`` metres."""
    if half_width <= 0 or len(values) < 3:
        return values.copy()
    step = float(np.median(np.diff(s)))
    n = max(1, round(half_width / max(step, 1e-6)))
    kernel = np.ones(2 * n + 1) / (2 * n + 1)
    padded = np.pad(values, n, mode="wrap" if closed else "edge")
    return np.convolve(padded, kernel, mode="valid")


@dataclass
class DriverPath:
    """The rear-axle path a driver follows: route samples shifted by ``axle_offset`` (m, left).

    ``body_offset`` (N,) is the wanted offset of the body centre, after the lane limits;
    ``points`` (N, 2) the rear-axle path xy; ``max_speed`` (N,) the speed limit from curvature;
    ``driver`` the driver as used (on a closed route its sway wavelength is rounded to a whole
    number of periods per lap).
    """

    route: RouteLike
    body_offset: np.ndarray
    axle_offset: np.ndarray
    points: np.ndarray
    max_speed: np.ndarray
    curvature: np.ndarray = field(repr=False)
    heading: np.ndarray = field(repr=False, default=None)  # (N,) rad, of the rear-axle path
    path_curvature: np.ndarray = field(repr=False, default=None)  # (N,) 1/m, of the rear-axle path
    driver: Driver | None = None
    _ext: dict = field(repr=False, default_factory=dict)
    _table: tuple | None = field(repr=False, default=None)

    @staticmethod
    def build(
        route: RouteLike,
        driver: Driver,
        lane_width: float,
        params: VehicleParams,
        config: AutopilotConfig,
    ) -> DriverPath:
        s = np.asarray(route.s, dtype=np.float64)
        if route.closed and driver.sway_amplitude:
            # A whole number of sway periods per lap, so the path has no step at the seam.
            laps = max(1, round(route.length / driver.sway_wavelength))
            driver = replace(driver, sway_wavelength=route.length / laps)
        kappa = _smooth(
            np.asarray(route.curvature, dtype=np.float64),
            s,
            config.curvature_smoothing,
            route.closed,
        )
        shift, band = swept_band(kappa, params)
        room = np.maximum((lane_width - band) / 2.0 - config.lane_margin, 0.0)
        # Narrow the room early and widen it late (moving minimum over +-2 car lengths, then a
        # moving mean over +-1): never wider than the raw room, and the body offset changes
        # gently enough to be tracked.
        room = _smooth(
            _moving_min(room, s, 2.0 * params.length, route.closed), s, params.length, route.closed
        )
        body = np.clip(driver.offset(s), -room, room)
        axle = body - shift
        heading = np.asarray(route.heading, dtype=np.float64)
        normal = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
        points = np.asarray(route.points, dtype=np.float64) + axle[:, None] * normal
        path_heading, path_kappa = _heading_curvature(points, route.closed)
        path_kappa = _smooth(path_kappa, s, config.curvature_smoothing / 2.0, route.closed)
        # Radius of the body path: the lane centre radius minus the offset toward the centre.
        k_abs = np.abs(kappa)
        radius = np.where(
            k_abs > 1e-6, 1.0 / np.maximum(k_abs, 1e-9) - np.sign(kappa) * body, np.inf
        )
        vmax = np.minimum(
            config.cruise_speed, np.sqrt(config.max_lateral_accel * np.maximum(radius, 1e-3))
        )
        return DriverPath(
            route, body, axle, points, vmax, kappa, path_heading, path_kappa, driver=driver
        )

    def interp(self, values: np.ndarray, s: float | np.ndarray) -> np.ndarray:
        """Linear interpolation of per-sample ``values`` ((N,) or (N, C)) at arc length(s) ``s``
        (m); wraps around a closed route, clamps on an open one."""
        key = id(values)
        cached = self._ext.get(key)
        if cached is None or cached[0] is not values:
            rs = np.asarray(self.route.s, dtype=np.float64)
            vals = np.asarray(values, dtype=np.float64)
            if self.route.closed:
                rs = np.append(rs, self.route.length)
                vals = np.concatenate([vals, vals[:1]], axis=0)
            cached = (values, rs, vals.reshape(len(rs), -1).T.copy())
            self._ext[key] = cached
        _, rs, cols = cached
        s = np.asarray(s, dtype=np.float64)
        s = np.mod(s, self.route.length) if self.route.closed else np.clip(s, rs[0], rs[-1])
        out = [np.interp(s, rs, c) for c in cols]
        return out[0] if np.ndim(values) == 1 else np.stack(out, axis=-1)

    #: Spacing (m) of the uniform lookup table used by the controller.
    TABLE_STEP = 0.05

    def _build_table(self) -> None:
        route = self.route
        length = float(route.length) if route.closed else float(route.s[-1])
        n = max(math.ceil(length / self.TABLE_STEP), 2)
        step = length / n if route.closed else length / (n - 1)
        grid = np.arange(n + 1 if route.closed else n) * step
        rh = np.asarray(route.heading, dtype=np.float64)
        cols = np.column_stack(
            [
                self.interp(self.points, grid),
                self.interp_unit(self.heading, grid),
                self.interp(self.path_curvature, grid),
                self.interp(self.max_speed, grid),
                self.interp(np.asarray(route.points, dtype=np.float64), grid),
                self.interp_unit(rh, grid),
            ]
        )
        self._table = (step, len(grid), cols, [tuple(row) for row in cols.tolist()])

    def sample(self, s: float) -> tuple[float, ...]:
        """Fast scalar lookup at route arc length ``s`` (m): (path x, path y, path cos heading,
        path sin heading, path curvature, max speed, lane-centre x, y, cos heading, sin heading);
        headings as unit-vector components (not renormalised; close to unit)."""
        if getattr(self, "_table", None) is None:
            self._build_table()
        step, n, _, rows = self._table
        u = s / step
        if self.route.closed:
            u %= n - 1
        else:
            u = min(max(u, 0.0), n - 1.000001)
        i = int(u)
        f = u - i
        a, b = rows[i], rows[i + 1]
        return tuple(x + f * (y - x) for x, y in zip(a, b))

    def sample_column(self, column: int, s: np.ndarray) -> np.ndarray:
        """Vectorised lookup of one column of :meth:`sample` at arc lengths ``s`` (m)."""
        if getattr(self, "_table", None) is None:
            self._build_table()
        step, n, cols, _ = self._table
        u = np.asarray(s, dtype=np.float64) / step
        u = np.mod(u, n - 1) if self.route.closed else np.clip(u, 0.0, n - 1.000001)
        i = u.astype(np.int64)
        f = u - i
        return cols[i, column] * (1.0 - f) + cols[i + 1, column] * f

    def track(self, x: float, y: float, s_guess: float, iterations: int = 3) -> tuple[float, float]:
        """Project the point (x, y) on the route near ``s_guess`` (m) by Gauss-Newton along the
        lane centre: returns (s unwrapped, lateral m positive left). Cheap; for small moves."""
        s = s_guess
        lateral = 0.0
        for _ in range(iterations):
            r = self.sample(s)
            cx, cy, tx, ty = r[6], r[7], r[8], r[9]
            norm = math.hypot(tx, ty)
            tx, ty = tx / norm, ty / norm
            along = (x - cx) * tx + (y - cy) * ty
            lateral = tx * (y - cy) - ty * (x - cx)
            s += along
            if abs(along) < 1e-6:
                break
        return s, lateral

    def interp_unit(self, angles: np.ndarray, s: np.ndarray) -> np.ndarray:
        """(M, 2) interpolated unit-vector components (cos, sin) of ``angles`` at ``s``."""
        return self.interp(np.stack([np.cos(angles), np.sin(angles)], axis=1), s)

    def point_at(self, s: float) -> np.ndarray:
        """Rear-axle path xy (2,) at route arc length ``s`` (m)."""
        return self.interp(self.points, s)


def _moving_min(values: np.ndarray, s: np.ndarray, half_width: float, closed: bool) -> np.ndarray:
    """Moving minimum of ``values`` (sampled at arc lengths ``s``) over ``±half_width`` m."""
    from scipy.ndimage import minimum_filter1d

    step = float(np.median(np.diff(s)))
    n = max(1, round(half_width / max(step, 1e-6)))
    return minimum_filter1d(values, 2 * n + 1, mode="wrap" if closed else "nearest")


def _heading_curvature(points: np.ndarray, closed: bool) -> tuple[np.ndarray, np.ndarray]:
    """Heading (rad) and curvature (1/m) of a polyline (N, 2) by central differences."""
    if closed:
        ext = np.vstack([points[-1:], points, points[:1]])
    else:
        ext = np.vstack([2 * points[:1] - points[1:2], points, 2 * points[-1:] - points[-2:-1]])
    d = np.diff(ext, axis=0)
    seg_heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    seg_len = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
    heading = 0.5 * (seg_heading[:-1] + seg_heading[1:])
    kappa = (seg_heading[1:] - seg_heading[:-1]) / (0.5 * (seg_len[:-1] + seg_len[1:]))
    return np.mod(heading + np.pi, 2 * np.pi) - np.pi, kappa


def project_local(
    route: RouteLike, xy: np.ndarray, s_guess: float, window: float = 8.0
) -> tuple[float, float]:
    """Project a point onto the route near ``s_guess`` (m): returns ``(s, lateral)``, lateral in
    metres positive LEFT of the route direction. Searches ``±window`` m of arc length only, so a
    route that crosses itself (a loop through one intersection twice) is projected unambiguously.
    On a closed route ``s`` is unwrapped to lie within half a loop of ``s_guess``."""
    rs = np.asarray(route.s, dtype=np.float64)
    pts = np.asarray(route.points, dtype=np.float64)
    n = len(rs)
    if route.closed:
        lap, s_mod = divmod(s_guess, route.length)
        c = int(np.searchsorted(rs, s_mod))
        w = int(np.searchsorted(rs, min(window, route.length / 2))) + 1
        ext = np.arange(c - w, c + w + 1)
        idx = np.mod(ext, n)
        seg_s = rs[idx] + np.floor_divide(ext, n) * route.length + lap * route.length
    else:
        c = int(np.searchsorted(rs, s_guess))
        lo = int(np.searchsorted(rs, s_guess - window))
        hi = int(np.searchsorted(rs, s_guess + window))
        idx = np.arange(max(min(lo, c) - 1, 0), min(max(hi, c) + 2, n))
        seg_s = rs[idx]
    a, b = pts[idx[:-1]], pts[idx[1:]]
    d = b - a
    dd = np.maximum(np.einsum("ij,ij->i", d, d), 1e-12)
    t = np.clip(np.einsum("ij,ij->i", xy - a, d) / dd, 0.0, 1.0)
    foot = a + t[:, None] * d
    rel = xy - foot
    dist2 = np.einsum("ij,ij->i", rel, rel)
    j = int(np.argmin(dist2))
    s = float(seg_s[j] + t[j] * (seg_s[j + 1] - seg_s[j]))
    if route.closed:
        s = s_guess + math.remainder(s - s_guess, route.length)
    side = d[j, 0] * rel[j, 1] - d[j, 1] * rel[j, 0]
    return s, float(math.copysign(math.sqrt(dist2[j]), side))


class Autopilot:
    """Steers a :class:`Bicycle` along a :class:`DriverPath`; one verb: :meth:`control`."""

    def __init__(
        self,
        path: DriverPath,
        params: VehicleParams | None = None,
        config: AutopilotConfig | None = None,
    ) -> None:
        self.path = path
        self.params = params or VehicleParams()
        self.config = config or AutopilotConfig()
        self.bicycle = Bicycle(self.params)

    def lookahead(self, speed: float) -> float:
        """Pure-pursuit lookahead distance (m) at ``speed`` (m/s)."""
        return max(self.config.lookahead_min, self.config.lookahead_time * speed)

    def wanted_speed(self, s: float, speed: float) -> float:
        """Speed (m/s) for route arc length ``s``: the lowest curvature limit over the preview."""
        horizon = self.config.preview_s * max(speed, self.config.cruise_speed) + 2.0
        probe = s + np.linspace(0.0, horizon, 16)
        return float(np.min(self.path.sample_column(5, probe)))

    @staticmethod
    def _pursuit_curvature(
        x: float, y: float, cos_yaw: float, sin_yaw: float, gx: float, gy: float
    ) -> float:
        """Pure-pursuit curvature 2 sin(alpha) / d = 2 left / d^2 (1/m) from pose to goal."""
        dx, dy = gx - x, gy - y
        fwd, left = cos_yaw * dx + sin_yaw * dy, -sin_yaw * dx + cos_yaw * dy
        return 2.0 * left / max(fwd * fwd + left * left, 1e-6)

    def feed_forward(self, s: float) -> float:
        """Steering (rad, positive left, clamped) of the path's own curvature at route arc length
        ``s`` (m): what the autopilot commands when the car is exactly on its path."""
        kappa = self.path.sample(s)[4]
        return self.bicycle.clamp_steering(math.atan(self.params.wheelbase * kappa))

    def control(self, state: VehicleState, s: float) -> tuple[float, float]:
        """(steering rad, throttle [0, 1]) for the car at ``state`` whose projection on the
        route is at arc length ``s`` (m).

        Curvature = pure pursuit from the car, corrected by a feed-forward term: the path's own
        curvature minus what pure pursuit would command from the path point itself. On the path
        the car therefore follows the path's curvature exactly (no corner cutting where the
        curvature changes); off the path the pure-pursuit term pulls it back.
        """
        ld = self.lookahead(state.speed)
        goal = self.path.sample(s + ld)
        gx, gy = goal[0], goal[1]
        kappa = self._pursuit_curvature(
            state.x, state.y, math.cos(state.yaw), math.sin(state.yaw), gx, gy
        )
        if self.config.feed_forward:
            here = self.path.sample(s)
            norm = math.hypot(here[2], here[3])
            kappa += here[4] - self._pursuit_curvature(
                here[0], here[1], here[2] / norm, here[3] / norm, gx, gy
            )
        steering = self.bicycle.clamp_steering(math.atan(self.params.wheelbase * kappa))
        v_want = self.wanted_speed(s, state.speed)
        throttle = self.params.throttle_for_speed(
            v_want + self.config.speed_gain * (v_want - state.speed) * self.params.speed_tau
        )
        return steering, throttle


@dataclass
class DriveLog:
    """A simulated drive sampled at the frames: arrays of shape (N,) each.

    ``time`` s; ``x``, ``y`` rear-axle position m; ``yaw`` rad; ``speed`` m/s; ``steering``
    rad (the angle applied over the interval that follows the frame; positive left);
    ``route_s`` arc length of the rear axle's projection on the route m (unwrapped: it grows past
    ``route.length`` on a closed loop); ``lateral`` rear-axle offset from the lane centre m
    (positive left). With noise injection (else None): ``autopilot_steering`` the autopilot's
    clean command rad (positive left) and ``perturbation`` the perturbation rad added to it;
    ``steering`` is then the executed ``clamp(autopilot_steering + perturbation)``.
    """

    time: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    steering: np.ndarray
    route_s: np.ndarray
    lateral: np.ndarray
    autopilot_steering: np.ndarray | None = None
    perturbation: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.time)

    def state(self, k: int) -> VehicleState:
        return VehicleState(
            float(self.x[k]), float(self.y[k]), float(self.yaw[k]), float(self.speed[k])
        )

    def world_from_vehicle(self) -> np.ndarray:
        """(N, 4, 4) world_from_vehicle poses (rear axle on the ground, z = 0)."""
        n = len(self)
        out = np.tile(np.eye(4), (n, 1, 1))
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s, s, c
        out[:, 0, 3], out[:, 1, 3] = self.x, self.y
        return out


def start_state(path: DriverPath, s0: float, speed: float) -> VehicleState:
    """The car on its path at route arc length ``s0`` (m), aligned with the path, at ``speed``."""
    r = path.sample(s0)
    return VehicleState(float(r[0]), float(r[1]), math.atan2(r[3], r[2]), speed)


def simulate_drive(
    autopilot: Autopilot,
    start: VehicleState,
    s0: float,
    fps: float,
    n_frames: int | None = None,
    distance: float | None = None,
    control_hz: float = 60.0,
    noise: SteeringNoise | None = None,
) -> DriveLog:
    """Drive from ``start`` (projected on the route at about ``s0`` m) and sample every frame.

    Runs ``n_frames`` frames at ``fps``, or until the route progress reaches ``s0 + distance``
    metres (whichever is given; with both, the first reached; an open route also ends
    ``lookahead`` metres before its end). Control runs at ``ceil(control_hz / fps) * fps`` Hz so
    that frames fall on control steps. Deterministic.

    ``noise``: a :class:`SteeringNoise`; at every control step the car executes
    ``clamp(noise.executed(autopilot, feed-forward, t))`` (``t`` the step's time, s: the
    autopilot plus the perturbation in mode ``add``; in mode ``drift`` the path's feed-forward
    plus the perturbation inside a stretch) and the log records the clean command and the
    perturbation (mode add: the one added; drift: executed - clean) at each frame beside the
    executed steering. Without it the drive is exactly the noise-free one.
    """
    if n_frames is None and distance is None:
        raise ValueError("give n_frames or distance")
    route = autopilot.path.route
    substeps = max(1, math.ceil(control_hz / fps - 1e-9))
    dt = 1.0 / (fps * substeps)
    end_s = s0 + distance if distance is not None else math.inf
    if not route.closed:
        end_s = min(end_s, route.length - autopilot.lookahead(autopilot.config.cruise_speed) - 0.5)
    cols: dict[str, list[float]] = {
        k: [] for k in ("time", "x", "y", "yaw", "speed", "steering", "route_s", "lateral")
    }
    clean: list[float] = []
    added: list[float] = []
    state = start
    s, lateral = project_local(route, np.array([state.x, state.y]), s0)
    k = 0
    while (n_frames is None or k < n_frames) and s < end_s:
        steering, throttle = autopilot.control(state, s)
        if noise is not None:
            clean.append(steering)
            steering = _perturbed(autopilot, noise, steering, state, s, lateral, k / fps)
            if noise.mode == "add":  # as logged before the drift mode existed
                added.append(noise(k / fps))
            else:
                added.append(steering - clean[-1] if noise.active(k / fps) else 0.0)
        for name, value in (
            ("time", k / fps),
            ("x", state.x),
            ("y", state.y),
            ("yaw", state.yaw),
            ("speed", state.speed),
            ("steering", steering),
            ("route_s", s),
            ("lateral", lateral),
        ):
            cols[name].append(value)
        for sub in range(substeps):
            if sub:
                steering, throttle = autopilot.control(state, s)
                if noise is not None:
                    steering = _perturbed(
                        autopilot, noise, steering, state, s, lateral, k / fps + sub * dt
                    )
            state = autopilot.bicycle.step(state, steering, throttle, dt)
            s, lateral = autopilot.path.track(state.x, state.y, s)
        k += 1
    log = DriveLog(**{name: np.asarray(v, dtype=np.float64) for name, v in cols.items()})
    if noise is not None:
        log.autopilot_steering = np.asarray(clean, dtype=np.float64)
        log.perturbation = np.asarray(added, dtype=np.float64)
    return log


def box_lateral(
    params: VehicleParams, lateral: float, cos_rel: float, sin_rel: float
) -> tuple[float, float]:
    """Lateral extremes (right, left) in m from the lane centre (positive left) of the car box
    whose rear axle sits ``lateral`` m left of the lane centre with heading ``(cos_rel, sin_rel)``
    relative to the lane (unit vector)."""
    ahead, behind = params.length - params.rear_overhang, -params.rear_overhang
    half = params.width / 2.0
    ys = [lateral + a * sin_rel + b * half * cos_rel for a in (ahead, behind) for b in (-1, 1)]
    return min(ys), max(ys)


def _perturbed(
    autopilot: Autopilot,
    noise: SteeringNoise,
    clean: float,
    state: VehicleState,
    s: float,
    lateral: float,
    t: float,
) -> float:
    """The clamped steering (rad) the car executes at time ``t`` (s) in ``state``, route arc
    length ``s`` (m), ``lateral`` m left of the lane centre, when the autopilot commands
    ``clean`` (rad) under ``noise`` (the road guard of mode ``drift`` is checked first)."""
    if noise.mode == "add":  # the feed-forward is not needed (and not computed) then
        return autopilot.bicycle.clamp_steering(clean + noise(t))
    if noise.band_m is not None and noise.active(t):
        lane = autopilot.path.sample(s)
        norm = math.hypot(lane[8], lane[9])
        c, d = math.cos(state.yaw), math.sin(state.yaw)
        tx, ty = lane[8] / norm, lane[9] / norm
        noise.guard(t, *box_lateral(autopilot.params, lateral, c * tx + d * ty, d * tx - c * ty))
    return autopilot.bicycle.clamp_steering(noise.executed(clean, autopilot.feed_forward(s), t))
