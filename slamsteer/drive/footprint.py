"""Buildings on the ground plane, for the collision count of :mod:`slamsteer.drive.metrics`.

The scene's mesh has no building list, so the footprints of the buildings are the ROOF
triangles of ``town.scene().mesh`` projected onto the ground and rasterised at ``resolution``
metres (world xy metres; a cell is marked if a roof covers it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class BuildingMask:
    """Raster of building footprints: ``mask`` (H, W) bool, row = y, column = x, cell (0, 0) at
    ``origin`` (x, y) m, ``resolution`` m per cell."""

    mask: np.ndarray
    origin: tuple[float, float]
    resolution: float

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """(M,) bool: points (M, 2) m on a building footprint (False outside the raster)."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        c = np.floor((xy[:, 0] - self.origin[0]) / self.resolution).astype(np.int64)
        r = np.floor((xy[:, 1] - self.origin[1]) / self.resolution).astype(np.int64)
        h, w = self.mask.shape
        ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        out = np.zeros(len(xy), bool)
        out[ok] = self.mask[r[ok], c[ok]]
        return out


_CACHE: dict[int, BuildingMask] = {}


def building_mask(town, resolution: float = 0.25) -> BuildingMask:
    """The :class:`BuildingMask` of ``town`` (cached per town object)."""
    import cv2

    from slamsteer.sim.scene import Material

    hit = _CACHE.get(id(town))
    if hit is not None:
        return hit
    xmin, ymin, xmax, ymax = town.bounds
    w = int(np.ceil((xmax - xmin) / resolution)) + 1
    h = int(np.ceil((ymax - ymin) / resolution)) + 1
    mask = np.zeros((h, w), np.uint8)
    mesh = town.scene().mesh
    tri = mesh.positions.reshape(-1, 3, 3)
    roof = mesh.material.reshape(-1, 3)[:, 0] == Material.ROOF
    for t in tri[roof]:
        px = np.round((t[:, :2] - (xmin, ymin)) / resolution).astype(np.int32)
        cv2.fillConvexPoly(mask, px, 1)
    out = BuildingMask(mask.astype(bool), (xmin, ymin), resolution)
    _CACHE[id(town)] = out
    return out


def box_points(
    x: np.ndarray, y: np.ndarray, yaw: np.ndarray, length: float, width: float, nx=9, ny=5
) -> np.ndarray:
    """(M * nx * ny, 2) sample points of boxes centred at (x, y) (M,) m with headings yaw (M,)
    rad, ``length`` x ``width`` m (the grid of :meth:`slamsteer.sim.town.Town.footprints`)."""
    uu, vv = np.meshgrid(
        np.linspace(-length / 2, length / 2, nx), np.linspace(-width / 2, width / 2, ny)
    )
    g = np.stack([uu.ravel(), vv.ravel()], axis=1)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    px = x[:, None] + c * g[:, 0] - s * g[:, 1]
    py = y[:, None] + s * g[:, 0] + c * g[:, 1]
    return np.stack([px, py], axis=2).reshape(-1, 2)
