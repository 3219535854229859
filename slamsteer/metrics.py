"""Trajectory metrics: KITTI devkit t_rel/r_rel, ATE, RPE and final drift.

Every function takes poses as (N, 4, 4) float64 ``world_from_cam`` arrays (ground truth ``gt``
first, estimate ``est`` second; frame ``i`` of one is frame ``i`` of the other) and returns a
small frozen dataclass whose ``as_dict()`` is JSON-ready. The ground truth and the estimate may
live in different world frames: ATE aligns them (Umeyama), the relative metrics do not need to.

Units (also in every key name):

- ``t_rel_pct``: KITTI devkit translational error, percent (metres of error per 100 m driven);
- ``r_rel_deg_per_100m``: KITTI devkit rotational error, degrees per 100 m driven, the unit most
  papers report (the devkit itself stores radians per metre, the KITTI web table shows deg/m:
  divide by 100);
- ATE / RPE translation in metres, rotation in degrees;
- final drift in percent of the ground-truth path length (and degrees).

The devkit part follows ``evaluate_odometry.cpp`` of the KITTI odometry development kit
(``trajectoryDistances``, ``lastFrameFromSegmentLength``, ``calcSequenceErrors``): segments of
lengths 100..800 m start every 10 frames, the segment ends at the first frame whose path distance
(measured on the ground truth) exceeds the start's by more than the length, the error of a segment
is ``inv(inv(est_a) est_b) @ (inv(gt_a) gt_b)``, t_err = translation norm / length, r_err = angle /
length, and the results are the means over all segments of all lengths. The devkit computes in
float32; this module in float64 (differences are of order 1e-7 relative).

ATE and RPE agree with ``evo`` (``evo.core.metrics.APE`` / ``RPE`` after
``PosePath3D.align(correct_scale=...)``); ``tests/test_metrics.py`` checks it to 1e-6.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from slamsteer.errors import UserError
from slamsteer.geometry import invert, rotation_angle

#: Segment lengths of the KITTI odometry benchmark (metres).
KITTI_LENGTHS: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
#: Short segments (metres) for sequences too short for the KITTI lengths, e.g. the 60 m excerpt.
SHORT_LENGTHS: tuple[float, ...] = (5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0, 45.0, 50.0)
#: Segment starts every this many frames, as in the devkit (one second of KITTI at 10 Hz).
KITTI_STEP_FRAMES = 10

AlignMode = Literal["se3", "sim3", "none"]
ALIGN_MODES: tuple[str, ...] = ("se3", "sim3", "none")


# --------------------------------------------------------------------------------------------
# helpers


def _as_poses(poses: np.ndarray, name: str) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"{name}: expected (N, 4, 4) poses, got shape {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError(f"{name}: poses hold NaN or infinite values")
    return poses


def _check_pair(gt: np.ndarray, est: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gt, est = _as_poses(gt, "gt"), _as_poses(est, "est")
    if len(gt) != len(est):
        raise ValueError(f"gt has {len(gt)} poses but est has {len(est)}; associate them first")
    if len(gt) == 0:
        raise ValueError("empty trajectories")
    return gt, est


def _stats(values: np.ndarray) -> dict[str, float]:
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        nan = float("nan")
        return {"rmse": nan, "mean": nan, "median": nan, "std": nan, "min": nan, "max": nan}
    return {
        "rmse": float(np.sqrt(np.mean(values**2))),
        "mean": float(np.mean(values)),
        "median": float(np.median(values)),
        "std": float(np.std(values)),
        "min": float(np.min(values)),
        "max": float(np.max(values)),
    }


def _jsonable(obj: object) -> object:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None  # strict JSON has no NaN
    return obj


# --------------------------------------------------------------------------------------------
# alignment


@dataclass(frozen=True)
class Alignment:
    """A similarity ``gt_world_from_est_world``: ``p_gt = scale * rotation @ p_est +
    translation``."""

    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0
    mode: str = "none"
    #: The positions span less than a plane (a straight drive): the rotation about the line is
    #: not determined by the data (any choice gives the same, minimal, ATE).
    degenerate: bool = False

    def apply(self, world_from_cam: np.ndarray) -> np.ndarray:
        """Move (N, 4, 4) estimated poses into the ground-truth world (rotation stays
        orthonormal)."""
        poses = np.array(world_from_cam, dtype=np.float64, copy=True)
        poses[:, :3, :3] = self.rotation @ poses[:, :3, :3]
        poses[:, :3, 3] = self.scale * poses[:, :3, 3] @ self.rotation.T + self.translation
        return poses

    def as_dict(self) -> dict:
        return {
            "mode": self.mode,
            "scale": float(self.scale),
            "rotation": self.rotation.tolist(),
            "translation_m": self.translation.tolist(),
            "degenerate": self.degenerate,
        }


def umeyama_alignment(
    gt_xyz: np.ndarray, est_xyz: np.ndarray, mode: AlignMode = "se3"
) -> Alignment:
    """Least-squares similarity (Umeyama 1991) taking ``est_xyz`` (N, 3) onto ``gt_xyz`` (N, 3).

    ``mode``: ``se3`` (rotation + translation), ``sim3`` (also scale) or ``none`` (identity).
    Collinear points (a straight drive), where evo refuses to align, give one of the equally good
    solutions and ``degenerate=True``; identical estimated points keep scale 1.
    """
    if mode not in ALIGN_MODES:
        raise ValueError(f"align mode {mode!r}; valid: {', '.join(ALIGN_MODES)}")
    if mode == "none":
        return Alignment(mode="none")
    x = np.asarray(est_xyz, dtype=np.float64)
    y = np.asarray(gt_xyz, dtype=np.float64)
    mean_x, mean_y = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mean_x, y - mean_y
    sigma_x = float(np.mean(np.sum(xc**2, axis=1)))
    cov = yc.T @ xc / len(x)
    u, d, vt = np.linalg.svd(cov)
    degenerate = bool(np.count_nonzero(d > np.finfo(d.dtype).eps) < 2)
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        s[2, 2] = -1.0
    rotation = u @ s @ vt
    scale = 1.0
    if mode == "sim3" and sigma_x > np.finfo(np.float64).tiny:
        scale = float(np.trace(np.diag(d) @ s) / sigma_x)
    translation = mean_y - scale * rotation @ mean_x
    return Alignment(rotation, translation, scale, mode, degenerate)


def align_trajectory(
    gt: np.ndarray, est: np.ndarray, mode: AlignMode = "se3"
) -> tuple[np.ndarray, Alignment]:
    """``est`` (N, 4, 4) moved into the frame of ``gt`` by :func:`umeyama_alignment` on
    positions."""
    gt, est = _check_pair(gt, est)
    alignment = umeyama_alignment(gt[:, :3, 3], est[:, :3, 3], mode)
    return alignment.apply(est), alignment


# --------------------------------------------------------------------------------------------
# ATE


@dataclass(frozen=True)
class ATEResult:
    """Absolute trajectory error after alignment.

    ``trans_m``: statistics (rmse, mean, median, std, min, max) of ``|p_est_aligned - p_gt|`` in
    metres; ``rot_deg``: of the angle of ``inv(est_aligned) @ gt`` in degrees (evo's APE with
    ``rotation_angle_deg``); ``errors_m`` (N,) the per-frame translation errors.
    """

    trans_m: dict[str, float]
    rot_deg: dict[str, float]
    alignment: Alignment
    errors_m: np.ndarray
    num_poses: int

    @property
    def rmse_m(self) -> float:
        return self.trans_m["rmse"]

    def as_dict(self) -> dict:
        return {
            "rmse_m": self.rmse_m,
            "trans_m": self.trans_m,
            "rot_deg": self.rot_deg,
            "num_poses": self.num_poses,
            "alignment": self.alignment.as_dict(),
        }


def ate(gt: np.ndarray, est: np.ndarray, align: AlignMode = "se3") -> ATEResult:
    """ATE of ``est`` against ``gt`` (both (N, 4, 4) world_from_cam) after ``align``."""
    gt, est = _check_pair(gt, est)
    if align != "none" and len(gt) < 3:
        raise ValueError(f"{align} alignment needs at least 3 poses, got {len(gt)}")
    aligned, alignment = align_trajectory(gt, est, align)
    errors = np.linalg.norm(aligned[:, :3, 3] - gt[:, :3, 3], axis=1)
    rot_err = np.degrees(rotation_angle(np.swapaxes(aligned[:, :3, :3], 1, 2) @ gt[:, :3, :3]))
    return ATEResult(_stats(errors), _stats(rot_err), alignment, errors, len(gt))


# --------------------------------------------------------------------------------------------
# RPE


def path_distances(world_from_cam: np.ndarray) -> np.ndarray:
    """Cumulative path length (N,) in metres along the camera positions; 0 at frame 0.

    The devkit's ``trajectoryDistances``.
    """
    poses = _as_poses(world_from_cam, "poses")
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def rpe_pairs(
    gt: np.ndarray,
    delta: float,
    unit: Literal["frames", "m"] = "frames",
    all_pairs: bool = False,
    rel_tol: float = 0.1,
) -> list[tuple[int, int]]:
    """Frame pairs (i, j) of the RPE, chosen on the ground truth ``gt`` (N, 4, 4).

    ``unit="frames"``: j = i + delta; consecutive pairs start every ``delta`` frames, or every
    frame with ``all_pairs``. ``unit="m"``: consecutive pairs end where the path since the pair's
    start reaches ``delta`` metres; with ``all_pairs`` each frame is paired with the frame whose
    path distance ahead is nearest to ``delta`` if within ``delta * rel_tol``. Same rules as evo's
    ``filter_pairs_by_index`` / ``filter_pairs_by_path``.
    """
    n = len(gt)
    if unit == "frames":
        step = int(delta)
        if step != delta or step < 1:
            raise ValueError(f"RPE delta in frames must be a positive integer, got {delta}")
        if all_pairs:
            return [(i, i + step) for i in range(n - step)]
        ids = list(range(0, n, step))
        return list(zip(ids, ids[1:]))
    if unit != "m":
        raise ValueError(f"RPE unit {unit!r}; valid: frames, m")
    if not delta > 0:
        raise ValueError(f"RPE delta in metres must be positive, got {delta}")
    dist = path_distances(gt)
    if all_pairs:
        tol = delta * rel_tol
        pairs = []
        for i in range(n - 1):
            ahead = dist[i + 1 :] - dist[i]
            k = int(np.argmin(np.abs(ahead - delta)))
            if abs(ahead[k] - delta) <= tol:
                pairs.append((i, i + 1 + k))
        return pairs
    steps = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)
    ids, current = [0], 0.0
    for i, step_m in enumerate(steps, start=1):
        current += float(step_m)
        if current >= delta:
            ids.append(i)
            current = 0.0
    return list(zip(ids, ids[1:]))


@dataclass(frozen=True)
class RPEResult:
    """Relative pose error over frame pairs (i, j).

    The error pose of a pair is ``inv(inv(gt_i) gt_j) @ (inv(est_i) est_j)`` (TUM RGB-D / evo);
    ``trans_m`` are statistics of its translation norm (metres), ``rot_deg`` of its angle (deg).
    """

    trans_m: dict[str, float]
    rot_deg: dict[str, float]
    delta: float
    unit: str
    all_pairs: bool
    num_pairs: int

    def as_dict(self) -> dict:
        return {
            "delta": self.delta,
            "unit": self.unit,
            "all_pairs": self.all_pairs,
            "num_pairs": self.num_pairs,
            "trans_m": self.trans_m,
            "rot_deg": self.rot_deg,
        }


def rpe(
    gt: np.ndarray,
    est: np.ndarray,
    delta: float = 1,
    unit: Literal["frames", "m"] = "frames",
    all_pairs: bool = False,
    rel_tol: float = 0.1,
) -> RPEResult:
    """RPE of ``est`` against ``gt`` ((N, 4, 4) world_from_cam each) for a delta in frames or
    metres.

    Pairs are chosen on the ground truth (:func:`rpe_pairs`; evo with
    ``pairs_from_reference=True``). No alignment is needed: the error is frame-independent (up to
    scale: a scaled estimate shows its scale error here).
    """
    gt, est = _check_pair(gt, est)
    pairs = rpe_pairs(gt, delta, unit, all_pairs, rel_tol)
    if not pairs:
        return RPEResult(
            _stats(np.array([])), _stats(np.array([])), float(delta), unit, all_pairs, 0
        )
    i, j = np.array(pairs).T
    gt_rel = invert(gt[i]) @ gt[j]
    est_rel = invert(est[i]) @ est[j]
    err = invert(gt_rel) @ est_rel
    trans = np.linalg.norm(err[:, :3, 3], axis=1)
    rot = np.degrees(rotation_angle(err[:, :3, :3]))
    return RPEResult(_stats(trans), _stats(rot), float(delta), unit, all_pairs, len(pairs))


# --------------------------------------------------------------------------------------------
# KITTI devkit


def last_frame_from_segment_length(dist: np.ndarray, first_frame: int, length: float) -> int:
    """First frame ``i >= first_frame`` with ``dist[i] > dist[first_frame] + length``; -1 if none.

    The devkit's ``lastFrameFromSegmentLength``; ``dist`` from :func:`path_distances` of the GT.
    """
    dist = np.asarray(dist)
    hits = np.nonzero(dist[first_frame:] > dist[first_frame] + length)[0]
    return int(first_frame + hits[0]) if hits.size else -1


def _devkit_rotation_error(pose_error: np.ndarray) -> np.ndarray:
    """The devkit's ``rotationError``: arccos of the trace, as the C++ computes it (kept here, not
    :func:`~slamsteer.geometry.rotation_angle`, so that the port stays exact)."""
    d = 0.5 * (np.trace(pose_error[..., :3, :3], axis1=-2, axis2=-1) - 1.0)
    return np.arccos(np.clip(d, -1.0, 1.0))


@dataclass(frozen=True)
class KittiSegment:
    """One devkit segment: frames first..last, nominal length (m), errors per metre."""

    first_frame: int
    last_frame: int
    length_m: float
    t_err_per_m: float
    r_err_rad_per_m: float


@dataclass(frozen=True)
class KittiResult:
    """KITTI devkit errors: ``t_rel_pct`` (%), ``r_rel_deg_per_100m`` (deg / 100 m).

    ``per_length``: the same two numbers per segment length (m) that had segments; ``segments``:
    every segment. Both means are NaN when no segment fits (the path is shorter than every length).
    """

    t_rel_pct: float
    r_rel_deg_per_100m: float
    lengths_m: tuple[float, ...]
    step_frames: int
    num_segments: int
    per_length: dict[float, dict[str, float]]
    segments: tuple[KittiSegment, ...]

    def as_dict(self, with_segments: bool = False) -> dict:
        out = {
            "t_rel_pct": self.t_rel_pct,
            "r_rel_deg_per_100m": self.r_rel_deg_per_100m,
            "lengths_m": list(self.lengths_m),
            "step_frames": self.step_frames,
            "num_segments": self.num_segments,
            "per_length": {f"{k:g}": v for k, v in self.per_length.items()},
        }
        if with_segments:
            out["segments"] = [dataclasses.asdict(s) for s in self.segments]
        return out


def kitti_errors(
    gt: np.ndarray,
    est: np.ndarray,
    lengths: Sequence[float] = KITTI_LENGTHS,
    step_frames: int = KITTI_STEP_FRAMES,
) -> KittiResult:
    """KITTI odometry devkit t_rel / r_rel of ``est`` against ``gt`` ((N, 4, 4) world_from_cam).

    Segments start every ``step_frames`` frames and have the given ``lengths`` (m, measured on
    the GT path); see the module docstring. The estimate's world frame does not matter.
    """
    gt, est = _check_pair(gt, est)
    if step_frames < 1:
        raise ValueError(f"step_frames must be >= 1, got {step_frames}")
    lengths = tuple(float(v) for v in lengths)
    if not lengths or min(lengths) <= 0:
        raise ValueError(f"segment lengths must be positive, got {lengths}")
    dist = path_distances(gt)
    # lastFrameFromSegmentLength for every (start, length) at once: dist is non-decreasing, so the
    # first frame strictly beyond dist[first] + length is a right-sided binary search.
    starts = np.arange(0, len(gt), step_frames)
    a = np.repeat(starts, len(lengths))
    seg_len = np.tile(np.array(lengths), len(starts))
    b = np.searchsorted(dist, dist[a] + seg_len, side="right")
    keep = b < len(gt)
    a, b, seg_len = a[keep], b[keep], seg_len[keep]
    if a.size == 0:
        nan = float("nan")
        return KittiResult(nan, nan, lengths, step_frames, 0, {}, ())
    # General inverses, as the devkit's Matrix::inv (file poses are not exactly orthonormal).
    delta_gt = np.linalg.inv(gt[a]) @ gt[b]
    delta_est = np.linalg.inv(est[a]) @ est[b]
    pose_error = np.linalg.inv(delta_est) @ delta_gt
    t_err = np.linalg.norm(pose_error[:, :3, 3], axis=1) / seg_len
    r_err = _devkit_rotation_error(pose_error) / seg_len
    per_length = {}
    for length in lengths:
        sel = seg_len == length
        if sel.any():
            per_length[length] = {
                "t_rel_pct": float(100.0 * t_err[sel].mean()),
                "r_rel_deg_per_100m": float(np.degrees(r_err[sel].mean()) * 100.0),
                "num_segments": int(sel.sum()),
            }
    segments = tuple(
        KittiSegment(int(first), int(last), float(s), float(t), float(r))
        for first, last, s, t, r in zip(a, b, seg_len, t_err, r_err)
    )
    return KittiResult(
        float(100.0 * t_err.mean()),
        float(np.degrees(r_err.mean()) * 100.0),
        lengths,
        step_frames,
        len(segments),
        per_length,
        segments,
    )


def parse_segments(text: str) -> tuple[float, ...]:
    """``"kitti"`` -> :data:`KITTI_LENGTHS`, ``"short"`` -> :data:`SHORT_LENGTHS`, ``"5,10,20"`` ->
    lengths (m)."""
    key = text.strip().lower()
    if key == "kitti":
        return KITTI_LENGTHS
    if key == "short":
        return SHORT_LENGTHS
    try:
        lengths = tuple(float(v) for v in key.split(",") if v.strip())
    except ValueError:
        raise UserError(
            f"--segments {text!r}: expected 'kitti', 'short' or lengths in metres like 100,200"
        ) from None
    if not lengths or min(lengths) <= 0:
        raise UserError(f"--segments {text!r}: segment lengths must be positive metres")
    return lengths


def auto_lengths(gt: np.ndarray) -> tuple[float, ...]:
    """KITTI lengths when the GT path is longer than the shortest of them (100 m), else short
    ones."""
    return KITTI_LENGTHS if path_distances(gt)[-1] > KITTI_LENGTHS[0] else SHORT_LENGTHS


# --------------------------------------------------------------------------------------------
# drift


@dataclass(frozen=True)
class DriftResult:
    """End-point drift: the error of the motion from the first to the last frame.

    ``trans_m`` is ``|t(inv(inv(gt_0) gt_N) @ inv(est_0) est_N)|`` (the end-point error once both
    trajectories start at the same pose), ``trans_pct`` that divided by the GT path length
    ``path_m`` in percent, ``rot_deg`` the angle of that error pose.
    """

    trans_m: float
    trans_pct: float
    rot_deg: float
    path_m: float

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def final_drift(gt: np.ndarray, est: np.ndarray) -> DriftResult:
    """End-point drift of ``est`` against ``gt`` ((N, 4, 4) world_from_cam), start-aligned."""
    gt, est = _check_pair(gt, est)
    gt_rel = invert(gt[0]) @ gt[-1]
    est_rel = invert(est[0]) @ est[-1]
    err = invert(gt_rel) @ est_rel
    trans = float(np.linalg.norm(err[:3, 3]))
    path = float(path_distances(gt)[-1])
    pct = 100.0 * trans / path if path > 0 else float("nan")
    return DriftResult(trans, pct, float(np.degrees(rotation_angle(err[:3, :3]))), path)


# --------------------------------------------------------------------------------------------
# everything at once


def trajectory_metrics(
    gt: np.ndarray,
    est: np.ndarray,
    align: AlignMode = "se3",
    segments: Sequence[float] | str = "auto",
    step_frames: int = KITTI_STEP_FRAMES,
    rpe_delta: float = 1,
    rpe_unit: Literal["frames", "m"] = "frames",
    valid: np.ndarray | None = None,
) -> dict:
    """All metrics of ``est`` against ``gt`` ((N, 4, 4) world_from_cam, frame-associated).

    ``segments``: lengths in metres, or ``"kitti"``, ``"short"``, ``"auto"`` (:func:`auto_lengths`).
    ``valid`` (N,) bool: the frames to evaluate (e.g. not lost); by default every frame whose
    ``est`` and ``gt`` poses are finite. The other frames are dropped before every metric (the
    devkit then counts its 10-frame starts on the kept frames) and counted in ``num_dropped``.
    Returns a JSON-ready dict (the content of a ``metrics.json``; NaN is written as null)::

        {"num_poses", "num_dropped", "path_length_m",
         "kitti": {"t_rel_pct", "r_rel_deg_per_100m", "lengths_m", "num_segments", ...},
         "ate": {"align", "rmse_m", "trans_m": {...}, "rot_deg": {...}, "alignment": {...}},
         "rpe": {"delta", "unit", "trans_m": {...}, "rot_deg": {...}, ...},
         "drift": {"trans_m", "trans_pct", "rot_deg", "path_m"}, "units": {...}}
    """
    gt = np.asarray(gt, dtype=np.float64)
    est = np.asarray(est, dtype=np.float64)
    if gt.shape != est.shape:
        raise ValueError(f"gt has shape {gt.shape} but est {est.shape}; associate them first")
    finite = np.isfinite(gt).all(axis=(1, 2)) & np.isfinite(est).all(axis=(1, 2))
    keep = finite if valid is None else np.asarray(valid, dtype=bool) & finite
    if keep.shape != (len(gt),):
        raise ValueError(f"valid has shape {np.shape(valid)}, expected ({len(gt)},)")
    num_dropped = int(len(gt) - keep.sum())
    gt, est = _check_pair(gt[keep], est[keep])
    if isinstance(segments, str):
        lengths = (
            auto_lengths(gt) if segments.strip().lower() == "auto" else parse_segments(segments)
        )
    else:
        lengths = tuple(float(v) for v in segments)
    kitti = kitti_errors(gt, est, lengths, step_frames)
    out: dict = {
        "num_poses": len(gt),
        "num_dropped": num_dropped,
        "path_length_m": float(path_distances(gt)[-1]),
    }
    out["kitti"] = kitti.as_dict()
    ate_res = ate(gt, est, align) if len(gt) >= 3 or align == "none" else None
    out["ate"] = (
        {"align": align, **ate_res.as_dict()} if ate_res else {"align": align, "rmse_m": None}
    )
    out["rpe"] = rpe(gt, est, rpe_delta, rpe_unit).as_dict()
    out["drift"] = final_drift(gt, est).as_dict()
    out["units"] = {
        "t_rel_pct": "percent of segment length",
        "r_rel_deg_per_100m": "degrees per 100 m",
        "ate": "metres / degrees",
        "rpe": "metres / degrees per pair",
        "drift": "metres, percent of GT path length, degrees",
    }
    return _jsonable(out)  # type: ignore[return-value]


# --------------------------------------------------------------------------------------------
# files


def associate_by_time(
    times_a: np.ndarray, times_b: np.ndarray, max_diff: float = 0.01
) -> tuple[np.ndarray, np.ndarray]:
    """Indices (ia, ib) pairing each stamp of ``times_a`` (s) with the nearest of ``times_b``.

    A pair is kept when the two stamps differ by at most ``max_diff`` seconds; each stamp of ``b``
    is used at most once (the closer of two candidates wins). ``times_b`` must be sorted.
    """
    a = np.asarray(times_a, dtype=np.float64)
    b = np.asarray(times_b, dtype=np.float64)
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    if np.any(np.diff(b) < 0):
        order = np.argsort(b, kind="stable")
        ia, ib = associate_by_time(a, b[order], max_diff)
        return ia, order[ib]
    hi = np.clip(np.searchsorted(b, a), 0, len(b) - 1)
    lo = np.clip(hi - 1, 0, len(b) - 1)
    pick = np.where(np.abs(b[lo] - a) <= np.abs(b[hi] - a), lo, hi)
    diff = np.abs(b[pick] - a)
    keep = diff <= max_diff
    ia, ib, diff = np.nonzero(keep)[0], pick[keep], diff[keep]
    order = np.lexsort((diff, ib))  # by b index, closest first
    _, first = np.unique(ib[order], return_index=True)
    chosen = np.sort(order[first])
    return ia[chosen], ib[chosen]


@dataclass(frozen=True)
class PosePair:
    """Two associated trajectories: ``gt``, ``est`` (N, 4, 4), ``times`` (N,) s of the GT or
    None."""

    gt: np.ndarray
    est: np.ndarray
    times: np.ndarray | None
    gt_count: int
    est_count: int


def load_pose_pair(
    gt_path: str | os.PathLike, est_path: str | os.PathLike, max_time_diff: float = 0.01
) -> PosePair:
    """Read two KITTI or TUM files (auto-detected) and associate them frame by frame.

    Two TUM files are associated by timestamp (nearest within ``max_time_diff`` s); otherwise the
    files must have the same number of poses. Problems are one-line ``UserError`` naming the files.
    """
    from slamsteer.io.poses import read_poses

    gt_path, est_path = Path(gt_path), Path(est_path)
    gt_times, gt = read_poses(gt_path)
    est_times, est = read_poses(est_path)
    if gt_times is not None and est_times is not None:
        ig, ie = associate_by_time(gt_times, est_times, max_time_diff)
        if len(ig) < 2:
            raise UserError(
                f"{gt_path} and {est_path}: {len(ig)} poses match in time within {max_time_diff} s "
                f"(GT {gt_times[0]:.3f}..{gt_times[-1]:.3f} s, estimate "
                f"{est_times[0]:.3f}..{est_times[-1]:.3f} s)"
            )
        return PosePair(gt[ig], est[ie], gt_times[ig], len(gt), len(est))
    if len(gt) != len(est):
        raise UserError(
            f"{gt_path} has {len(gt)} poses but {est_path} has {len(est)}; KITTI files must have "
            "one pose per frame each (give both as TUM files to associate them by timestamp)"
        )
    return PosePair(gt, est, gt_times if gt_times is not None else est_times, len(gt), len(est))


def _ground_heading(world_from_cam: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit forward (camera z projected on the ground plane) and left (up x forward), (N, 3)
    each."""
    fwd = world_from_cam[:, :3, 2] - np.outer(world_from_cam[:, :3, 2] @ up, up)
    fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
    return fwd, np.cross(up, fwd)


def map_frame_errors(gt: np.ndarray, est: np.ndarray, up: np.ndarray) -> dict:
    """Errors of poses placed in a map, with no alignment fitted (the frames are already shared).

    ``gt``, ``est``: (N, 4, 4) world_from_cam in the same frame; ``up``: (3,) unit up vector of
    that frame. Per frame: position error (m), lateral error (m, the component along the GT's
    left direction on the ground plane, positive when the estimate lies LEFT of the truth) and
    heading error (deg, about ``up``). Returns medians, 95th percentiles and RMS of each.
    """
    gt, est = _check_pair(gt, est)
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    diff = est[:, :3, 3] - gt[:, :3, 3]
    fwd_gt, left_gt = _ground_heading(gt, up)
    fwd_est, _ = _ground_heading(est, up)
    heading = np.degrees(
        np.arctan2(np.cross(fwd_gt, fwd_est) @ up, np.sum(fwd_gt * fwd_est, axis=1))
    )
    errors = {
        "position_m": np.linalg.norm(diff, axis=1),
        "lateral_m": np.sum(diff * left_gt, axis=1),
        "heading_deg": heading,
    }
    out: dict = {name: _stats(np.abs(v)) for name, v in errors.items()}
    for name, v in errors.items():
        out[name]["p95"] = float(np.percentile(np.abs(v), 95)) if len(v) else float("nan")
    out["frames"] = len(gt)
    return out


def relative_map_errors(
    gt_ref: np.ndarray, est_ref: np.ndarray, gt: np.ndarray, est: np.ndarray, up: np.ndarray
) -> dict:
    """Errors of a run relative to the reference run beside it: what a label (dy to the
    reference) sees, free of the map's own drift.

    For each frame i of the run, the reference frame j nearest in GT position; the relative pose
    ``inv(ref_j) @ run_i`` of the estimate against the GT's; errors as :func:`map_frame_errors`
    (expressed in the reference's frame). All (N, 4, 4) world_from_cam; ``up`` (3,) of the
    estimates' frame (the GT's relative poses need none).
    """
    from scipy.spatial import cKDTree

    _, j = cKDTree(gt_ref[:, :3, 3]).query(gt[:, :3, 3])
    rel_gt = invert(gt_ref[j]) @ gt
    rel_est = invert(est_ref[j]) @ est
    # Express both in the frame of the estimated reference pose: est_ref_j @ rel.
    return map_frame_errors(est_ref[j] @ rel_gt, est_ref[j] @ rel_est, up)
