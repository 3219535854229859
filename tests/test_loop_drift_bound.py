"""Loops that no VO drift can explain (look-alike streets) are rejected; true ones are kept."""

import numpy as np

from slamsteer.geometry import make_pose, rot_z
from slamsteer.mapping.config import LoopConfig
from slamsteer.mapping.loops import LoopCheck, drift_check
from slamsteer.vo.types import Keyframe


def _kf(i: int, x: float) -> Keyframe:
    return Keyframe.pose_only(i, make_pose(np.eye(3), (x, 0.0, 0.0)))


def _check(old_from_new: np.ndarray) -> LoopCheck:
    return LoopCheck(0, 1, 0.5, 100, 80, True, old_from_new)


def test_look_alike_loop_is_rejected_and_a_drifted_true_loop_kept():
    old, new = _kf(0, 0.0), _kf(1, 40.0)
    path = {0: 0.0, 1: 40.0}
    fake = _check(np.eye(4))  # "same place": 40 m from where the VO says, after 40 m of driving
    drift_check(fake, old, new, path, [], LoopConfig())
    assert not fake.accepted and "drift bound" in fake.reason
    true = _check(make_pose(rot_z(np.radians(1.0)), (40.8, 0.3, 0.0)))  # 2 % drift, 1 degree
    drift_check(true, old, new, path, [], LoopConfig())
    assert true.accepted


def test_no_bound_across_a_tracking_restart_or_when_disabled():
    old, new = _kf(0, 0.0), _kf(1, 40.0)
    path = {0: 0.0, 1: 40.0}
    across = _check(np.eye(4))
    drift_check(across, old, new, path, [20.0], LoopConfig())
    assert across.accepted
    off = _check(np.eye(4))
    drift_check(off, old, new, path, [], LoopConfig(drift_bound_frac=None))
    assert off.accepted
