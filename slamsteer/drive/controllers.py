"""What drives the car: the controller protocols, the reference controllers and the loader.

Two kinds of controller step the loop (:mod:`slamsteer.drive.loop`):

- an image controller (:class:`Controller`, the interface of
  ``slamsteer.learn.controller.Controller``): ``predict(images uint8 (B, 128, 128, 3),
  commands int (B,)) -> dy (B,) metres`` and ``steering(images, commands) -> (B,) rad``
  (positive LEFT), ``alpha`` the dy -> steering gain (``δ = atan(alpha dy)``), ``target``
  'dy' or 'steering_rad'. The loop calls ``predict`` once per step and steers
  ``atan(alpha dy)`` (for the oracle ``predict`` gives ``tan(δ)/alpha``, so that is its δ);
- a state controller (:class:`StateController`, ``needs_images = False``): the references,
  which read the car's true pose and the episode's route and never see an image.

References (``REFERENCES``): ``pure-pursuit`` on the true lane centre (the upper bound),
``zero`` steering (the lower bound), ``route-autopilot`` (the recording autopilot itself: pure
pursuit with curvature feed-forward on the driver path of a driver with no lateral preference),
``label-law`` (the labels' definition on the true pose: a network that predicted its labels
exactly).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from slamsteer.errors import UserError
from slamsteer.sim.vehicle import VehicleParams, VehicleState

#: The default dy -> steering gain of the references' reported dy: the labels' default
#: alpha = wheelbase / dx^2 (2.7 m / (3 m)^2).
DEFAULT_ALPHA = 2.7 / 3.0**2


@runtime_checkable
class Controller(Protocol):
    """An image controller (the shared learn/drive interface; see the module docstring)."""

    target: str
    alpha: float

    def predict(self, images: np.ndarray, commands: np.ndarray) -> np.ndarray: ...

    def steering(self, images: np.ndarray, commands: np.ndarray) -> np.ndarray: ...


@dataclass
class StepInput:
    """What a state controller sees at one control step of B episodes: ``episodes`` (B,),
    ``states`` (B,) :class:`VehicleState` (rear axle), ``route_s`` (B,) arc length (m) of the
    rear axle's projection on each episode's route, ``commands`` (B,) int, ``steps`` (B,) int
    the control step of each episode (0 = its first; None when the caller does not know, e.g. a
    replay of a log: a controller with per-episode memory then keys on the episode object)."""

    episodes: list
    states: list[VehicleState]
    route_s: np.ndarray
    commands: np.ndarray
    steps: np.ndarray | None = None


class StateController(Protocol):
    name: str
    needs_images: bool
    alpha: float

    def act(self, step: StepInput) -> np.ndarray:
        """(B,) steering rad, positive left."""
        ...


def _pursuit_curvature(state: VehicleState, gx: float, gy: float) -> float:
    """Pure-pursuit curvature (1/m) from the rear axle to the goal: 2 left / d^2."""
    dx, dy = gx - state.x, gy - state.y
    c, s = math.cos(state.yaw), math.sin(state.yaw)
    fwd, left = c * dx + s * dy, -s * dx + c * dy
    return 2.0 * left / max(fwd * fwd + left * left, 1e-6)


class PurePursuit:
    """Pure pursuit (Coulter 1992) of the rear axle on the TRUE lane centre of the episode's
    route, lookahead ``max(lookahead_min, lookahead_time * speed)`` m, with the autopilot's
    curvature feed-forward (``feed_forward``: the path's curvature minus what pure pursuit
    commands from the path point itself, so it does not cut corners where the curvature
    changes). The upper bound.

    ``swing_out``: in a turn the box sweeps a band wider than the car, toward the outside (the
    outer front corner swings out), so the rear axle pursues the lane centre shifted toward the
    inside of the turn by half the swing-out (:func:`slamsteer.sim.autopilot.swept_band` of the
    lane curvature smoothed over ``±smoothing_m``; the autopilot's
    :class:`~slamsteer.sim.autopilot.DriverPath` of a driver with no lateral preference): the
    swept band stays centred on the lane. Without it, town2's tightest junction turns
    (lane-centre radius 3.8-4.6 m at nodes s, t, u, v) put a box corner into the other lane on
    25 of its 340 episodes."""

    name = "pure-pursuit"
    needs_images = False

    def __init__(
        self,
        params: VehicleParams | None = None,
        lookahead_min: float = 3.0,
        lookahead_time: float = 0.6,
        alpha: float = DEFAULT_ALPHA,
        feed_forward: bool = True,
        swing_out: bool = True,
        smoothing_m: float = 2.0,
    ) -> None:
        self.params = params or VehicleParams()
        self.feed_forward = feed_forward
        self.lookahead_min = lookahead_min
        self.lookahead_time = lookahead_time
        self.alpha = alpha
        self.swing_out = swing_out
        self.smoothing_m = smoothing_m
        self._paths: dict[int, tuple] = {}

    def _path(self, route) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(s (N,) m, rear-axle path xy (N, 2) m, its heading (N,) rad and curvature (N,) 1/m)
        of ``route``, cached per route."""
        hit = self._paths.get(id(route))
        if hit is not None and hit[0] is route:
            return hit[1]
        s = np.asarray(route.s, np.float64)
        if self.swing_out:
            from slamsteer.sim.autopilot import AutopilotConfig, Driver, DriverPath

            cfg = AutopilotConfig(curvature_smoothing=self.smoothing_m)
            # a driver with no preference wants the body on the lane centre: the lane width
            # only limits a non-zero preference, so any width gives the same path
            path = DriverPath.build(route, Driver(), 3.5, self.params, cfg)
            out = (s, path.points, path.heading, path.path_curvature)
        else:
            out = (s, np.asarray(route.points), np.asarray(route.heading), route.curvature)
        self._paths[id(route)] = (route, out)
        return out

    def act(self, step: StepInput) -> np.ndarray:
        out = np.empty(len(step.states))
        for b, (ep, st, s) in enumerate(zip(step.episodes, step.states, step.route_s)):
            ld = max(self.lookahead_min, self.lookahead_time * st.speed)
            rs, points, heading, curvature = self._path(ep.route)
            q = min(s + ld, ep.route.length)
            gx = float(np.interp(q, rs, points[:, 0]))
            gy = float(np.interp(q, rs, points[:, 1]))
            kappa = _pursuit_curvature(st, gx, gy)
            if self.feed_forward:
                # the path's own curvature minus what pure pursuit commands from the path point
                # itself: no corner cutting where the curvature changes (as the autopilot)
                px = float(np.interp(s, rs, points[:, 0]))
                py = float(np.interp(s, rs, points[:, 1]))
                i = min(int(np.searchsorted(rs, s)), len(rs) - 1)
                here = VehicleState(px, py, float(heading[i]))
                kappa += float(np.interp(s, rs, curvature)) - _pursuit_curvature(here, gx, gy)
            out[b] = math.atan(self.params.wheelbase * kappa)
        return out


class Zero:
    """Zero steering: the car drives straight on. The lower bound."""

    name = "zero"
    needs_images = False

    def __init__(self, alpha: float = DEFAULT_ALPHA) -> None:
        self.alpha = alpha

    def act(self, step: StepInput) -> np.ndarray:
        return np.zeros(len(step.states))


class RouteAutopilot:
    """The recording autopilot (:class:`slamsteer.sim.autopilot.Autopilot`) steering along the
    episode's route with a driver of no lateral preference; its throttle is not used (the loop
    holds the episode's fixed throttle)."""

    name = "route-autopilot"
    needs_images = False

    def __init__(
        self, lane_width: float, params: VehicleParams | None = None, alpha: float = DEFAULT_ALPHA
    ) -> None:
        self.params = params or VehicleParams()
        self.lane_width = lane_width
        self.alpha = alpha
        self._autopilots: dict[int, tuple] = {}  # id(route) -> (route, its Autopilot)

    def _autopilot(self, episode):
        from slamsteer.sim.autopilot import Autopilot, AutopilotConfig, Driver, DriverPath

        hit = self._autopilots.get(id(episode.route))
        if hit is not None and hit[0] is episode.route:
            return hit[1]
        cfg = AutopilotConfig()
        path = DriverPath.build(episode.route, Driver(), self.lane_width, self.params, cfg)
        ap = Autopilot(path, self.params, cfg)
        self._autopilots[id(episode.route)] = (episode.route, ap)
        return ap

    def act(self, step: StepInput) -> np.ndarray:
        out = np.empty(len(step.states))
        for b, (ep, st, s) in enumerate(zip(step.episodes, step.states, step.route_s)):
            out[b] = self._autopilot(ep).control(st, float(s))[0]
        return out


class LabelLaw:
    """The labels' own definition applied to the car's TRUE pose: what a network that predicted
    its labels exactly would steer (the upper bound of a learned model, as pure pursuit is the
    upper bound of steering). The labels' rule (:mod:`slamsteer.labels.label`,
    ``frame="motion"``): x' = the chord from the rear axle's position ``dx_m`` of driven path
    behind to its position now (before the episode's start the car is taken to have come along
    its start heading), target = the reference ``dx_m`` ahead of the reference point closest to
    the car, ``dy`` = the target's lateral offset in that frame (m, positive left), and
    ``δ = atan(alpha dy)``. The reference is the lane centre of the episode's route (a centred
    reference run). ``frame="heading"`` takes x' along the car's heading instead (what the
    image shows), which drops the chord's curvature term: the law then steers half the
    curvature on a circle (for diagnosis). ``dy`` of the last call is kept in ``last_dy``."""

    name = "label-law"
    needs_images = False

    def __init__(
        self, dx_m: float = 3.0, alpha: float = DEFAULT_ALPHA, frame: str = "motion"
    ) -> None:
        if frame not in ("motion", "heading"):
            raise ValueError(f"frame {frame!r}: 'motion' or 'heading'")
        self.dx_m = dx_m
        self.alpha = alpha
        self.frame = frame
        # per episode, by id: (the episode, its start yaw, driven positions (2,), path lengths)
        self._tracks: dict[int, tuple[object, float, list, list]] = {}
        self.last_dy = np.zeros(0)

    def _behind(self, episode, st: VehicleState, first: bool) -> np.ndarray:
        """The rear axle's position ``dx_m`` of driven path behind the current one (m). The
        ``first`` step of an episode, a new episode or a new object that reuses a freed one's id
        starts a new track."""
        track = self._tracks.get(id(episode))
        if first or track is None or track[0] is not episode:
            track = self._tracks[id(episode)] = (episode, st.yaw, [], [])
        _, yaw0, pts, dist = track
        here = np.array([st.x, st.y])
        d = dist[-1] + float(np.linalg.norm(here - pts[-1])) if pts else 0.0
        pts.append(here)
        dist.append(d)
        want = d - self.dx_m
        if want <= 0.0:  # before the start: straight back along the start heading
            first = pts[0]
            return first + want * np.array([math.cos(yaw0), math.sin(yaw0)])
        i = int(np.searchsorted(dist, want))
        t = (want - dist[i - 1]) / max(dist[i] - dist[i - 1], 1e-12)
        return pts[i - 1] + t * (pts[i] - pts[i - 1])

    def act(self, step: StepInput) -> np.ndarray:
        out = np.empty(len(step.states))
        dys = np.empty(len(step.states))
        for b, (ep, st, s) in enumerate(zip(step.episodes, step.states, step.route_s)):
            here = np.array([st.x, st.y])
            behind = self._behind(ep, st, step.steps is not None and step.steps[b] == 0)
            if self.frame == "motion" and np.linalg.norm(here - behind) > 1e-6:
                xd = (here - behind) / np.linalg.norm(here - behind)
            else:
                xd = np.array([math.cos(st.yaw), math.sin(st.yaw)])
            route = ep.route
            q = min(float(s) + self.dx_m, route.length)
            target = np.array(
                [
                    np.interp(q, route.s, route.points[:, 0]),
                    np.interp(q, route.s, route.points[:, 1]),
                ]
            )
            v = target - here
            dys[b] = -xd[1] * v[0] + xd[0] * v[1]
            out[b] = math.atan(self.alpha * dys[b])
        self.last_dy = dys
        return out


#: Names of the reference controllers.
REFERENCES = ("pure-pursuit", "zero", "route-autopilot", "label-law")


def reference_controller(name: str, lane_width: float, params: VehicleParams | None = None):
    """A reference controller by name (see ``REFERENCES``)."""
    if name == "pure-pursuit":
        return PurePursuit(params)
    if name == "zero":
        return Zero()
    if name == "route-autopilot":
        return RouteAutopilot(lane_width, params)
    if name == "label-law":
        return LabelLaw()
    raise UserError(f"unknown controller {name!r}; one of {', '.join(REFERENCES)} or a checkpoint")


def load_controller(spec: str, lane_width: float = 3.5, params: VehicleParams | None = None):
    """A reference by name, or a checkpoint of ``slamsteer train`` loaded through
    ``slamsteer.learn.controller.Controller.load`` (imported here, lazily). Raises a one-line
    :class:`UserError` for an unknown name, a missing file or module, or a bad checkpoint."""
    if spec in REFERENCES:
        return reference_controller(spec, lane_width, params)
    path = Path(spec)
    if not path.exists():
        raise UserError(
            f"controller {spec!r}: no such checkpoint file; give a checkpoint of 'slamsteer "
            f"train' or one of {', '.join(REFERENCES)}"
        )
    try:
        from slamsteer.learn.controller import Controller as LearnedController
    except ImportError as exc:
        raise UserError(
            f"controller {spec}: cannot load checkpoints, slamsteer.learn.controller is not "
            f"available ({exc})"
        ) from None
    controller = LearnedController.load(path)
    return controller


def controller_name(controller, spec: str | None = None) -> str:
    """A short name for reports: the reference's name or the checkpoint path."""
    return getattr(controller, "name", None) or spec or type(controller).__name__


def needs_images(controller) -> bool:
    return bool(getattr(controller, "needs_images", True))
