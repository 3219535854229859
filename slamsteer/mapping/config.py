"""Configuration of ``slamsteer build-map``: pose graph noise, loop detection, verification,
relocalization of other runs and their multi-session graph (each a typed stage config)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from slamsteer.config import StageConfig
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
        description="road grade change per metre (rad/m): a keyframe s metres from "
        "its plane's node sees it with sigmas grown by curvature*s (tilt), "
        "curvature*s^2/2 (height)",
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


class RelocalizeConfig(StageConfig):
    """Thresholds of frame relocalization (pixels, metres, degrees as named)."""

    # ORB extraction for frames that bring their own images (sequence given)
    n_features: int = Field(1500, ge=100, description="ORB features per frame (at most)")
    orb_scale_factor: float = Field(1.2, gt=1.0)
    orb_levels: int = Field(
        1, ge=1, description="1: level-0 descriptors, as the VO's keyframes describe their corners"
    )
    orb_fast_threshold: int = Field(
        6, ge=1, description="low: enough corners in wet and low-contrast weathers"
    )
    # candidate keyframes
    n_candidates_appearance: int = Field(
        3,
        ge=1,
        description="best keyframes by appearance tried (each with its neighbours) when not locked",
    )
    n_candidates_odometry: int = Field(
        3,
        ge=1,
        description="keyframes nearest to the predicted pose (or to an appearance candidate)",
    )
    candidate_max_angle_deg: float = Field(
        60.0, gt=0, description="max viewing-direction difference to a candidate"
    )
    vocabulary_words: int = Field(
        500, ge=8, description="bag-of-words vocabulary size when the map brings none"
    )
    # matching
    ratio: float = Field(0.8, gt=0, le=1, description="Lowe ratio on Hamming distances")
    max_hamming: int = Field(64, ge=1, le=256)
    guided_min_matches: int = Field(
        80, ge=0, description="fewer guided matches: brute-force matching instead"
    )
    guided_window_px: float = Field(
        12.0,
        ge=0,
        description="guided search: match only landmarks projected (predicted pose) within "
        "this of a keypoint, plus the shift of each landmark's projection that the prior's "
        "error (guided_prior_*) can cause (0: brute force)",
    )
    guided_prior_trans_m: float | None = Field(
        None,
        ge=0,
        description="position error (m) of a prior given without its uncertainty that the "
        "guided search must absorb; None: agree_trans_m, the largest correction of a "
        "prediction a relocalization may make and still be accepted",
    )
    guided_prior_rot_deg: float | None = Field(
        None, ge=0, description="rotation error (deg) of such a prior; None: agree_rot_deg"
    )
    guided_sigmas: float = Field(
        3.0,
        ge=0,
        description="a prediction from a relocalization is searched within this many sigmas "
        "of that relocalization's covariance (plus the VO drift since); a guided placement is "
        "then matched again from its own pose within this many sigmas of its covariance and "
        "solved again (the wide first windows admit rivals that the ratio test drops, a narrow "
        "one only the matches that agree with the prior); 0: one pass",
    )
    guided_drift_trans_frac: float = Field(
        0.02, ge=0, description="VO drift of a prediction (m per m of path), for its window"
    )
    guided_drift_rot_deg_per_m: float = Field(
        0.05, ge=0, description="VO rotation drift of a prediction (deg per m of path)"
    )
    guided_max_window_px: float = Field(
        120.0,
        gt=0,
        description="largest guided window (px): a landmark nearer than the prior's error "
        "allows is searched only this far",
    )
    # PnP
    ransac_max_error_px: float = Field(3.0, gt=0)
    ransac_confidence: float = Field(0.9999, gt=0, lt=1)
    ransac_min_trials: int = Field(
        30,
        ge=1,
        description="RANSAC trials at least (its dynamic count stops earlier at high inlier "
        "ratios)",
    )
    ransac_max_trials: int = Field(2000, ge=10)
    max_pnp_points: int = Field(
        150, ge=6, description="matches handed to PnP (random subset); inliers are counted on all"
    )
    refine_max_iterations: int = Field(20, ge=1)
    feature_workers: int = Field(
        2, ge=0, description="threads extracting frame features ahead (0: inline)"
    )
    refine_loss_scale_px: float = Field(
        1.0, gt=0, description="Cauchy scale of the pose refinement"
    )
    pixel_sigma: float = Field(
        1.0, gt=0, description="keypoint noise (px) that scales pycolmap's unit covariance"
    )
    seed: int = 0
    # acceptance
    min_inliers: int = Field(30, ge=6)
    min_inlier_ratio: float = Field(0.2, ge=0, le=1, description="PnP inliers / ratio-test matches")
    locked_min_inliers: int = Field(
        20,
        ge=6,
        description="min_inliers while locked on (the placement must also agree with the "
        "odometry prediction): rain lowers the inliers of true placements; MidRainSunset "
        "86.5 % of frames at 30 / 0.2, 97.8 % at 20 / 0.12, none > 1 m off",
    )
    locked_min_inlier_ratio: float = Field(
        0.12, ge=0, le=1, description="min_inlier_ratio while locked on"
    )
    lock_count: int = Field(
        3, ge=1, description="consecutive mutually consistent relocalizations needed to lock on"
    )
    lock_max_gap: int = Field(
        5, ge=1, description="max frames between two relocalizations of a lock-on"
    )
    agree_trans_m: float = Field(
        0.4, gt=0, description="max disagreement with the odometry prediction"
    )
    agree_trans_frac: float = Field(
        0.02, ge=0, description="... plus this fraction of the path since the last accepted one"
    )
    agree_rot_deg: float = Field(2.0, gt=0)
    max_predict_frames: int = Field(
        60, ge=1, description="frames the odometry prediction may bridge before unlocking"
    )
    search_backoff_frames: int = Field(
        10, ge=1, description="unlocked and failing this many frames: try only every k-th frame"
    )
    search_max_stride: int = Field(4, ge=1, description="largest k of that back-off")
    max_disagreements: int = Field(
        8, ge=1, description="consecutive disagreeing relocalizations that unlock"
    )
    # KLT fallback (slamsteer.mapping.flow): when ORB places no frame, track the landmarks of
    # the map keyframes' images into the frame's, both contrast normalised, and solve PnP
    flow_fallback: bool = Field(
        True,
        description="KLT from the map's keyframe images where ORB fails (hard rain's haze); "
        "needs the map's images and each frame's image (sequence_features gives it)",
    )
    flow_preferred: bool = Field(
        False,
        description="with a predicted pose, KLT before ORB in every weather (by default only "
        "after a KLT placement)",
    )
    flow_lcn_sigma_px: float = Field(
        4.0, gt=0, description="window (Gaussian sigma, px) of the local contrast normalisation"
    )
    flow_window_px: int = Field(
        15, ge=5, description="KLT window (px, odd); 21: ~2x the time, no more frames placed"
    )
    flow_levels: int = Field(3, ge=0, description="KLT pyramid levels above the image")
    flow_fb_max_px: float = Field(
        1.0, gt=0, description="a track whose way back ends farther from its start is dropped"
    )
    flow_min_ncc: float = Field(
        0.5,
        ge=-1.0,
        le=1.0,
        description="a track whose patches (contrast normalised) correlate less is dropped "
        "(-1: no check); without it KLT from an unrelated keyframe passes PnP, 28-39 m off",
    )
    flow_ncc_half_px: int = Field(5, ge=1, description="half side of those patches (px)")
    flow_max_points: int = Field(
        400, ge=6, description="landmarks of one keyframe tracked at most (evenly thinned)"
    )
    flow_keyframes: int = Field(
        2, ge=1, description="keyframes nearest to a predicted pose tracked together"
    )
    place_candidates: int = Field(
        3, ge=1, description="no prediction: keyframes by thumbnail correlation, each tried alone"
    )
    place_thumb_px: int = Field(32, ge=8, description="place-recognition thumbnail side (px)")
    place_thumb_sigma_px: float = Field(
        2.0, gt=0, description="its contrast normalisation window (thumbnail px)"
    )


class MultiSessionConfig(StageConfig):
    """Noise sigmas and decisions of the multi-session graph."""

    key_char: str = Field(
        "r", min_length=1, max_length=1, description="gtsam.symbol character of the run's frames"
    )
    vo_sigma_rot_deg: float = Field(0.05, gt=0, description="per-frame VO rotation sigma")
    vo_sigma_trans_m: float = Field(0.005, gt=0, description="per-frame VO translation sigma")
    vo_sigma_trans_frac: float = Field(
        0.02, ge=0, description="... plus this fraction of the frame's step"
    )
    lost_sigma_scale: float = Field(
        1000.0, ge=1, description="VO sigmas multiplied by this across a LOST frame"
    )
    vo_sigma_from_run: bool = Field(
        True,
        description="raise the per-frame VO translation sigma to the run's own (its VO motion "
        "against its accepted relocalizations', multisession.run_vo_sigma) where that is "
        "larger than vo_sigma_trans_m + vo_sigma_trans_frac * step (a hard rain's VO)",
    )
    vo_fit_max_lag: int = Field(8, ge=3, description="frame lags that fit")
    reloc_floor_trans_m: float = Field(
        0.005, ge=0, description="added to the PnP sigma: error of the map itself"
    )
    reloc_floor_rot_deg: float = Field(0.1, ge=0)
    reloc_cov_scale: float = Field(1.0, gt=0, description="PnP covariance multiplied by this")
    robust_kernel: Literal["cauchy", "huber"] = "cauchy"
    robust_k: float = Field(2.0, gt=0, description="kernel width, in whitened units (sigmas)")
    outlier_trans_m: float = Field(
        0.3, gt=0, description="relocalization residual after the solve that makes an outlier"
    )
    outlier_rot_deg: float = Field(2.0, gt=0)
    min_relocalized: int = Field(
        10, ge=1, description="fewer accepted relocalizations: the run is not relocalized"
    )
    min_relocalized_fraction: float = Field(
        0.05, ge=0, le=1, description="... or fewer than this fraction of the frames"
    )
    max_iterations: int = Field(100, ge=1)


class MapConfig(StageConfig):
    """Everything ``slamsteer build-map`` needs, saved as ``config.yaml`` in the map folder
    (the VO stage's own config included)."""

    vo: VOConfig = Field(default_factory=VOConfig)
    loops: LoopConfig = Field(default_factory=LoopConfig)
    graph: PoseGraphConfig = Field(default_factory=PoseGraphConfig)
    relocalize: RelocalizeConfig = Field(default_factory=RelocalizeConfig)
    multisession: MultiSessionConfig = Field(default_factory=MultiSessionConfig)
    colmap_format: Literal["text", "binary"] = "text"
    keyframe_images: bool = Field(
        True,
        description="store each run's keyframe images (grey, lossless PNG, ~150 KiB a 512 x 512 "
        "keyframe) in the map, runs/<run>/keyframe_images.npz: the KLT fallback of "
        "relocalization then works once the runs' images are gone",
    )
