"""The typed config of ``slamsteer drive`` (saved in ``summary.json`` and ``config.yaml``).

Units: metres, seconds, degrees at this edge (converted to radians inside the loop), throttle
in [0, 1]. Defaults follow the paper (CARLA 0.8 episodes at throttle 0.5, about 5.5 m/s) and the
recording (the same rig, vehicle and observation as the training images).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from slamsteer.config import StageConfig

#: How the 128x128 observation is made (see :mod:`slamsteer.drive.observe`).
ObservationPath = Literal["native128", "native128-noise4", "render256", "render512"]


class DriveConfig(StageConfig):
    """Settings of a closed-loop evaluation.

    Episodes: ``kinds`` of manoeuvre taken from the town's road graph (``corner``: a rounded
    corner; ``intersection``: a left, right or straight crossing of a junction; ``straight``: a
    stretch along one road), starting ``before_m`` before the manoeuvre's node and ending
    ``after_m`` after it (``straight_m`` long for a stretch); ``episodes`` keeps the first N of
    the seeded, kind-interleaved list (None: all). Start variants: the lane centre, lateral
    offsets of ``±start_offset_m`` (positive left) and heading errors of ``±start_yaw_deg``.

    Control: ``control_hz`` steps a second; the throttle is fixed (``throttle``, or the one whose
    steady-state speed is ``speed_mps`` when given); the controller's steering is clipped to
    ``±max_steer_deg``. ``perturb_pct``: the share (%) of an episode's control steps on which a
    steering perturbation of ``perturb_deg`` (random sign, in bursts of ``perturb_burst_s``)
    is added to the controller's command, seeded per episode (0 = off).

    Camera (test-time only): ``camera_yaw_deg`` (positive left), ``camera_pitch_deg``
    (positive down) and ``camera_y_m`` (positive left) move the left camera on the car.

    Episode end: the car reaches ``after_m`` past the node, or ``max_time_factor`` times the
    nominal duration passes, or its box is ``leave_road_share`` or more off the road (an episode
    that leaves the road; its remaining nominal steps count as out of lane), or the controller
    fails (NaN or an exception; recorded with its reason).
    """

    town: str = "town1"
    weather: str = "CloudyNoon"
    seed: int = Field(0, ge=0)
    episodes: int | None = Field(None, ge=1)
    kinds: list[Literal["corner", "intersection", "straight"]] = [
        "corner",
        "intersection",
        "straight",
    ]
    before_m: float = Field(20.0, gt=0.0)
    after_m: float = Field(20.0, gt=0.0)
    straight_m: float = Field(40.0, gt=0.0)
    start_offset_m: float = Field(0.5, ge=0.0)
    start_yaw_deg: float = Field(5.0, ge=0.0, le=45.0)
    variants: list[Literal["centre", "left", "right", "yaw_left", "yaw_right"]] = [
        "centre",
        "left",
        "right",
        "yaw_left",
        "yaw_right",
    ]
    control_hz: float = Field(15.0, gt=0.0, le=120.0)
    throttle: float = Field(0.5, gt=0.0, le=1.0)
    speed_mps: float | None = Field(None, gt=0.0, le=11.0)
    max_steer_deg: float = Field(70.0, gt=0.0, le=90.0)
    alpha: float | None = Field(
        None, gt=0.0, description="dy -> steering gain; None: the controller's"
    )
    perturb_pct: float = Field(0.0, ge=0.0, le=100.0)
    perturb_deg: float = Field(10.0, ge=0.0, le=70.0)
    perturb_burst_s: float = Field(0.5, gt=0.0)
    camera_yaw_deg: float = Field(0.0, ge=-45.0, le=45.0)
    camera_pitch_deg: float = Field(0.0, ge=-30.0, le=30.0)
    camera_y_m: float = Field(0.0, ge=-2.0, le=2.0)
    # render512: the only path whose controller dy matches the dataset's image to < 1 cm (the
    # proxy network of eval/bench_drive.py --proxy: native128 median 7.7 cm, render256 2.3 cm)
    observation: ObservationPath = "render512"
    batch: int = Field(32, ge=1, le=256)
    leave_road_share: float = Field(0.5, gt=0.0, le=1.0)
    max_time_factor: float = Field(2.0, ge=1.0)
    intervention_m: float = Field(1.0, gt=0.0)
    intervention_cost_s: float = Field(6.0, ge=0.0)
    bootstrap: int = Field(2000, ge=100)

    @field_validator("town", "weather")
    @classmethod
    def _not_empty(cls, value: str) -> str:
        if not value.strip():
            raise ValueError("must not be empty")
        return value

    def target_throttle(self, max_speed: float) -> float:
        """The fixed throttle of every step: ``throttle``, or ``speed_mps / max_speed``."""
        if self.speed_mps is not None:
            return min(self.speed_mps / max_speed, 1.0)
        return self.throttle
