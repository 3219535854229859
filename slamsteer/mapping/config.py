"""Configuration of ``slamsteer build-map``: pose graph noise, loop detection, verification."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from slamsteer.config import StageConfig
from slamsteer.mapping.multisession import MultiSessionConfig
from slamsteer.mapping.relocalize import RelocalizeConfig
from slamsteer.vo.config import VOConfig


class LoopConfig(StageConfig):
    """Appearance-based loop detection (bag of binary words) and its geometric check."""

    enabled: bool = True
    vocabulary_words: int = Field(1000, ge=8, description="ORB words (k-majority clusters)")
    vocabulary_iterations: int = Field(6, ge=1, description="k-majority iterations")
    vocabulary_max_descriptors: int = Field(
        6000, ge=100, description="descriptors sampled from the run to train the words"
    )
    vocabulary_seed: int = 0
    min_keyframe_gap: int = Field(
        20,
        ge=1,
        description="skip candidates whose keyframe id is within this gap (temporal neighbours)",
    )
    min_time_gap_s: float = Field(
        5.0, ge=0.0, description="and whose timestamp is within this many seconds"
    )
    top_k: int = Field(
        10,
        ge=1,
        description="candidates verified per keyframe (look-alike places take the first ones)",
    )
    min_score: float = Field(
        0.05, ge=0.0, le=1.0, description="tf-idf cosine score to consider a candidate"
    )
    match_max_hamming: int = Field(64, ge=1, le=256, description="ORB descriptor distance (bits)")
    match_ratio: float = Field(0.8, gt=0.0, le=1.0, description="Lowe ratio test")
    ransac_max_error_px: float = Field(3.0, gt=0.0)
    min_inliers: int = Field(40, ge=6, description="PnP inliers to accept a loop")
    min_inlier_ratio: float = Field(0.35, ge=0.0, le=1.0, description="inliers / putative matches")
    max_depth_m: float = Field(60.0, gt=0.0, description="ignore stereo points farther than this")
    min_consistent: int = Field(
        1, ge=0, description="other verified loops (neighbouring keyframes) a loop needs; 0: none"
    )
    consistency_window: int = Field(3, ge=1, description="keyframe ids apart for loops to agree")
    drift_bound_frac: float | None = Field(
        0.05,
        gt=0.0,
        description="reject a loop whose correction of the VO exceeds this fraction of the path "
        "driven between its keyframes (plus the floors below); look-alike streets give loops "
        "PnP accepts that no drift can explain. None: no bound. No bound across a tracking loss",
    )
    drift_bound_floor_m: float = Field(2.0, ge=0.0)
    drift_bound_rot_deg_per_m: float = Field(0.05, ge=0.0)
    drift_bound_floor_rot_deg: float = Field(3.0, ge=0.0)


class GroundPlaneConfig(StageConfig):
    """Road-plane factors: each keyframe's stereo points below the camera give the road plane in
    its frame (RANSAC); keyframes along a stretch of road must see one plane. Visual odometry
    drifts in pitch and height, which a loop at the start of a lap cannot locate; the road under
    the car is an absolute reference for both. ``segment_m`` is the road length one plane spans
    (planes of neighbouring stretches share the keyframes between them, so a road that climbs
    bends from one plane to the next); None: one plane for the whole run (a level site)."""

    enabled: bool = True
    max_depth_m: float = Field(12.0, gt=0.0, description="road points nearer than this (z, m)")
    min_below_m: float = Field(
        0.5, ge=0.0, description="and at least this far below the camera (its y axis, m)"
    )
    max_tilt_deg: float = Field(
        20.0, gt=0.0, le=90.0, description="plane normals farther than this from the camera's -y"
    )
    ransac_iterations: int = Field(100, ge=1)
    inlier_m: float = Field(0.03, gt=0.0, description="point-to-plane distance of an inlier")
    min_inliers: int = Field(20, ge=3)
    gate_height_m: float = Field(
        0.1,
        ge=0.0,
        description="keep planes whose camera height is within this of the run's "
        "median (a kerb, a sidewalk or a car face is another plane)",
    )
    gate_tilt_deg: float = Field(
        3.0, ge=0.0, description="and whose normal (camera frame) is within this of the median"
    )
    segment_m: float | None = Field(
        100.0, gt=0.0, description="road length (VO path, m) one plane spans; None: one plane"
    )
    sigma_tilt_rad: float = Field(0.1, gt=0.0, description="of one keyframe's plane normal")
    sigma_height_m: float = Field(0.2, gt=0.0, description="of one keyframe's camera height")
    curvature_per_m: float = Field(
        1e-4,
        ge=0.0,
        description="road grade change per metre (rad/m): a keyframe s metres from its plane's "
        "node sees it with sigmas grown by curvature*s (tilt), curvature*s^2/2 (height)",
    )


class PoseGraphConfig(StageConfig):
    """Noise models of the pose graph (sigmas: radians and metres) and the optimiser."""

    prior_sigma_rot_rad: float = Field(1e-4, gt=0.0)
    prior_sigma_trans_m: float = Field(1e-4, gt=0.0)
    odometry_covariance_floor: float = Field(
        1e-8,
        ge=0.0,
        description="added to the diagonal of each VO covariance (keeps it positive definite)",
    )
    odometry_sigma_trans_per_m: float = Field(
        0.02,
        ge=0.0,
        description="translation sigma added per metre of a VO edge (m/m): BA marginals of a "
        "short window are far tighter than VO's real drift, which a loop must be able to undo",
    )
    odometry_sigma_rot_per_m: float = Field(
        5e-4, ge=0.0, description="rotation sigma added per metre of a VO edge (rad/m)"
    )
    loop_sigma_rot_rad: float = Field(0.01, gt=0.0)
    loop_sigma_trans_m: float = Field(0.05, gt=0.0)
    robust_kernel: Literal["cauchy", "huber", "none"] = "cauchy"
    robust_k: float = Field(1.0, gt=0.0, description="kernel width in whitened units (sigmas)")
    robust_k_start: float = Field(
        100.0,
        gt=0.0,
        description="graduated non-convexity: LM runs with the kernel width shrinking "
        "geometrically from this to robust_k, so a true loop far from the drifted initial guess "
        "is not lost",
    )
    graduated_steps: int = Field(4, ge=1, description="LM runs of the schedule (1: robust_k only)")
    ground: GroundPlaneConfig = Field(default_factory=GroundPlaneConfig)
    max_iterations: int = Field(100, ge=1)
    relative_error_tol: float = Field(1e-5, gt=0.0)
    absolute_error_tol: float = Field(1e-9, gt=0.0)


class MapConfig(StageConfig):
    """Everything ``slamsteer build-map`` needs, saved as ``config.yaml`` in the map folder
    (the VO stage's own config included)."""

    vo: VOConfig = Field(default_factory=VOConfig)
    loops: LoopConfig = Field(default_factory=LoopConfig)
    graph: PoseGraphConfig = Field(default_factory=PoseGraphConfig)
    relocalize: RelocalizeConfig = Field(default_factory=RelocalizeConfig)
    multisession: MultiSessionConfig = Field(default_factory=MultiSessionConfig)
    colmap_format: Literal["text", "binary"] = "text"
