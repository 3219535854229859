"""slamsteer.vo: stereo visual odometry (front end + GTSAM local bundle adjustment).

``StereoOdometry(calib, config).track(frame) -> FrameEstimate`` per frame and ``.result() ->
VOResult``; ``run_odometry(sequence, config)`` runs a whole sequence. Reads images only: no
simulator, torch or rerun here. Names are imported lazily (importing ``slamsteer.vo.types`` or
``slamsteer.vo.config`` does not load OpenCV or GTSAM).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "VOConfig": "slamsteer.vo.config",
    "StereoOdometry": "slamsteer.vo.odometry",
    "run_odometry": "slamsteer.vo.odometry",
    "FrameEstimate": "slamsteer.vo.types",
    "Keyframe": "slamsteer.vo.types",
    "OdometryEdge": "slamsteer.vo.types",
    "TrackStatus": "slamsteer.vo.types",
    "VOResult": "slamsteer.vo.types",
}
__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'slamsteer.vo' has no attribute {name!r}")
