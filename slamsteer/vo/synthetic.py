"""A tiny exact stereo renderer for tests and benchmarks of the VO (no simulator involved).

The scene is the inside of an axis-aligned box (a "corridor": floor, ceiling, side walls, end
walls) with band-limited random textures; each pixel's ray is intersected with the box
analytically and the wall texture is sampled bilinearly. The camera poses are known exactly,
so the recovered motion can be compared with the truth. World axes are those of the first
camera (OpenCV: x right, y down, z forward), metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from slamsteer.io.calib import StereoCalib
from slamsteer.io.sequence import StereoFrame


def random_texture(rng: np.random.Generator, size: int, blur_px: float = 1.5) -> np.ndarray:
    """(size, size) uint8 texture: random blobs at several scales, low-passed by ``blur_px``
    texels so that the renderer does not alias."""
    tex = np.zeros((size, size), np.float32)
    for sigma, weight in ((blur_px, 0.6), (4.0, 1.0), (12.0, 0.8)):
        noise = rng.standard_normal((size, size)).astype(np.float32)
        layer = cv2.GaussianBlur(noise, (0, 0), sigma)
        tex += weight * layer / (layer.std() + 1e-6)
    tex = (tex - tex.mean()) / (tex.std() + 1e-6)
    return np.clip(128 + 45 * tex, 0, 255).astype(np.uint8)


@dataclass
class BoxWorld:
    """The inside of the box ``lo <= p <= hi`` (world metres) with one texture per wall.

    ``textures`` (6, T, T) uint8 in the order (-x, +x, -y, +y, -z, +z); ``texel_m`` is the size
    of a texel on the walls (textures repeat)."""

    lo: np.ndarray
    hi: np.ndarray
    textures: np.ndarray
    texel_m: float

    @staticmethod
    def corridor(seed: int = 0, texture_px: int = 512, texel_m: float = 0.04) -> BoxWorld:
        """A 16 m wide, 5 m high, 80 m long box; the first camera sits 1.5 m above the floor,
        10 m from the near end, looking down the corridor (+z)."""
        rng = np.random.default_rng(seed)
        textures = np.stack([random_texture(rng, texture_px) for _ in range(6)])
        return BoxWorld(
            np.array([-8.0, -3.5, -10.0]), np.array([8.0, 1.5, 70.0]), textures, texel_m
        )

    def render(
        self, world_from_cam: np.ndarray, calib: StereoCalib, right: bool = False
    ) -> np.ndarray:
        """(H, W) uint8 image of the left (or right, ``baseline`` along camera +x) camera at
        ``world_from_cam`` (4x4)."""
        w, h = calib.width, calib.height
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        d_cam = np.stack(
            [(u - calib.cx) / calib.fx, (v - calib.cy) / calib.fy, np.ones_like(u)], -1
        )
        R, t = world_from_cam[:3, :3], world_from_cam[:3, 3]
        origin = t + (R[:, 0] * calib.baseline if right else 0.0)
        d = d_cam.reshape(-1, 3) @ R.T
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = np.where(d > 0, self.hi, self.lo)
            t_axis = (bound - origin) / d
        t_axis[~np.isfinite(t_axis) | (t_axis <= 0)] = np.inf
        axis = np.argmin(t_axis, axis=1)
        t_hit = t_axis[np.arange(len(d)), axis]
        p = origin + t_hit[:, None] * d
        side = (d[np.arange(len(d)), axis] > 0).astype(np.int64)
        wall = 2 * axis + side
        other = np.array([[1, 2], [0, 2], [0, 1]])[axis]
        a = p[np.arange(len(p)), other[:, 0]] - self.lo[other[:, 0]]
        b = p[np.arange(len(p)), other[:, 1]] - self.lo[other[:, 1]]
        size = self.textures.shape[1]
        tx = np.mod(a / self.texel_m, size - 1)
        ty = np.mod(b / self.texel_m, size - 1) + wall * size
        atlas = self.textures.reshape(-1, size)
        img = cv2.remap(
            atlas,
            tx.reshape(h, w).astype(np.float32),
            ty.reshape(h, w).astype(np.float32),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REFLECT,
        )
        return img

    def frame(
        self, index: int, timestamp: float, world_from_cam: np.ndarray, calib: StereoCalib
    ) -> StereoFrame:
        """A rendered :class:`StereoFrame` at ``world_from_cam``."""
        return StereoFrame(
            index,
            timestamp,
            self.render(world_from_cam, calib),
            self.render(world_from_cam, calib, right=True),
            calib,
        )


def forward_trajectory(n: int, step_m: float, yaw_deg_per_frame: float = 0.0) -> np.ndarray:
    """(n, 4, 4) world_from_cam poses moving ``step_m`` forward (+z) per frame while turning by
    ``yaw_deg_per_frame`` about the camera's vertical (-y) axis (positive turns left)."""
    poses = np.zeros((n, 4, 4))
    pose = np.eye(4)
    a = np.radians(yaw_deg_per_frame)
    step = np.eye(4)
    step[:3, :3] = cv2.Rodrigues(np.array([0.0, -a, 0.0]))[0]
    step[:3, 3] = [0.0, 0.0, step_m]
    for i in range(n):
        poses[i] = pose
        pose = pose @ step
    return poses
