"""The renderable scene of a town: what ``sim.town`` builds and ``sim.render`` draws.

World frame: z up, metres. The ground is split in two flat layers so curbs are real steps:
the road level at z = 0 and the kerb level (sidewalks, grass, plazas) at z = ``curb_height``;
both sample one top-down ground raster. Everything standing (curb faces, buildings, trees,
poles, signs) is a triangle mesh with a material per triangle.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np


class Material(IntEnum):
    """Per-pixel material ids (the renderer's id buffer). 0 is the sky."""

    SKY = 0
    ASPHALT = 1
    MARKING = 2  # painted lines (white)
    SIDEWALK = 3
    CURB = 4
    GRASS = 5
    FACADE = 6  # building walls; the texture style is chosen per building (``style``)
    ROOF = 7
    TRUNK = 8
    FOLIAGE = 9
    POLE = 10
    SIGN = 11


@dataclass
class GroundRaster:
    """Top-down raster of the ground, row 0 at ``origin_xy[1]`` growing +y, column 0 at
    ``origin_xy[0]`` growing +x; each texel covers ``resolution`` metres.

    ``albedo``: (H, W, 3) uint8 linear-ish colour of paint/asphalt/sidewalk/grass.
    ``wet``: (H, W) uint8, 255 where the surface is sealed (asphalt, paint, sidewalk) and shows
    specular water when wet, 0 on grass.
    ``material``: (H, W) uint8 :class:`Material` ids (nearest sampling, for the id buffer).
    ``raised``: (H, W) bool, True where the ground is at kerb level (not roadway).
    """

    origin_xy: tuple[float, float]
    resolution: float
    albedo: np.ndarray
    wet: np.ndarray
    material: np.ndarray
    raised: np.ndarray

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) in metres."""
        h, w = self.material.shape
        x0, y0 = self.origin_xy
        return x0, y0, x0 + w * self.resolution, y0 + h * self.resolution


@dataclass
class Mesh:
    """Triangles with per-vertex attributes; the triangle list is ``vertices`` taken 3 by 3.

    ``positions`` (N, 3) float32 metres (world), ``normals`` (N, 3) float32 unit, ``uv`` (N, 2)
    float32 texture coordinates in metres along the surface (so textures keep a physical scale),
    ``material`` (N,) uint8 :class:`Material`, ``style`` (N,) uint8 texture variant within the
    material (facade style, sign face...), ``color`` (N, 3) float32 per-vertex tint in [0, 1].
    """

    positions: np.ndarray
    normals: np.ndarray
    uv: np.ndarray
    material: np.ndarray
    style: np.ndarray
    color: np.ndarray

    @staticmethod
    def empty() -> Mesh:
        return Mesh(
            np.zeros((0, 3), np.float32),
            np.zeros((0, 3), np.float32),
            np.zeros((0, 2), np.float32),
            np.zeros(0, np.uint8),
            np.zeros(0, np.uint8),
            np.zeros((0, 3), np.float32),
        )

    @staticmethod
    def concat(meshes: list[Mesh]) -> Mesh:
        meshes = [m for m in meshes if len(m.positions)]
        if not meshes:
            return Mesh.empty()
        return Mesh(
            *(
                np.concatenate([getattr(m, f) for m in meshes])
                for f in ("positions", "normals", "uv", "material", "style", "color")
            )
        )

    @property
    def n_triangles(self) -> int:
        return len(self.positions) // 3


@dataclass
class Scene:
    """A town ready to render: ground raster, standing geometry, and the kerb height (m)."""

    name: str
    ground: GroundRaster
    mesh: Mesh
    curb_height: float = 0.15
    seed: int = 0
    info: dict = field(default_factory=dict)
