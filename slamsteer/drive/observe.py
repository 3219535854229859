"""The camera image the controller sees in closed loop, made the way the training images were.

The training images are the recorder's 512x512 left renders (sensor noise, rain streaks)
downscaled by :func:`slamsteer.labels.observe.observation` (``cv2.INTER_AREA``). The drive loop
makes its image with :func:`observe` along one of these paths (``DriveConfig.observation``):

- ``render512``: the recorder's render at 512x512, then ``observation()`` (the reference; the
  same pixels as the dataset up to the renderer's grey level or two of batch placement);
- ``render256``: a 256x256 render, then ``observation()``;
- ``native128``: a 128x128 render (the noise is at full per-pixel strength, where the 16-pixel
  area average of the reference divides it by 4);
- ``native128-noise4``: a 128x128 render with the weather's ``noise_sigma`` divided by 4 (the
  standard deviation of a mean of 16 independent samples), everything else unchanged.

``eval/bench_drive.py`` measures each path against the dataset's image of the same pose.
Over 500 poses of a town1 lap (``python -m eval.bench_drive --fidelity --poses 500``, load
7-16, so the speeds are noisy), mean |difference| in grey levels (p99) and observations/s at 32
per render call: CloudyNoon native128 4.10 (37) 353/s, native128-noise4 3.62 (37), render256
1.80 (18) 57/s, render512 0.03 (1) 16/s; HardRainNoon native128 4.09 (18), native128-noise4
2.25 (16), render256 1.96 (7), render512 0.01 (0). The difference is mostly aliasing at edges
(a 512 render averaged down is supersampled), not the noise: dividing the noise by 4 barely
helps in CloudyNoon. A proxy of the controller (the paper's network trained on ground-truth dy
of 1500 reference images, test MAE 9.9 cm; ``--proxy``) moves its dy between a path's image
and the reference image by a median 7.65 cm (native128), 7.68 cm (native128-noise4),
2.26 cm (render256): only ``render512`` keeps the issue's median under 1 cm, so it is the
default. Run ``--fidelity --checkpoint best.pt`` with a trained model to re-decide.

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
    "render256": (256, 1.0),
    "render512": (512, 1.0),
}


def camera_mount(yaw_deg: float = 0.0, pitch_deg: float = 0.0, y_m: float = 0.0) -> np.ndarray:
    """4x4 ``vehicle_from_cam`` of the left camera: the recorder's mount, turned by ``yaw_deg``
    (about the vehicle z axis, positive left), tilted by ``pitch_deg`` (positive down) and moved
    ``y_m`` to the left."""
    from slamsteer.sim.render import StereoRig

    base = StereoRig().vehicle_from_cam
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
    """The left camera of the recorder's rig at the render size of an observation ``path``."""

    path: str = "native128"
    vehicle_from_cam: np.ndarray | None = None

    def __post_init__(self) -> None:
        from slamsteer.sim.render import StereoRig

        if self.path not in PATHS:
            raise ValueError(f"unknown observation path {self.path!r}; one of {', '.join(PATHS)}")
        size, self.noise_divisor = PATHS[self.path]
        self.rig = StereoRig(width=size, height=size)
        if self.vehicle_from_cam is None:
            self.vehicle_from_cam = self.rig.vehicle_from_cam.copy()
        self.size = size

    def world_from_cam(self, world_from_vehicle: np.ndarray) -> np.ndarray:
        """(B, 4, 4) camera poses of (B, 4, 4) vehicle poses."""
        return np.asarray(world_from_vehicle, np.float64) @ self.vehicle_from_cam

    def renderer(self, town):
        """A :class:`~slamsteer.sim.render.Renderer` of ``town`` at this camera's size."""
        from slamsteer.sim.render import Renderer

        return Renderer(town.scene(), self.size, self.size, self.rig.K)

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
        K=camera.rig.K,
        width=camera.size,
        height=camera.size,
        eye=0,
    )
    return observation(out.rgb)
