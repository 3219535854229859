"""Labels from poses: bicycle model, local frame, fixed-dx pairing, reference, runner.

Every map and run here is synthetic and written as files (the labels stage never imports the
simulator). Map poses are expressed in the first camera's frame (y down, z forward), like VO.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from slamsteer.errors import UserError
from slamsteer.geometry import invert, make_pose, rot_z, vehicle_from_cam
from slamsteer.io.poses import write_kitti_poses
from slamsteer.labels.config import LabelConfig
from slamsteer.labels.label import label_runs
from slamsteer.labels.local import to_local
from slamsteer.mapping.reference import choose_reference
from slamsteer.paths import estimate_ground_plane

L = 2.7
CAM_ON_AXLE = vehicle_from_cam(0.0, 0.0, 1.6, pitch=0.04)  # camera above the rear axle
CAM_FRONT = vehicle_from_cam(1.6, 0.0, 1.5, pitch=0.06)


def cam_poses(
    x: np.ndarray, y: np.ndarray, yaw: np.ndarray, mount: np.ndarray = CAM_ON_AXLE
) -> np.ndarray:
    """(N, 4, 4) world_from_cam of a vehicle at (x, y, yaw) in a z-up world."""
    return np.stack([make_pose(rot_z(h), (a, b, 0.0)) @ mount for a, b, h in zip(x, y, yaw)])


def to_map(world_from_cam: np.ndarray, map_origin: np.ndarray) -> np.ndarray:
    """Express poses in the frame of ``map_origin`` (a camera pose): the VO map convention."""
    return invert(map_origin) @ world_from_cam


def circle(radius: float, arc: np.ndarray, left: bool = True, mount=CAM_ON_AXLE) -> np.ndarray:
    """Vehicle on a circle through the origin heading +x; ``arc`` (N,) path length of the axle."""
    sign = 1.0 if left else -1.0
    phi = arc / radius
    x, y = radius * np.sin(phi), sign * radius * (1 - np.cos(phi))
    return cam_poses(x, y, sign * phi, mount)


def line(arc: np.ndarray, offset_left: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    x, y = arc * c - offset_left * s, arc * s + offset_left * c
    return cam_poses(x, y, np.full(len(arc), yaw))


def bicycle(
    steering: np.ndarray, step: np.ndarray, x0=0.0, y0=0.0, yaw0=0.0
) -> tuple[np.ndarray, ...]:
    """Exact kinematic bicycle (rear axle) for per-step steering (rad) and path steps (m)."""
    x, y, yaw = [x0], [y0], [yaw0]
    for d, ds in zip(steering, step):
        k = np.tan(d) / L
        h = yaw[-1]
        if abs(k) < 1e-12:
            x.append(x[-1] + ds * np.cos(h))
            y.append(y[-1] + ds * np.sin(h))
            yaw.append(h)
        else:
            h2 = h + k * ds
            x.append(x[-1] + (np.sin(h2) - np.sin(h)) / k)
            y.append(y[-1] - (np.cos(h2) - np.cos(h)) / k)
            yaw.append(h2)
    return np.array(x), np.array(y), np.array(yaw)


def single(poses: np.ndarray, config: LabelConfig, name: str = "a"):
    if "smooth_m" not in config.model_fields_set:  # exact geometry: no smoothing unless asked
        config = config.model_copy(update={"smooth_m": 0.0})
    labels, _ = label_runs({name: poses}, name, config)
    return labels[name]


def _axle_run(
    mount: np.ndarray, seed: int = 0, jitter_m: float = 0.0, heading_noise_rad: float = 0.0
):
    """A kinematic car (bicycle model, S-curves at varying speed) seen by a camera at ``mount``:
    (camera poses moved to the rear axle, the car's forward axis in the camera frame), with optional
    per-frame position jitter and heading noise of the camera poses (VO-like)."""
    from slamsteer.labels.local import move_to_point, rear_axle_in_camera, vehicle_forward_in_camera

    n = 700
    t = np.arange(n)
    steering = 0.25 * np.sin(t / 90.0) + 0.1 * np.sin(t / 23.0)
    step = 0.12 + 0.08 * (1 + np.sin(t / 50.0))  # 3.6 .. 8.4 m/s at 30 fps
    x, y, yaw = bicycle(steering, step)
    rng = np.random.default_rng(seed)
    yaw = yaw + rng.normal(0.0, heading_noise_rad, len(yaw))
    poses = cam_poses(x, y, yaw, mount)
    poses[:, :3, 3] += rng.normal(0.0, jitter_m, (len(poses), 3))
    meta = {"camera_rig": {"vehicle_from_cam": mount.tolist()}}
    truth = cam_poses(*bicycle(steering, step), mount)
    point = rear_axle_in_camera(meta)
    return move_to_point(poses, point), move_to_point(truth, point), vehicle_forward_in_camera(meta)


def test_nonholonomic_smoother_keeps_a_kinematic_path_and_removes_jitter():
    dx = 3.0
    noisy, truth, forward = _axle_run(CAM_FRONT, jitter_m=0.005, heading_noise_rad=2e-4)
    np.testing.assert_allclose(
        forward, [0.0, -np.sin(0.06), np.cos(0.06)], atol=1e-12
    )  # pitched camera

    def lab(poses, **cfg):
        labels, _ = label_runs(
            {"a": poses}, "a", LabelConfig(dx_m=dx, **cfg), forward={"a": forward}
        )
        return labels["a"]

    exact = lab(truth, smoother="none")
    kept = lab(truth, smoother="nonholonomic")  # the truth obeys the constraint: unchanged
    np.testing.assert_array_equal(kept.frames, exact.frames)
    np.testing.assert_allclose(kept.dy, exact.dy, atol=2e-5)
    err = {}
    for how in ("none", "gaussian", "nonholonomic"):
        got = lab(noisy, smoother=how)
        common, a, b = np.intersect1d(got.frames, exact.frames, return_indices=True)
        assert len(common) > 600
        err[how] = np.abs(got.dy[a] - exact.dy[b]).mean()
    assert err["nonholonomic"] < 0.35 * err["gaussian"] and err["gaussian"] < 0.6 * err["none"]
    assert err["nonholonomic"] < 1e-3


def test_nonholonomic_needs_the_rear_axle_else_gaussian():
    from slamsteer.labels.label import smoother_used

    cfg = LabelConfig()
    assert cfg.smoother == "nonholonomic"
    assert smoother_used(cfg, np.array([0.0, 0.0, 1.0])) == "nonholonomic"
    assert smoother_used(cfg, None) == "gaussian"
    assert smoother_used(cfg.model_copy(update={"smoother": "none"}), None) == "none"
    with pytest.raises(UserError, match="nonholonomic.slip_rad"):
        LabelConfig.from_dict({"nonholonomic": {"slip_rad": -1}})


# ---------------------------------------------------------------- geometry of one run


@pytest.mark.parametrize("radius", [8.0, 20.0, 60.0])
def test_circle_gives_bicycle_steering(radius):
    dx = 3.0
    poses = to_map(circle(radius, np.arange(0, 60, 0.17)), circle(radius, np.array([0.0]))[0])
    lab = single(poses, LabelConfig(dx_m=dx, wheelbase_m=L))
    assert len(lab) > 200
    exact_dy = 2 * radius * np.sin(dx / (2 * radius)) * np.sin(dx / radius)  # two chords of arc dx
    # chord-length arc length falls short of the true arc by step^2 / 24R^2 (relative): < 1e-4 m
    # here
    np.testing.assert_allclose(lab.dy, exact_dy, atol=1e-4)
    np.testing.assert_allclose(
        lab.dx, 2 * radius * np.sin(dx / (2 * radius)) * np.cos(dx / radius), atol=1e-4
    )
    # small-angle bicycle model: dy / (dx^2 / R) = 1 - 5 theta^2 / 24 + O(theta^4), theta = dx / R
    theta = dx / radius
    np.testing.assert_allclose(
        lab.steering_rad, np.arctan(L / radius), rtol=5 * theta**2 / 24 + 0.002
    )
    assert np.all(lab.steering_rad < np.arctan(L / radius))


def test_rear_axle_label_point_from_the_rig_gives_the_axle_circle():
    from slamsteer.labels.local import move_to_point, rear_axle_in_camera

    radius, dx = 10.0, 3.0
    poses = circle(radius, np.arange(0, 40, 0.17), mount=CAM_FRONT)
    camera_lab = single(poses, LabelConfig(dx_m=dx))
    point = rear_axle_in_camera({"camera_rig": {"vehicle_from_cam": CAM_FRONT.tolist()}})
    moved = move_to_point(poses, point)
    np.testing.assert_allclose(
        moved[:, :2, 3], circle(radius, np.arange(0, 40, 0.17))[:, :2, 3], atol=1e-12
    )
    axle_lab = single(moved, LabelConfig(dx_m=dx))
    exact = 2 * radius * np.sin(dx / (2 * radius)) * np.sin(dx / radius)
    np.testing.assert_allclose(axle_lab.dy, exact, atol=1e-4)
    rc = np.hypot(radius, 1.6)  # the camera, 1.6 m ahead of the axle, drives a wider circle
    np.testing.assert_allclose(
        camera_lab.dy, 2 * rc * np.sin(dx / (2 * rc)) * np.sin(dx / rc), atol=1e-4
    )
    assert rear_axle_in_camera({"weather": "CloudyNoon"}) is None


def test_smoothing_cuts_pose_noise_but_keeps_a_tight_circle():
    from slamsteer.labels.pairs import smooth_along_path

    radius, dx = 8.0, 3.0
    poses = circle(radius, np.arange(0, 45, 0.17))
    raw = single(poses, LabelConfig(dx_m=dx, smooth_m=0.0))
    smooth = single(poses, LabelConfig(dx_m=dx, smooth_m=0.5))
    np.testing.assert_array_equal(smooth.frames, raw.frames)
    arc = np.arange(0, 45, 0.17)[raw.frames]
    interior = (arc > dx + 1.5) & (arc < 45 - dx - 1.5)  # 3 sigma away from the ends
    np.testing.assert_allclose(smooth.dy[interior], raw.dy[interior], rtol=0.005)  # shrink ~0.2 %
    np.testing.assert_allclose(smooth.dy, raw.dy, rtol=0.02)  # ends: the window narrows
    noisy = line(np.arange(0, 60, 0.17))
    noisy[:, :3, 3] += np.random.default_rng(3).normal(0, 0.01, (len(noisy), 3))
    raw = single(noisy, LabelConfig(dx_m=dx, smooth_m=0.0))
    smooth = single(noisy, LabelConfig(dx_m=dx, smooth_m=0.5))
    assert np.std(smooth.dy) < 0.4 * np.std(raw.dy)
    xy = np.random.default_rng(0).normal(size=(50, 2))
    np.testing.assert_array_equal(smooth_along_path(xy, 0.0), xy)


def test_camera_frame_option_matches_bicycle_with_pure_pursuit_alpha():
    radius, dx = 15.0, 3.0
    lab = single(circle(radius, np.arange(0, 50, 0.17)), LabelConfig(dx_m=dx, frame="camera"))
    # heading frame: the chord ahead has half the lateral offset, alpha = 2L/dx^2 restores atan(L/R)
    np.testing.assert_allclose(lab.dy, 2 * radius * np.sin(dx / (2 * radius)) ** 2, atol=2e-3)
    np.testing.assert_allclose(lab.steering_rad, np.arctan(L / radius), rtol=0.03)


@pytest.mark.parametrize("left", [True, False])
def test_turn_direction_gives_sign_of_dy_and_steering(left):
    lab = single(circle(12.0, np.arange(0, 30, 0.2), left=left), LabelConfig(dx_m=2.0))
    sign = 1.0 if left else -1.0
    assert np.all(sign * lab.dy > 0.1) and np.all(sign * lab.steering_rad > 0.1)


def test_straight_line_gives_zero():
    lab = single(line(np.arange(0, 30, 0.2), yaw=0.7), LabelConfig(dx_m=2.0))
    np.testing.assert_allclose(lab.dy, 0.0, atol=1e-9)
    np.testing.assert_allclose(lab.dx, 2.0, atol=1e-9)


def _wiggle(arc: np.ndarray):
    def steer_of_s(s):
        return 0.25 * np.sin(s / 9.0)

    fine = np.linspace(0, arc[-1], 40001)
    x, y, yaw = bicycle(steer_of_s(fine[:-1]), np.diff(fine))
    return cam_poses(np.interp(arc, fine, x), np.interp(arc, fine, y), np.interp(arc, fine, yaw))


def test_fixed_dx_labels_do_not_depend_on_speed_or_frame_rate():
    config = LabelConfig(dx_m=2.5)
    base = np.arange(0, 80, 5.0 / 30)  # 5 m/s at 30 fps: the frames of the reference
    fast = base[::2]  # 10 m/s at 30 fps (or 5 m/s at 15 fps)
    slow_rate = base[::3]  # 5 m/s at 10 fps
    variable = np.concatenate([base[:150], base[150:300:2], base[300::3]])  # speeding up
    out = {}
    for name, arc in (
        ("base", base),
        ("fast", fast),
        ("slow_rate", slow_rate),
        ("variable", variable),
    ):
        lab = single(_wiggle(arc), config, name)
        out[name] = dict(zip(np.round(arc[lab.frames], 6), lab.dy))
    assert np.ptp(list(out["base"].values())) > 0.3  # labels vary along the path
    for name in ("fast", "slow_rate", "variable"):
        common = sorted(set(out[name]) & set(out["base"]))
        assert len(common) > 100
        np.testing.assert_allclose(
            [out[name][s] for s in common], [out["base"][s] for s in common], atol=2e-3
        )
    # pairing by frame count instead of by path length would not give this: consecutive chords
    # differ
    assert (
        abs(
            np.linalg.norm(np.diff(_wiggle(fast)[:2, :3, 3], axis=0))
            - np.linalg.norm(np.diff(_wiggle(base)[:2, :3, 3], axis=0))
        )
        > 0.1
    )


def test_supplement_example_rotated_trajectory_has_same_local_labels():
    steering = np.radians(
        np.concatenate([np.zeros(50), np.full(100, 12.0), np.full(80, -7.0), np.zeros(40)])
    )
    steps = np.full(len(steering), 0.15)
    a = cam_poses(*bicycle(steering, steps))
    b = cam_poses(*bicycle(steering, steps, x0=40.0, y0=-13.0, yaw0=np.radians(118.0)))
    # the global translations differ...
    assert np.abs(np.diff(a[:, :3, 3], axis=0) - np.diff(b[:, :3, 3], axis=0)).max() > 0.1
    la, lb = single(a, LabelConfig(dx_m=2.0), "a"), single(b, LabelConfig(dx_m=2.0), "b")
    np.testing.assert_array_equal(la.frames, lb.frames)
    np.testing.assert_allclose(la.dx, lb.dx, atol=1e-9)
    np.testing.assert_allclose(la.dy, lb.dy, atol=1e-9)
    assert la.dy.max() > 0.1 and la.dy.min() < -0.05


def test_to_local_rotation_of_the_supplement():
    v_t = np.array([[np.cos(0.4), np.sin(0.4)]])
    v_next = np.array([[np.cos(0.5), np.sin(0.5)]]) * 2.0
    np.testing.assert_allclose(
        to_local(v_next, v_t), [[2 * np.cos(0.1), 2 * np.sin(0.1)]], atol=1e-12
    )


def test_ground_plane_from_vo_frame_is_minus_first_camera_y():
    arc = np.arange(0, 40, 0.2)
    world = circle(25.0, arc)
    poses = to_map(world, world[0])
    plane = estimate_ground_plane([poses])
    world_up_in_map = invert(world[0])[:3, :3] @ np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(plane.up, world_up_in_map, atol=1e-9)
    assert plane.method == "plane_fit"
    straight = to_map(line(arc), line(arc)[0])
    plane = estimate_ground_plane([straight])  # pitched camera on a line: no plane to fit
    assert plane.method == "camera_y_minus_motion"
    np.testing.assert_allclose(plane.up, invert(line(arc)[0])[:3, :3] @ [0, 0, 1.0], atol=1e-9)


# ---------------------------------------------------------------- several runs


def test_offset_run_points_back_to_the_reference():
    arc = np.arange(0, 40, 0.2)
    origin = line(arc)[0]
    runs = {
        "ref": to_map(line(arc), origin),
        "left": to_map(line(arc + 0.05, offset_left=0.5), origin),
    }
    cfg = LabelConfig(dx_m=3.0)
    labels, _ = label_runs(runs, "ref", cfg)
    np.testing.assert_allclose(labels["left"].dy, -0.5, atol=1e-9)  # target (dx, -0.5) in its frame
    np.testing.assert_allclose(labels["left"].dx, 3.0, atol=1e-9)
    np.testing.assert_allclose(labels["left"].steering_rad, np.arctan(-0.5 * L / 9.0), atol=1e-9)
    np.testing.assert_allclose(labels["left"].lateral_to_reference_m, 0.5, atol=1e-9)
    np.testing.assert_allclose(labels["ref"].dy, 0.0, atol=1e-9)


def test_offset_run_on_a_curve_exact_value():
    radius, off, dx = 20.0, 0.5, 3.0
    arc_ref = np.arange(0, 50, 0.1)
    inner = radius - off  # the run drives 0.5 m LEFT of a left curve
    phi = np.arange(0, 50, 0.1) / inner
    x, y = inner * np.sin(phi), radius - inner * np.cos(phi)
    runs = {"ref": circle(radius, arc_ref), "inner": cam_poses(x, y, phi)}
    labels, _ = label_runs(runs, "ref", LabelConfig(dx_m=dx, smooth_m=0.0))
    lab = labels["inner"]
    p = phi[lab.frames]
    # frame at angle p on radius `inner` (centre (0, R)); heading = chord from dx behind
    pos = np.stack([inner * np.sin(p), radius - inner * np.cos(p)], 1)
    pb = p - dx / inner
    back = np.stack([inner * np.sin(pb), radius - inner * np.cos(pb)], 1)
    pt = p + dx / radius  # closest ref point has angle p; dx ahead along it
    target = np.stack([radius * np.sin(pt), radius - radius * np.cos(pt)], 1)
    head = (pos - back) / np.linalg.norm(pos - back, axis=1, keepdims=True)
    v = target - pos
    expected_dy = head[:, 0] * v[:, 1] - head[:, 1] * v[:, 0]
    np.testing.assert_allclose(lab.dy, expected_dy, atol=3e-4)
    assert np.all(lab.dy < labels["ref"].dy.mean())  # pulled right, towards the reference


def test_choose_reference_picks_the_middle_of_three_parallel_lines():
    arc = np.arange(0, 30, 0.25)
    origin = line(arc)[0]
    runs = {
        "a_left": to_map(line(arc, 1.2), origin),
        "b_right": to_map(line(arc + 0.1, -0.9), origin),
        "c_mid": to_map(line(arc + 0.05, 0.1), origin),
    }
    name, table = choose_reference(runs)
    assert name == "c_mid"
    assert table["sum_m"]["c_mid"] == pytest.approx(1.1 + 1.0, abs=1e-6)
    assert table["sum_m"]["a_left"] == pytest.approx(1.1 + 2.1, abs=1e-6)


def test_choose_reference_ignores_a_crossing_road():
    arc = np.arange(0, 30, 0.25)
    runs = {
        "a": line(arc, 1.0),
        "b": line(arc, -1.0),
        "m": line(arc, 0.0),
        "cross": line(arc - 15, 0.0, yaw=np.pi / 2) @ make_pose(np.eye(3), (0, 0, 0)),
    }
    runs["cross"][:, 0, 3] += 15.0
    table = choose_reference(runs)[1]
    assert table["alongside_fraction"]["cross"]["m"] == 0.0  # heading test rejects the crossing
    assert table["sum_m"]["cross"] is None


# ---------------------------------------------------------------- bad input


def test_run_shorter_than_dx_is_a_user_error_naming_the_run():
    runs = {"long": line(np.arange(0, 30, 0.2)), "short_run": line(np.arange(0, 3, 0.2), 0.3)}
    with pytest.raises(UserError, match="short_run"):
        label_runs(runs, "long", LabelConfig(dx_m=2.0))
    with pytest.raises(UserError, match="long"):
        label_runs({"long": runs["long"]}, "long", LabelConfig(dx_m=20.0))


def test_nan_and_repeated_poses_are_user_errors_naming_the_run():
    poses = line(np.arange(0, 30, 0.2))
    bad = poses.copy()
    bad[7, 0, 3] = np.nan
    with pytest.raises(UserError, match="run nan_run.*frame 7"):
        label_runs({"nan_run": bad}, "nan_run", LabelConfig())
    held = poses.copy()
    held[20:30] = held[19]
    with pytest.raises(UserError, match="run held_run.*frame 20"):
        label_runs({"held_run": held}, "held_run", LabelConfig())
    lab, _ = label_runs({"held_run": held}, "held_run", LabelConfig(repeated_poses="keep"))
    assert np.all(np.isfinite(lab["held_run"].dy))


# ---------------------------------------------------------------- the runner, on files


def write_run(
    folder: Path,
    world_from_cam: np.ndarray,
    steering: np.ndarray | None,
    weather: str | None,
    size=(40, 24),
) -> Path:
    folder.mkdir(parents=True)
    w, h = size
    rng = np.random.default_rng(len(world_from_cam))
    import cv2

    for side in ("image_2", "image_3"):
        (folder / side).mkdir()
        for i in range(len(world_from_cam)):
            img = np.full((h, w, 3), i % 256, np.uint8)
            img[:, : w // 2, 0] = rng.integers(0, 255)
            cv2.imwrite(str(folder / side / f"{i:06d}.png"), img)
    fx = 30.0
    (folder / "calib.txt").write_text(
        f"P2: {fx} 0 {w / 2} 0 0 {fx} {h / 2} 0 0 0 1 0\nP3: {fx} 0 {w / 2} {-fx * 0.5} 0 {fx} "
        f"{h / 2} 0 0 0 1 0\n"
    )
    (folder / "times.txt").write_text(
        "".join(f"{i / 30:.6f}\n" for i in range(len(world_from_cam)))
    )
    meta = {"fps": 30.0, "complete": True}
    if weather:
        meta["weather"] = weather
    (folder / "meta.json").write_text(json.dumps(meta))
    (folder / "gt").mkdir()
    write_kitti_poses(folder / "gt" / "poses.txt", world_from_cam)
    if steering is not None:
        with open(folder / "gt" / "vehicle.csv", "w", newline="") as f:
            wr = csv.writer(f)
            wr.writerow(
                ["frame", "time", "x", "y", "yaw", "speed", "steering_rad", "lateral_offset_m"]
            )
            for i, d in enumerate(steering):
                wr.writerow([i, i / 30, 0, 0, 0, 5, d, 0])
    return folder


def write_map(
    map_dir: Path, runs: dict[str, tuple[Path, np.ndarray, list[str]]], reference: str | None
) -> Path:
    map_dir.mkdir(parents=True)
    entries = []
    for name, (path, poses, status) in runs.items():
        d = map_dir / "runs" / name
        d.mkdir(parents=True)
        write_kitti_poses(d / "poses_kitti.txt", poses)
        with open(d / "status.csv", "w", newline="") as f:
            wr = csv.writer(f)
            wr.writerow(["frame", "status", "inliers"])
            wr.writerows([i, s, 100] for i, s in enumerate(status))
        entries.append({"name": name, "path": str(path), "frames": len(poses)})
    (map_dir / "map.json").write_text(
        json.dumps({"version": 1, "runs": entries, "reference_run": reference, "calibration": {}})
    )
    return map_dir


@pytest.fixture
def small_map(tmp_path):
    """Three runs through a left curve (offsets 0.4 m left, 0, 0.3 m right), map frame = camera
    0."""
    radius, arc = 15.0, np.arange(0, 24, 0.25)
    runs = {}
    origin = None
    for name, off in (("run_a", 0.4), ("run_b", 0.0), ("run_c", -0.3)):
        r = radius - off
        phi = (arc + 0.05 * off) / r
        world = cam_poses(r * np.sin(phi), radius - r * np.cos(phi), phi, CAM_FRONT)
        origin = world[0] if origin is None else origin
        steering = np.full(len(arc), np.arctan(L / r))
        path = write_run(
            tmp_path / "rec" / name,
            world,
            steering if name != "run_c" else None,
            "CloudyNoon" if name != "run_c" else None,
        )
        status = ["tracked"] * len(arc)
        if name == "run_a":
            status[40] = "lost"
        runs[name] = (path, to_map(world, origin), status)
    return write_map(tmp_path / "map", runs, None), tmp_path


def test_wheelbase_from_meta_json_config_overrides(small_map):
    from slamsteer.labels.dataset import build_dataset

    map_dir, tmp = small_map
    cfg = LabelConfig(dx_m=2.0, smooth_m=0.0, report_dx_m=[2.0])

    def build(out, config=cfg):
        return build_dataset(map_dir, tmp / out, config, images=False, progress=False)

    # no run names its car (like real KITTI): the default, with a note
    r = build("none")
    assert r["wheelbase_source"] == "default" and "default 2.7 m" in r["wheelbase_note"]
    assert r["alpha"] == pytest.approx(2.7 / 2.0**2)

    def set_wheelbase(run, value):
        path = tmp / "rec" / run / "meta.json"
        meta = json.loads(path.read_text())
        meta["vehicle"] = {"wheelbase_m": value, "length_m": 4.5}
        path.write_text(json.dumps(meta))

    for run in ("run_a", "run_b", "run_c"):
        set_wheelbase(run, 3.2)
    r = build("meta")
    assert r["wheelbase_source"] == "meta.json" and "wheelbase_note" not in r
    assert r["alpha"] == pytest.approx(3.2 / 2.0**2)
    assert LabelConfig.load(tmp / "meta" / "config.yaml").wheelbase_m == 3.2
    r = build("config", cfg.model_copy(update={"wheelbase_m": 2.0}))
    assert r["wheelbase_source"] == "config" and r["alpha"] == pytest.approx(2.0 / 2.0**2)
    set_wheelbase("run_c", 2.9)
    with pytest.raises(UserError, match="different wheelbases.*run_c 2.9 m"):
        build("disagree")


def test_build_dataset_end_to_end(small_map):
    import pyarrow.parquet as pq

    from slamsteer.labels.dataset import build_dataset

    map_dir, tmp = small_map
    out = tmp / "dataset"
    report = build_dataset(
        map_dir, out, LabelConfig(dx_m=2.0, smooth_m=0.0, report_dx_m=[1.0, 2.0]), progress=False
    )
    table = pq.read_table(out / "labels.parquet").to_pydict()
    assert report["reference_run"] == "run_b" and report["reference_chosen_here"]
    assert set(table["run"]) == {"run_a", "run_b", "run_c"}
    assert 40 not in [
        f for r, f in zip(table["run"], table["frame"]) if r == "run_a"
    ]  # lost frame dropped
    for col in ("dx", "dy", "steering_rad"):
        assert all(np.isfinite(table[col]))
    gt_c = [g for r, g in zip(table["run"], table["gt_steering_rad"]) if r == "run_c"]
    assert gt_c and all(g is None for g in gt_c)  # no vehicle.csv: nulls, never NaN
    assert all(g is not None and np.isfinite(g) for g in table["gt_dy"])
    dy, gdy = np.array(table["dy"]), np.array(table["gt_dy"], float)
    assert np.abs(dy - gdy).max() < 1e-5  # map poses = GT in another frame (9-digit files)
    assert report["overall"]["dy_mae_m"] < 1e-6
    assert report["reference_run_metrics"]["sign_agreement_turning"] == 1.0
    # The reference run's steering against the simulator's, read here from gt/vehicle.csv: its
    # rear axle drives a circle of r = 15 m (steering atan(L / r) = 0.1781 rad); with no rig in
    # meta.json the label point is the camera, 1.6 m ahead of the axle, on a circle of
    # Rc = sqrt(r^2 + 1.6^2). On a circle the motion-frame label is exact in closed form (two
    # chords of arc dx): dy = 2 Rc sin(dx / 2Rc) sin(dx / Rc), steering atan(L dy / dx^2) =
    # 0.1765 rad, so the label differs from the true steering by that much, 1.6e-3 rad; the
    # pairing on 0.25 m steps adds < 1e-4 m of dy (test_circle_gives_bicycle_steering), i.e.
    # L / dx^2 * 1e-4 < 1e-4 rad.
    r, rc, dx = 15.0, np.hypot(15.0, 1.6), 2.0
    closed_form = np.arctan(L / dx**2 * 2 * rc * np.sin(dx / (2 * rc)) * np.sin(dx / rc))
    with open(tmp / "rec" / "run_b" / "gt" / "vehicle.csv") as f:
        true = {int(row["frame"]): float(row["steering_rad"]) for row in csv.DictReader(f)}
    rows = [i for i, run in enumerate(table["run"]) if run == "run_b"]
    assert len(rows) > 50
    label = np.array([table["steering_rad"][i] for i in rows])
    truth = np.array([true[table["frame"][i]] for i in rows])
    assert np.allclose(truth, np.arctan(L / r))
    assert np.abs(label - closed_form).max() < 1e-4
    bound = abs(closed_form - np.arctan(L / r)) + 1e-4
    assert np.abs(label - truth).max() <= bound, (np.abs(label - truth).max(), bound)
    # run_a drives 0.4 m left of the reference: at dx = 2 m its pull back (-0.4 m) beats the
    # curve's dx^2/R = 0.27 m, so its labels steer right while its driver steers left
    assert report["per_run"]["run_a"]["sign_agreement_turning"] == 0.0
    assert report["per_run"]["run_a"]["dy_mean_m"] == pytest.approx(0.27 - 0.4, abs=0.03)
    # ... yet labelled against its own path it steers left like its driver: the geometry is right
    assert report["own_path"]["per_run"]["run_a"]["sign_agreement_turning"] == 1.0
    assert "run_c" not in report["own_path"]["per_run"]  # no true steering to compare with
    assert (
        report["targets"]["sign_agreement_own_path_met"]
        and report["targets"]["sign_agreement_reference_met"]
    )
    assert (
        report["per_run"]["run_a"]["smoother"] == "gaussian"
    )  # no camera rig in meta.json: no rear axle
    assert set(table["command"]) <= {"left", "straight", "right"}
    assert set(table["weather"]) == {"CloudyNoon", "unknown"}
    a_rows = [i for i, r in enumerate(table["run"]) if r == "run_a"]
    a_dy = dy[a_rows]
    assert np.all(
        a_dy < dy[[i for i, r in enumerate(table["run"]) if r == "run_b"]].min()
    )  # left run pulled right
    stack = np.load(out / "images" / "run_a.npy", mmap_mode="r")
    assert stack.shape == (len(a_rows), 128, 128, 3)
    import cv2

    k = a_rows[5]
    png = cv2.cvtColor(cv2.imread(str(out / table["image"][k])), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(png, stack[table["image_index"][k]])
    assert (out / "config.yaml").is_file() and (out / "report.png").stat().st_size > 1000
    assert LabelConfig.load(out / "config.yaml").dx_m == 2.0
    assert [r["dx_m"] for r in report["dx_sweep"]] == [1.0, 2.0]
    text = (out / "report.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    json.loads(text)
    for name, values in table.items():  # NaN-free: unknown values are nulls
        assert not any(isinstance(v, float) and not np.isfinite(v) for v in values), name
    with pytest.raises(UserError, match="--overwrite"):
        build_dataset(map_dir, out, LabelConfig(dx_m=2.0), progress=False)


def test_map_naming_a_missing_run_is_a_user_error(small_map):
    from slamsteer.labels.dataset import build_dataset

    map_dir, tmp = small_map
    manifest = json.loads((map_dir / "map.json").read_text())
    manifest["runs"].append({"name": "run_ghost", "path": str(tmp / "nowhere"), "frames": 10})
    (map_dir / "map.json").write_text(json.dumps(manifest))
    with pytest.raises(UserError, match="run_ghost"):
        build_dataset(map_dir, tmp / "ds", progress=False)
    manifest["runs"].pop()
    manifest["reference_run"] = "run_zzz"
    (map_dir / "map.json").write_text(json.dumps(manifest))
    with pytest.raises(UserError, match="run_zzz"):
        build_dataset(map_dir, tmp / "ds", progress=False)


def test_cli_labels_dx_longer_than_a_run_exits_1(small_map):
    from typer.testing import CliRunner

    from slamsteer.cli import app

    map_dir, tmp = small_map
    result = CliRunner().invoke(
        app, ["labels", str(map_dir), "--out", str(tmp / "ds"), "--dx", "30"]
    )
    assert result.exit_code != 0
    assert isinstance(result.exception, UserError) and "shorter than 2*dx" in str(result.exception)
    result = CliRunner().invoke(
        app,
        [
            "labels",
            str(map_dir),
            "--out",
            str(tmp / "ds2"),
            "--dx",
            "2",
            "--no-images",
            "--frame",
            "camera",
            "--reference",
            "run_a",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "frames labelled" in result.output and "reference run run_a" in result.output
    assert json.loads((tmp / "ds2" / "report.json").read_text())["reference_run"] == "run_a"
    result = CliRunner().invoke(
        app, ["labels", str(map_dir), "--out", str(tmp / "ds3"), "--reference", "run_q"]
    )
    assert isinstance(result.exception, UserError) and "run_q" in str(result.exception)


def test_labels_stage_keeps_its_walls():
    import subprocess
    import sys

    code = (
        "import sys, slamsteer.labels, slamsteer.labels.dataset, slamsteer.labels.report, "
        "slamsteer.labels.mapfolder, slamsteer.cli.labels; "
        "bad = [m for m in sys.modules if m.startswith(('slamsteer.sim', 'torch', 'rerun'))]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=False
    )
    assert result.returncode == 0, result.stdout + result.stderr
