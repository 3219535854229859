"""Build the renderable :class:`~slamsteer.sim.scene.Scene` of a town: a top-down ground raster
(grass, sidewalks, curb strips, asphalt, painted markings) drawn with OpenCV at sub-pixel
precision, and a small triangle mesh of everything standing (curb faces, buildings, trees,
street lights, signs). Props come from a numpy Generator seeded by the file's ``seed``, so one
file always gives byte-identical arrays.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from slamsteer.sim import town_geom as tg
from slamsteer.sim.scene import GroundRaster, Material, Mesh, Scene

if TYPE_CHECKING:
    from slamsteer.sim.town import Town

_SHIFT = 4  # OpenCV sub-pixel bits (1/16 px)

# base albedo colours (RGB, 0..255)
_GRASS = np.array([78, 112, 52], np.float32)
_SIDEWALK = np.array([168, 164, 156], np.float32)
_CURB = np.array([196, 194, 188], np.float32)
_ASPHALT = np.array([78, 78, 80], np.float32)
_MARKING = np.array([232, 232, 226], np.float32)


# ----------------------------------------------------------------------------------------
# ground raster
# ----------------------------------------------------------------------------------------
class _Canvas:
    """World <-> pixel mapping of the ground raster (row 0 at ymin growing +y)."""

    def __init__(self, bounds: tuple[float, float, float, float], res: float) -> None:
        x0, y0, x1, y1 = bounds
        self.res = res
        self.origin = (float(np.floor(x0 / res) * res), float(np.floor(y0 / res) * res))
        self.w = int(np.ceil((x1 - self.origin[0]) / res))
        self.h = int(np.ceil((y1 - self.origin[1]) / res))

    def px(self, xy: np.ndarray) -> np.ndarray:
        """Fixed-point pixel coordinates (int32, ``_SHIFT`` fractional bits) of world xy (N, 2)."""
        p = (np.asarray(xy, np.float64) - np.array(self.origin)) / self.res - 0.5
        return np.round(p * (1 << _SHIFT)).astype(np.int32)

    def mask(self) -> np.ndarray:
        return np.zeros((self.h, self.w), np.uint8)

    def fill(self, mask: np.ndarray, polys: list[np.ndarray], aa: bool = True) -> None:
        if polys:
            cv2.fillPoly(
                mask, [self.px(p) for p in polys], 255, cv2.LINE_AA if aa else cv2.LINE_8, _SHIFT
            )


def _band(line: np.ndarray, lat0: float, lat1: float) -> np.ndarray:
    """Polygon (2N, 2) between lateral offsets ``lat0`` and ``lat1`` (m, left positive) of a
    polyline."""
    n = tg.left_normals(line)
    return np.concatenate([line + lat1 * n, (line + lat0 * n)[::-1]])


def _chunks(line: np.ndarray, max_pts: int = 400) -> list[np.ndarray]:
    """Split a long polyline into overlapping pieces (keeps fillPoly polygons simple on curves)."""
    out, i = [], 0
    while i < len(line) - 1:
        out.append(line[i : i + max_pts + 1])
        i += max_pts
    return out


def _noise(rng: np.random.Generator, h: int, w: int, cell_px: float, amp: float) -> np.ndarray:
    """Smooth value noise (h, w) float32 with features about ``cell_px`` pixels wide, std
    ~``amp``."""
    gh, gw = max(int(h / cell_px) + 2, 2), max(int(w / cell_px) + 2, 2)
    g = rng.standard_normal((gh, gw)).astype(np.float32) * amp
    return cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)


def build_ground(town: Town, rng: np.random.Generator) -> tuple[GroundRaster, dict]:
    """Rasterise the road network into a :class:`GroundRaster`."""
    spec, net = town.spec, town.net
    cv = _Canvas(town.bounds, spec.ground_resolution)
    h, w, res = cv.h, cv.w, cv.res
    lw = spec.lane_width
    outer = spec.sidewalk_outer
    curb_out = lw + spec.curb_width

    sidewalk, curb, road, paint = cv.mask(), cv.mask(), cv.mask(), cv.mask()
    sidewalk_n, curb_n, road_n, paint_n = cv.mask(), cv.mask(), cv.mask(), cv.mask()
    for r in net.roads:
        for piece in _chunks(r.centreline):
            for m, mn, hw in (
                (sidewalk, sidewalk_n, outer),
                (curb, curb_n, curb_out),
                (road, road_n, lw),
            ):
                poly = [_band(piece, -hw, hw)]
                cv.fill(m, poly)
                cv.fill(mn, poly, aa=False)
    for ix in net.intersections.values():
        for m, mn, hw in (
            (sidewalk, sidewalk_n, outer),
            (curb, curb_n, curb_out),
            (road, road_n, lw),
        ):
            poly = [ix.patch(hw)]
            cv.fill(m, poly)
            cv.fill(mn, poly, aa=False)

    # painted markings: solid edge lines, dashed centre line, stop lines at intersection entries
    lwid = spec.line_width
    marks: list[np.ndarray] = []
    edge_lat = lw - 0.25 - lwid / 2
    for r in net.roads:
        c = r.centreline
        for piece in _chunks(c):
            marks.append(_band(piece, edge_lat - lwid / 2, edge_lat + lwid / 2))
            marks.append(_band(piece, -edge_lat - lwid / 2, -edge_lat + lwid / 2))
        s = tg.polyline_length(c)
        period = spec.dash_length + spec.dash_gap
        start = (s[-1] % period) / 2.0  # centre the pattern on the road
        for s0 in np.arange(start, s[-1] - spec.dash_length + 1e-9, period):
            dash = tg.cut(c, s0, s0 + spec.dash_length)
            marks.append(_band(dash, -lwid / 2, lwid / 2))
    for ix in net.intersections.values():
        for _, p, t in ix.ends:
            n = np.array(
                [-t[1], t[0]]
            )  # traffic entering the patch drives along -t, its lane is +n
            a = p + t * 0.6 + n * 0.1
            b = p + t * 0.6 + n * (lw - 0.3)
            line = np.stack([a, b])
            marks.append(_band(line, -0.2, 0.2))
    cv.fill(paint, marks)
    cv.fill(paint_n, marks, aa=False)
    paint = cv2.bitwise_and(paint, road)
    paint_n = cv2.bitwise_and(paint_n, road_n)

    # colour: constant base colours blended by the anti-aliased masks, then a shared
    # low-frequency variation (amplitude per material) and grain; paving joints on sidewalks,
    # repair patches and tyre tracks on asphalt
    patches, tracks = _asphalt_masks(cv, town, rng)
    n_mid = _noise(rng, h, w, 6.0 / res, 1.0)
    n_mid += _noise(rng, h, w, 1.0 / res, 0.6)
    n_far = _noise(rng, h, w, 15.0 / res, 0.06)
    gauss = rng.standard_normal((h, w), dtype=np.float32)
    xx = (np.arange(w, dtype=np.float32) + 0.5) * res + cv.origin[0]
    jx = (np.abs(((xx + 0.5) % 1.0) - 0.5) < res * 0.6).astype(np.float32)
    albedo_u8 = np.empty((h, w, 3), np.uint8)
    for r0 in range(0, h, 256):  # in strips of rows, to bound the float work memory
        r1 = min(r0 + 256, h)
        a_side, a_curb, a_road, a_paint = (
            m[r0:r1].astype(np.float32) * (1.0 / 255.0) for m in (sidewalk, curb, road, paint)
        )
        # weight of each layer after painting sidewalk, curb, road, paint in that order
        rem = 1.0 - a_paint
        w_paint = a_paint
        w_road = a_road * rem
        rem *= 1.0 - a_road
        w_curb = a_curb * rem
        rem *= 1.0 - a_curb
        w_side = a_side * rem
        rem *= 1.0 - a_side
        weights = (
            (rem, _GRASS, 0.09, 6.0),
            (w_side, _SIDEWALK, 0.05, 5.0),
            (w_curb, _CURB, 0.04, 4.0),
            (w_road, _ASPHALT, 0.08, 7.0),
            (w_paint, _MARKING, 0.03, 6.0),
        )
        amp = sum(wt * a for wt, _, a, _ in weights)
        grain = sum(wt * g for wt, _, _, g in weights)
        yy = (np.arange(r0, r1, dtype=np.float32) + 0.5) * res + cv.origin[1]
        jy = (np.abs(((yy + 0.5) % 1.0) - 0.5) < res * 0.6).astype(np.float32)
        shade = 1.0 - 0.18 * np.maximum(jy[:, None], jx[None, :]) * w_side
        shade -= (patches[r0:r1] * (0.22 / 255.0) + tracks[r0:r1] * (0.07 / 255.0)) * w_road
        shade += amp * n_mid[r0:r1]
        shade += n_far[r0:r1] * rem
        grain *= gauss[r0:r1]
        for ch in range(3):
            col = sum(wt * float(base[ch]) for wt, base, _, _ in weights)
            col *= shade
            col += grain
            albedo_u8[r0:r1, :, ch] = np.clip(col + 0.5, 0, 255).astype(np.uint8)
    del n_mid, n_far, gauss

    material = np.full((h, w), Material.GRASS, np.uint8)
    material[sidewalk_n > 0] = Material.SIDEWALK
    material[(curb_n > 0) & (sidewalk_n > 0)] = Material.CURB
    material[road_n > 0] = Material.ASPHALT
    material[paint_n > 0] = Material.MARKING
    raised = ~np.isin(material, (Material.ASPHALT, Material.MARKING))
    wet = np.where(material == Material.GRASS, 0, 255).astype(np.uint8)
    ground = GroundRaster(cv.origin, res, albedo_u8, wet, material, raised)
    occ = {"sidewalk": sidewalk_n, "canvas": cv}
    return ground, occ


def _asphalt_masks(
    cv: _Canvas, town: Town, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """uint8 masks (h, w) of asphalt repair patches and of tyre tracks in each lane."""
    net, lw = town.net, town.lane_width
    mask = cv.mask()
    for r in net.roads:
        c = r.centreline
        L = tg.polyline_length(c)[-1]
        for _ in range(int(rng.poisson(L / 40.0))):
            p, t = tg.point_at(c, rng.uniform(0, L))
            n = np.array([-t[1], t[0]])
            ctr = p + n * rng.uniform(-lw * 0.8, lw * 0.8)
            a, b = rng.uniform(0.8, 4.0), rng.uniform(0.6, 2.5)
            quad = np.array(
                [ctr - a * t - b * n, ctr + a * t - b * n, ctr + a * t + b * n, ctr - a * t + b * n]
            )
            cv.fill(mask, [quad])
    tracks = cv.mask()
    polys = []
    for r in net.roads:
        for piece in _chunks(r.centreline):
            for lat in (lw / 2 - 0.8, lw / 2 + 0.8, -lw / 2 - 0.8, -lw / 2 + 0.8):
                polys.append(_band(piece, lat - 0.3, lat + 0.3))
    cv.fill(tracks, polys)
    return mask, tracks


# ----------------------------------------------------------------------------------------
# mesh
# ----------------------------------------------------------------------------------------
class _MeshBuilder:
    """Collects triangles; normals are flat per triangle and oriented toward ``outward``."""

    def __init__(self) -> None:
        self.parts: list[Mesh] = []

    def add(
        self,
        tri: np.ndarray,
        uv: np.ndarray,
        outward: np.ndarray,
        material: int,
        style: int | np.ndarray = 0,
        color: np.ndarray | tuple = (1.0, 1.0, 1.0),
    ) -> None:
        """``tri`` (T, 3, 3) world positions, ``uv`` (T, 3, 2) m, ``outward`` (T, 3) a direction the
        face should look to (winding is flipped to match)."""
        tri = np.asarray(tri, np.float64).reshape(-1, 3, 3)
        uv = np.asarray(uv, np.float64).reshape(-1, 3, 2)
        nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        flip = np.sum(nrm * np.asarray(outward, np.float64).reshape(-1, 3), axis=1) < 0
        tri[flip] = tri[flip][:, ::-1]
        uv[flip] = uv[flip][:, ::-1]
        nrm[flip] *= -1
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        t = len(tri)
        st = np.broadcast_to(np.asarray(style, np.uint8), (t,))
        col = np.broadcast_to(np.asarray(color, np.float32).reshape(-1, 3), (t, 3))
        self.parts.append(
            Mesh(
                tri.reshape(-1, 3).astype(np.float32),
                np.repeat(nrm, 3, axis=0).astype(np.float32),
                uv.reshape(-1, 2).astype(np.float32),
                np.full(3 * t, int(material), np.uint8),
                np.repeat(st, 3).astype(np.uint8),
                np.repeat(col, 3, axis=0).astype(np.float32),
            )
        )

    def wall_strip(
        self,
        xy: np.ndarray,
        z0: float,
        z1: float,
        outward_xy: np.ndarray,
        material: int,
        style: int = 0,
        color=(1.0, 1.0, 1.0),
        u0: float = 0.0,
    ) -> None:
        """Vertical quads along a polyline ``xy`` (N, 2) from height ``z0`` to ``z1``;
        ``outward_xy`` (N-1, 2) or (2,) the side each quad faces; uv = (along m, height m)."""
        xy = np.asarray(xy, np.float64)
        if len(xy) < 2:
            return
        s = u0 + tg.polyline_length(xy)
        a, b = xy[:-1], xy[1:]
        sa, sb = s[:-1], s[1:]
        m = len(a)
        za, zb = np.full(m, z0), np.full(m, z1)
        p00 = np.column_stack([a, za])
        p10 = np.column_stack([b, za])
        p11 = np.column_stack([b, zb])
        p01 = np.column_stack([a, zb])
        tri = np.stack([np.stack([p00, p10, p11], 1), np.stack([p00, p11, p01], 1)], 1).reshape(
            -1, 3, 3
        )
        uv = np.stack(
            [
                np.stack(
                    [
                        np.column_stack([sa, za]),
                        np.column_stack([sb, za]),
                        np.column_stack([sb, zb]),
                    ],
                    1,
                ),
                np.stack(
                    [
                        np.column_stack([sa, za]),
                        np.column_stack([sb, zb]),
                        np.column_stack([sa, zb]),
                    ],
                    1,
                ),
            ],
            1,
        ).reshape(-1, 3, 2)
        out = np.broadcast_to(np.asarray(outward_xy, np.float64).reshape(-1, 2), (m, 2))
        out3 = np.repeat(np.column_stack([out, np.zeros(m)]), 2, axis=0)
        self.add(tri, uv, out3, material, style, color)

    def prism(
        self,
        ring: np.ndarray,
        z0: float,
        z1: float,
        material: int,
        style: int = 0,
        color=(1.0, 1.0, 1.0),
        cap: bool = True,
        cap_material: int | None = None,
        cap_style: int | None = None,
    ) -> None:
        """Vertical prism over a convex counter-clockwise ``ring`` (K, 2) with a flat top."""
        closed = np.concatenate([ring, ring[:1]])
        ctr = ring.mean(axis=0)
        mids = (closed[:-1] + closed[1:]) / 2
        self.wall_strip(closed, z0, z1, mids - ctr, material, style, color)
        if cap:
            k = len(ring)
            tri = np.stack(
                [
                    np.column_stack([np.repeat(ctr[None], k, 0), np.full(k, z1)]),
                    np.column_stack([ring, np.full(k, z1)]),
                    np.column_stack([np.roll(ring, -1, 0), np.full(k, z1)]),
                ],
                1,
            )
            uv = tri[..., :2]
            self.add(
                tri,
                uv,
                np.tile([0, 0, 1.0], (k, 1)),
                cap_material if cap_material is not None else material,
                cap_style if cap_style is not None else style,
                color,
            )

    def mesh(self) -> Mesh:
        return Mesh.concat(self.parts)


def _simplify(xy: np.ndarray, tol: float = 0.02) -> np.ndarray:
    """Douglas-Peucker simplification (keeps both ends) of an (N, 2) polyline, in metres."""
    if len(xy) < 3:
        return xy
    o = xy[0]
    out = cv2.approxPolyDP((xy - o).astype(np.float32).reshape(-1, 1, 2), tol, False)
    return out.reshape(-1, 2).astype(np.float64) + o


def _curbs(town: Town, mb: _MeshBuilder) -> None:
    """Vertical curb faces along every roadway boundary (facing the road), including the
    intersection patches (not across road openings) and dead-end caps."""
    net, lw, ch = town.net, town.lane_width, town.curb_height
    for r in net.roads:
        c = r.centreline
        n = tg.left_normals(c)
        for side in (1.0, -1.0):
            edge = _simplify(c + side * lw * n)
            # facing the road: toward the centreline, i.e. -side * normal (approx. at midpoints)
            d = edge[1:] - edge[:-1]
            left = np.column_stack([-d[:, 1], d[:, 0]])
            mb.wall_strip(edge, 0.0, ch, -side * left, Material.CURB)
        for node, at_start in ((r.a, True), (r.b, False)):
            if net.degree(node) == 1:
                i = 0 if at_start else -1
                p, t = c[i], tg.tangents(c)[i]
                nn = np.array([-t[1], t[0]])
                cap = np.stack([p + lw * nn, p - lw * nn])
                mb.wall_strip(cap, 0.0, ch, t if at_start else -t, Material.CURB)
    for ix in net.intersections.values():
        poly = ix.polygon
        k = len(poly)
        for e in range(k):
            if ix.opening[e]:
                continue
            a, b = poly[e], poly[(e + 1) % k]
            d = b - a
            mb.wall_strip(np.stack([a, b]), 0.0, ch, np.array([-d[1], d[0]]), Material.CURB)


class _Occupancy:
    """Coarse occupancy grid (0.5 m) to keep props off roads, sidewalks and each other."""

    def __init__(self, town: Town, res: float = 0.5) -> None:
        self.cv = _Canvas(town.bounds, res)
        self.grid = self.cv.mask()
        spec, net = town.spec, town.net
        polys = []
        for r in net.roads:
            for piece in _chunks(r.centreline):
                polys.append(_band(piece, -spec.sidewalk_outer - 0.5, spec.sidewalk_outer + 0.5))
        for ix in net.intersections.values():
            polys.append(ix.patch(spec.sidewalk_outer + 0.5))
        self.cv.fill(self.grid, polys, aa=False)
        x0, y0, x1, y1 = town.bounds
        self.inner = (x0 + 2.0, y0 + 2.0, x1 - 2.0, y1 - 2.0)

    def _poly_mask(self, poly: np.ndarray) -> tuple[np.ndarray, tuple[slice, slice]]:
        p = self.cv.px(poly)
        lo = np.maximum((p.min(axis=0) >> _SHIFT) - 1, 0)
        hi = np.minimum((p.max(axis=0) >> _SHIFT) + 2, [self.cv.w, self.cv.h])
        win = (slice(int(lo[1]), int(hi[1])), slice(int(lo[0]), int(hi[0])))
        m = np.zeros((max(hi[1] - lo[1], 0), max(hi[0] - lo[0], 0)), np.uint8)
        if m.size:
            off = lo.astype(np.int32) << _SHIFT
            cv2.fillConvexPoly(m, p - off, 255, cv2.LINE_8, _SHIFT)
        return m, win

    def free(self, poly: np.ndarray) -> bool:
        x0, y0, x1, y1 = self.inner
        if (
            poly[:, 0].min() < x0
            or poly[:, 1].min() < y0
            or poly[:, 0].max() > x1
            or poly[:, 1].max() > y1
        ):
            return False
        m, win = self._poly_mask(poly)
        return m.size > 0 and not np.any(self.grid[win][m > 0])

    def take(self, poly: np.ndarray) -> None:
        m, win = self._poly_mask(poly)
        if m.size:
            self.grid[win][m > 0] = 255


def _rect(ctr: np.ndarray, t: np.ndarray, half_len: float, half_dep: float) -> np.ndarray:
    n = np.array([-t[1], t[0]])
    return np.array(
        [
            ctr - half_len * t - half_dep * n,
            ctr + half_len * t - half_dep * n,
            ctr + half_len * t + half_dep * n,
            ctr - half_len * t + half_dep * n,
        ]
    )


def _buildings(town: Town, rng: np.random.Generator, occ: _Occupancy, mb: _MeshBuilder) -> int:
    """Boxes in slots along both sides of every road, set back behind the sidewalk."""
    spec, net = town.spec, town.net
    bs = spec.buildings
    count = 0
    for r in net.roads:
        c = r.centreline
        L = tg.polyline_length(c)[-1]
        for side in (1.0, -1.0):
            s = rng.uniform(0.0, bs.gap[1] + 2.0)
            while s < L:
                front = rng.uniform(*bs.frontage)
                depth = rng.uniform(*bs.depth)
                height = rng.uniform(*bs.height)
                setback = rng.uniform(*bs.setback)
                style = int(rng.choice(bs.styles))
                tint = np.clip(1.0 - rng.uniform(0.0, 0.25) + rng.uniform(-0.05, 0.05, 3), 0.5, 1.0)
                place = rng.random() < bs.probability
                stepped = rng.random() < 0.3  # a set-back top storey block
                inset, top = rng.uniform(1.5, 3.0), rng.uniform(3.0, 7.0)
                sc = s + front / 2
                if sc > L:
                    break
                p, t = tg.point_at(c, sc)
                n = np.array([-t[1], t[0]])
                ctr = p + side * n * (spec.sidewalk_outer + setback + depth / 2)
                ring = _rect(ctr, t, front / 2, depth / 2)
                if place and occ.free(ring):
                    occ.take(_rect(ctr, t, front / 2 + 0.5, depth / 2 + 0.5))
                    mb.prism(
                        ring,
                        0.0,
                        height,
                        Material.FACADE,
                        style,
                        tint,
                        cap_material=Material.ROOF,
                        cap_style=style % 4,
                    )
                    if stepped and min(front, depth) > 2 * inset + 3.0:
                        upper = _rect(ctr, t, front / 2 - inset, depth / 2 - inset)
                        mb.prism(
                            upper,
                            height,
                            height + top,
                            Material.FACADE,
                            style,
                            tint,
                            cap_material=Material.ROOF,
                            cap_style=style % 4,
                        )
                    count += 1
                s += front + rng.uniform(*bs.gap)
    return count


class _IntersectionGuard:
    """Keeps props off and clear of intersections: :meth:`near` is True within
    ``intersection_size`` of a node or within ``extra`` m of its roadway patch."""

    def __init__(self, town: Town) -> None:
        self.town = town
        self._polys: dict[float, list[np.ndarray]] = {}

    def near(self, xy: np.ndarray, extra: float) -> bool:
        net, spec = self.town.net, self.town.spec
        if extra not in self._polys:
            self._polys[extra] = [
                ix.patch(spec.lane_width + spec.curb_width + extra)
                for ix in net.intersections.values()
            ]
        for node, poly in zip(net.intersections, self._polys[extra]):
            if np.linalg.norm(xy - net.nodes[node]) < spec.intersection_size:
                return True
            if tg.points_in_convex(poly, xy[None])[0]:
                return True
        return False


def _tree(
    mb: _MeshBuilder,
    rng: np.random.Generator,
    xy: np.ndarray,
    conifer: bool,
    max_radius: float = 3.0,
) -> None:
    """A tree at ``xy``: hexagonal trunk and an icosahedron crown (above head height, radius
    <= ``max_radius`` + 1 m), or a cone (conifer, base radius <= ``max_radius``)."""
    trunk_r = rng.uniform(0.12, 0.22)
    ang = np.linspace(0, 2 * np.pi, 6, endpoint=False) + rng.uniform(0, np.pi)
    ring = xy + trunk_r * np.column_stack([np.cos(ang), np.sin(ang)])
    green = np.array([0.55, 0.8, 0.45]) * rng.uniform(0.75, 1.15) + rng.uniform(-0.06, 0.06, 3)
    green = np.clip(green, 0.2, 1.0)
    if conifer:
        h_trunk = rng.uniform(1.0, 1.8)
        mb.prism(ring, 0.0, h_trunk, Material.TRUNK, 0, (0.9, 0.85, 0.8), cap=False)
        top = rng.uniform(6.0, 10.0)
        rad = min(rng.uniform(1.6, 2.6), max_radius)
        k = 8
        a2 = np.linspace(0, 2 * np.pi, k, endpoint=False) + rng.uniform(0, np.pi)
        base = np.column_stack(
            [xy + rad * np.column_stack([np.cos(a2), np.sin(a2)]), np.full(k, h_trunk * 0.8)]
        )
        apex = np.array([xy[0], xy[1], top])
        tri = np.stack([base, np.roll(base, -1, 0), np.repeat(apex[None], k, 0)], 1)
        out = tri.mean(axis=1) - np.array([xy[0], xy[1], (top + h_trunk) / 2])
        out[:, 2] = np.abs(out[:, 2]) + 0.3
        uv = np.stack([tri[..., 0] + tri[..., 1], tri[..., 2]], -1)
        mb.add(tri, uv, out, Material.FOLIAGE, 1, green)
        ctr_b = np.array([xy[0], xy[1], h_trunk * 0.8])
        tri_b = np.stack([np.roll(base, -1, 0), base, np.repeat(ctr_b[None], k, 0)], 1)
        mb.add(tri_b, tri_b[..., :2], np.tile([0, 0, -1.0], (k, 1)), Material.FOLIAGE, 1, green)
        return
    h_trunk = rng.uniform(2.0, 3.2)
    mb.prism(ring, 0.0, h_trunk + 0.5, Material.TRUNK, 0, (0.9, 0.85, 0.8), cap=False)
    rad = min(rng.uniform(1.6, 3.0), max_radius + 1.0)
    ctr = np.array([xy[0], xy[1], h_trunk + rad * 0.8])
    v, f = _ICOSA
    verts = (
        v
        * rad
        * np.array([1.0, 1.0, rng.uniform(0.75, 1.05)])
        * rng.uniform(0.85, 1.15, (len(v), 1))
        + ctr
    )
    tri = verts[f]
    out = tri.mean(axis=1) - ctr
    uv = np.stack([tri[..., 0] + tri[..., 1], tri[..., 2]], -1)
    mb.add(tri, uv, out, Material.FOLIAGE, 0, green)


def _icosahedron() -> tuple[np.ndarray, np.ndarray]:
    p = (1 + 5**0.5) / 2
    v = np.array(
        [
            [-1, p, 0],
            [1, p, 0],
            [-1, -p, 0],
            [1, -p, 0],
            [0, -1, p],
            [0, 1, p],
            [0, -1, -p],
            [0, 1, -p],
            [p, 0, -1],
            [p, 0, 1],
            [-p, 0, -1],
            [-p, 0, 1],
        ],
        float,
    )
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    f = np.array(
        [
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ]
    )
    return v, f


_ICOSA = _icosahedron()


def _trees(
    town: Town,
    rng: np.random.Generator,
    occ: _Occupancy,
    mb: _MeshBuilder,
    guard: _IntersectionGuard,
) -> int:
    """Street trees on the outer part of the sidewalks, and trees in free grass."""
    spec, net = town.spec, town.net
    ts = spec.trees
    lat = spec.lane_width + spec.curb_width + 0.75 * spec.sidewalk_width
    count = 0
    for r in net.roads:
        c = r.centreline
        L = tg.polyline_length(c)[-1]
        for side in (1.0, -1.0):
            for s0 in np.arange(rng.uniform(0, ts.spacing), L, ts.spacing):
                s1 = s0 + rng.uniform(-ts.jitter, ts.jitter)
                if rng.random() > ts.probability or not 0 <= s1 <= L:
                    continue
                conifer = rng.random() < ts.conifer_share
                p, t = tg.point_at(c, s1)
                xy = p + side * lat * np.array([-t[1], t[0]])
                if guard.near(xy, 3.0):
                    continue
                _tree(
                    mb, rng, xy, conifer, max_radius=lat - spec.lane_width - spec.curb_width - 0.1
                )
                count += 1
    x0, y0, x1, y1 = occ.inner
    tries = 0
    placed = 0
    while placed < ts.park_count and tries < ts.park_count * 20:
        tries += 1
        xy = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
        box = _rect(xy, np.array([1.0, 0.0]), 2.5, 2.5)
        if not occ.free(box):
            continue
        occ.take(box)
        _tree(mb, rng, xy, rng.random() < ts.conifer_share)
        placed += 1
    return count + placed


def _poles(
    town: Town, rng: np.random.Generator, mb: _MeshBuilder, guard: _IntersectionGuard
) -> int:
    """Street lights: square poles on the sidewalk near the curb, alternating sides, with an arm."""
    spec, net = town.spec, town.net
    ps = spec.poles
    lat = spec.lane_width + spec.curb_width + 0.4
    count = 0
    for r in net.roads:
        c = r.centreline
        L = tg.polyline_length(c)[-1]
        side = 1.0 if rng.random() < 0.5 else -1.0
        for s0 in np.arange(rng.uniform(0, ps.spacing / 2), L, ps.spacing):
            p, t = tg.point_at(c, s0)
            n = np.array([-t[1], t[0]])
            xy = p + side * lat * n
            if not guard.near(xy, 1.0):
                ring = _rect(xy, t, 0.08, 0.08)
                mb.prism(ring, 0.0, ps.height, Material.POLE, 0, (0.8, 0.8, 0.82))
                arm_ctr = xy - side * n * 0.9
                arm = _rect(arm_ctr, n, 1.0, 0.06)
                mb.prism(arm, ps.height - 0.15, ps.height, Material.POLE, 0, (0.8, 0.8, 0.82))
                count += 1
            side = -side
    return count


def _signs(town: Town, rng: np.random.Generator, mb: _MeshBuilder) -> int:
    """A sign on the right-hand sidewalk of every road entering an intersection, facing the
    approaching traffic: pole + plate (front ``style`` from the file, back style 0)."""
    spec, net = town.spec, town.net
    ss = spec.signs
    if not ss.enabled:
        return 0
    lat = spec.lane_width + spec.curb_width + 0.5
    count = 0
    for ix in net.intersections.values():
        for _, p, t in ix.ends:
            if rng.random() > ss.probability:
                continue
            style = int(rng.choice(ss.styles))
            n = np.array([-t[1], t[0]])
            xy = p + t * 2.0 + n * lat  # traffic arrives along -t; its right side is +n
            mb.prism(_rect(xy, t, 0.04, 0.04), 0.0, 2.7, Material.POLE, 0, (0.75, 0.75, 0.78))
            a, b = xy + 0.06 * t - 0.35 * n, xy + 0.06 * t + 0.35 * n
            z0, z1 = 2.0, 2.7
            tri = np.array(
                [
                    [a[0], a[1], z0],
                    [b[0], b[1], z0],
                    [b[0], b[1], z1],
                    [a[0], a[1], z0],
                    [b[0], b[1], z1],
                    [a[0], a[1], z1],
                ]
            ).reshape(2, 3, 3)
            uv = np.array(
                [[0, 0], [0.7, 0], [0.7, 0.7], [0, 0], [0.7, 0.7], [0, 0.7]], float
            ).reshape(2, 3, 2)
            out = np.tile(np.append(t, 0.0), (2, 1))
            mb.add(tri, uv, out, Material.SIGN, style)
            back = tri - np.append(t * 0.02, 0.0)
            mb.add(back, uv, -out, Material.SIGN, 0)
            count += 1
    return count


def build_scene(town: Town) -> Scene:
    """Ground raster and mesh of ``town``, deterministic for its file."""
    rng = np.random.default_rng(town.seed)
    ground, _ = build_ground(town, np.random.default_rng([town.seed, 1]))
    mb = _MeshBuilder()
    _curbs(town, mb)
    occ = _Occupancy(town)
    n_build = _buildings(town, np.random.default_rng([town.seed, 2]), occ, mb)
    guard = _IntersectionGuard(town)
    n_trees = _trees(town, np.random.default_rng([town.seed, 3]), occ, mb, guard)
    n_poles = _poles(town, np.random.default_rng([town.seed, 4]), mb, guard)
    n_signs = _signs(town, np.random.default_rng([town.seed, 5]), mb)
    del rng
    mesh = mb.mesh()
    info = {
        "town": town.name,
        "buildings": n_build,
        "trees": n_trees,
        "poles": n_poles,
        "signs": n_signs,
        "triangles": mesh.n_triangles,
        "roads": len(town.net.roads),
        "intersections": len(town.net.intersections),
    }
    return Scene(town.name, ground, mesh, curb_height=town.curb_height, seed=town.seed, info=info)


_TOP_COLOURS = {
    Material.FACADE: (150, 70, 60),
    Material.ROOF: (120, 60, 55),
    Material.TRUNK: (90, 60, 30),
    Material.FOLIAGE: (40, 150, 40),
    Material.POLE: (230, 230, 60),
    Material.SIGN: (40, 60, 230),
}


def top_view(town: Town, metres_per_pixel: float = 0.4, route: bool = True) -> np.ndarray:
    """A north-up map image (H, W, 3) uint8 RGB of the town: the ground raster downscaled to
    ``metres_per_pixel``, standing things drawn from above (highest last), and the recording
    route in red. Row 0 is the town's north edge (max y)."""
    scene = town.scene()
    g = scene.ground
    scale = g.resolution / metres_per_pixel
    h, w = g.material.shape
    img = cv2.resize(
        g.albedo, (max(int(w * scale), 1), max(int(h * scale), 1)), interpolation=cv2.INTER_AREA
    )
    m = scene.mesh
    tri = m.positions.reshape(-1, 3, 3)
    mat = m.material[::3]
    order = np.argsort(tri[:, :, 2].max(axis=1), kind="stable")
    px = ((tri[..., :2] - np.array(g.origin_xy, np.float32)) / metres_per_pixel * 16).astype(
        np.int32
    )
    for k in order:
        col = _TOP_COLOURS.get(Material(int(mat[k])))
        if col is not None:
            cv2.fillConvexPoly(img, px[k], col, cv2.LINE_AA, 4)
    if route:
        pts = town.route().points
        p = ((pts - np.array(g.origin_xy)) / metres_per_pixel * 16).astype(np.int32)
        cv2.polylines(
            img,
            [p],
            town.route().closed,
            (220, 30, 30),
            max(round(0.8 / metres_per_pixel), 1),
            cv2.LINE_AA,
            4,
        )
    return np.ascontiguousarray(img[::-1])
