"""Non-holonomic smoothing of a run's rear-axle path: a GTSAM ``Pose2`` factor graph.

A car's rear axle (the bicycle model's point A) moves along its heading: between two frames it
follows an arc, so the chord of the step points half the turn ahead of the heading and has no
other sideways component. VO poses jitter by millimetres from frame to frame; a label is a
second difference of positions over ``dx`` (the angle between two chords), so that jitter is
what limits a label's precision, not the drift. The graph (one ``Pose2`` per kept frame, in the
ground plane):

- a prior on every frame at its VO position (``position_m``) and heading (``heading_deg``,
  loose: the headings' shape comes from the steps below, their offset from the positions, so a
  small yaw between camera and car does not bias the path);
- a ``BetweenFactorPose2`` between consecutive frames at most ``max_gap_m`` apart: the arc
  ``(c cos(t/2), c sin(t/2), t)`` of the measured chord length ``c`` and heading change ``t``, with
  sigmas ``step_m`` along it, ``max(slip_rad * c, slip_floor_m)`` sideways (the non-holonomic
  constraint) and ``turn_deg`` on the turn.

The names are the fields of :class:`~slamsteer.labels.config.NonholonomicSigmas`. ``step_m`` and
``turn_deg`` are per frame step, so they assume a frame rate near the 30 fps they were chosen at.

A path that already satisfies the constraint (a kinematic car's ground truth) comes back
unchanged: every factor has zero error there. The defaults come from a small sweep on a
recorded pair of 1 km town1 laps at 30 fps, with a prototype that held the headings at VO's
(dx 4 m). It measured the label dy error against the GT label: position sigmas from 0.02 to 0.2 m
and sideways sigmas from 0.1 to 2 mm a step all gave 0.61–0.80 cm, against 1.91 cm for the
gaussian smoother.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict

import numpy as np

from slamsteer.labels.config import NonholonomicSigmas

#: smoothed paths by a digest of their inputs: the labels stage smooths the same run once per dx
#: of its report sweep and again for the own-path check; the result depends on none of those.
_CACHE: OrderedDict[bytes, np.ndarray] = OrderedDict()
_CACHE_SIZE = 64


def clear_cache() -> None:
    """Forget the smoothed paths (benchmarks time the smoothing itself)."""
    _CACHE.clear()


def nonholonomic_smooth(
    xy: np.ndarray,
    forward: np.ndarray,
    sigmas: NonholonomicSigmas | None = None,
    max_gap_m: float = 1.0,
) -> np.ndarray:
    """Smoothed (N, 2) ground-plane positions (m) of a rear-axle path.

    ``xy`` (N, 2) positions; ``forward`` (N, 2) the car's heading direction at each frame (need
    not be unit length; rows of NaN or zero keep their position). Consecutive frames farther
    apart than ``max_gap_m`` are not linked (each piece is smoothed on its own).
    """
    import gtsam

    sigmas = sigmas or NonholonomicSigmas()
    xy = np.asarray(xy, dtype=np.float64)
    forward = np.asarray(forward, dtype=np.float64)
    n = len(xy)
    good = (
        np.isfinite(xy).all(axis=1)
        & np.isfinite(forward).all(axis=1)
        & (np.linalg.norm(forward, axis=1) > 1e-9)
    )
    if n < 2 or good.sum() < 2:
        return xy.copy()
    key = hashlib.blake2b(
        xy.tobytes()
        + forward.tobytes()
        + sigmas.model_dump_json().encode()
        + np.float64(max_gap_m).tobytes(),
        digest_size=20,
    ).digest()
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key].copy()
    theta = np.arctan2(forward[:, 1], forward[:, 0])
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    prior = gtsam.noiseModel.Diagonal.Sigmas(
        np.array([sigmas.position_m, sigmas.position_m, np.radians(sigmas.heading_deg)])
    )
    idx = np.flatnonzero(good)
    for i in idx:
        pose = gtsam.Pose2(xy[i, 0], xy[i, 1], theta[i])
        values.insert(int(i), pose)
        graph.add(gtsam.PriorFactorPose2(int(i), pose, prior))
    a, b = idx[:-1], idx[1:]
    d = xy[b] - xy[a]
    chord = np.linalg.norm(d, axis=1)
    turn = np.angle(np.exp(1j * (theta[b] - theta[a])))
    linked = (b == a + 1) & (chord <= max_gap_m)
    # a step runs backwards when its chord points behind the heading (a reversing car)
    sign = np.where((d * forward[a]).sum(axis=1) < 0, -1.0, 1.0)
    for i, j, c, t, sg in zip(a[linked], b[linked], chord[linked], turn[linked], sign[linked]):
        rel = gtsam.Pose2(sg * c * np.cos(t / 2), sg * c * np.sin(t / 2), t)
        noise = gtsam.noiseModel.Diagonal.Sigmas(
            np.array(
                [
                    sigmas.step_m,
                    max(sigmas.slip_rad * c, sigmas.slip_floor_m),
                    np.radians(sigmas.turn_deg),
                ]
            )
        )
        graph.add(gtsam.BetweenFactorPose2(int(i), int(j), rel, noise))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(20)
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-12)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    out = xy.copy()
    for i in idx:
        p = result.atPose2(int(i))
        out[i] = (p.x(), p.y())
    _CACHE[key] = out
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return out.copy()
