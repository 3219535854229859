"""eval.probe_recovery: the labels of poses moved off the lane (the probe's yardstick)."""

from __future__ import annotations

import math

import numpy as np

from eval.probe_recovery import _slope, lane_labels
from slamsteer.sim.town import load_town


def test_lane_labels_gains_on_a_straight_and_the_curvature_term_in_a_turn():
    route = load_town("town1").route()
    dx = 3.0
    straight = np.flatnonzero(np.abs(route.curvature) < 1e-6)
    s = route.s[straight[len(straight) // 2]] + np.array([0.0])
    offsets = np.array([-1.0, -0.5, 0.0, 0.5, 1.0])
    dys = np.stack([lane_labels(route, s, e, 0.0, dx)[1] for e in offsets])
    assert np.allclose(dys[:, 0], -offsets, atol=1e-3)  # the target stays on the lane
    assert math.isclose(_slope(offsets, dys)[0], -1.0, abs_tol=1e-3)
    psi = math.radians(5.0)
    dy_turned = lane_labels(route, s, 0.0, psi, dx)[1][0]
    assert math.isclose(dy_turned, -dx * math.sin(psi), abs_tol=1e-3)
    # in a turn on the lane centre the label is the two chords' dy ~ dx^2 * curvature
    i = int(np.argmax(np.abs(route.curvature)))
    j = np.flatnonzero(np.abs(route.curvature - route.curvature[i]) < 1e-3)
    mid = route.s[j[len(j) // 2]]
    poses, dy = lane_labels(route, np.array([mid]), 0.0, 0.0, dx)
    kappa = route.curvature[i]
    assert abs(dy[0] - dx**2 * kappa) < 0.15 * abs(dx**2 * kappa)
    moved, _ = lane_labels(route, np.array([mid]), 0.5, 0.0, dx)
    x, y, yaw = (float(v[0]) for v in route.pose_at(np.array([mid])))
    assert np.allclose(moved[0], [x - 0.5 * math.sin(yaw), y + 0.5 * math.cos(yaw), yaw])
    assert np.allclose(poses[0], [x, y, yaw])


def test_the_autopilots_gains_are_steeper_than_the_labels():
    """The oracle's teacher (pure pursuit, 3 m lookahead): lateral ~ -2 (2 e / lookahead^2 of
    curvature, times dx^2 / L * L), heading ~ -6 m/rad, against the label's -1 and -dx."""
    from eval.probe_recovery import autopilot_gains

    g = autopilot_gains("town1", 50.0, [-1.0, -0.5, 0.0, 0.5, 1.0], [-5.0, 0.0, 5.0])
    assert g["positions"] >= 15
    assert -2.0 < g["lateral_gain_median"] < -1.6
    assert -6.5 < g["heading_gain_m_per_rad_median"] < -5.5
