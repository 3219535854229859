"""Labels of every frame of every run from poses alone (DESIGN.md section 3).

For a frame at path length ``s`` of its run:

- ``V^t`` = position(s) - position(s - dx): the direction of current motion, x' of the local
  frame (``frame="motion"``, the paper's supplement); or the camera's optical axis projected on
  the ground plane (``frame="camera"``); y' is 90 deg to the LEFT of x';
- target = the reference pose ``dx`` ahead (along the reference) of the reference point closest
  to the frame; for frames of the reference run itself that is its own pose ``dx`` ahead, i.e.
  ``V^{t+1}`` = position(s + dx) - position(s);
- (dx, dy) = (target - position(s)) in the local frame, metres, dy > 0 to the LEFT;
- steering = atan(alpha * dy), rad, > 0 for a LEFT turn, alpha = L/dx^2 (paper) by default.

On a circle of radius R the two chords of arc length dx meet at the angle dx/R, so
dy = 2R sin(dx/2R) sin(dx/R) ~ dx^2/R and steering ~ atan(L/R): the bicycle model.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from slamsteer.errors import UserError
from slamsteer.labels.command import commands_from_heading, heading_change
from slamsteer.labels.config import LabelConfig
from slamsteer.labels.local import camera_directions, to_local
from slamsteer.labels.pairs import fixed_dx_pairs, smooth_along_path
from slamsteer.labels.smooth import nonholonomic_smooth
from slamsteer.paths import ArcPath, GroundPlane, PathIndex, check_trajectory


@dataclass
class RunLabels:
    """Labels of one run. All arrays (M,) for the M labelled frames, in frame order.

    ``frames`` frame indices into the run; ``dx``/``dy`` metres in the frame's local frame;
    ``steering_rad``; ``command`` int8 (0 left, 1 straight, 2 right); ``heading_change_rad`` over
    the command horizon; ``lateral_to_reference_m`` signed offset of the frame from the reference
    path (m, > 0 = LEFT of it; 0 on the reference run); ``route_s`` distance (m) along the
    reference path of the frame's closest reference point (its own path length on the reference
    run), the same for every run, for splitting by road segment. ``dropped``: reason -> count of
    frames without a label.
    """

    frames: np.ndarray
    dx: np.ndarray
    dy: np.ndarray
    steering_rad: np.ndarray
    command: np.ndarray
    heading_change_rad: np.ndarray
    lateral_to_reference_m: np.ndarray
    route_s: np.ndarray
    dropped: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.frames)


@dataclass
class ReferencePath:
    """The reference run's path in the ground plane with its closest-point index."""

    name: str
    path: ArcPath
    index: PathIndex


def smoother_used(config: LabelConfig, forward_cam: np.ndarray | None) -> str:
    """The smoother :func:`run_path` applies: 'nonholonomic' needs the car's forward axis (the
    trajectory must then be the rear axle's); without it, 'gaussian' (``smooth_m``) is used."""
    if config.smoother == "nonholonomic" and forward_cam is None:
        return "gaussian"
    return config.smoother


def run_path(
    name: str,
    world_from_cam: np.ndarray,
    plane: GroundPlane,
    keep: np.ndarray | None = None,
    config: LabelConfig | None = None,
    forward_cam: np.ndarray | None = None,
) -> tuple[np.ndarray, ArcPath]:
    """Frames kept (indices) and their ground-plane path, smoothed as ``config.smoother`` says
    (:func:`smoother_used`); ``forward_cam`` (3,) is the car's forward axis in the camera frame,
    for trajectories of the rear axle. UserError naming the run on NaN poses or
    (``repeated_poses="error"``) a kept pose bit-identical to the previous kept one."""
    config = config or LabelConfig()
    poses = check_trajectory(name, world_from_cam)
    keep = np.ones(len(poses), dtype=bool) if keep is None else np.asarray(keep, dtype=bool)
    if len(keep) != len(poses):
        raise UserError(f"run {name}: {len(keep)} status rows for {len(poses)} poses")
    idx = np.flatnonzero(keep)
    if len(idx) < 2:
        raise UserError(f"run {name}: {len(idx)} usable frames; at least 2 are needed for a label")
    kept = poses[idx]
    if config.repeated_poses == "error":
        same = np.all(kept[1:] == kept[:-1], axis=(1, 2))
        if same.any():
            first = int(idx[1:][same][0])
            raise UserError(
                f"run {name}: pose of frame {first} repeats the previous one exactly "
                f"({int(same.sum())} frames); a held pose is not a measurement - mark such frames "
                "'lost' in status.csv, or set repeated_poses: keep for a car at rest"
            )
    xy = plane.to_2d(kept[:, :3, 3])
    how = smoother_used(config, forward_cam)
    if how == "nonholonomic":
        heading = plane.to_2d(
            kept[:, :3, :3] @ np.asarray(forward_cam, dtype=np.float64).reshape(3)
        )
        xy = nonholonomic_smooth(xy, heading, config.nonholonomic, config.max_gap_m)
    elif how == "gaussian":
        xy = smooth_along_path(xy, config.smooth_m)
    return idx, ArcPath.from_xy(xy)


def make_reference(
    name: str,
    world_from_cam: np.ndarray,
    plane: GroundPlane,
    keep: np.ndarray | None = None,
    config: LabelConfig | None = None,
    forward_cam: np.ndarray | None = None,
) -> ReferencePath:
    """The :class:`ReferencePath` of a run (its kept frames; arguments as :func:`run_path`)."""
    _, path = run_path(name, world_from_cam, plane, keep, config, forward_cam)
    return ReferencePath(name, path, PathIndex(path))


def label_run(
    name: str,
    world_from_cam: np.ndarray,
    plane: GroundPlane,
    reference: ReferencePath,
    config: LabelConfig,
    keep: np.ndarray | None = None,
    forward_cam: np.ndarray | None = None,
) -> RunLabels:
    """Labels of run ``name`` (poses (N, 4, 4) world_from_cam in the reference's frame).

    ``keep`` (N,) bool marks frames with a usable pose (False for lost ones). If ``name`` is the
    reference's name the frames are labelled against their own path. UserError naming the run
    when its path is shorter than 2 dx (no frame has a pose dx behind and dx ahead).
    ``forward_cam``: as :func:`run_path`.
    """
    dx_m = config.dx_m
    idx, path = run_path(name, world_from_cam, plane, keep, config, forward_cam)
    if path.length < 2 * dx_m:
        raise UserError(
            f"run {name}: path is {path.length:.2f} m long, shorter than 2*dx = {2 * dx_m:.2f} m "
            "(a pose dx behind and dx ahead is needed); use a smaller --dx or drop the run"
        )
    n_all = len(np.asarray(world_from_cam))
    dropped = {"status": int(n_all - len(idx))}
    behind, ahead, ok = fixed_dx_pairs(path, dx_m, config.max_gap_m)
    dropped["no_pose_dx_behind_or_ahead"] = int((~ok).sum())
    motion = path.xy - behind
    norm = np.linalg.norm(motion, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        motion = np.where(norm > 1e-6 * dx_m, motion / norm, np.nan)
    if config.frame == "motion":
        x_dirs = motion
    else:
        x_dirs = camera_directions(np.asarray(world_from_cam, dtype=np.float64)[idx], plane)
    good_dir = np.isfinite(x_dirs).all(axis=1) & np.isfinite(motion).all(axis=1)
    dropped["no_direction"] = int((ok & ~good_dir).sum())
    ok &= good_dir
    if name == reference.name:
        target = ahead
        lateral = np.zeros(len(idx))
        route_s = path.s
    else:
        cp = reference.index.closest(
            path.xy, np.where(np.isfinite(motion), motion, np.nan), config.max_heading_diff_deg
        )
        s_target = cp.s + dx_m
        on_ref = (
            cp.alongside
            & (cp.distance <= config.max_lateral_m)
            & reference.path.valid(s_target, config.max_gap_m)
        )
        dropped["off_reference"] = int((ok & ~on_ref).sum())
        ok &= on_ref
        target = reference.path.at(s_target)
        lateral = cp.lateral
        route_s = cp.s
    local = to_local(target - path.xy, np.nan_to_num(x_dirs))
    change = heading_change(path, path.s, dx_m, config.command_horizon_m)
    sel = np.flatnonzero(ok)
    dy = local[sel, 1]
    return RunLabels(
        frames=idx[sel],
        dx=local[sel, 0],
        dy=dy,
        steering_rad=np.arctan(config.steering_alpha() * dy),
        command=commands_from_heading(change[sel], config.turn_threshold_deg),
        heading_change_rad=change[sel],
        lateral_to_reference_m=lateral[sel],
        route_s=np.asarray(route_s, dtype=np.float64)[sel],
        dropped=dropped,
    )


def label_runs(
    trajectories: dict[str, np.ndarray],
    reference: str,
    config: LabelConfig,
    keep: dict[str, np.ndarray] | None = None,
    plane: GroundPlane | None = None,
    forward: dict[str, np.ndarray] | None = None,
) -> tuple[dict[str, RunLabels], GroundPlane]:
    """Labels of every run against the run named ``reference`` (all in one shared frame).

    ``trajectories``: name -> (N, 4, 4) world_from_cam; ``keep``: name -> (N,) bool usable frames;
    ``forward``: name -> (3,) the car's forward axis in the camera frame, for the runs whose
    trajectory is the rear axle's (enables ``smoother="nonholonomic"`` for them).
    The ground plane is estimated from all runs together unless given.
    """
    from slamsteer.paths import estimate_ground_plane

    if reference not in trajectories:
        raise UserError(
            f"reference run {reference!r} is not among the runs ({', '.join(trajectories)})"
        )
    keep = keep or {}
    forward = forward or {}
    checked = {n: check_trajectory(n, t) for n, t in trajectories.items()}
    if plane is None:
        plane = estimate_ground_plane([p[keep[n]] if n in keep else p for n, p in checked.items()])
    ref = make_reference(
        reference, checked[reference], plane, keep.get(reference), config, forward.get(reference)
    )
    if ref.path.length < 2 * config.dx_m:
        raise UserError(
            f"run {reference}: reference path is {ref.path.length:.2f} m long, shorter than 2*dx = "
            f"{2 * config.dx_m:.2f} m; use a smaller --dx"
        )
    out = {
        n: label_run(n, checked[n], plane, ref, config, keep.get(n), forward.get(n))
        for n in trajectories
    }
    return out, plane
