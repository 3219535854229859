"""Configuration of the labels stage (saved as ``config.yaml`` beside every dataset)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from slamsteer.config import StageConfig

#: Wheelbase (m) for runs whose ``meta.json`` names none (real KITTI drives) when the config
#: does not either; our recorder's car (``meta.json`` ``vehicle.wheelbase_m``) has 2.7 m too.
DEFAULT_WHEELBASE_M = 2.7


class NonholonomicSigmas(BaseModel):
    """Sigmas of the non-holonomic path smoother (:mod:`slamsteer.labels.smooth`), per frame
    step."""

    model_config = ConfigDict(extra="forbid")

    position_m: float = Field(0.05, gt=0.0, description="prior on each frame's VO position (m)")
    heading_deg: float = Field(
        2.0, gt=0.0, description="prior on each frame's VO heading (deg; loose)"
    )
    step_m: float = Field(0.01, gt=0.0, description="chord length of a step (m)")
    slip_rad: float = Field(
        0.003, gt=0.0, description="sideways motion of the rear axle per metre of step (rad)"
    )
    slip_floor_m: float = Field(
        1e-4, gt=0.0, description="least sideways sigma of a step (m; a car at rest)"
    )
    turn_deg: float = Field(0.02, gt=0.0, description="heading change of a step (deg)")


class LabelConfig(StageConfig):
    """How poses become steering labels (DESIGN.md section 3).

    Distances are metres along the path in the ground plane; angles in degrees only where the
    name says ``_deg``.
    """

    dx_m: float = Field(
        3.0,
        gt=0.0,
        description="fixed path distance between the paired poses (m); 3 m from the report's dx "
        "sweep on a recorded 1 km town1 lap pair (report.json dx_choice): the smallest steering "
        "error vs the true steering on the reference run (0.29 deg) among the dx whose own-path "
        "sign agreement is >= 98 % and whose implied pure-pursuit lookahead sqrt(2)*dx is >= "
        "min_lookahead_m",
    )
    frame: Literal["motion", "camera"] = Field(
        "motion",
        description="local frame x' axis: 'motion' = previous relative translation V^t (chord from "
        "the pose dx behind), 'camera' = the camera's optical axis projected onto the ground "
        "plane",
    )
    label_point: Literal["rear_axle", "camera"] = Field(
        "rear_axle",
        description="the point whose path is labelled: 'rear_axle' (the bicycle model's point A; "
        "needs camera_rig.vehicle_from_cam in the run's meta.json, else the camera is used and "
        "the report says so) or 'camera' (the left camera centre)",
    )
    wheelbase_m: float | None = Field(
        None,
        gt=0.0,
        description="L of the bicycle model (m); None = the runs' meta.json vehicle.wheelbase_m "
        "(DEFAULT_WHEELBASE_M for runs without one, noted in report.json); a value overrides it",
    )
    alpha: float | None = Field(
        None,
        gt=0.0,
        description="delta = atan(alpha * dy) (1/m); default L/dx^2 for frame=motion (the paper) "
        "and 2L/dx^2 for frame=camera (pure-pursuit geometry: the chord ahead of the heading has "
        "half the lateral offset)",
    )
    smoother: Literal["nonholonomic", "gaussian", "none"] = Field(
        "nonholonomic",
        description="how every run's ground-plane path is smoothed before labelling (map and GT "
        "alike): 'nonholonomic' = the rear axle moves along its heading (a GTSAM Pose2 graph, "
        "slamsteer.labels.smooth; needs label_point rear_axle, else 'gaussian' is used and the "
        "report says so), 'gaussian' = smooth_m, 'none'. On a recorded 1 km town1 lap pair at dx "
        "3 m, dy MAE vs the GT label (all runs / reference run) and the reference's steering "
        "error vs the true steering: none 2.14 / 2.04 cm, 0.52 deg; gaussian 0.5 m 1.72 / 1.61 "
        "cm, 0.47 deg; nonholonomic 0.62 / 0.22 cm, 0.29 deg",
    )
    nonholonomic: NonholonomicSigmas = Field(default_factory=NonholonomicSigmas)
    smooth_m: float = Field(
        0.5,
        ge=0.0,
        description="sigma (metres of path) of the 'gaussian' smoother; 0 = off",
    )
    max_gap_m: float = Field(
        1.0,
        gt=0.0,
        description="interpolation tolerance: no pose is interpolated across a path gap longer "
        "than this (m)",
    )
    max_lateral_m: float = Field(
        3.0,
        gt=0.0,
        description="frames of other runs farther than this from the reference path get no label "
        "(m)",
    )
    max_heading_diff_deg: float = Field(
        60.0,
        gt=0.0,
        le=180.0,
        description="the closest reference point must have a path direction within this of the "
        "frame's motion",
    )
    command_horizon_m: float = Field(
        15.0, gt=0.0, description="path distance ahead for the command's heading change (m)"
    )
    turn_threshold_deg: float = Field(
        30.0, gt=0.0, description="heading change ahead above which the command is left/right"
    )
    drop_statuses: list[str] = Field(
        ["lost"], description="status.csv values whose frames get no label"
    )
    repeated_poses: Literal["error", "keep"] = Field(
        "error",
        description="a map pose bit-identical to the previous one: 'error' (a VO that held its "
        "pose; mark the frames lost) or 'keep' (a car at rest)",
    )
    image_size: int = Field(
        128, ge=8, description="stored images are image_size x image_size RGB (cv2.INTER_AREA)"
    )
    png_compression: int = Field(
        1, ge=0, le=9, description="PNG compression level of the stored images"
    )
    workers: int = Field(2, ge=1, description="threads that read and downscale images")
    min_lookahead_m: float = Field(
        3.0,
        gt=0.0,
        description="the report's dx choice needs sqrt(2)*dx >= this (m): a label pulls an offset "
        "run back like pure pursuit with lookahead sqrt(2)*dx; 3 m = 0.6 s at 5 m/s, a common "
        "pure-pursuit minimum",
    )
    report_dx_m: list[float] = Field(
        [1.0, 2.0, 3.0, 4.0, 6.0], description="dx values the report compares (GT columns needed)"
    )

    def steering_alpha(self) -> float:
        """alpha (1/m) of delta = atan(alpha * dy) for this config (``wheelbase_m`` None counts as
        :data:`DEFAULT_WHEELBASE_M`; the labels stage sets it from the runs' meta.json first)."""
        if self.alpha is not None:
            return float(self.alpha)
        factor = 1.0 if self.frame == "motion" else 2.0
        wheelbase = DEFAULT_WHEELBASE_M if self.wheelbase_m is None else self.wheelbase_m
        return factor * wheelbase / self.dx_m**2
