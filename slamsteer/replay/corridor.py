"""The drivable corridor of a map, from its runs alone (no simulator, no lane graph).

Frame: the replay's GROUND frame (:class:`slamsteer.replay.world.GroundFrame`): x, y metres
in the road plane, z up, yaw counter-clockwise; vehicle positions are the rear axle on the
ground (``world_from_cam @ cam_from_vehicle`` of the recording's mount).

- ``centre``: the reference run's rear-axle path (the centermost run, whose path the labels
  measure ``dy`` from), resampled every ``step_m``: the "lane centre" of the in-lane metric;
- ``left_m`` / ``right_m`` (N,): the lane band around it, from the lateral spread of ALL runs
  at each station (the most left / right any run's rear axle went, over a ``window_m`` window)
  widened by half the car's width and ``margin_m``, at least ``min_half_m`` each side: the road
  the recorded cars covered;
- with ``lane_from_road`` the band is widened to the right-hand lane of the road's extent
  (right edge: where the road raster ends right of the reference; left edge: the road's
  middle) wherever the road is ``min_road_m`` .. ``max_road_m`` wide: the runs alone only know
  where the cars drove, which is narrower than the lane when every driver keeps to one side;
- ``road``: the road surface's extent, a raster of the mesh (:mod:`slamsteer.mapping.dense`):
  a cell is road when the mesh has points within ``road_tol_m`` of the local road height and
  at most half as many between ``kerb_m`` and 2.5 m above it (a kerb, a wall, a car; a stray
  blob of stereo noise over the road does not make it one), plus the lane band itself.

The in-lane metric of a replay (:meth:`Corridor.footprints`): a box sample point is in the own
lane inside the band, on the other lane on road outside it, and off road outside the road
raster or farther than ``max_lateral_m`` from the centre (the map says nothing there).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field

from slamsteer.config import StageConfig
from slamsteer.geometry import box_points


class CorridorConfig(StageConfig):
    """How the corridor is built from the runs (metres); see the module docstring."""

    step_m: float = Field(0.25, gt=0.0)
    window_m: float = Field(20.0, gt=0.0)
    margin_m: float = Field(0.4, ge=0.0)
    min_half_m: float = Field(1.5, gt=0.0)
    max_lateral_m: float = Field(8.0, gt=0.0)
    road_cell_m: float = Field(0.25, gt=0.0)
    road_tol_m: float = Field(0.07, gt=0.0)
    kerb_m: float = Field(0.08, gt=0.0)
    probe_half_m: float = Field(
        1.5, gt=0.0, description="road_reference: points this near the centre"
    )
    probe_dz_m: float = Field(0.3, gt=0.0, description="road_reference: and this near its height")
    road_colour_tol: float = Field(
        0.25, ge=0.0, description="RGB distance (0..1) from the road's colour; 0: colour unused"
    )
    closed_gap_m: float = Field(5.0, gt=0.0, description="a reference ending this near its start")
    lane_from_road: bool = Field(
        True,
        description="widen the band to the right-hand lane of the road's extent (a two-lane "
        "road, right-hand traffic) where the road is min_road_m..max_road_m wide",
    )
    min_road_m: float = Field(4.0, gt=0.0)
    max_road_m: float = Field(
        8.0,
        gt=0.0,
        description="the widest road that sets the lane width (two lanes of 4 m); wider "
        "samples are the far side's raster running over the far sidewalk",
    )


def _running(values: np.ndarray, n: int, closed: bool, fn) -> np.ndarray:
    """``fn`` (np.max / np.min) over a window of ``2n+1`` samples (wrapping when closed)."""
    pad = (
        np.concatenate([values[-n:], values, values[:n]])
        if closed
        else np.pad(values, n, mode="edge")
    )
    windows = np.lib.stride_tricks.sliding_window_view(pad, 2 * n + 1)
    return fn(windows, axis=1)


@dataclass
class RoadRaster:
    """``mask`` (H, W) bool, row = y, column = x, cell (0, 0) at ``origin`` (x, y) m."""

    mask: np.ndarray
    origin: tuple[float, float]
    cell_m: float

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """(M,) bool: points (M, 2) on road (False outside the raster)."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        c = np.floor((xy[:, 0] - self.origin[0]) / self.cell_m).astype(np.int64)
        r = np.floor((xy[:, 1] - self.origin[1]) / self.cell_m).astype(np.int64)
        h, w = self.mask.shape
        ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        out = np.zeros(len(xy), bool)
        out[ok] = self.mask[r[ok], c[ok]]
        return out


class Corridor:
    """See the module docstring. ``route``: the centre as a
    :class:`slamsteer.sim.town.Route` (the drive loop's lane path); ``left_m``, ``right_m``
    (N,) the band's half widths per route sample; ``road`` the :class:`RoadRaster`."""

    def __init__(self, route, left_m: np.ndarray, right_m: np.ndarray, road: RoadRaster, config):
        self.route = route
        self.left_m = np.asarray(left_m, np.float64)
        self.right_m = np.asarray(right_m, np.float64)
        self.road = road
        self.config = config

    @property
    def lane_width(self) -> float:
        """The band's median full width (m)."""
        return float(np.median(self.left_m + self.right_m))

    def classify(self, xy: np.ndarray, yaw: np.ndarray | None = None):
        """Per point (M, 2): (in band, on road, within ``max_lateral_m``), bool (M,) each."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        if yaw is None:
            i, _, lateral = self.route._nearest(xy)
        else:
            i = self.route._match(xy, yaw)
            rel = xy - self.route.points[i]
            t = self.route._tan[i]
            lateral = t[:, 0] * rel[:, 1] - t[:, 1] * rel[:, 0]
        band = (lateral <= self.left_m[i]) & (lateral >= -self.right_m[i])
        near = np.abs(lateral) <= self.config.max_lateral_m
        road = (self.road.contains(xy) | band) & near
        return band, road, near

    def footprints(self, x, y, yaw, route=None, length=4.5, width=1.9, nx=9, ny=5):
        """As :meth:`slamsteer.sim.town.Town.footprints` on the corridor: (in_own_lane (M,),
        other_lane_share (M,), off_road_share (M,)) of boxes centred at ``x``, ``y`` (M,) with
        headings ``yaw`` (M,). ``route`` is accepted for the interface; the corridor's own
        centre defines the lane."""
        x, y, yaw = (np.atleast_1d(np.asarray(v, np.float64)) for v in (x, y, yaw))
        g = nx * ny
        xy = box_points(x, y, yaw, length, width, nx, ny)
        band, road, _ = self.classify(xy, np.repeat(yaw, g))
        off = np.count_nonzero(~road.reshape(-1, g), axis=1) / g
        other = np.count_nonzero((road & ~band).reshape(-1, g), axis=1) / g
        return (off == 0.0) & (other == 0.0), other, off


def _window_medians(
    i: np.ndarray, values: np.ndarray, near: np.ndarray, n: int, config: CorridorConfig
) -> np.ndarray:
    """(N, C) per route sample: the median of ``values`` (P, C) over the ``near`` points (P,)
    whose route samples ``i`` (P,) fall in its ``window_m`` window (the median of all ``near``
    points where a window has none)."""
    k = max(1, int(round(config.window_m / 2 / config.step_m)))
    bins = np.minimum(i[near] // k, (n - 1) // k)
    order = np.argsort(bins, kind="stable")
    b, v = bins[order], values[near][order]
    keys, start = np.unique(b, return_index=True)
    per_bin = np.tile(np.median(values[near], axis=0), ((n - 1) // k + 1, 1))
    per_bin[keys] = [np.median(part, axis=0) for part in np.split(v, start[1:])]
    return per_bin[np.arange(n) // k]


def road_reference(
    i: np.ndarray,
    lateral: np.ndarray,
    dz: np.ndarray,
    colors: np.ndarray | None,
    route,
    config: CorridorConfig,
) -> tuple[np.ndarray, np.ndarray | None]:
    """The mesh's own road per route sample, from the points (route samples ``i`` (P,),
    ``lateral`` (P,) m, height ``dz`` (P,) m above the reference's road height, ``colors`` (P, 3)
    RGB in [0, 1] or None) within ``probe_half_m`` of the centre and ``probe_dz_m`` of that
    height, medians over a ``window_m`` window: ``(offset (N,) m, colour (N, 3) or None)``.

    The reference's height comes from its camera poses and the mount, the road from the fused
    mesh: on the 3-lap town1 map the road lies 5 to 10 cm below it, at the edge of
    ``road_tol_m``, and the raster lost the road where it did. The colour tells the road from
    the far sidewalk, whose 15 cm kerb the mesh smooths away when seen across the road (asphalt
    grey 70 against the pavement's 140 there)."""
    near = (np.abs(lateral) <= config.probe_half_m) & (np.abs(dz) <= config.probe_dz_m)
    n = len(route.points)
    if not near.any():
        return np.zeros(n), None
    offset = _window_medians(i, dz[:, None], near, n, config)[:, 0]
    colour = None if colors is None else _window_medians(i, colors, near, n, config)
    return offset, colour


def road_raster(
    points: np.ndarray,
    route,
    config: CorridorConfig,
    ground_z: np.ndarray,
    colors: np.ndarray | None = None,
) -> RoadRaster:
    """The road's extent from mesh points (P, 3) (ground frame): cells with a point within
    ``road_tol_m`` of the local road height (``ground_z`` (N,) per route sample, the nearest
    sample's, raised to the mesh's own road there, :func:`road_reference`) and, with ``colors``
    (P, 3, RGB in [0, 1]), left of the centre beyond ``probe_half_m`` (the far side of a road
    driven on the right, whose kerb the mesh smooths), within ``road_colour_tol`` of the road's
    colour there (the near kerb is sharp, and colours blend over its last cells), and at most
    half as many from ``kerb_m`` to 2.5 m above it; points farther than ``max_lateral_m`` from
    the route are ignored. A 3x3 closing fills single-cell holes (a lane marking)."""
    import cv2

    pts = np.asarray(points, np.float64)
    i, _, lateral = route._nearest(pts[:, :2])
    keep = np.abs(lateral) <= config.max_lateral_m + 1.0
    pts, i, lateral = pts[keep], i[keep], lateral[keep]
    if colors is not None:
        colors = np.asarray(colors, np.float64)[keep]
    dz = pts[:, 2] - ground_z[i]
    offset, colour = road_reference(i, lateral, dz, colors, route, config)
    dz -= offset[i]
    on = np.abs(dz) <= config.road_tol_m
    if colour is not None and config.road_colour_tol > 0:  # the far (left) side only
        far = lateral > config.probe_half_m
        on &= ~far | (np.linalg.norm(colors - colour[i], axis=1) <= config.road_colour_tol)
    cell = config.road_cell_m
    lo = route.points.min(0) - config.max_lateral_m - 2.0
    hi = route.points.max(0) + config.max_lateral_m + 2.0
    w, h = (np.ceil((hi - lo) / cell).astype(int) + 1).tolist()
    c = np.floor((pts[:, 0] - lo[0]) / cell).astype(np.int64)
    r = np.floor((pts[:, 1] - lo[1]) / cell).astype(np.int64)
    inside = (c >= 0) & (c < w) & (r >= 0) & (r < h)
    c, r, dz, on = c[inside], r[inside], dz[inside], on[inside]
    flat = np.zeros((h, w), np.int32)
    raised = np.zeros((h, w), np.int32)
    up = (dz >= config.kerb_m) & (dz <= 2.5)
    np.add.at(flat, (r[on], c[on]), 1)
    np.add.at(raised, (r[up], c[up]), 1)
    mask = ((flat > 0) & (raised * 2 <= flat)).astype(np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    return RoadRaster(mask.astype(bool), (float(lo[0]), float(lo[1])), cell)


def band_from_runs(
    route, runs_xy: list[np.ndarray], config: CorridorConfig, car_width_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """(left_m, right_m) (N,) half widths of the lane band per route sample: the most left /
    right any run's positions (lists of (M, 2)) went from the route within ``window_m``, plus
    ``car_width_m / 2 + margin_m``, at least ``min_half_m``."""
    n = len(route.points)
    most_left = np.full(n, -np.inf)
    most_right = np.full(n, np.inf)
    for xy in runs_xy:
        i, _, lateral = route._nearest(np.asarray(xy, np.float64))
        np.maximum.at(most_left, i, lateral)
        np.minimum.at(most_right, i, lateral)
    k = max(1, int(round(config.window_m / 2 / config.step_m)))
    most_left = _running(np.where(np.isfinite(most_left), most_left, 0.0), k, route.closed, np.max)
    most_right = _running(
        np.where(np.isfinite(most_right), most_right, 0.0), k, route.closed, np.min
    )
    half = car_width_m / 2 + config.margin_m
    left = np.maximum(most_left + half, config.min_half_m)
    right = np.maximum(-most_right + half, config.min_half_m)
    return left, right


def road_edges(route, road: RoadRaster, config: CorridorConfig) -> tuple[np.ndarray, np.ndarray]:
    """(to_left, to_right) (N,) m: how far the road raster reaches left / right of each route
    sample along its normal (0.1 m steps, at most ``max_lateral_m``), a running median over
    ``window_m``."""
    from scipy.ndimage import median_filter

    steps = np.arange(0.1, config.max_lateral_m + 1e-9, 0.1)
    normal = np.stack([-np.sin(route.heading), np.cos(route.heading)], axis=1)
    out = []
    for sign in (1.0, -1.0):
        pts = route.points[:, None, :] + sign * steps[None, :, None] * normal[:, None, :]
        on = road.contains(pts.reshape(-1, 2)).reshape(len(pts), len(steps))
        first_off = np.where((~on).any(axis=1), np.argmax(~on, axis=1), len(steps))
        reach = np.where(first_off > 0, steps[np.maximum(first_off - 1, 0)], 0.0)
        size = max(1, int(round(config.window_m / config.step_m)) | 1)
        out.append(median_filter(reach, size=size, mode="wrap" if route.closed else "nearest"))
    return out[0], out[1]


def lane_from_road(
    to_left: np.ndarray, to_right: np.ndarray, config: CorridorConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The right-hand lane of a two-lane road from its edges around the reference, ``(left_m,
    right_m, valid)`` (N,): the right edge where the road ends on the right (local), the left
    edge one lane width further, the lane width half the map's median road width over the
    samples where the road is ``min_road_m`` .. ``max_road_m`` wide. The far kerb is seen less
    well than the near one (from across the road the fused mesh smooths its step, and the
    raster runs on over the far sidewalk to ``max_lateral_m``), so it sets only the one width
    and never the band. Valid where the right edge lies within a lane of the reference, whatever
    the far side's reach."""
    width = to_left + to_right
    sized = (width >= config.min_road_m) & (width <= config.max_road_m)
    if not sized.any():
        return np.zeros_like(width), np.zeros_like(width), sized
    lane = float(np.median(width[sized])) / 2
    valid = (to_right > 0) & (to_right <= lane)
    return lane - to_right, to_right, valid
