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
pursuit with curvature feed-forward on the driver path of a driver with no lateral preference).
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
    rear axle's projection on each episode's route, ``commands`` (B,) int."""

    episodes: list
    states: list[VehicleState]
    route_s: np.ndarray
    commands: np.ndarray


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
    curvature feed-forward (``feed_forward``: the lane's curvature minus what pure pursuit
    commands from the lane point itself, so it does not cut corners where the curvature
    changes). The upper bound. In town2's tightest junction turns (lane-centre radius ~4.6 m
    at nodes v and u) the box still puts 2-7 % of itself outside the own-lane band on ~20 % of
    those episodes' steps (the autopilot, which shifts the rear axle by the body's swing-out,
    stays in); town2 pooled in-lane 0.989."""

    name = "pure-pursuit"
    needs_images = False

    def __init__(
        self,
        params: VehicleParams | None = None,
        lookahead_min: float = 3.0,
        lookahead_time: float = 0.6,
        alpha: float = DEFAULT_ALPHA,
        feed_forward: bool = True,
    ) -> None:
        self.params = params or VehicleParams()
        self.feed_forward = feed_forward
        self.lookahead_min = lookahead_min
        self.lookahead_time = lookahead_time
        self.alpha = alpha

    def act(self, step: StepInput) -> np.ndarray:
        out = np.empty(len(step.states))
        for b, (ep, st, s) in enumerate(zip(step.episodes, step.states, step.route_s)):
            ld = max(self.lookahead_min, self.lookahead_time * st.speed)
            route = ep.route
            q = min(s + ld, route.length)
            gx = float(np.interp(q, route.s, route.points[:, 0]))
            gy = float(np.interp(q, route.s, route.points[:, 1]))
            kappa = _pursuit_curvature(st, gx, gy)
            if self.feed_forward:
                # the lane's own curvature minus what pure pursuit commands from the lane point
                # itself: no corner cutting where the curvature changes (as the autopilot)
                px = float(np.interp(s, route.s, route.points[:, 0]))
                py = float(np.interp(s, route.s, route.points[:, 1]))
                i = min(int(np.searchsorted(route.s, s)), len(route.s) - 1)
                here = VehicleState(px, py, float(route.heading[i]))
                kappa += float(np.interp(s, route.s, route.curvature)) - _pursuit_curvature(
                    here, gx, gy
                )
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
        self._autopilots: dict[int, object] = {}
        self._s: dict[int, float] = {}

    def _autopilot(self, episode):
        from slamsteer.sim.autopilot import Autopilot, AutopilotConfig, Driver, DriverPath

        ap = self._autopilots.get(id(episode.route))
        if ap is None:
            cfg = AutopilotConfig()
            path = DriverPath.build(episode.route, Driver(), self.lane_width, self.params, cfg)
            ap = self._autopilots[id(episode.route)] = Autopilot(path, self.params, cfg)
        return ap

    def act(self, step: StepInput) -> np.ndarray:
        out = np.empty(len(step.states))
        for b, (ep, st, s) in enumerate(zip(step.episodes, step.states, step.route_s)):
            out[b] = self._autopilot(ep).control(st, float(s))[0]
        return out


#: Names of the reference controllers.
REFERENCES = ("pure-pursuit", "zero", "route-autopilot")


def reference_controller(name: str, lane_width: float, params: VehicleParams | None = None):
    """A reference controller by name (see ``REFERENCES``)."""
    if name == "pure-pursuit":
        return PurePursuit(params)
    if name == "zero":
        return Zero()
    if name == "route-autopilot":
        return RouteAutopilot(lane_width, params)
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
