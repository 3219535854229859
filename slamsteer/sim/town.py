"""Towns as data: load a ``maps/*.yaml`` town, plan routes on its road graph, answer lane
queries for the closed-loop metric, and build its renderable :class:`~slamsteer.sim.scene.Scene`.

World frame: x, y in metres on the ground, z up; yaw in radians counter-clockwise from +x.
Right-hand traffic, two lanes per road (one each way). Lateral offsets are positive to the LEFT
of the direction of travel.

>>> town = load_town("town1")
>>> route = town.route()                     # the recording loop, right-hand lane centre
>>> x, y, yaw = route.pose_at(10.0)
>>> town.lane_at(x, y, yaw).lateral          # ~0.0
>>> town.footprint(x, y, yaw, route).in_own_lane
"""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from slamsteer.errors import UserError
from slamsteer.geometry import box_points
from slamsteer.sim import town_geom as tg
from slamsteer.sim.town_spec import TownSpec, read_town_file
from slamsteer.sim.vehicle import VehicleParams

#: The default car, whose box the footprint checks use unless told another size.
CAR = VehicleParams()

#: Shipped towns live in ``maps/`` at the repository root.
MAPS_DIR = Path(__file__).resolve().parents[2] / "maps"


def _maps_dirs() -> list[Path]:
    dirs = []
    env = os.environ.get("SLAMSTEER_MAPS")
    if env:
        dirs += [Path(p) for p in env.split(os.pathsep) if p]
    dirs.append(MAPS_DIR)
    return dirs


def list_towns() -> list[str]:
    """Names of the towns found in ``$SLAMSTEER_MAPS`` (``os.pathsep``-separated folders) and the
    repository's ``maps/`` folder (the ``*.yaml`` file stems), sorted."""
    names = set()
    for d in _maps_dirs():
        if d.is_dir():
            names.update(p.stem for p in d.glob("*.yaml"))
    return sorted(names)


def town_path(name_or_path: str | os.PathLike) -> Path:
    """File of a town given by shipped name (``town1``) or by path to a ``.yaml`` file."""
    text = str(name_or_path)
    p = Path(text)
    if p.suffix in (".yaml", ".yml") or os.sep in text or "/" in text:
        if not p.is_file():
            raise UserError(f"{p}: town file not found")
        return p
    for d in _maps_dirs():
        cand = d / f"{text}.yaml"
        if cand.is_file():
            return cand
    raise UserError(
        f"unknown town {text!r}; valid towns: {', '.join(list_towns()) or '(none)'} "
        f"(or give a path to a .yaml town file)"
    )


def load_town(name_or_path: str | os.PathLike) -> Town:
    """Load a shipped town by name or a user's town file by path.

    Raises :class:`UserError` naming the valid towns for an unknown name, or the file and key
    for a malformed file.
    """
    path = town_path(name_or_path)
    spec = read_town_file(path)
    return Town(spec, str(path))


@dataclass(frozen=True)
class LaneInfo:
    """The lane of a pose: ``road_id``; ``direction`` +1 if the lane runs along the road's
    ``from -> to`` direction, -1 against it; ``lateral`` signed offset (m) of the position from
    that lane's centre, positive LEFT of the lane's travel direction; ``heading`` the lane's
    travel heading (rad); ``in_intersection`` True inside an intersection patch."""

    road_id: str
    direction: int
    lateral: float
    heading: float
    in_intersection: bool


@dataclass(frozen=True)
class Footprint:
    """Where the car's box lies: ``in_own_lane`` (every sample point inside the own lane),
    ``other_lane_share`` and ``off_road_share`` (fractions of the box's sample points, in [0,
    1])."""

    in_own_lane: bool
    other_lane_share: float
    off_road_share: float


@dataclass
class Route:
    """A lane path: ``points`` (N, 2) world xy of the lane centre every <= 0.25 m, ``s`` (N,)
    arc length m, ``heading`` (N,) rad, ``curvature`` (N,) 1/m (positive = left turn),
    ``in_intersection`` (N,) bool, ``length`` m (for a closed loop including the closing step),
    ``closed``, and the ``nodes`` it was planned through."""

    points: np.ndarray = field(repr=False)
    closed: bool
    in_intersection: np.ndarray
    nodes: list[str] = field(default_factory=list)
    s: np.ndarray = field(init=False, repr=False)
    heading: np.ndarray = field(init=False, repr=False)
    curvature: np.ndarray = field(init=False, repr=False)
    length: float = field(init=False)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, np.float64)
        self.points = pts
        ext = np.concatenate([pts, pts[:1]]) if self.closed else pts
        s_ext = tg.polyline_length(ext)
        self.s = s_ext[: len(pts)]
        self.length = float(s_ext[-1])
        if self.closed:
            pad = 10
            wrapped = np.concatenate([pts[-pad:], pts, pts[:pad]])
            d = np.gradient(wrapped, axis=0)[pad:-pad]
        else:
            d = np.gradient(pts, axis=0)
        self.heading = np.arctan2(d[:, 1], d[:, 0])
        self.curvature = self._curvature()
        self._tan = np.stack([np.cos(self.heading), np.sin(self.heading)], axis=1)
        self._tree = cKDTree(pts)

    def _curvature(self, window: float = 1.0) -> np.ndarray:
        """d(heading)/ds, smoothed over ``window`` metres."""
        h = np.unwrap(self.heading)
        ds = np.diff(self.s)
        dh = np.diff(h)
        if self.closed:
            closing = self.length - self.s[-1]
            dh_close = (self.heading[0] - self.heading[-1] + np.pi) % (2 * np.pi) - np.pi
            ds = np.append(ds, closing)
            dh = np.append(dh, dh_close)
        else:
            ds = np.append(ds, ds[-1] if len(ds) else 1.0)
            dh = np.append(dh, 0.0)
        k = dh / np.maximum(ds, 1e-9)
        n = max(round(window / tg.SAMPLE_STEP), 1)
        kern = np.ones(n) / n
        if self.closed:
            kp = np.concatenate([k[-n:], k, k[:n]])
            return np.convolve(kp, kern, mode="same")[n:-n]
        return np.convolve(k, kern, mode="same")

    def pose_at(self, s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, yaw) at arc length(s) ``s`` (m); wraps around for a closed route, clamps
        otherwise."""
        s = np.asarray(s, np.float64)
        pts = self.points
        if self.closed:
            sq = np.mod(s, self.length)
            sp = np.append(self.s, self.length)
            px, py = np.append(pts[:, 0], pts[0, 0]), np.append(pts[:, 1], pts[0, 1])
            h = np.unwrap(np.append(self.heading, self.heading[0]))
        else:
            sq = np.clip(s, 0.0, self.length)
            sp, px, py = self.s, pts[:, 0], pts[:, 1]
            h = np.unwrap(self.heading)
        yaw = np.interp(sq, sp, h)
        yaw = (yaw + np.pi) % (2 * np.pi) - np.pi
        return np.interp(sq, sp, px), np.interp(sq, sp, py), yaw

    def project(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length (m) of the closest route point and lateral offset (m, positive LEFT of the
        route direction) of ``xy`` (2,) or (M, 2). Returns scalars for a single point."""
        xy = np.asarray(xy, np.float64)
        single = xy.ndim == 1
        _, s, lateral = self._nearest(xy.reshape(-1, 2))
        if single:
            return s[0], lateral[0]
        return s, lateral

    def _nearest(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Index of the nearest sample, arc length and lateral offset of points (M, 2)."""
        _, i = self._tree.query(q)
        c = self.points[i]
        t = self._tan[i]
        rel = q - c
        along = rel[:, 0] * t[:, 0] + rel[:, 1] * t[:, 1]
        lateral = t[:, 0] * rel[:, 1] - t[:, 1] * rel[:, 0]
        s = self.s[i] + along
        s = np.mod(s, self.length) if self.closed else np.clip(s, 0.0, self.length)
        return i, s, lateral

    def _match(self, xy: np.ndarray, yaw: np.ndarray, k: int = 24) -> np.ndarray:
        """Indices (M,) of the route samples nearest to points (M, 2) among those heading within
        60 degrees of ``yaw`` (M,) (so a self-crossing route is matched to the right pass); the
        nearest sample where none is aligned."""
        _, idx = self._tree.query(xy, k=min(k, len(self.points)))
        idx = idx.reshape(len(xy), -1)
        ok = np.cos(self.heading[idx] - np.asarray(yaw)[:, None]) > 0.5
        first = np.where(ok.any(axis=1), np.argmax(ok, axis=1), 0)
        return idx[np.arange(len(xy)), first]

    def _local_lateral(
        self, q: np.ndarray, j: np.ndarray, half_window: float, k: int = 8
    ) -> np.ndarray:
        """Lateral offsets (M,) of points q (M, 2) from the route stretch within
        ``half_window`` m of sample ``j`` (M,) (the nearest of the ``k`` nearest samples that
        lies in that stretch; the plain nearest if none does)."""
        n = len(self.points)
        if len(q) == 0:
            return np.zeros(0)
        w = half_window / max(self.length / n, 1e-6)
        _, idx = self._tree.query(q, k=min(k, n))
        idx = idx.reshape(len(q), -1)
        di = np.abs(idx - np.asarray(j).reshape(-1, 1))
        if self.closed:
            di = np.minimum(di, n - di)
        ok = di <= w
        m = idx[np.arange(len(q)), np.argmax(ok, axis=1)]
        rel = q - self.points[m]
        tm = self._tan[m]
        return tm[:, 0] * rel[:, 1] - tm[:, 1] * rel[:, 0]

    def turns(
        self, min_angle_deg: float = 45.0, min_curvature: float = 1.0 / 40.0
    ) -> list[tuple[float, float]]:
        """Turns of the route: (arc length of the turn's middle m, signed heading change rad,
        positive = left) for every stretch curving more than ``min_curvature`` whose total
        heading change exceeds ``min_angle_deg``."""
        k = self.curvature
        ds = np.diff(np.append(self.s, self.length if self.closed else self.s[-1]))
        sign = np.where(k > min_curvature, 1, np.where(k < -min_curvature, -1, 0))
        n = len(sign)
        start = 0
        if self.closed and sign[0] != 0:
            zeros = np.nonzero(sign == 0)[0]
            if len(zeros) == 0:
                return [(0.0, float(np.sum(k * ds)))]
            start = int(zeros[0])
        order = (np.arange(n) + start) % n if self.closed else np.arange(n)
        out: list[tuple[float, float]] = []
        cur, acc, s_list = 0, 0.0, []
        for i in list(order) + [None]:
            sg = 0 if i is None else sign[i]
            if sg != cur:
                if cur != 0 and abs(acc) >= np.deg2rad(min_angle_deg):
                    out.append((float(s_list[len(s_list) // 2]), acc))
                cur, acc, s_list = sg, 0.0, []
            if i is not None and sg != 0:
                acc += float(k[i] * ds[i])
                s_list.append(float(self.s[i]))
        return sorted(out)


class Town:
    """A town built deterministically from its file (:class:`TownSpec`)."""

    def __init__(self, spec: TownSpec, source: str = "<town>") -> None:
        self.spec = spec
        self.source = source
        self.net = tg.build_network(spec, source)
        self._build_lane_index()
        self._scene = None

    # -- properties ----------------------------------------------------------------------
    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def seed(self) -> int:
        return self.spec.seed

    @property
    def lane_width(self) -> float:
        """Width of one lane, m."""
        return self.spec.lane_width

    @property
    def curb_height(self) -> float:
        return self.spec.curb_height

    @cached_property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) m: the road network's extent plus the file's ``margin``."""
        pts = np.concatenate([r.raw for r in self.net.roads])
        m = self.spec.margin + self.spec.sidewalk_outer
        lo, hi = pts.min(axis=0) - m, pts.max(axis=0) + m
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    @property
    def road_ids(self) -> list[str]:
        return [r.id for r in self.net.roads]

    def __repr__(self) -> str:
        return (
            f"Town({self.name!r}, {len(self.net.nodes)} nodes, {len(self.net.roads)} roads, "
            f"{len(self.net.intersections)} intersections)"
        )

    # -- routes --------------------------------------------------------------------------
    def plan_route(self, waypoints: list[str]) -> Route:
        """Shortest path through the road graph visiting ``waypoints`` (node ids) in order, as the
        right-hand lane centre. If the first and last waypoint are the same node the route is a
        closed loop."""
        if len(waypoints) < 2:
            raise UserError(
                f"{self.source}: a route needs at least two waypoints, got {waypoints!r}"
            )
        for w in waypoints:
            if w not in self.net.nodes:
                raise UserError(
                    f"{self.source}: unknown node {w!r} in route; nodes: "
                    f"{', '.join(self.net.nodes)}"
                )
        path = [waypoints[0]]
        for u, v in itertools.pairwise(waypoints):
            path += self.net.shortest_path(u, v)[1:]
        pts, flags, closed = tg.route_polyline(self.net, path)
        return Route(pts, closed, flags, nodes=path)

    def route(self) -> Route:
        """The recording route of the file (its ``route`` waypoints), cached."""
        if not hasattr(self, "_route"):
            self._route = self.plan_route(list(self.spec.route))
        return self._route

    # -- lane queries --------------------------------------------------------------------
    def _build_lane_index(self) -> None:
        pts, tan, road = [], [], []
        for r in self.net.roads:
            c = r.centreline
            pts.append(c)
            tan.append(tg.tangents(c))
            road.append(np.full(len(c), r.index))
        self._lane_pts = np.concatenate(pts)
        self._lane_tan = np.concatenate(tan)
        self._lane_road = np.concatenate(road)
        self._lane_tree = cKDTree(self._lane_pts)
        self._polys = []
        for ix in self.net.intersections.values():
            poly = tg.simplify_convex(ix.polygon)
            ctr = poly.mean(axis=0)
            self._polys.append((poly, ctr, float(np.max(np.linalg.norm(poly - ctr, axis=1)))))

    def _in_intersection(self, xy: np.ndarray) -> np.ndarray:
        inside = np.zeros(len(xy), bool)
        for poly, ctr, rad in self._polys:
            near = np.nonzero(np.sum((xy - ctr) ** 2, axis=1) <= rad * rad)[0]
            if len(near):
                inside[near] |= tg.points_in_convex(poly, xy[near])
        return inside

    def _classify(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For points (M, 2): nearest centreline sample index, lateral offset from the road
        centreline (m, left of the road's a->b direction), on a road body, and in an
        intersection patch (only evaluated where not on a road body; False there)."""
        _, i = self._lane_tree.query(xy)
        rel = xy - self._lane_pts[i]
        t = self._lane_tan[i]
        along = rel[:, 0] * t[:, 0] + rel[:, 1] * t[:, 1]
        lat = t[:, 0] * rel[:, 1] - t[:, 1] * rel[:, 0]
        on_body = (np.abs(lat) <= self.lane_width) & (np.abs(along) <= tg.SAMPLE_STEP)
        in_ix = np.zeros(len(xy), bool)
        off = np.nonzero(~on_body)[0]
        if len(off):
            in_ix[off] = self._in_intersection(xy[off])
        return i, lat, on_body, in_ix

    def lane_at(self, x: float, y: float, yaw: float) -> LaneInfo | None:
        """The lane at a pose: on the nearest road, the lane whose travel direction is aligned with
        ``yaw`` (so a car drifting over the centre line keeps its lane and a growing offset).
        Returns None off road (sidewalk, grass)."""
        xy = np.array([[x, y]], np.float64)
        i, lat, on_body, in_ix = self._classify(xy)
        if not (on_body[0] or in_ix[0]):
            return None
        t = self._lane_tan[i[0]]
        d = 1 if t[0] * np.cos(yaw) + t[1] * np.sin(yaw) >= 0 else -1
        lateral = d * lat[0] + self.lane_width / 2.0
        heading = float(np.arctan2(d * t[1], d * t[0]))
        return LaneInfo(
            self.net.roads[self._lane_road[i[0]]].id, d, float(lateral), heading, bool(in_ix[0])
        )

    def footprint(
        self,
        x: float,
        y: float,
        yaw: float,
        route: Route | None = None,
        length: float = CAR.length,
        width: float = CAR.width,
        nx: int = 9,
        ny: int = 5,
    ) -> Footprint:
        """Classify the car's box (centre ``x, y`` m, heading ``yaw`` rad, ``length`` x ``width`` m,
        by default :class:`~slamsteer.sim.vehicle.VehicleParams`') on an ``nx`` x ``ny`` grid of
        points spanning it (corners included).

        Own lane: the right-hand lane for the travel direction (the ``route``'s heading at the
        car's match on the route when given, else ``yaw``). Inside intersections the own lane is
        the band of half width ``lane_width / 2`` around the route's lane path (all road counts as
        own lane there without a route); intersection road outside that band counts as other lane.
        """
        own, other, off = self.footprints(
            np.array([x]), np.array([y]), np.array([yaw]), route, length, width, nx, ny
        )
        return Footprint(bool(own[0]), float(other[0]), float(off[0]))

    def footprints(
        self,
        x: np.ndarray,
        y: np.ndarray,
        yaw: np.ndarray,
        route: Route | None = None,
        length: float = CAR.length,
        width: float = CAR.width,
        nx: int = 9,
        ny: int = 5,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`footprint` of M poses at once (box centres ``x``, ``y`` (M,) m, headings ``yaw``
        (M,) rad). Returns (in_own_lane (M,) bool, other_lane_share (M,), off_road_share (M,))."""
        x, y, yaw = (np.atleast_1d(np.asarray(v, np.float64)) for v in (x, y, yaw))
        g = nx * ny
        xy = box_points(x, y, yaw, length, width, nx, ny)
        i, lat, on_body, in_ix = self._classify(xy)
        if route is not None:
            j = route._match(np.stack([x, y], axis=1), yaw)
            travel = route.heading[j]
        else:
            travel = yaw
        travel = np.repeat(travel, g)
        t = self._lane_tan[i]
        d = np.where(t[:, 0] * np.cos(travel) + t[:, 1] * np.sin(travel) >= 0, 1.0, -1.0)
        own = on_body & (d * lat <= 0.0)
        ix_only = np.nonzero(in_ix)[0]  # in_ix is only set off the road bodies
        if len(ix_only):
            if route is not None:
                lat_route = route._local_lateral(xy[ix_only], j[ix_only // g], length + 10.0)
                own[ix_only] = np.abs(lat_route) <= self.lane_width / 2.0
            else:
                own[ix_only] = True
        road = on_body | in_ix
        off = np.count_nonzero(~road.reshape(-1, g), axis=1) / g
        other = np.count_nonzero((road & ~own).reshape(-1, g), axis=1) / g
        return (off == 0.0) & (other == 0.0), other, off

    def lateral_of(self, xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
        """Vectorised :meth:`lane_at` lateral offsets (M,) for positions (M, 2) and headings (M,);
        NaN off road."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        yaw = np.broadcast_to(np.asarray(yaw, np.float64), (len(xy),))
        i, lat, on_body, in_ix = self._classify(xy)
        t = self._lane_tan[i]
        d = np.where(t[:, 0] * np.cos(yaw) + t[:, 1] * np.sin(yaw) >= 0, 1.0, -1.0)
        out = d * lat + self.lane_width / 2.0
        out[~(on_body | in_ix)] = np.nan
        return out

    # -- scene ---------------------------------------------------------------------------
    def scene(self):
        """The renderable :class:`~slamsteer.sim.scene.Scene` (ground raster + mesh), built once
        from the file's seed; identical arrays for the same file."""
        if self._scene is None:
            from slamsteer.sim.town_scene import build_scene

            self._scene = build_scene(self)
        return self._scene
