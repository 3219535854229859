"""The camera image the controller sees in closed loop, made the way the training images were.

The training images are the recorder's 512x512 left renders (sensor noise, rain streaks)
downscaled by :func:`slamsteer.labels.observe.observation` (``cv2.INTER_AREA``). The drive loop
makes its image with :func:`observe` along one of these paths (``DriveConfig.observation``):

- ``render512``: the recorder's render at 512x512, then ``observation()`` (the reference; the
  same pixels as the dataset up to the renderer's grey level or two of batch placement);
- ``render256``: a 256x256 render, then ``observation()``; ``render256-noise2``: the same with
  the weather's ``noise_sigma`` halved (a 2x2 area average then divides it by 2 more, as the
  4x4 average of the reference divides it by 4); ``render192``: a 192x192 render (noise
  divided by 8/3), then ``observation()``;
- ``native128``: a 128x128 render (the noise is at full per-pixel strength, where the 16-pixel
  area average of the reference divides it by 4);
- ``native128-noise4``: a 128x128 render with the weather's ``noise_sigma`` divided by 4 (the
  standard deviation of a mean of 16 independent samples), everything else unchanged.

``eval/bench_drive.py`` measures each path against the dataset's image of the same pose.
Over 500 poses of a town1 lap (``python -m eval.bench_drive --fidelity --poses 500
--checkpoint /tmp/demo_main/train/best.pt --checkpoint /tmp/lap3/t_vo_multi/best.pt``, load
25-30), mean |difference| in grey levels, CloudyNoon / HardRainNoon: native128 4.10 / 4.09,
render192 2.54 / 1.65, render256 1.80 / 1.96, render256-noise2 1.64 / 1.35 (render512 0.03 /
0.01 in an earlier run). The difference is mostly aliasing at edges (a 512 render averaged
down is supersampled), not the noise. The controller's median |dy| difference against its dy
on the dataset's image, CloudyNoon (HardRainNoon), for vo_multi trained on the demo's labels
and vo_multi trained on 3 whole town1 laps (``/tmp/lap3``): native128 1.48 (0.28) and 2.32
(0.52) cm, render192 0.58 (0.08) and 1.82 (0.33), render256 0.37 (0.09) and 0.95 (0.19),
render256-noise2 0.36 (0.05) and 0.93 (0.18). The stronger model is the more sensitive: only
the 256 renders keep it under the issue's 1 cm, with little margin. The default is
``render256-noise2`` (the speed of ``render256``, closer in pixels and dy); a still stronger
model may need ``render512``: re-decide with its checkpoint. (A 128 render with 4x MSAA on
llvmpipe costs about as much CPU as a 256 render and misses: 1.13 and 2.61 cm.)

Frames: poses are ``world_from_vehicle`` (rear axle on the ground, x forward, y left, z up);
the camera is the recorder's left camera, moved on the car by the test-time changes of the
config (yaw positive left, pitch positive down, lateral y positive left).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from slamsteer.geometry import make_pose, rot_z
from slamsteer.labels.observe import OBSERVATION_SIZE, observation

#: Render size (pixels) and noise divisor of each observation path.
PATHS: dict[str, tuple[int, float]] = {
    "native128": (OBSERVATION_SIZE, 1.0),
    "native128-noise4": (OBSERVATION_SIZE, 4.0),
    "render192": (192, 8.0 / 3.0),
    "render256": (256, 1.0),
    "render256-noise2": (256, 2.0),
    "render512": (512, 1.0),
}


def camera_mount(
    yaw_deg: float = 0.0, pitch_deg: float = 0.0, y_m: float = 0.0, base: np.ndarray | None = None
) -> np.ndarray:
    """4x4 ``vehicle_from_cam`` of the left camera: the recorder's mount (``base``, another
    recording's mount such as a replayed map's, when given), turned by ``yaw_deg`` (about the
    vehicle z axis, positive left), tilted by ``pitch_deg`` (positive down) and moved ``y_m`` to
    the left."""
    from slamsteer.sim.render import StereoRig

    base = StereoRig().vehicle_from_cam if base is None else np.asarray(base, np.float64)
    pitch = math.radians(pitch_deg)
    # Pitch about the camera's own x axis (OpenCV: y down, z forward; positive looks down).
    c, s = math.cos(pitch), math.sin(pitch)
    cam_pitch = make_pose(np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]]), (0, 0, 0))
    yaw = make_pose(rot_z(math.radians(yaw_deg)), (0.0, y_m, 0.0))
    mount = base.copy()
    mount[:3, 3] = 0.0
    out = yaw @ mount @ cam_pitch
    out[:3, 3] += base[:3, 3]
    return out


@dataclass
class Camera:
    """The left camera of the recorder's rig at the render size of an observation ``path``, or,
    with ``image_K`` (3x3 pixels) and ``image_size`` (W, H), another recording's camera (a
    replayed map's, e.g. KITTI's 1226x370): its images are rendered at ``size`` x ``size`` with
    the intrinsics scaled per axis (:attr:`K`), as :func:`slamsteer.labels.observe.observation`
    squeezes that recording's images into the 128x128 training images."""

    path: str = "native128"
    vehicle_from_cam: np.ndarray | None = None
    image_K: np.ndarray | None = None
    image_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        from slamsteer.sim.render import StereoRig

        if self.path not in PATHS:
            raise ValueError(f"unknown observation path {self.path!r}; one of {', '.join(PATHS)}")
        size, self.noise_divisor = PATHS[self.path]
        self.rig = StereoRig(width=size, height=size)
        if self.vehicle_from_cam is None:
            self.vehicle_from_cam = self.rig.vehicle_from_cam.copy()
        self.size = size
        if (self.image_K is None) != (self.image_size is None):
            raise ValueError("Camera: give image_K and image_size together")

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsics (pixels) of the ``size`` x ``size`` render."""
        if self.image_K is None:
            return self.rig.K
        from slamsteer.camera import scale_intrinsics

        w, h = self.image_size
        return scale_intrinsics(self.image_K, self.size / w, self.size / h)

    def world_from_cam(self, world_from_vehicle: np.ndarray) -> np.ndarray:
        """(B, 4, 4) camera poses of (B, 4, 4) vehicle poses."""
        return np.asarray(world_from_vehicle, np.float64) @ self.vehicle_from_cam

    def renderer(self, town):
        """A :class:`~slamsteer.sim.render.Renderer` of ``town`` at this camera's size."""
        from slamsteer.sim.render import Renderer

        return Renderer(town.scene(), self.size, self.size, self.K)

    def weather(self, weather):
        """The weather as this path renders it (noise divided for ``native128-noise4``)."""
        from slamsteer.sim.weather import get_weather

        w = get_weather(weather)
        if self.noise_divisor != 1.0:
            w = w.with_(noise_sigma=w.noise_sigma / self.noise_divisor)
        return w


def observe(
    renderer,
    camera: Camera,
    world_from_vehicle: np.ndarray,
    weather,
    seed: np.ndarray | int,
    frame: np.ndarray | int,
) -> np.ndarray:
    """(B, 128, 128, 3) uint8 observations of B vehicle poses (B, 4, 4), in ONE render call.

    ``seed``, ``frame`` (ints or (B,)): the rain and noise stream of each image (eye 0, the left
    camera, as the recorder draws it)."""
    poses = camera.world_from_cam(world_from_vehicle)
    out = renderer.render(
        poses,
        camera.weather(weather),
        seed=seed,
        frame=frame,
        K=camera.K,
        width=camera.size,
        height=camera.size,
        eye=0,
    )
    return observation(out.rgb)
