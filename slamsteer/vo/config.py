"""Configuration of the stereo visual odometry stage (front end, motion, keyframes, local BA)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from slamsteer.config import StageConfig


class VOConfig(StageConfig):
    """Every knob of :class:`slamsteer.vo.odometry.StereoOdometry`. Pixels are left-image pixels
    at full resolution, distances metres, angles degrees, times seconds."""

    # --- image conditioning
    prefilter_sigma_px: float = Field(
        0.0, ge=0, description="Gaussian pre-blur of both images (noise, rain)"
    )

    # --- features (FAST corners, one grid of buckets, oriented ORB descriptors on keyframes)
    # 1 km CloudyNoon laps (3), with the PnP and BA thresholds below: 800 features t_rel 0.296 %
    # r_rel 0.196 deg/100 m, 1200: 0.243 % 0.168 (pnp_reprojection_px 1.0, no BA outlier test)
    max_features: int = Field(
        1200, ge=10, description="target number of tracked features per frame"
    )
    grid_cell_px: int = Field(40, ge=8, description="bucket size of the feature grid")
    fast_threshold: int = Field(12, ge=1, description="FAST intensity threshold")
    fast_threshold_min: int = Field(4, ge=1, description="retry threshold on low-texture images")
    border_px: int = Field(10, ge=0, description="no features this close to the image border")
    min_corner_distance_px: float = Field(
        6.0, ge=0, description="new features keep this far from tracked ones"
    )

    # --- KLT tracking (temporal, left(t-1) -> left(t))
    klt_window: int = Field(11, ge=5, description="KLT window side (odd, px)")
    klt_levels: int = Field(3, ge=0, description="KLT pyramid levels for temporal tracking")
    klt_iterations: int = Field(10, ge=1)
    klt_fb_check: bool = Field(True, description="forward-backward consistency check of KLT tracks")
    klt_fb_max_px: float = Field(1.0, gt=0)
    klt_fb_levels: int = Field(
        1, ge=0, description="pyramid levels of the backward pass (it starts at the true point)"
    )

    # --- stereo (KLT from left to right along the rows, sub-pixel)
    stereo_window: int = Field(11, ge=5, description="KLT window side of the left->right search")
    stereo_levels: int = Field(4, ge=0, description="pyramid levels for the left->right search")
    stereo_max_dy_px: float = Field(1.0, gt=0, description="max row offset of a rectified match")
    stereo_lr_check: bool = Field(
        True, description="right->left consistency check of stereo matches"
    )
    stereo_lr_max_px: float = Field(0.5, gt=0)
    stereo_lr_levels: int = Field(1, ge=0, description="pyramid levels of the right->left check")
    stereo_tracked_levels: int | None = Field(
        None,
        ge=0,
        description="pyramid levels for tracked landmarks, whose disparity is predicted from "
        "their depth (None: stereo_levels)",
    )
    min_disparity_px: float = Field(1.0, gt=0, description="closer than fx*b/this only")
    max_disparity_px: float = Field(250.0, gt=0)

    # --- motion (PnP in RANSAC + Levenberg-Marquardt refinement)
    # Tracks that slide along edges or across occlusion boundaries (their KLT window mixes near and
    # far) lag the true flow and shrink the estimated translation: at 2 px the 1 km laps came out
    # 0.1-0.25 % short (chord lengths) with t_rel 0.361 % and r_rel 0.229 deg/100 m (mean of 3);
    # at 1 px the scale is right to 0.1 % (0.296 %, 0.196). 0.75 px is no better (0.320, 0.197).
    pnp_reprojection_px: float = Field(
        1.0, gt=0, description="RANSAC and final inlier threshold; outlier tracks are dropped"
    )
    pnp_fallback_px: float | None = Field(
        2.0,
        gt=0,
        description="when fewer than kf_min_inliers tracks agree to pnp_reprojection_px (noisy "
        "images), PnP again at this threshold (None: never)",
    )
    pnp_iterations: int = Field(100, ge=10)
    pnp_confidence: float = Field(0.999, gt=0, lt=1)
    min_inliers: int = Field(20, ge=6, description="fewer PnP inliers: the frame is LOST")
    max_speed_mps: float = Field(40.0, gt=0, description="faster motion is implausible: LOST")
    max_rotation_rate_dps: float = Field(
        180.0, gt=0, description="faster turning is implausible: LOST"
    )

    # --- keyframes
    kf_max_frames: int = Field(8, ge=1, description="a keyframe at least every this many frames")
    kf_max_translation_m: float = Field(5.0, gt=0)
    kf_max_rotation_deg: float = Field(8.0, gt=0)
    # with the 1 px PnP threshold fewer tracks survive, and 0.6 made a keyframe of 41 of the 51
    # KITTI frames (28.7 ms a frame); 0.5: 31 (21.7 ms, drift 0.894 %, ATE 0.067 m), and on the
    # 3 laps t_rel 0.221 % r_rel 0.153 deg/100 m (0.6: 0.217 %, 0.162; 0.4: 0.279 %, 0.175)
    kf_min_tracked_ratio: float = Field(0.5, gt=0, le=1, description="inliers / keyframe landmarks")
    kf_min_inliers: int = Field(50, ge=0, description="fewer inliers: a new keyframe")

    # --- local bundle adjustment (GTSAM, GenericStereoFactor3D, batch LM over a window)
    ba_enabled: bool = True
    ba_window: int = Field(6, ge=2, description="keyframes in the sliding window")
    # one Gauss-Newton step per window: each keyframe is stepped in ba_window windows anyway.
    # 1 km CloudyNoon lap, VO only: LM 3 iterations t_rel 0.440 % r_rel 0.237 deg/100 m,
    # LM 1: 0.341 % 0.209, GN 1: 0.329 % 0.201, GN 2: 0.334 % 0.212
    ba_iterations: int = Field(
        1, ge=1, description="BA iterations per window (one removes most of the error)"
    )
    ba_solver: Literal["lm", "gauss_newton"] = Field(
        "gauss_newton",
        description="GTSAM Levenberg-Marquardt, or Gauss-Newton steps (kept when they lower the "
        "error) whose elimination also gives the covariances",
    )
    ba_sigma_px: float = Field(1.0, gt=0, description="stereo measurement sigma (uL, uR, v)")
    ba_robust: Literal["huber", "cauchy"] = "huber"
    ba_robust_k: float = Field(1.345, gt=0, description="robust kernel width in sigmas")
    # 3 laps, 1200 features: none t_rel 0.243 % r_rel 0.168 deg/100 m, 1.5 px 0.217 % 0.162,
    # 1.0 px 0.243 % 0.172 (2.0 px, on a 1,800-frame excerpt only: t_rel 0.243 -> 0.212 %, r_rel
    # 0.305 -> 0.327 deg/100 m over 50-200 m)
    ba_outlier_px: float | None = Field(
        1.5,
        gt=0,
        description="after each window, drop stereo observations whose residual exceeds this "
        "many pixels (None: keep all)",
    )
    # more landmarks or keyframes per window made the laps worse (600: 0.373 % 0.222; a window of
    # 10: 0.440 % 0.258, with 800 features)
    ba_max_landmarks: int = Field(300, ge=10, description="cap on landmarks in one window")
    covariance: Literal["marginals", "model"] = Field(
        "marginals", description="odometry edge covariance: BA marginals or a fixed model"
    )
    model_sigma_rot_deg: float = Field(0.1, gt=0, description="'model' rotation sigma per metre")
    model_sigma_trans_m: float = Field(
        0.02, gt=0, description="'model' translation sigma per metre"
    )
    lost_sigma_scale: float = Field(
        100.0, gt=1, description="edge covariance inflation across a loss"
    )
