"""``map_frame_errors`` / ``relative_map_errors`` on hand-built offsets with known answers.

The cameras follow DESIGN.md section 2: OpenCV axes (x right, y down, z forward) in a z-up world,
so a camera looking along world +x has its left (the vehicle's +y) along world +y.
"""

from __future__ import annotations

import numpy as np
import pytest

from slamsteer.geometry import invert
from slamsteer.metrics import map_frame_errors, relative_map_errors

UP = np.array([0.0, 0.0, 1.0])
# columns: camera x (right) = world -y, camera y (down) = world -z, camera z (forward) = world +x
CAM_ALONG_X = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def yaw(deg: float) -> np.ndarray:
    """(4, 4) rotation about world up (z) by ``deg``, counter-clockwise seen from above."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    return out


def road(n: int = 40, heading_deg: float = 30.0, curve_deg_per_m: float = 0.5) -> np.ndarray:
    """(n, 4, 4) world_from_cam of a level camera driving a gentle left curve, 1 m a frame."""
    poses, xy, h = [], np.zeros(2), np.radians(heading_deg)
    for _ in range(n):
        pose = yaw(np.degrees(h))
        pose[:3, :3] = pose[:3, :3] @ CAM_ALONG_X
        pose[:2, 3], pose[2, 3] = xy, 1.6
        poses.append(pose)
        xy = xy + [np.cos(h), np.sin(h)]
        h += np.radians(curve_deg_per_m)
    return np.array(poses)


def moved(poses: np.ndarray, left_m=0.0, forward_m=0.0, up_m=0.0, yaw_deg=0.0) -> np.ndarray:
    """Each pose moved in its own vehicle axes (left, forward, up) and yawed about world up."""
    out = poses.copy()
    for k, p in enumerate(poses):
        fwd, down, right = p[:3, 2], p[:3, 1], p[:3, 0]
        out[k, :3, 3] = p[:3, 3] - right * left_m + fwd * forward_m - down * up_m
        out[k, :3, :3] = yaw(yaw_deg)[:3, :3] @ p[:3, :3]
    return out


def test_left_offset_is_lateral_forward_and_up_are_not():
    gt = road()
    e = map_frame_errors(gt, moved(gt, left_m=0.3), UP)
    assert e["lateral_m"]["median"] == pytest.approx(0.3, abs=1e-9)
    assert e["lateral_m"]["max"] == pytest.approx(0.3, abs=1e-9)
    assert e["position_m"]["median"] == pytest.approx(0.3, abs=1e-9)
    assert e["heading_deg"]["max"] == pytest.approx(0.0, abs=1e-9)
    for kw in ({"forward_m": 0.3}, {"up_m": 0.3}):  # along the path or above it: no lateral
        e = map_frame_errors(gt, moved(gt, **kw), UP)
        assert e["lateral_m"]["max"] == pytest.approx(0.0, abs=1e-9), kw
        assert e["position_m"]["median"] == pytest.approx(0.3, abs=1e-9), kw
    assert e["frames"] == len(gt)


def test_one_degree_of_yaw_is_one_degree_of_heading_and_pitch_is_not_heading():
    gt = road()
    e = map_frame_errors(gt, moved(gt, yaw_deg=1.0), UP)
    assert e["heading_deg"]["median"] == pytest.approx(1.0, abs=1e-9)
    assert e["heading_deg"]["min"] == pytest.approx(1.0, abs=1e-9)
    assert e["position_m"]["max"] == pytest.approx(0.0, abs=1e-12)
    pitched = gt.copy()  # 2 degrees nose down about the camera's x axis: no heading change
    c, s = np.cos(np.radians(2.0)), np.sin(np.radians(2.0))
    pitched[:, :3, :3] = gt[:, :3, :3] @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    assert map_frame_errors(gt, pitched, UP)["heading_deg"]["max"] == pytest.approx(0.0, abs=1e-9)


def test_the_map_frame_up_vector_is_used():
    """The same offsets in a map frame (the first camera's OpenCV axes: up is -y there)."""
    gt = road()
    map_from_world = invert(gt[0])
    up = map_from_world[:3, :3] @ UP
    assert np.allclose(up, [0.0, -1.0, 0.0])
    est = moved(gt, left_m=0.3, yaw_deg=1.0)
    e = map_frame_errors(map_from_world @ gt, map_from_world @ est, up)
    assert e["lateral_m"]["median"] == pytest.approx(0.3, abs=1e-9)
    assert e["heading_deg"]["median"] == pytest.approx(1.0, abs=1e-9)


def test_relative_errors_cancel_the_maps_drift_and_keep_the_runs_own_error():
    ref_gt = road(60)
    run_gt = moved(road(60, heading_deg=30.0), left_m=0.8, forward_m=0.4)  # a driver 0.8 m left
    # the map drifted: the estimated reference is the truth under a rigid 2 m, 3 degree error
    drift = yaw(3.0)
    drift[:3, 3] = [1.5, -1.2, 0.1]
    ref_est = drift @ ref_gt
    # a run placed perfectly relative to the estimated reference has no relative error at all
    run_est = drift @ run_gt
    rel = relative_map_errors(ref_gt, ref_est, run_gt, run_est, UP)
    for key in ("lateral_m", "position_m", "heading_deg"):
        assert rel[key]["max"] == pytest.approx(0.0, abs=1e-9), key
    # ... while its absolute errors carry the map's drift
    assert map_frame_errors(run_gt, run_est, UP)["heading_deg"]["median"] == pytest.approx(3.0)
    # 0.3 m left of where it belongs beside the reference and 1 degree of yaw: exactly that
    rel = relative_map_errors(ref_gt, ref_est, run_gt, moved(run_est, left_m=0.3), UP)
    assert rel["lateral_m"]["median"] == pytest.approx(0.3, abs=1e-9)
    assert rel["lateral_m"]["min"] == pytest.approx(0.3, abs=1e-9)
    rel = relative_map_errors(ref_gt, ref_est, run_gt, moved(run_est, yaw_deg=1.0), UP)
    assert rel["heading_deg"]["median"] == pytest.approx(1.0, abs=1e-9)
    assert rel["frames"] == len(run_gt)
