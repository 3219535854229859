"""Stereo visual odometry: a stateful core with one verb, ``StereoOdometry.track(frame)``.

Per frame: KLT-track the landmarks of the current keyframe segment from the previous left image
(initialised by a constant-velocity prediction), estimate ``world_from_cam`` by PnP in RANSAC
(OpenCV AP3P) against their 3-D world positions, refine by Levenberg-Marquardt on the inliers
(1 px by default, 2 px when too few tracks agree to 1 px, as in rain), drop the outlier tracks,
check plausibility (inliers, speed, turn rate). On keyframes: stereo-match the tracked points
(sub-pixel KLT along the rows), add new gridded FAST corners with stereo depth as landmarks,
describe all keypoints with oriented ORB, bundle-adjust the sliding window of keyframes with
GTSAM (:mod:`slamsteer.vo.local_ba`) and drop the observations BA leaves more than
``ba_outlier_px`` off.

A failure (too few inliers, implausible motion, black or textureless images) marks the frame
``LOST`` with a constant-velocity pose guess, drops the tracks and re-initialises a new keyframe
from the stereo pair as soon as one has enough depth; the odometry edge across the gap carries an
inflated covariance. "world" is the first frame's left camera.
"""

from __future__ import annotations

import sys
import time
from collections import defaultdict

import cv2
import numpy as np

from slamsteer.errors import UserError
from slamsteer.geometry import invert, rotation_angle
from slamsteer.io.calib import StereoCalib
from slamsteer.io.sequence import StereoFrame, StereoSequence, to_gray
from slamsteer.vo.config import VOConfig
from slamsteer.vo.frontend import (
    Pyramid,
    describe,
    detect_features,
    orb_angles,
    stereo_match,
    track_features,
    triangulate,
)
from slamsteer.vo.local_ba import (
    StereoObservations,
    local_bundle_adjustment,
    stereo_residuals,
)
from slamsteer.vo.types import FrameEstimate, Keyframe, OdometryEdge, TrackStatus, VOResult

#: Gauss-Newton steps of :meth:`StereoOdometry._refine_frames`: it starts within millimetres,
#: and 1, 2, 3 steps or OpenCV's LM gave the same figures on the KITTI excerpt and a town1 drive.
REFINE_STEPS = 1


def _clock() -> tuple[float, float]:
    """(wall, process CPU) seconds now: the stage timers read both (each ~1 us a call here)."""
    return time.perf_counter(), time.process_time()


def _scale_motion(a_from_b: np.ndarray, factor: float) -> np.ndarray:
    """The relative motion ``a_from_b`` scaled by ``factor`` (rotation vector and translation)."""
    if abs(factor - 1.0) < 1e-9:
        return a_from_b.copy()
    rvec, _ = cv2.Rodrigues(a_from_b[:3, :3])
    rot, _ = cv2.Rodrigues(rvec * factor)
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = a_from_b[:3, 3] * factor
    return out


class StereoOdometry:
    """Stereo VO of one run: ``track(frame) -> FrameEstimate`` per frame, ``result()`` at the end.

    ``calib`` is the rectified rig (pixels, baseline metres); frames must come in order.
    """

    def __init__(self, calib: StereoCalib, config: VOConfig | None = None) -> None:
        self.calib = calib
        self.config = config or VOConfig()
        self.K = calib.K.astype(np.float64)
        self._frames: list[FrameEstimate] = []
        self._keyframes: list[Keyframe] = []
        self._kf_obs: dict[int, StereoObservations] = {}
        self._segment: list[int] = []
        self._kf_first_lm: dict[int, int] = {}  # keyframe id -> its first new landmark id
        self._edge_cov: dict[tuple[int, int], np.ndarray] = {}
        self._edge_lost: dict[tuple[int, int], np.ndarray] = {}
        self._lm_xyz = np.zeros((4096, 3), np.float64)
        self._lm_desc = np.zeros((4096, 32), np.uint8)
        self._lm_anchor = np.zeros(4096, np.int64)  # the keyframe whose stereo made it
        self._lm_refined = np.zeros(4096, bool)  # selected by a BA window once
        # frames between keyframes awaiting refine_frames: (frame list index, keyframe id,
        # inlier pixels (n, 2), their landmark ids (n,)); refined kf_from_cam by list index
        self._pending: list[tuple[int, int, np.ndarray, np.ndarray]] = []
        self._refined: dict[int, np.ndarray] = {}
        self._n_lm = 0
        self._tracks_pts = np.zeros((0, 2), np.float32)
        self._tracks_lm = np.zeros(0, np.int64)
        self._kf_track_count = 0
        self._frames_since_kf = 0
        self._prev_pyr: Pyramid | None = None
        self._prev_pose = np.eye(4)
        self._prev_time = 0.0
        self._velocity: np.ndarray | None = None  # prev_from_cur of the last tracked step
        self._velocity_dt = 1.0
        self._timing: dict[str, float] = defaultdict(float)
        self._ba_errors: list[tuple[float, float]] = []
        self._lost_reasons: dict[str, int] = defaultdict(int)
        self._n_rejected = 0  # stereo observations dropped as BA outliers
        self._n_wide_pnp = 0  # frames whose pose took the wider PnP threshold

    # ------------------------------------------------------------------ public verb
    def track(self, frame: StereoFrame) -> FrameEstimate:
        """Estimate the pose of ``frame`` (the next stereo pair of the run) and return it."""
        cfg = self.config
        t_start = _clock()
        left, right = to_gray(frame.left), to_gray(frame.right)
        size = (self.calib.height, self.calib.width)
        if left.shape != size or right.shape != size:
            raise UserError(
                f"frame {frame.index}: images are {left.shape[1]}x{left.shape[0]} (left) and "
                f"{right.shape[1]}x{right.shape[0]} (right), the calibration is {size[1]}x{size[0]}"
            )
        if cfg.prefilter_sigma_px > 0:
            left = cv2.GaussianBlur(left, (0, 0), cfg.prefilter_sigma_px)
            right = cv2.GaussianBlur(right, (0, 0), cfg.prefilter_sigma_px)
        pyr = Pyramid.build(left, cfg.klt_window, max(cfg.klt_levels, cfg.stereo_levels))
        self._tick("convert", t_start)

        if not self._frames:
            pose = np.eye(4)
            n = self._make_keyframe(frame, left, right, pyr, pose, new_segment=True, force=True)
            ok = n >= cfg.min_inliers
            status, inliers = (TrackStatus.TRACKED if ok else TrackStatus.LOST), n
            if not ok:
                self._lost_reasons["too few stereo features"] += 1
            pose = self._keyframes[-1].world_from_cam
        else:
            dt = frame.timestamp - self._prev_time
            dt = dt if dt > 0 else self._velocity_dt
            predicted = self._prev_pose @ (
                _scale_motion(self._velocity, dt / self._velocity_dt)
                if self._velocity is not None
                else np.eye(4)
            )
            ok, pose, inliers, reason = self._track_motion(pyr, predicted, dt)
            self._frames_since_kf += 1
            if ok:
                status = TrackStatus.TRACKED
                self._velocity, self._velocity_dt = invert(self._prev_pose) @ pose, dt
                if self._need_keyframe(pose, inliers):
                    self._make_keyframe(frame, left, right, pyr, pose, new_segment=False)
                    pose = self._keyframes[-1].world_from_cam
            else:
                status, pose = TrackStatus.LOST, predicted
                self._lost_reasons[reason] += 1
                self._tracks_pts = np.zeros((0, 2), np.float32)
                self._tracks_lm = np.zeros(0, np.int64)
                if self._make_keyframe(frame, left, right, pyr, pose, new_segment=True) is not None:
                    pose = self._keyframes[-1].world_from_cam
        kf = self._keyframes[-1]
        if cfg.refine_frames and status == TrackStatus.TRACKED and kf.frame_index != frame.index:
            self._pending.append(
                (len(self._frames), kf.id, self._tracks_pts.copy(), self._tracks_lm.copy())
            )
        estimate = FrameEstimate(
            index=int(frame.index),
            timestamp=float(frame.timestamp),
            world_from_cam=pose.copy(),
            status=status,
            inliers=int(inliers),
            keyframe_id=kf.id,
            kf_from_cam=invert(kf.world_from_cam) @ pose,
        )
        self._frames.append(estimate)
        self._prev_pyr, self._prev_pose, self._prev_time = pyr, pose, float(frame.timestamp)
        self._tick("total", t_start)
        return estimate

    def result(self) -> VOResult:
        """Everything so far: every frame's pose (re-expressed through its keyframe's final,
        bundle-adjusted pose), keyframes, odometry edges between consecutive keyframes and the
        landmark table."""
        kf_world = {kf.id: kf.world_from_cam for kf in self._keyframes}
        refined = dict(self._refined)
        t0 = _clock()
        refined.update(self._refine_frames(self._pending))  # the frames of the last window
        self._tick("refine", t0)
        frames = []
        for i, f in enumerate(self._frames):
            kf_from_cam = refined.get(i, f.kf_from_cam)
            frames.append(
                FrameEstimate(
                    f.index,
                    f.timestamp,
                    kf_world[f.keyframe_id] @ kf_from_cam,
                    f.status,
                    f.inliers,
                    f.keyframe_id,
                    kf_from_cam.copy(),
                )
            )
        edges = []
        for a, b in zip(self._keyframes[:-1], self._keyframes[1:]):
            key = (a.id, b.id)
            if key in self._edge_lost:
                a_from_b = self._edge_lost[key]
                cov = self._model_covariance(a_from_b) * self.config.lost_sigma_scale**2
            else:
                a_from_b = invert(a.world_from_cam) @ b.world_from_cam
                cov = self._edge_cov.get(key)
                if cov is None:
                    cov = self._model_covariance(a_from_b)
            edges.append(OdometryEdge(a.id, b.id, a_from_b, cov))
        n_frames = len(self._frames)
        statuses = [f.status for f in self._frames]
        stats = {
            "frames": n_frames,
            "keyframes": len(self._keyframes),
            "landmarks": self._n_lm,
            "lost_frames": int(sum(s == TrackStatus.LOST for s in statuses)),
            "lost_reasons": dict(self._lost_reasons),
            "mean_inliers": float(np.mean([f.inliers for f in self._frames])) if n_frames else 0.0,
            "ba_runs": len(self._ba_errors),
            "ba_rejected_observations": self._n_rejected,
            "wide_pnp_frames": self._n_wide_pnp,
            "ba_error_before_mean": float(np.mean([e[0] for e in self._ba_errors]))
            if self._ba_errors
            else 0.0,
            "ba_error_after_mean": float(np.mean([e[1] for e in self._ba_errors]))
            if self._ba_errors
            else 0.0,
            # seconds spent in each stage of track(): wall (perf_counter) as "STAGE", process
            # CPU time (both OpenCV threads) as "STAGE_cpu"; "ba_*" are parts of "ba"
            "stage_s": {k: float(v) for k, v in self._timing.items()},
            "track_ms_per_frame": 1e3 * self._timing["total"] / n_frames if n_frames else 0.0,
        }
        return VOResult(
            frames,
            list(self._keyframes),
            edges,
            self._lm_xyz[: self._n_lm].copy(),
            self._lm_desc[: self._n_lm].copy(),
            stats,
        )

    # ------------------------------------------------------------------ motion
    def _tick(self, stage: str, start: tuple[float, float]) -> None:
        """Add the wall and CPU seconds since ``start`` (a :func:`_clock`) to ``stage``."""
        wall, cpu = _clock()
        self._timing[stage] += wall - start[0]
        self._timing[f"{stage}_cpu"] += cpu - start[1]

    def _track_motion(
        self, pyr: Pyramid, predicted: np.ndarray, dt: float
    ) -> tuple[bool, np.ndarray, int, str]:
        cfg = self.config
        pts, lm = self._tracks_pts, self._tracks_lm
        if len(pts) < cfg.min_inliers or self._prev_pyr is None:
            return False, predicted, 0, "too few tracks"
        t0 = _clock()
        world = self._lm_xyz[lm]
        cam_from_world = invert(predicted)
        cam = world @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
        guess = pts.copy()
        front = cam[:, 2] > 0.1
        proj = cam[front] @ self.K.T
        guess[front] = (proj[:, :2] / proj[:, 2:3]).astype(np.float32)
        tracked, valid = track_features(self._prev_pyr, pyr, pts, guess, cfg)
        self._tick("klt", t0)
        if valid.sum() < cfg.min_inliers:
            return False, predicted, int(valid.sum()), "too few tracks"
        t0 = _clock()
        obj = world[valid]
        img = tracked[valid].astype(np.float64)
        pnp = self._pnp(obj, img, cfg.pnp_reprojection_px)
        if (pnp is None or pnp[2].sum() < cfg.kf_min_inliers) and cfg.pnp_fallback_px:
            # noisy images (rain): too few tracks agree to a pixel; accept a wider band
            wide = self._pnp(obj, img, cfg.pnp_fallback_px)
            if wide is not None and (pnp is None or wide[2].sum() > pnp[2].sum()):
                pnp = wide
                self._n_wide_pnp += 1
        self._tick("pnp", t0)
        if pnp is None:
            return False, predicted, 0, "too few inliers"
        rvec, tvec, inliers = pnp
        n_in = int(inliers.sum())
        if n_in < cfg.min_inliers:
            return False, predicted, n_in, "too few inliers"
        cam_from_world = np.eye(4)
        cam_from_world[:3, :3] = cv2.Rodrigues(rvec)[0]
        cam_from_world[:3, 3] = tvec.reshape(3)
        pose = invert(cam_from_world)
        step = invert(self._prev_pose) @ pose
        if np.linalg.norm(step[:3, 3]) / dt > cfg.max_speed_mps:
            return False, predicted, n_in, "implausible speed"
        if np.degrees(rotation_angle(step[:3, :3])) / dt > cfg.max_rotation_rate_dps:
            return False, predicted, n_in, "implausible rotation"
        keep = np.flatnonzero(valid)[inliers]
        self._tracks_pts = tracked[keep]
        self._tracks_lm = lm[keep]
        return True, pose, n_in, ""

    def _pnp(
        self, obj: np.ndarray, img: np.ndarray, max_px: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Camera pose from landmarks ``obj`` (N, 3) world metres seen at pixels ``img`` (N, 2):
        AP3P in RANSAC, then Levenberg-Marquardt on the inliers, re-selected at ``max_px`` px
        and refined again. Returns (rvec, tvec) of ``cam_from_world`` and the inlier mask (N,),
        or None when RANSAC finds fewer than ``min_inliers``."""
        cfg = self.config
        try:
            ok, rvec, tvec, inl = cv2.solvePnPRansac(
                obj,
                img,
                self.K,
                None,
                iterationsCount=cfg.pnp_iterations,
                reprojectionError=max_px,
                confidence=cfg.pnp_confidence,
                flags=cv2.SOLVEPNP_AP3P,
            )
        except cv2.error:
            ok, inl = False, None
        if not ok or inl is None or len(inl) < cfg.min_inliers:
            return None
        inl = inl.reshape(-1)
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], self.K, None, rvec, tvec)
        proj, _ = cv2.projectPoints(obj, rvec, tvec, self.K, None)
        inliers = np.linalg.norm(proj.reshape(-1, 2) - img, axis=1) <= max_px
        if inliers.sum() >= cfg.min_inliers:
            rvec, tvec = cv2.solvePnPRefineLM(obj[inliers], img[inliers], self.K, None, rvec, tvec)
        return rvec, tvec, inliers

    def _need_keyframe(self, pose: np.ndarray, inliers: int) -> bool:
        cfg = self.config
        kf_from_cam = invert(self._keyframes[-1].world_from_cam) @ pose
        return (
            self._frames_since_kf >= cfg.kf_max_frames
            or float(np.linalg.norm(kf_from_cam[:3, 3])) > cfg.kf_max_translation_m
            or np.degrees(rotation_angle(kf_from_cam[:3, :3])) > cfg.kf_max_rotation_deg
            or inliers < cfg.kf_min_tracked_ratio * self._kf_track_count
            or inliers < cfg.kf_min_inliers
        )

    # ------------------------------------------------------------------ keyframes
    def _grow_landmarks(self, n: int) -> None:
        if self._n_lm + n <= len(self._lm_xyz):
            return
        size = max(2 * len(self._lm_xyz), self._n_lm + n)
        self._lm_xyz = np.resize(self._lm_xyz, (size, 3))
        self._lm_desc = np.resize(self._lm_desc, (size, 32))
        self._lm_anchor = np.resize(self._lm_anchor, size)
        self._lm_refined = np.resize(self._lm_refined, size)

    def _make_keyframe(
        self,
        frame: StereoFrame,
        left: np.ndarray,
        right: np.ndarray,
        pyr: Pyramid,
        pose: np.ndarray,
        new_segment: bool,
        force: bool = False,
    ) -> int | None:
        """Make the current frame a keyframe at ``pose`` (world_from_cam). Returns the number of
        stereo keypoints, or None (nothing changed) when a new segment would start with fewer
        than ``min_inliers`` of them and ``force`` is off."""
        cfg, c = self.config, self.calib
        t0 = _clock()
        tr_pts, tr_lm = self._tracks_pts, self._tracks_lm
        new_pts = detect_features(left, tr_pts, cfg)
        self._tick("detect", t0)
        t0 = _clock()
        right_pyr = Pyramid.build(right, cfg.klt_window, cfg.stereo_levels)
        fxb = c.fx * c.baseline
        if len(tr_pts):  # tracked landmarks: disparity predicted from their depth
            cam_from_world = invert(pose)
            z = self._lm_xyz[tr_lm] @ cam_from_world[2, :3] + cam_from_world[2, 3]
            tr_guess = fxb / np.maximum(z, 0.5)
            new_guess = float(np.median(tr_guess))
        else:
            tr_guess, new_guess = np.zeros(0), 0.0
        n_tr = len(tr_pts)
        tr_levels = cfg.stereo_tracked_levels
        if tr_levels is None or tr_levels == cfg.stereo_levels:
            guess = np.concatenate([tr_guess, np.full(len(new_pts), new_guess)])
            disp, ok = stereo_match(pyr, right_pyr, np.vstack([tr_pts, new_pts]), guess, cfg)
            tr_disp, tr_ok, new_disp, new_ok = disp[:n_tr], ok[:n_tr], disp[n_tr:], ok[n_tr:]
        else:  # the predicted disparities of tracked landmarks need a shallower search
            tr_disp, tr_ok = stereo_match(pyr, right_pyr, tr_pts, tr_guess, cfg, tr_levels)
            new_disp, new_ok = stereo_match(pyr, right_pyr, new_pts, new_guess, cfg)
        self._tick("stereo", t0)
        n_stereo = int(tr_ok.sum() + new_ok.sum())
        if new_segment and n_stereo < cfg.min_inliers and not force:
            return None

        t0 = _clock()
        new_pts, new_disp = new_pts[new_ok], new_disp[new_ok]
        new_ids = np.arange(self._n_lm, self._n_lm + len(new_pts), dtype=np.int64)
        new_cam = triangulate(new_pts, new_disp, c.fx, c.fy, c.cx, c.cy, c.baseline)
        self._grow_landmarks(len(new_pts))
        self._lm_xyz[new_ids] = new_cam @ pose[:3, :3].T + pose[:3, 3]
        self._lm_anchor[new_ids] = len(self._keyframes)
        self._lm_refined[new_ids] = False
        self._n_lm += len(new_pts)

        kp = np.vstack([tr_pts[tr_ok], new_pts]).astype(np.float32)
        disp = np.concatenate([tr_disp[tr_ok], new_disp])
        lm_ids = np.concatenate([tr_lm[tr_ok], new_ids])
        desc = describe(left, kp, orb_angles(left, kp))
        self._lm_desc[new_ids] = desc[int(tr_ok.sum()) :]
        kf_id = len(self._keyframes)
        self._kf_first_lm[kf_id] = int(new_ids[0]) if len(new_ids) else self._n_lm
        keyframe = Keyframe(
            id=kf_id,
            frame_index=int(frame.index),
            timestamp=float(frame.timestamp),
            world_from_cam=pose.copy(),
            keypoints=kp,
            descriptors=desc,
            points_cam=triangulate(kp, disp, c.fx, c.fy, c.cx, c.cy, c.baseline),
            landmark_ids=lm_ids,
        )
        uv = np.stack([kp[:, 0], kp[:, 0] - disp, kp[:, 1]], axis=1).astype(np.float64)
        self._kf_obs[kf_id] = StereoObservations(lm_ids, uv)
        self._keyframes.append(keyframe)
        self._tracks_pts = np.vstack([tr_pts, new_pts]).astype(np.float32)
        self._tracks_lm = np.concatenate([tr_lm, new_ids])
        self._kf_track_count = len(self._tracks_lm)
        self._frames_since_kf = 0
        self._tick("describe", t0)

        if new_segment:
            if self._pending:  # the old segment's keyframes are final
                self._refined.update(self._refine_frames(self._pending))
                self._pending = []
            if self._segment:
                prev = self._keyframes[self._segment[-1]]
                self._edge_lost[(prev.id, kf_id)] = invert(prev.world_from_cam) @ pose
            self._segment = [kf_id]
        else:
            self._segment.append(kf_id)
            self._bundle_adjust()
        return n_stereo

    def _bundle_adjust(self) -> None:
        cfg = self.config
        window = self._segment[-cfg.ba_window :]
        for k in [k for k in self._kf_obs if k not in window]:  # no later window holds these
            del self._kf_obs[k]  # (nor their cached GTSAM factors)
        if self._pending and self._pending[0][1] < window[0]:  # their keyframes are final now
            t0 = _clock()
            done = [p for p in self._pending if p[1] < window[0]]
            self._pending = [p for p in self._pending if p[1] >= window[0]]
            self._refined.update(self._refine_frames(done))
            self._tick("refine", t0)
        if not cfg.ba_enabled or len(window) < 2:
            return
        t0 = _clock()
        poses = {k: self._keyframes[k].world_from_cam for k in window}
        obs = {k: self._kf_obs[k] for k in window}
        res = local_bundle_adjustment(
            self.calib, poses, obs, self._lm_xyz, cfg, covariances=cfg.covariance == "marginals"
        )
        self._tick("ba", t0)
        if res is None:
            return
        for key, value in res.timing_s.items():
            self._timing[f"ba_{key}"] += value
        if not res.error_after <= res.error_before:
            return
        self._ba_errors.append((res.error_before, res.error_after))
        if cfg.ba_move_unselected:
            # a landmark the window left out is still its keyframe's stereo measurement: it
            # follows that keyframe, so that the frames tracked on it agree with the window
            lo = min(self._kf_first_lm[k] for k in window)
            ids = np.arange(lo, self._n_lm)
            ids = ids[~np.isin(ids, res.landmark_ids)]
            anchors = self._lm_anchor[ids]
            for k, p in res.poses.items():
                sel = ids[anchors == k]
                if len(sel):
                    move = p @ invert(self._keyframes[k].world_from_cam)
                    self._lm_xyz[sel] = self._lm_xyz[sel] @ move[:3, :3].T + move[:3, 3]
        for k, p in res.poses.items():
            self._keyframes[k].world_from_cam = p
        self._lm_xyz[res.landmark_ids] = res.landmarks_world
        self._lm_refined[res.landmark_ids] = True
        self._edge_cov.update(res.relative_covariances)
        if cfg.ba_outlier_px is not None:
            t0 = _clock()
            self._reject_outliers(window, cfg.ba_outlier_px)
            self._tick("outliers", t0)

    def _refine_frames(
        self, pending: list[tuple[int, int, np.ndarray, np.ndarray]]
    ) -> dict[int, np.ndarray]:
        """Re-estimate the pose of frames tracked between keyframes against the landmarks as
        bundle adjustment left them (Gauss-Newton on the frame's own PnP inliers, from
        its pose through its keyframe's current pose; they agreed to ``pnp_reprojection_px``
        when tracked). Tracking used landmarks in two frames at once: the ones a window adjusted,
        and the newest keyframe's own, still where its pose before adjustment put them; in turns
        the latter carry most tracks and the frames after a keyframe were off by that keyframe's
        adjustment (steps into it long, out of it short). Only landmarks some window adjusted
        are used. Returns ``kf_from_cam`` by index into the frame list."""
        cfg = self.config
        out: dict[int, np.ndarray] = {}
        for i, kf_id, pts, lm in pending:
            use = self._lm_refined[lm]
            if use.sum() < cfg.min_inliers:
                continue
            kf_world = self._keyframes[kf_id].world_from_cam
            cam_from_world = invert(kf_world @ self._frames[i].kf_from_cam)
            obj, img = self._lm_xyz[lm[use]], pts[use].astype(np.float64)
            for _ in range(REFINE_STEPS):
                cam_from_world = self._gauss_newton_pose(cam_from_world, obj, img)
            out[i] = invert(kf_world) @ invert(cam_from_world)
        return out

    def _gauss_newton_pose(
        self, cam_from_world: np.ndarray, obj: np.ndarray, img: np.ndarray
    ) -> np.ndarray:
        """One Gauss-Newton step of ``cam_from_world`` (4x4) on the reprojection error of
        landmarks ``obj`` (N, 3) world metres seen at ``img`` (N, 2) pixels (left perturbation
        ``exp([w, v]) @ cam_from_world``)."""
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        p = obj @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
        x, y, iz = p[:, 0], p[:, 1], 1.0 / p[:, 2]
        xz, yz = x * iz, y * iz
        res = np.concatenate([fx * xz + cx - img[:, 0], fy * yz + cy - img[:, 1]])
        zero = np.zeros_like(x)
        ju = np.stack(
            [-fx * xz * yz, fx * (1 + xz * xz), -fx * yz, fx * iz, zero, -fx * xz * iz], 1
        )
        jv = np.stack([-fy * (1 + yz * yz), fy * xz * yz, fy * xz, zero, fy * iz, -fy * yz * iz], 1)
        J = np.concatenate([ju, jv])
        delta = np.linalg.solve(J.T @ J, -J.T @ res)
        step = np.eye(4)
        step[:3, :3] = cv2.Rodrigues(delta[:3])[0]
        step[:3, 3] = delta[3:]
        return step @ cam_from_world

    def _reject_outliers(self, window: list[int], max_px: float) -> None:
        """Drop the stereo observations of the ``window`` keyframes whose (uL, uR, v) residual
        after BA exceeds ``max_px`` pixels (or whose landmark is behind the camera), so that no
        later window uses them; a landmark rejected in the newest keyframe is no longer tracked.
        These are mostly tracks that slid along an edge or across an occlusion boundary."""
        rejected_newest = np.zeros(0, np.int64)
        for k in window:
            obs = self._kf_obs[k]
            pose = self._keyframes[k].world_from_cam
            bad = (
                stereo_residuals(self.calib, pose, self._lm_xyz[obs.landmark_ids], obs.uv) > max_px
            )
            if not bad.any():
                continue
            self._kf_obs[k] = obs.subset(~bad)
            self._n_rejected += int(bad.sum())
            if k == window[-1]:
                rejected_newest = obs.landmark_ids[bad]
        if len(rejected_newest):
            keep = ~np.isin(self._tracks_lm, rejected_newest)
            self._tracks_pts, self._tracks_lm = self._tracks_pts[keep], self._tracks_lm[keep]

    def _model_covariance(self, a_from_b: np.ndarray) -> np.ndarray:
        cfg = self.config
        dist = max(float(np.linalg.norm(a_from_b[:3, 3])), 0.1)
        sr = np.radians(cfg.model_sigma_rot_deg) * dist
        st = cfg.model_sigma_trans_m * dist
        return np.diag([sr**2] * 3 + [st**2] * 3)


def run_odometry(
    sequence: StereoSequence, config: VOConfig | None = None, progress: bool = True
) -> VOResult:
    """Run :class:`StereoOdometry` over every frame of ``sequence`` (in order) and return its
    :class:`VOResult`. A tqdm bar is shown when ``progress`` and stderr is a terminal."""
    from tqdm import tqdm

    odometry = StereoOdometry(sequence.calib, config)
    bar = tqdm(
        total=len(sequence),
        desc=f"vo {sequence.name}",
        unit="frame",
        disable=not (progress and sys.stderr.isatty()),
    )
    t0 = time.perf_counter()
    for i in range(len(sequence)):
        estimate = odometry.track(sequence[i])
        bar.set_postfix(inliers=estimate.inliers, status=estimate.status.value, refresh=False)
        bar.update(1)
    bar.close()
    result = odometry.result()
    result.stats["wall_s"] = time.perf_counter() - t0
    result.stats["wall_ms_per_frame"] = 1e3 * result.stats["wall_s"] / max(len(sequence), 1)
    return result
