"""What visual odometry hands to mapping, relocalization and labels (no simulator in sight).

Poses are 4x4 float64 ``world_from_cam`` of the LEFT camera (OpenCV frame); "world" is the
first frame of the run for VO, the map frame after mapping.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np


class TrackStatus(StrEnum):
    """How a frame got its pose (written to ``status.csv``)."""

    TRACKED = "tracked"  # by the run's own VO
    RELOCALIZED = "relocalized"  # by PnP against another run's map
    INTERPOLATED = "interpolated"  # between neighbours after a failure
    LOST = "lost"  # tracking failed; pose is a re-initialised guess


@dataclass
class FrameEstimate:
    """Pose of one frame. ``keyframe_id`` is the keyframe it is attached to and
    ``kf_from_cam`` (4x4) its pose relative to that keyframe's camera."""

    index: int
    timestamp: float
    world_from_cam: np.ndarray
    status: TrackStatus
    inliers: int
    keyframe_id: int
    kf_from_cam: np.ndarray


@dataclass
class Keyframe:
    """A keyframe with its stereo features.

    ``keypoints`` (N, 2) float32 left-image pixels; ``descriptors`` (N, 32) uint8 ORB/binary;
    ``points_cam`` (N, 3) float64 stereo-triangulated points in this keyframe's camera frame
    (metres); ``landmark_ids`` (N,) int64 into the landmark table, -1 for none.
    """

    id: int
    frame_index: int
    timestamp: float
    world_from_cam: np.ndarray
    keypoints: np.ndarray
    descriptors: np.ndarray
    points_cam: np.ndarray
    landmark_ids: np.ndarray
    global_descriptor: np.ndarray | None = None

    @staticmethod
    def pose_only(id: int, world_from_cam: np.ndarray, timestamp: float | None = None) -> Keyframe:
        """A keyframe with a pose and no features (pose-graph tests and benchmarks)."""
        return Keyframe(
            id,
            id,
            float(id) if timestamp is None else timestamp,
            np.asarray(world_from_cam, np.float64),
            np.zeros((0, 2), np.float32),
            np.zeros((0, 32), np.uint8),
            np.zeros((0, 3)),
            np.zeros(0, np.int64),
        )


@dataclass
class OdometryEdge:
    """Relative pose constraint between keyframes: ``a_from_b`` (4x4) with a 6x6 covariance
    in GTSAM's tangent order (rotation rx, ry, rz then translation tx, ty, tz)."""

    a: int
    b: int
    a_from_b: np.ndarray
    covariance: np.ndarray
    kind: str = "odometry"  # or "loop"


@dataclass
class VOResult:
    """Everything one run's VO produced. ``landmarks_world`` (M, 3) metres,
    ``landmark_descriptors`` (M, 32) uint8."""

    frames: list[FrameEstimate]
    keyframes: list[Keyframe]
    edges: list[OdometryEdge]
    landmarks_world: np.ndarray
    landmark_descriptors: np.ndarray
    stats: dict = field(default_factory=dict)
