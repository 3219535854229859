"""Road-graph geometry of a town: sampled centrelines, rounded corners, trimmed road ends,
intersection patches and lane paths through intersections.

All coordinates are world xy in metres (z up, so +yaw is counter-clockwise seen from above).
Right-hand traffic: a lane's centre is ``lane_width / 2`` to the right of the road centreline
for travel along the road, so the two lanes of a road run in opposite directions.
"""

from __future__ import annotations

import heapq
import itertools
from dataclasses import dataclass, field

import numpy as np

from slamsteer.errors import UserError
from slamsteer.sim.town_spec import TownSpec

#: Spacing of every sampled centreline / lane path, m.
SAMPLE_STEP = 0.2


def polyline_length(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length (N,) of an (N, 2) polyline, starting at 0."""
    if len(points) < 2:
        return np.zeros(len(points))
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def resample(points: np.ndarray, step: float = SAMPLE_STEP) -> np.ndarray:
    """Resample an (N, 2) polyline at (nearly) uniform arc-length spacing <= ``step``; keeps both
    ends."""
    s = polyline_length(points)
    keep = np.concatenate([[True], np.diff(s) > 1e-9])
    points, s = points[keep], s[keep]
    if len(points) < 2:
        return points.copy()
    n = max(int(np.ceil(s[-1] / step)), 1)
    q = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(q, s, points[:, 0]), np.interp(q, s, points[:, 1])], axis=1)


def tangents(points: np.ndarray) -> np.ndarray:
    """Unit tangents (N, 2) of an (N, 2) polyline (central differences, one-sided at the ends)."""
    d = np.gradient(points, axis=0)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def left_normals(points: np.ndarray) -> np.ndarray:
    """Unit normals (N, 2) pointing LEFT of the polyline direction."""
    t = tangents(points)
    return np.stack([-t[:, 1], t[:, 0]], axis=1)


def point_at(points: np.ndarray, s_query: float) -> tuple[np.ndarray, np.ndarray]:
    """Point and unit tangent at arc length ``s_query`` along a polyline."""
    s = polyline_length(points)
    s_query = float(np.clip(s_query, 0.0, s[-1]))
    p = np.array([np.interp(s_query, s, points[:, 0]), np.interp(s_query, s, points[:, 1])])
    i = int(np.clip(np.searchsorted(s, s_query), 1, len(points) - 1))
    t = points[i] - points[i - 1]
    return p, t / max(np.linalg.norm(t), 1e-12)


def cut(points: np.ndarray, s0: float, s1: float) -> np.ndarray:
    """Part of a polyline between arc lengths ``s0 < s1`` (interpolated ends)."""
    s = polyline_length(points)
    inside = (s > s0) & (s < s1)
    p0, _ = point_at(points, s0)
    p1, _ = point_at(points, s1)
    return np.concatenate([p0[None], points[inside], p1[None]])


def bezier_join(p0: np.ndarray, t0: np.ndarray, p3: np.ndarray, t3: np.ndarray) -> np.ndarray:
    """Smooth cubic join from ``p0`` (leaving along unit ``t0``) to ``p3`` (arriving along ``t3``).

    Control distances are chosen so that a symmetric join is close to a circular arc
    (``4/3 tan(theta/4) R``); a straight join degenerates to a line. Returns (N, 2) sampled densely.
    """
    chord = float(np.linalg.norm(p3 - p0))
    theta = float(np.arccos(np.clip(np.dot(t0, t3), -1.0, 1.0)))
    if theta < 1e-3:
        a = chord / 3.0
    else:
        radius = chord / (2.0 * np.sin(theta / 2.0))
        a = 4.0 / 3.0 * np.tan(theta / 4.0) * radius
    c1, c2 = p0 + a * t0, p3 - a * t3
    n = max(int(np.ceil(chord * 1.6 / (SAMPLE_STEP / 2))), 8)
    u = np.linspace(0.0, 1.0, n + 1)[:, None]
    return (
        ((1 - u) ** 3) * p0 + 3 * ((1 - u) ** 2) * u * c1 + 3 * (1 - u) * (u**2) * c2 + (u**3) * p3
    )


def arc_points(
    a: np.ndarray, b: np.ndarray, bulge: float = 0.0, via: np.ndarray | None = None
) -> np.ndarray:
    """Sampled centreline from ``a`` to ``b``: straight, or a circular arc with sagitta ``bulge``
    (m, positive to the left of a->b) or through ``via``."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    chord = b - a
    c = float(np.linalg.norm(chord))
    if via is None and abs(bulge) < 1e-6:
        return resample(np.stack([a, b]))
    if via is not None:
        v = np.asarray(via, float)
        # circle through a, v, b
        m = np.array([[2 * (v - a)[0], 2 * (v - a)[1]], [2 * (b - a)[0], 2 * (b - a)[1]]])
        rhs = np.array([v @ v - a @ a, b @ b - a @ a])
        if abs(np.linalg.det(m)) < 1e-9:
            return resample(np.stack([a, b]))
        centre = np.linalg.solve(m, rhs)
        w = v - a
        side = chord[0] * w[1] - chord[1] * w[0]  # 2-D cross product; >0: via left of a->b
        bulge_sign = 1.0 if side > 0 else -1.0
    else:
        h = abs(bulge)
        radius = (c * c / 4.0 + h * h) / (2.0 * h)
        normal = np.array([-chord[1], chord[0]]) / c  # left of a->b
        bulge_sign = np.sign(bulge)
        # centre lies on the opposite side of the bulge, at distance radius - h from the chord
        # midpoint
        centre = (a + b) / 2.0 - bulge_sign * normal * (radius - h)
    radius = float(np.linalg.norm(a - centre))
    ang_a = np.arctan2(*(a - centre)[::-1])
    ang_b = np.arctan2(*(b - centre)[::-1])
    # bulge to the left of a->b means travelling clockwise around the centre
    if bulge_sign > 0:
        sweep = (ang_b - ang_a) % (2 * np.pi) - 2 * np.pi
    else:
        sweep = (ang_b - ang_a) % (2 * np.pi)
    n = max(int(np.ceil(abs(sweep) * radius / (SAMPLE_STEP / 2))), 8)
    ang = ang_a + np.linspace(0.0, sweep, n + 1)
    pts = centre + radius * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    pts[0], pts[-1] = a, b
    return resample(pts)


@dataclass
class Road:
    """A road of the graph. ``centreline`` (N, 2) runs from node ``a`` to node ``b`` (the file's
    ``from`` -> ``to``), with rounded corners at degree-2 nodes and trimmed at intersections."""

    id: str
    index: int
    a: str
    b: str
    raw: np.ndarray
    length_raw: float
    centreline: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    cut_a: float = 0.0
    cut_b: float = 0.0


@dataclass
class Intersection:
    """Asphalt patch around a node of degree >= 3: a convex polygon (K, 2) counter-clockwise,
    and for each polygon edge whether it is an opening into a road (no curb there)."""

    node: str
    polygon: np.ndarray
    opening: np.ndarray
    #: (road index, end point (2,), unit tangent leaving the node (2,)) of every road end
    ends: list[tuple[int, np.ndarray, np.ndarray]] = field(default_factory=list)
    #: roadway half width (m) the polygon was built for
    half_width: float = 0.0

    def patch(self, half_width: float) -> np.ndarray:
        """Convex polygon (K, 2), counter-clockwise, spanning the road ends at lateral
        +-``half_width`` and the roadway polygon grown by ``half_width - roadway half width``
        (e.g. the sidewalk's outer edge around the patch)."""
        from scipy.spatial import ConvexHull

        pts = []
        for _, p, t in self.ends:
            n = np.array([-t[1], t[0]])
            pts += [p + half_width * n, p - half_width * n]
        grow = half_width - self.half_width
        pts += list(self.polygon)
        if grow > 0:
            ang = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)
            ring = grow * np.stack([np.cos(ang), np.sin(ang)], axis=1)
            pts += list((self.polygon[:, None, :] + ring[None]).reshape(-1, 2))
        pts = np.asarray(pts)
        return pts[ConvexHull(pts).vertices]


@dataclass
class RoadNetwork:
    """The road graph of a town with its final geometry."""

    spec: TownSpec
    source: str
    nodes: dict[str, np.ndarray]
    roads: list[Road]
    incident: dict[str, list[int]]
    intersections: dict[str, Intersection]

    @property
    def lane_width(self) -> float:
        return self.spec.lane_width

    def degree(self, node: str) -> int:
        return len(self.incident.get(node, []))

    def road_between(self, u: str, v: str) -> tuple[int, int] | None:
        """(road index, direction +1 if the road runs u->v else -1), or None."""
        for k in self.incident.get(u, []):
            r = self.roads[k]
            if r.a == u and r.b == v:
                return k, 1
            if r.b == u and r.a == v:
                return k, -1
        return None

    def oriented(self, k: int, direction: int) -> np.ndarray:
        """Centreline of road ``k`` in the travel direction (+1: a->b)."""
        c = self.roads[k].centreline
        return c if direction > 0 else c[::-1]

    def lane_path(self, k: int, direction: int) -> np.ndarray:
        """Centre of the right-hand lane of road ``k`` for travel in ``direction``, (N, 2)."""
        c = self.oriented(k, direction)
        return c - left_normals(c) * (self.lane_width / 2.0)

    def shortest_path(self, u: str, v: str) -> list[str]:
        """Node ids of the shortest path u -> v along roads (Dijkstra on raw road lengths)."""
        if u == v:
            return [u]
        dist = {u: 0.0}
        prev: dict[str, str] = {}
        heap = [(0.0, u)]
        while heap:
            d, n = heapq.heappop(heap)
            if n == v:
                break
            if d > dist.get(n, np.inf):
                continue
            for k in self.incident.get(n, []):
                r = self.roads[k]
                m = r.b if r.a == n else r.a
                nd = d + r.length_raw
                if nd < dist.get(m, np.inf) - 1e-12:
                    dist[m], prev[m] = nd, n
                    heapq.heappush(heap, (nd, m))
        if v not in dist:
            raise UserError(f"{self.source}: no road connects node {u!r} to node {v!r}")
        path = [v]
        while path[-1] != u:
            path.append(prev[path[-1]])
        return path[::-1]


def _leaving(road: Road, node: str) -> np.ndarray:
    """Raw centreline of ``road`` oriented away from ``node``."""
    return road.raw if road.a == node else road.raw[::-1]


def build_network(spec: TownSpec, source: str) -> RoadNetwork:
    """Sample every road, round the corners (degree-2 nodes, radius ``corner_radius``), trim the
    roads at intersections (``intersection_size`` m from the node) and build intersection
    patches."""
    nodes = {k: np.asarray(v, float) for k, v in spec.nodes.items()}
    roads: list[Road] = []
    incident: dict[str, list[int]] = {}
    for i, r in enumerate(spec.roads):
        raw = arc_points(
            nodes[r.from_],
            nodes[r.to],
            r.bulge,
            None if r.via is None else np.asarray(r.via, float),
        )
        length = float(polyline_length(raw)[-1])
        if length < 1.0:
            raise UserError(f"{source}: key roads.{i}: road shorter than 1 m")
        roads.append(Road(r.id if r.id is not None else f"r{i}", i, r.from_, r.to, raw, length))
        incident.setdefault(r.from_, []).append(i)
        incident.setdefault(r.to, []).append(i)

    _check_overlaps(spec, source, nodes, roads)

    # pieces[k] = (prefix at a, suffix at b) polylines in a->b orientation
    prefix: dict[int, np.ndarray] = {}
    suffix: dict[int, np.ndarray] = {}
    cuts: dict[tuple[int, str], float] = {}
    intersections: dict[str, Intersection] = {}
    hw = spec.road_half_width

    for node, ks in incident.items():
        if len(ks) == 2:
            ri, rj = roads[ks[0]], roads[ks[1]]
            qi, qj = _leaving(ri, node), _leaving(rj, node)
            di, dj = tangents(qi[:3])[0], tangents(qj[:3])[0]
            turn = np.pi - np.arccos(np.clip(np.dot(di, dj), -1.0, 1.0))
            if turn < np.deg2rad(1.0):
                cuts[(ks[0], node)] = cuts[(ks[1], node)] = 0.0
                continue
            if turn > np.deg2rad(150.0):
                raise UserError(
                    f"{source}: key nodes.{node}: roads {ri.id!r} and {rj.id!r} meet at "
                    f"a hairpin sharper than 150 degrees"
                )
            t = spec.corner_radius * np.tan(turn / 2.0)
            t_max = 0.45 * min(ri.length_raw, rj.length_raw)
            if t > t_max:
                radius = t_max / np.tan(turn / 2.0)
                if radius <= spec.sidewalk_outer:
                    raise UserError(
                        f"{source}: key nodes.{node}: roads {ri.id!r} and {rj.id!r} are "
                        f"too short for a rounded corner here (need ~{2.3 * t:.0f} m)"
                    )
                t = t_max
            p0, ti = point_at(qi, t)
            p3, tj = point_at(qj, t)
            join = bezier_join(p0, -ti, p3, tj)
            mid = len(join) // 2
            half_i, half_j = join[: mid + 1], join[mid:]
            # half_i runs from road i (cut point) to the joint; half_j from the joint onto road j
            if ri.b == node:
                suffix[ks[0]] = half_i
            else:
                prefix[ks[0]] = half_i[::-1]
            if rj.a == node:
                prefix[ks[1]] = half_j
            else:
                suffix[ks[1]] = half_j[::-1]
            cuts[(ks[0], node)] = cuts[(ks[1], node)] = t
        elif len(ks) >= 3:
            pts, owner, ends = [], [], []
            for k in ks:
                q = _leaving(roads[k], node)
                if roads[k].length_raw < 2.0 * spec.intersection_size + 2.0:
                    raise UserError(
                        f"{source}: key roads.{k}: road {roads[k].id!r} too short "
                        f"for its intersections (intersection_size {spec.intersection_size} m)"
                    )
                p, t = point_at(q, spec.intersection_size)
                n = np.array([-t[1], t[0]])
                pts += [p + hw * n, p - hw * n]
                owner += [k, k]
                ends.append((k, p, t))
                cuts[(k, node)] = spec.intersection_size
            # every turning lane path (with its lane band) must lie on the patch
            extra = []
            for ki, pi, ti in ends:
                ni = np.array([-ti[1], ti[0]])
                a = pi + ni * (spec.lane_width / 2)  # arriving lane end (travel along -ti)
                for kj, pj, tj in ends:
                    if kj == ki:
                        continue
                    nj = np.array([-tj[1], tj[0]])
                    b = pj - nj * (spec.lane_width / 2)  # departing lane start (along +tj)
                    path = bezier_join(a, -ti, b, tj)
                    sp = polyline_length(path)
                    inner = (sp > 1.0) & (sp < sp[-1] - 1.0)
                    band = left_normals(path)[inner] * (spec.lane_width / 2 + 0.25)
                    extra += [path[inner] + band, path[inner] - band]
            if extra:
                extra_pts = np.concatenate(extra)
                pts = list(pts) + list(extra_pts)
                owner = list(owner) + list(-1 - np.arange(len(extra_pts)))
            intersections[node] = _hull_patch(node, np.asarray(pts), np.asarray(owner))
            intersections[node].ends = ends
            intersections[node].half_width = hw
        else:
            cuts[(ks[0], node)] = 0.0

    for r in roads:
        r.cut_a, r.cut_b = cuts[(r.index, r.a)], cuts[(r.index, r.b)]
        if r.cut_a + r.cut_b > r.length_raw - 1.0:
            raise UserError(
                f"{source}: key roads.{r.index}: road {r.id!r} too short for its corners"
            )
        body = cut(r.raw, r.cut_a, r.length_raw - r.cut_b)
        parts = [prefix[r.index]] if r.index in prefix else []
        parts.append(body)
        if r.index in suffix:
            parts.append(suffix[r.index])
        r.centreline = resample(np.concatenate(parts))
    return RoadNetwork(spec, source, nodes, roads, incident, intersections)


def _check_overlaps(
    spec: TownSpec, source: str, nodes: dict[str, np.ndarray], roads: list[Road]
) -> None:
    """Roadways may only meet at nodes: two roads whose centrelines come closer than a roadway
    width away from their shared nodes (crossing or overlapping) are an error."""
    from scipy.spatial import cKDTree

    clear = spec.intersection_size + spec.sidewalk_outer + spec.corner_radius
    for i, ri in enumerate(roads):
        for j in range(i + 1, len(roads)):
            rj = roads[j]
            shared = {ri.a, ri.b} & {rj.a, rj.b}
            pi, pj = ri.raw, rj.raw
            for n in shared:
                pi = pi[np.linalg.norm(pi - nodes[n], axis=1) > clear]
                pj = pj[np.linalg.norm(pj - nodes[n], axis=1) > clear]
            if len(pi) == 0 or len(pj) == 0:
                continue
            d, _ = cKDTree(pj).query(pi, distance_upper_bound=2 * spec.lane_width)
            if np.isfinite(d).any():
                where = pi[np.argmin(d)]
                raise UserError(
                    f"{source}: key roads.{j}: road {rj.id!r} crosses or overlaps road "
                    f"{ri.id!r} near ({where[0]:.0f}, {where[1]:.0f}) away from a node "
                    f"(roads may only meet at nodes)"
                )


def _hull_patch(node: str, pts: np.ndarray, owner: np.ndarray) -> Intersection:
    """Convex hull (counter-clockwise) of the road-end edges; hull edges whose two vertices belong
    to the same road end are openings."""
    from scipy.spatial import ConvexHull

    hull = ConvexHull(pts)
    idx = hull.vertices  # counter-clockwise for 2-D
    poly = pts[idx]
    own = owner[idx]
    opening = own == np.roll(own, -1)
    return Intersection(node, poly, opening)


def points_in_convex(poly: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(M,) bool: which points of ``xy`` (M, 2) lie inside the counter-clockwise convex ``poly``."""
    e = np.roll(poly, -1, axis=0) - poly
    rel = xy[:, None, :] - poly[None, :, :]
    cross = e[None, :, 0] * rel[..., 1] - e[None, :, 1] * rel[..., 0]
    return np.all(cross >= -1e-9, axis=1)


def simplify_convex(poly: np.ndarray, tol: float = 0.01) -> np.ndarray:
    """Drop nearly collinear vertices (within ``tol`` m) of a convex polygon (K, 2); the result
    keeps a subset of the vertices, so it stays convex and counter-clockwise."""
    out = cv2_approx(poly, tol)
    return out if len(out) >= 3 else poly


def cv2_approx(poly: np.ndarray, tol: float) -> np.ndarray:
    import cv2

    o = poly.mean(axis=0)
    res = cv2.approxPolyDP((poly - o).astype(np.float32).reshape(-1, 1, 2), tol, True)
    return res.reshape(-1, 2).astype(np.float64) + o


def route_polyline(net: RoadNetwork, node_path: list[str]) -> tuple[np.ndarray, np.ndarray, bool]:
    """Right-hand lane path along a node path. Returns (points (N, 2) resampled at
    ``SAMPLE_STEP``, in_intersection (N,) bool, closed)."""
    src = net.source
    trav: list[tuple[int, int]] = []
    for u, v in itertools.pairwise(node_path):
        hit = net.road_between(u, v)
        if hit is None:
            raise UserError(f"{src}: route: no road between nodes {u!r} and {v!r}")
        trav.append(hit)
    if not trav:
        raise UserError(f"{src}: route: needs at least two distinct nodes")
    closed = node_path[0] == node_path[-1] and len(trav) >= 2
    pieces: list[np.ndarray] = []
    flags: list[np.ndarray] = []

    def join(k_in: int, trav_out: tuple[int, int], node: str) -> None:
        if k_in == trav_out[0]:
            raise UserError(f"{src}: route: U-turn at node {node!r} (not supported)")
        if net.degree(node) >= 3:
            a, b = pieces[-1], net.lane_path(*trav_out)
            ta = a[-1] - a[-2]
            tb = b[1] - b[0]
            conn = bezier_join(a[-1], ta / np.linalg.norm(ta), b[0], tb / np.linalg.norm(tb))
            pieces.append(conn[1:-1])
            flags.append(np.ones(len(conn) - 2, bool))

    for i, (k, d) in enumerate(trav):
        if i > 0:
            join(trav[i - 1][0], (k, d), node_path[i])
        lp = net.lane_path(k, d)
        pieces.append(lp)
        flags.append(np.zeros(len(lp), bool))
    if closed:
        join(trav[-1][0], trav[0], node_path[0])
    pts = np.concatenate(pieces)
    flg = np.concatenate(flags)
    if closed:
        pts = np.concatenate([pts, pts[:1]])
        flg = np.concatenate([flg, flg[:1]])
    # drop duplicates, resample, carry the intersection flag by nearest arc length
    s = polyline_length(pts)
    keep = np.concatenate([[True], np.diff(s) > 1e-6])
    pts, flg, s = pts[keep], flg[keep], s[keep]
    out = resample(pts)
    so = polyline_length(out)
    idx = np.clip(np.searchsorted(s, so), 0, len(s) - 1)
    out_flag = flg[idx]
    if closed:
        out = out[:-1]
        out_flag = out_flag[:-1]
    return out, out_flag, closed
