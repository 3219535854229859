"""Configuration of the stereo visual odometry stage (front end, motion, keyframes, local BA)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from slamsteer.config import StageConfig


class VOConfig(StageConfig):
    """Every knob of :class:`slamsteer.vo.odometry.StereoOdometry`. Pixels are left-image pixels
    at full resolution, distances metres, angles degrees, times seconds.

    The defaults as measured on three recorded 1 km town1 CloudyNoon laps: t_rel 0.221 %, r_rel
    0.153 deg/100 m (``slamsteer record --town town1 --weather CloudyNoon --runs 3 --out LAPS``,
    ``python -m eval.bench_vo --run LAPS/run_000 --run LAPS/run_001 --run LAPS/run_002``; a knob
    is compared with ``--set KEY=VALUE``). The sweeps behind each default are in the git log of
    this file.
    """

    # --- image conditioning
    prefilter_sigma_px: float = Field(
        0.0, ge=0, description="Gaussian pre-blur of both images (noise, rain)"
    )

    # --- features (FAST corners, one grid of buckets, oriented ORB descriptors on keyframes)
    # more features than 800 keep enough tracks once the 1 px PnP threshold drops the sliding ones;
    # 1000 saves 13 % of the CPU time (town1 lap) but the 15 fps lap's t_rel goes 0.220 -> 0.269 %
    # (python -m eval.bench_vo --run LAP --set max_features=1000)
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
    # 9 px windows (and stereo_window 9) save 13 % of the CPU time, take the 15 fps lap's t_rel
    # 0.220 -> 0.188 %, but the 51 KITTI frames' drift 0.895 -> 0.949 % and k_town1's t_rel
    # 0.064 -> 0.076 % (bench_vo --set klt_window=9 --set stereo_window=9)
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
    # far) lag the true flow and shrink the estimated translation; a 1 px threshold drops them, so
    # the laps' chord lengths are right to 0.1 % (the chord ratio bench_vo prints).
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
    # with the 1 px PnP threshold fewer tracks survive; at 0.5 the 51 KITTI frames make 31
    # keyframes (python -m eval.bench_vo)
    # (0.4: 25 keyframes, 19 % less CPU, but the lap's t_rel 0.220 -> 0.247 %, k_town1's 0.064 ->
    # 0.108 %)
    kf_min_tracked_ratio: float = Field(0.5, gt=0, le=1, description="inliers / keyframe landmarks")
    kf_min_inliers: int = Field(50, ge=0, description="fewer inliers: a new keyframe")

    # --- local bundle adjustment (GTSAM, GenericStereoFactor3D, batch LM over a window)
    ba_enabled: bool = True
    ba_window: int = Field(6, ge=2, description="keyframes in the sliding window")
    # one Gauss-Newton step per window: each keyframe is stepped in ba_window windows anyway, and
    # more iterations or LM did not make the laps better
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
    # observations whose track slid keep pulling the window; 1.0 and 2.0 px did worse on the laps
    ba_outlier_px: float | None = Field(
        1.5,
        gt=0,
        description="after each window, drop stereo observations whose residual exceeds this "
        "many pixels (None: keep all)",
    )
    # more landmarks or keyframes per window made the laps worse
    ba_max_landmarks: int = Field(300, ge=10, description="cap on landmarks in one window")
    # A keyframe's new landmarks are seen by it alone, so no window holds them when it is made:
    # they stay where its pre-BA pose put them while BA moves the keyframe by a few cm, and the
    # frames tracked on them after it jump by as much (KITTI rig, 10 fps, town1: the step into a
    # keyframe is +8..+21 mm long in turns, the next one as short). Moving them with their
    # keyframe takes the step-length scatter in turns from 2.3 % to 0.7 % (town1) and 2.2 % to
    # 0.6 % (town2), but the 51 KITTI frames from 0.894 % to 0.996 % drift (ATE 0.067 -> 0.107 m)
    # and the synthetic corridor's t_rel from 0.227 % to 0.264 %. Under three neutral nudges
    # (ba_robust_k 1.3/1.4, pnp_reprojection_px 0.95, fast_threshold 11) the KITTI drift spans
    # 0.98-1.11 % with it, 0.89-0.97 % without (it is ~0.2 % longer there, steadily), while a
    # 130 m 30 fps town1 drive with two turns gives t_rel 0.16-0.24 % with, 0.18-0.24 % without.
    # Off until the 1 km laps are measured with it.
    ba_move_unselected: bool = Field(
        False,
        description="landmarks left out of a window (beyond ba_max_landmarks) move with the "
        "keyframe whose stereo made them",
    )
    # The frames between keyframes were tracked on landmarks in two frames at once (the window's,
    # and the newest keyframe's own, placed by its pose before BA): at 10 fps on the KITTI rig
    # the turns' step-length scatter was 2.3 % (town1) and 2.2 % (town2). Re-solved against the
    # adjusted landmarks: 0.5 % and 0.6 %; the 15 fps town1 lap's turns 3.7 -> 1.2 %, t_rel
    # 0.224 -> 0.220 %; the 51 KITTI frames' scatter 1.65 -> 0.45 %, drift 0.8943 -> 0.8946 %,
    # ATE 0.067 -> 0.066 m (python -m eval.bench_vo --run RUN ..., see its docstring).
    refine_frames: bool = Field(
        True,
        description="re-estimate the frames between keyframes against the landmarks as bundle "
        "adjustment left them, once their keyframe has left the window (result() only)",
    )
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
