"""The car's stereo camera as a model, without any renderer: :class:`StereoRig` (mount,
intrinsics, rectified calibration, camera poses from vehicle poses) and pixel-grid helpers.

Below everything but :mod:`slamsteer.geometry` and :mod:`slamsteer.io`: the recorder, the GL
renderer, the drive loop and a replay renderer share it, and none of them needs GL to use it.
Camera frame OpenCV (x right, y down, z forward); vehicle frame x forward, y left, z up, origin
on the ground under the rear axle; the centre of pixel (0, 0) is at (0, 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from slamsteer.geometry import make_pose
from slamsteer.geometry import vehicle_from_cam as _vehicle_from_cam
from slamsteer.io.calib import StereoCalib


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics of the same camera resampled by (sx, sy), pixel-centre convention kept:
    ``cx' = (cx + 0.5) * sx - 0.5``."""
    K2 = np.asarray(K, np.float64).copy()
    K2[0, 0] *= sx
    K2[0, 1] *= sx
    K2[1, 1] *= sy
    K2[0, 2] = (K2[0, 2] + 0.5) * sx - 0.5
    K2[1, 2] = (K2[1, 2] + 0.5) * sy - 0.5
    return K2


@dataclass
class StereoRig:
    """A rectified stereo pair at the front of the car.

    ``vehicle_from_cam`` is the mount of the LEFT camera (vehicle frame: x forward, y left,
    z up, origin on the ground under the rear axle; camera frame OpenCV); the right camera sits
    ``baseline`` metres along the left camera's +x (to the right). Square pixels, principal point
    at the image centre ``((W-1)/2, (H-1)/2)``, ``fx = W / (2 tan(hfov/2))``.
    """

    width: int = 512
    height: int = 512
    hfov_deg: float = 90.0
    baseline: float = 0.5
    vehicle_from_cam: np.ndarray = field(
        default_factory=lambda: _vehicle_from_cam(forward=1.6, left=0.25, up=1.5)
    )

    @property
    def fx(self) -> float:
        return self.width / (2.0 * np.tan(np.radians(self.hfov_deg) / 2.0))

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsics (pixels) of both cameras."""
        return self.calib.K

    @property
    def calib(self) -> StereoCalib:
        """KITTI-style rectified calibration (``P_left``, ``P_right`` 3x4)."""
        return StereoCalib.from_intrinsics(
            self.fx,
            (self.width - 1) / 2.0,
            (self.height - 1) / 2.0,
            self.baseline,
            self.width,
            self.height,
        )

    @property
    def left_from_right(self) -> np.ndarray:
        return make_pose(np.eye(3), (self.baseline, 0.0, 0.0))

    def world_from_left(self, world_from_vehicle: np.ndarray) -> np.ndarray:
        """4x4 world_from_cam of the left camera for a 4x4 world_from_vehicle (or (N,4,4))."""
        return np.asarray(world_from_vehicle, np.float64) @ self.vehicle_from_cam

    def world_from_right(self, world_from_vehicle: np.ndarray) -> np.ndarray:
        """4x4 world_from_cam of the right camera."""
        return self.world_from_left(world_from_vehicle) @ self.left_from_right

    def to_dict(self) -> dict:
        """JSON-able description (for ``meta.json``)."""
        return {
            "width": self.width,
            "height": self.height,
            "hfov_deg": self.hfov_deg,
            "baseline": self.baseline,
            "vehicle_from_cam": self.vehicle_from_cam.tolist(),
        }

    @classmethod
    def kitti(cls) -> StereoRig:
        """A KITTI-odometry-like rig: 1241x376 px, fx 718.856 px (KITTI sequence 00's ``P0``;
        hfov 81.6 deg), baseline 0.537 m, the left camera 1.65 m above the road and half a
        baseline left of the car's centre line, 1.6 m ahead of the rear axle. The principal
        point is the image centre (KITTI's is 13 px left of it and 2 px up)."""
        width, fx, baseline = 1241, 718.856, 0.537
        return cls(
            width=width,
            height=376,
            hfov_deg=float(np.degrees(2.0 * np.arctan(width / (2.0 * fx)))),
            baseline=baseline,
            vehicle_from_cam=_vehicle_from_cam(forward=1.6, left=baseline / 2.0, up=1.65),
        )


#: The rigs ``slamsteer record --rig`` knows: ``square`` is the paper's 512x512 (sized by
#: ``--size``), ``kitti`` is :meth:`StereoRig.kitti`.
RIG_NAMES = ("square", "kitti")
