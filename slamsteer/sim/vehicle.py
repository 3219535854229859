"""The car: a kinematic bicycle model integrated exactly on arcs.

Reference point: the middle of the REAR axle, on the ground (the origin of the vehicle frame of
:mod:`slamsteer.geometry`: x forward, y left, z up). The state is the world pose of that point
(``x``, ``y`` metres, ``yaw`` rad, counter-clockwise from world +x) and the ``speed`` (m/s, along
the heading; the rear axle of a kinematic bicycle never slips sideways).

Steering ``delta`` (rad, positive = LEFT, counter-clockwise) is the angle of the front wheel;
the path curvature is ``tan(delta) / wheelbase``. Over one step the steering is held constant,
so the rear axle moves exactly on a circle of radius ``wheelbase / tan(delta)`` (a line when
``delta == 0``): :meth:`Bicycle.step` integrates in closed form, there is no discretisation error
in the path for a given distance travelled.

Speed responds to throttle to first order: the target speed is ``throttle * max_speed``
(``max_speed`` 11 m/s, so throttle 0.5 gives 5.5 m/s) and ``speed`` approaches it with time
constant ``speed_tau`` s. That ODE is also integrated in closed form over a step (constant
throttle), including the distance travelled, so a step of ``dt`` equals two steps of ``dt/2``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from slamsteer.geometry import world_from_vehicle


@dataclass(frozen=True)
class VehicleParams:
    """Geometry and limits of the car (metres, radians, seconds): the one source of the car's
    size and wheelbase (the town's footprint checks, the recorder's ``meta.json`` key
    ``vehicle``, which the labels stage reads the wheelbase from).

    ``rear_overhang``: body length behind the rear axle, so the footprint box (``length`` x
    ``width``) has its centre ``length / 2 - rear_overhang`` metres ahead of the rear axle.
    """

    wheelbase: float = 2.7
    max_steer: float = math.radians(70.0)
    max_speed: float = 11.0
    speed_tau: float = 1.0
    length: float = 4.5
    width: float = 1.9
    rear_overhang: float = 0.9

    def to_dict(self) -> dict[str, float]:
        """JSON-able, with units in the keys (``meta.json`` key ``vehicle``)."""
        return {f"{name}_{unit}": getattr(self, name) for name, unit in _UNITS.items()}

    @classmethod
    def from_dict(cls, data: dict) -> VehicleParams:
        """The inverse of :meth:`to_dict`; keys it lacks keep their defaults."""
        return cls(**{n: float(data[f"{n}_{u}"]) for n, u in _UNITS.items() if f"{n}_{u}" in data})

    @property
    def footprint_offset(self) -> float:
        """Distance (m) from the rear axle forward to the centre of the footprint box."""
        return self.length / 2.0 - self.rear_overhang

    def speed_for_throttle(self, throttle: float) -> float:
        """Steady-state speed (m/s) of a throttle in [0, 1]."""
        return float(np.clip(throttle, 0.0, 1.0)) * self.max_speed

    def throttle_for_speed(self, speed: float) -> float:
        """The throttle in [0, 1] whose steady-state speed is ``speed`` (m/s)."""
        return float(np.clip(speed / self.max_speed, 0.0, 1.0))


#: Unit suffix of each :class:`VehicleParams` field in its dict form.
_UNITS = {
    "wheelbase": "m",
    "length": "m",
    "width": "m",
    "rear_overhang": "m",
    "max_steer": "rad",
    "max_speed": "mps",
    "speed_tau": "s",
}


@dataclass(frozen=True)
class VehicleState:
    """Rear-axle pose on the ground (``x``, ``y`` m, ``yaw`` rad) and ``speed`` (m/s).

    ``distance``: path length (m) the rear axle has travelled since the start.
    """

    x: float
    y: float
    yaw: float
    speed: float = 0.0
    distance: float = 0.0

    def world_from_vehicle(self) -> np.ndarray:
        """4x4 world_from_vehicle of the vehicle frame (origin at the rear axle on the ground)."""
        return world_from_vehicle(self.x, self.y, self.yaw)

    def footprint_center(self, params: VehicleParams) -> tuple[float, float, float]:
        """(x, y, yaw) of the centre of the footprint box, for ``town.footprint`` queries."""
        d = params.footprint_offset
        return (self.x + d * math.cos(self.yaw), self.y + d * math.sin(self.yaw), self.yaw)


def arc_displacement(yaw: float, curvature: float, distance: float) -> tuple[float, float, float]:
    """Exact motion along a circle: start heading ``yaw`` (rad), ``curvature`` (1/m, positive left),
    path length ``distance`` (m). Returns (dx, dy, dyaw) in the world frame."""
    dyaw = curvature * distance
    if abs(dyaw) < 1e-9:
        # Second-order series of the arc (exact to rounding for these magnitudes).
        c, s = math.cos(yaw + 0.5 * dyaw), math.sin(yaw + 0.5 * dyaw)
        return distance * c, distance * s, dyaw
    dx = (math.sin(yaw + dyaw) - math.sin(yaw)) / curvature
    dy = (math.cos(yaw) - math.cos(yaw + dyaw)) / curvature
    return dx, dy, dyaw


class Bicycle:
    """Kinematic bicycle with the rear axle as reference point; see the module docstring."""

    def __init__(self, params: VehicleParams | None = None) -> None:
        self.params = params or VehicleParams()

    def clamp_steering(self, steering: float) -> float:
        """Steering (rad) limited to ``±max_steer``."""
        m = self.params.max_steer
        return float(min(max(steering, -m), m))

    def curvature(self, steering: float) -> float:
        """Path curvature (1/m, positive left) of the rear axle for a steering angle (rad)."""
        return math.tan(self.clamp_steering(steering)) / self.params.wheelbase

    def step(
        self, state: VehicleState, steering: float, throttle: float, dt: float
    ) -> VehicleState:
        """Advance ``dt`` seconds with constant ``steering`` (rad, clamped to ±max_steer) and
        ``throttle`` (clamped to [0, 1]); exact closed-form integration."""
        p = self.params
        target = p.speed_for_throttle(throttle)
        decay = math.exp(-dt / p.speed_tau)
        speed = target + (state.speed - target) * decay
        distance = target * dt + (state.speed - target) * p.speed_tau * (1.0 - decay)
        dx, dy, dyaw = arc_displacement(state.yaw, self.curvature(steering), distance)
        yaw = math.remainder(state.yaw + dyaw, 2.0 * math.pi)
        return replace(
            state,
            x=state.x + dx,
            y=state.y + dy,
            yaw=yaw,
            speed=speed,
            distance=state.distance + distance,
        )
