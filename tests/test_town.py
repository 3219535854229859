"""Towns as data: loading, routes, lane queries, scene determinism, and file errors."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
import pytest

from slamsteer.errors import UserError
from slamsteer.sim.scene import Material
from slamsteer.sim.town import Footprint, LaneInfo, Route, list_towns, load_town

MINI = textwrap.dedent("""\
    # a small user town: a rectangle with one cross street (two T junctions)
    name: mini
    seed: 7
    ground_resolution: 0.25
    margin: 10
    corner_radius: 10
    intersection_size: 9
    nodes:
      a: [0, 0]
      b: [60, 0]
      c: [120, 0]
      d: [120, 70]
      e: [60, 70]
      f: [0, 70]
    roads:
      - {from: a, to: b}
      - {from: b, to: c}
      - {from: c, to: d, bulge: -6}
      - {from: d, to: e}
      - {from: e, to: f}
      - {from: f, to: a}
      - {id: cross, from: b, to: e}
    route: [a, b, c, d, e, f, a]
    buildings: {probability: 0.5}
    trees: {park_count: 5}
    """)


@pytest.fixture(scope="module")
def town1():
    return load_town("town1")


@pytest.fixture()
def mini_path(tmp_path: Path) -> Path:
    p = tmp_path / "mini.yaml"
    p.write_text(MINI)
    return p


def _write(tmp_path: Path, text: str, name: str = "bad.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


# -- names and files ----------------------------------------------------------------------
def test_shipped_towns_listed_and_unknown_name_lists_them():
    names = list_towns()
    assert {"town1", "town2"} <= set(names)
    with pytest.raises(UserError) as exc:
        load_town("town_nope")
    msg = str(exc.value)
    assert "town_nope" in msg and "town1" in msg and "town2" in msg
    assert "\n" not in msg


def test_maps_env_var_adds_towns(tmp_path, monkeypatch, mini_path):
    monkeypatch.setenv("SLAMSTEER_MAPS", str(mini_path.parent))
    assert "mini" in list_towns()
    assert load_town("mini").name == "mini"


@pytest.mark.parametrize(
    "mutate, key",
    [
        (lambda t: t.replace("roads:", "rodas:"), "rodas"),  # unknown key
        (lambda t: t.replace("  - {from: b, to: c}\n", "  - {from: b, to: q}\n"), "roads.1.to"),
        (lambda t: t.replace("seed: 7", "seed: 7\nlane_width: wide"), "lane_width"),
        (lambda t: t.replace("route: [a, b, c, d, e, f, a]", "route: [a, z]"), "route.1"),
        (lambda t: t.replace("  c: [120, 0]\n", "  c: [120]\n"), "nodes.c"),
        (lambda t: t.replace("corner_radius: 10", "corner_radius: 3"), "corner_radius"),
        (
            lambda t: t.replace("{from: a, to: b}", "{from: a, to: b, bulge: 2, via: [30, 3]}"),
            "roads.0",
        ),
    ],
)
def test_malformed_file_names_file_and_key(tmp_path, mutate, key):
    path = _write(tmp_path, mutate(MINI))
    with pytest.raises(UserError) as exc:
        load_town(path)
    msg = str(exc.value)
    assert str(path) in msg and key in msg, msg
    assert "\n" not in msg


def test_missing_key_and_unknown_node_messages(tmp_path):
    no_roads = "\n".join(
        line
        for line in MINI.splitlines()
        if not line.startswith("  - {") and not line.startswith("roads:")
    )
    path = _write(tmp_path, no_roads)
    with pytest.raises(UserError, match=r"bad\.yaml: key roads: Field required"):
        load_town(path)
    path = _write(
        tmp_path, MINI.replace("{id: cross, from: b, to: e}", "{id: cross, from: b, to: q}")
    )
    with pytest.raises(UserError, match=r"bad\.yaml: key roads\.6\.to: unknown node 'q'"):
        load_town(path)
    with pytest.raises(UserError, match="not found"):
        load_town(tmp_path / "missing.yaml")
    path = _write(tmp_path, "name: [unclosed\n")
    with pytest.raises(UserError, match="not valid YAML"):
        load_town(path)


# -- routes -------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["town1", "town2"])
def test_recording_route_length_and_turns(name):
    town = load_town(name)
    route = town.route()
    assert route.closed
    assert 900.0 <= route.length <= 1200.0
    steps = np.diff(np.vstack([route.points, route.points[:1]]), axis=0)
    assert np.linalg.norm(steps, axis=1).max() <= 0.25
    assert np.allclose(np.diff(route.s), np.linalg.norm(steps[:-1], axis=1))
    turns = route.turns()
    lefts = [a for _, a in turns if a > 0]
    rights = [a for _, a in turns if a < 0]
    assert len(lefts) >= 2 and len(rights) >= 2, turns
    # a closed loop that crosses itself once (figure eight) turns by 0 net; a simple one by 2 pi
    total = np.sum(route.curvature * np.diff(np.append(route.s, route.length)))
    assert min(abs(total), abs(abs(total) - 2 * np.pi)) < 0.2
    xmin, ymin, xmax, ymax = town.bounds
    assert 250 <= max(xmax - xmin, ymax - ymin) <= 450
    assert np.all(route.points[:, 0] > xmin) and np.all(route.points[:, 1] < ymax)


def test_towns_differ():
    t1, t2 = load_town("town1"), load_town("town2")
    assert set(t1.spec.nodes) != set(t2.spec.nodes) or t1.spec.nodes != t2.spec.nodes
    assert not set(t1.spec.buildings.styles) & set(t2.spec.buildings.styles)
    assert t2.spec.buildings.probability > t1.spec.buildings.probability
    assert abs(t1.route().length - t2.route().length) > 10.0


def test_route_pose_and_projection(town1):
    route = town1.route()
    s = np.array([0.0, 10.0, 123.4, route.length - 0.1, route.length + 10.0])
    x, y, yaw = route.pose_at(s)
    s_back, lat = route.project(np.stack([x, y], axis=1))
    assert np.allclose(lat, 0.0, atol=0.02)
    assert np.allclose(s_back[:4], s[:4], atol=0.15)
    assert abs(s_back[4] - 10.0) < 0.15  # wraps around the closed loop
    # a point 0.8 m to the left of the direction of travel
    px = x[1] - 0.8 * np.sin(yaw[1])
    py = y[1] + 0.8 * np.cos(yaw[1])
    _, lat1 = route.project(np.array([px, py]))
    assert lat1 == pytest.approx(0.8, abs=0.02)
    # curvature sign: the first turn of town1 (at h, from east to north) is a left turn
    first = route.turns()[0]
    assert first[1] > np.deg2rad(60)
    assert route.curvature[np.argmin(np.abs(route.s - first[0]))] > 0


def test_plan_route_follows_roads(town1):
    route = town1.plan_route(["d", "f"])
    assert route.nodes == ["d", "e", "f"]  # the only 300 m path
    assert not route.closed
    assert 279.0 <= route.length <= 281.0  # from patch edge to patch edge
    # the whole path runs in the eastbound lane of y = 100: 1.75 m right of the centreline
    assert np.allclose(route.points[:, 1], 100.0 - 1.75, atol=0.02)
    assert route.points[0, 0] == pytest.approx(0.0 + 10.0, abs=0.3)  # starts at d's patch
    assert route.points[-1, 0] == pytest.approx(300.0 - 10.0, abs=0.3)
    longer = town1.plan_route(["g", "e", "c"])
    assert longer.nodes[0] == "g" and "e" in longer.nodes and longer.nodes[-1] == "c"
    for u, v in zip(longer.nodes[:-1], longer.nodes[1:]):
        assert town1.net.road_between(u, v) is not None
    x, y, yaw = longer.pose_at(np.arange(0.0, longer.length, 2.0))
    assert all(town1.lane_at(a, b, c) is not None for a, b, c in zip(x, y, yaw))
    with pytest.raises(UserError, match="unknown node 'zz'"):
        town1.plan_route(["d", "zz"])


# -- lane queries -------------------------------------------------------------------------
def _sampled_share_bounds(w: float, width: float = 1.9, ny: int = 5) -> tuple[float, float]:
    """The share of a footprint's ``ny`` sample rows (every ``width / (ny - 1)`` m across the
    car, both sides included) that a strip ``w`` m wide along one side can hold: low, high."""
    rows = int(np.floor(w / (width / (ny - 1)) + 1e-9))
    return rows / ny, min(rows + 1, ny) / ny


def test_lane_queries_on_hand_placed_poses(town1):
    # road south_west runs from g (0, 0) to h (150, 0); eastbound right lane centre is y = -1.75
    info = town1.lane_at(75.0, -1.75, 0.0)
    assert isinstance(info, LaneInfo)
    assert info.road_id == "south_west" and info.direction == 1 and not info.in_intersection
    assert info.lateral == pytest.approx(0.0, abs=1e-6)
    assert info.heading == pytest.approx(0.0, abs=1e-6)
    fp = town1.footprint(75.0, -1.75, 0.0)
    assert isinstance(fp, Footprint)
    assert fp.in_own_lane and fp.other_lane_share == 0.0 and fp.off_road_share == 0.0
    # shifted 1 m to the left (towards the centre line): lateral +1, still in lane (1.9 m car)
    assert town1.lane_at(75.0, -0.75, 0.0).lateral == pytest.approx(1.0, abs=1e-6)
    fp = town1.footprint(75.0, -0.75, 0.0)
    # The box (1.9 m wide) spans y -1.7..+0.2: exactly 0.2 / 1.9 = 0.105 of its area lies over
    # the centre line. The footprint samples 9 x 5 points, corners included, so its 5 rows across
    # the width sit every 1.9 / 4 = 0.475 m; a strip w wide beyond a line holds floor(w / 0.475)
    # or one more of them, i.e. a share in [floor(w/0.475) / 5, (floor(w/0.475) + 1) / 5] =
    # [0, 0.2] here. The row at y = +0.2 is the one over the line: 9 of 45 samples.
    assert not fp.in_own_lane and fp.off_road_share == 0.0
    assert fp.other_lane_share == pytest.approx(0.2, abs=1e-12)
    assert _sampled_share_bounds(0.2) == (0.0, 0.2)
    # westbound: the lane north of the centre line is the own lane
    info = town1.lane_at(75.0, 1.75, np.pi)
    assert info.direction == -1 and info.lateral == pytest.approx(0.0, abs=1e-6)
    assert abs(abs(info.heading) - np.pi) < 1e-6
    assert town1.footprint(75.0, 1.75, np.pi).in_own_lane
    # driving east on the westbound lane: entirely on the other lane
    fp = town1.footprint(75.0, 1.75, 0.0)
    assert fp.other_lane_share == 1.0 and not fp.in_own_lane
    # on the sidewalk (south of the curb at y = -3.5 - 0.3): off road
    assert town1.lane_at(75.0, -5.5, 0.0) is None
    fp = town1.footprint(75.0, -5.5, 0.0)
    assert fp.off_road_share == 1.0 and not fp.in_own_lane
    # half over the road edge (y = -3.5): exactly 0.5 of the area; rows at y -4.45, -3.975
    # beyond it, the row on the edge itself counts as road: 2 of 5 rows (bounds [0.4, 0.6])
    fp = town1.footprint(75.0, -3.5, 0.0)
    assert fp.off_road_share == pytest.approx(0.4, abs=1e-12) and fp.other_lane_share == 0.0
    assert _sampled_share_bounds(0.95) == (0.4, 0.6)
    # 0.3 m further out: 1.25 / 1.9 = 0.658 of the area, 3 rows of 5 (bounds [0.4, 0.6])
    assert town1.footprint(75.0, -3.8, 0.0).off_road_share == pytest.approx(0.6, abs=1e-12)
    assert _sampled_share_bounds(1.25) == (0.4, 0.6)
    # inside the crossroads e (150, 100)
    info = town1.lane_at(150.0, 100.0, 0.0)
    assert info is not None and info.in_intersection
    # vectorised laterals agree with lane_at
    lat = town1.lateral_of(np.array([[75.0, -0.75], [75.0, -5.5]]), np.zeros(2))
    assert lat[0] == pytest.approx(1.0) and np.isnan(lat[1])


@pytest.mark.parametrize("name", ["town1", "town2"])
def test_route_stays_in_own_lane(name):
    """Along the whole recording route (corners, curves, intersections) the lane queries agree
    with the route: lateral ~0 on road bodies and the car box inside its own lane."""
    town = load_town(name)
    route = town.route()
    body = ~route.in_intersection
    for i in np.nonzero(body)[0][::25]:
        x, y = route.points[i]
        info = town.lane_at(x, y, route.heading[i])
        assert info is not None and abs(info.lateral) < 0.05, (i, info)
    x, y, yaw = route.pose_at(np.arange(0.0, route.length, 4.0))
    fps = [town.footprint(a, b, c, route) for a, b, c in zip(x, y, yaw)]
    assert all(f.in_own_lane for f in fps)
    # 1.5 m to the left everywhere: the car's left half is on the other lane or, in an
    # intersection, outside the route's band
    xs, ys = x - 1.5 * np.sin(yaw), y + 1.5 * np.cos(yaw)
    fps = [town.footprint(a, b, c, route) for a, b, c in zip(xs, ys, yaw)]
    assert not any(f.in_own_lane for f in fps)
    assert np.mean([f.other_lane_share for f in fps]) > 0.3


# -- user town and scene ------------------------------------------------------------------
def test_user_town_works_everywhere(mini_path):
    town = load_town(mini_path)
    assert town.name == "mini" and town.seed == 7 and town.lane_width == 3.5
    assert len(town.net.intersections) == 2
    route = town.route()
    assert isinstance(route, Route) and route.closed
    assert 300.0 < route.length < 400.0
    x, y, yaw = route.pose_at(20.0)
    assert town.lane_at(x, y, yaw).lateral == pytest.approx(0.0, abs=0.05)
    assert town.footprint(x, y, yaw, route).in_own_lane
    r2 = town.plan_route(["a", "e"])
    assert r2.nodes[0] == "a" and r2.nodes[-1] == "e"
    scene = town.scene()
    assert scene.mesh.n_triangles > 0
    assert scene is town.scene()  # cached


def _scene_arrays(scene):
    g, m = scene.ground, scene.mesh
    return [
        g.albedo,
        g.wet,
        g.material,
        g.raised,
        m.positions,
        m.normals,
        m.uv,
        m.material,
        m.style,
        m.color,
    ]


def test_scene_is_deterministic(mini_path, tmp_path):
    a = load_town(mini_path).scene()
    b = load_town(mini_path).scene()
    for x, y in zip(_scene_arrays(a), _scene_arrays(b)):
        assert x.dtype == y.dtype and np.array_equal(x, y)
    other = _write(tmp_path, MINI.replace("seed: 7", "seed: 8"), "mini8.yaml")
    c = load_town(other).scene()
    assert not np.array_equal(a.mesh.positions, c.mesh.positions) or not np.array_equal(
        a.ground.albedo, c.ground.albedo
    )


def test_scene_contents(mini_path):
    town = load_town(mini_path)
    scene = town.scene()
    g, mesh = scene.ground, scene.mesh
    h, w = g.material.shape
    assert g.albedo.shape == (h, w, 3) and g.albedo.dtype == np.uint8
    assert g.raised.dtype == bool and g.wet.dtype == np.uint8

    def texel(xy):
        xy = np.atleast_2d(xy)
        c = ((xy[:, 0] - g.origin_xy[0]) / g.resolution).astype(int)
        r = ((xy[:, 1] - g.origin_xy[1]) / g.resolution).astype(int)
        return r, c

    route = town.route()
    r, c = texel(route.points[::10])
    assert np.all(np.isin(g.material[r, c], (Material.ASPHALT, Material.MARKING)))
    assert not g.raised[r, c].any()
    # centre line dashes on the straight a-b road (y = 0), edge lines at |y| = 3.5 - 0.25 - 0.075
    r, c = texel(np.column_stack([np.linspace(15, 45, 300), np.zeros(300)]))
    dash = g.material[r, c] == Material.MARKING
    assert 0.15 < dash.mean() < 0.6
    r, c = texel(np.column_stack([np.linspace(15, 45, 50), np.full(50, -3.175)]))
    assert np.all(g.material[r, c] == Material.MARKING)
    r, c = texel(np.array([[30.0, -5.5], [30.0, 5.5]]))  # sidewalks
    assert np.all(g.material[r, c] == Material.SIDEWALK) and g.raised[r, c].all()
    r, c = texel(np.array([[30.0, -3.65]]))  # curb strip
    assert g.material[r, c][0] == Material.CURB
    r, c = texel(np.array([[60.0, 0.0]]))  # T junction b: asphalt, no paint
    assert g.material[r, c][0] == Material.ASPHALT
    # standing things: curb faces, buildings, trees, poles, signs; none stands on the roadway
    mats = set(np.unique(mesh.material).tolist())
    assert {
        Material.CURB,
        Material.FACADE,
        Material.ROOF,
        Material.TRUNK,
        Material.FOLIAGE,
        Material.POLE,
        Material.SIGN,
    } <= mats
    low = (mesh.positions[:, 2] < 0.5) & (mesh.material != Material.CURB)
    r, c = texel(mesh.positions[low, :2].astype(np.float64))
    assert not np.isin(g.material[r, c], (Material.ASPHALT, Material.MARKING)).any()
    assert np.allclose(np.linalg.norm(mesh.normals, axis=1), 1.0, atol=1e-4)
    # triangles wind counter-clockwise around their normals
    p = mesh.positions.reshape(-1, 3, 3).astype(np.float64)
    cr = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    assert np.all(np.sum(cr * mesh.normals[::3], axis=1) > 0)
    assert scene.curb_height == town.curb_height


def test_shipped_town_scene_budget(town1):
    scene = town1.scene()
    assert 2000 < scene.mesh.n_triangles < 60000
    assert scene.info["buildings"] >= 40 and scene.info["trees"] >= 80
    styles = np.unique(scene.mesh.style[scene.mesh.material == Material.FACADE])
    assert set(styles.tolist()) <= set(town1.spec.buildings.styles) and len(styles) >= 2
    x0, y0, x1, y1 = scene.ground.extent
    bx0, by0, bx1, by1 = town1.bounds
    assert x0 <= bx0 + 0.1 and y0 <= by0 + 0.1 and x1 >= bx1 - 0.1 and y1 >= by1 - 0.1
    assert 0.05 <= scene.ground.resolution <= 0.1


def test_dead_end_and_via_arc(tmp_path):
    text = MINI.replace("  f: [0, 70]\n", "  f: [0, 70]\n  g: [60, -50]\n")
    text = text.replace(
        "  - {id: cross, from: b, to: e}\n",
        "  - {id: cross, from: b, to: e, via: [66, 35]}\n  - {id: spur, from: b, to: g}\n",
    )
    town = load_town(_write(tmp_path, text, "spur.yaml"))
    assert len(town.net.intersections) == 2  # b now has four roads
    # the arc passes through its via point (centreline), 6 m east of the chord
    cross = next(r for r in town.net.roads if r.id == "cross")
    assert np.min(np.linalg.norm(cross.raw - [66.0, 35.0], axis=1)) < 0.15
    # southbound lane of the spur (x = 60 - 1.75 heading -y) and the dead end's cap at y = -50
    info = town.lane_at(58.25, -30.0, -np.pi / 2)
    assert (
        info.road_id == "spur"
        and info.direction == 1
        and info.lateral == pytest.approx(0.0, abs=1e-6)
    )
    assert town.lane_at(58.25, -49.5, -np.pi / 2) is not None
    assert town.lane_at(58.25, -51.0, -np.pi / 2) is None
    to_end = town.plan_route(["a", "g"])
    assert to_end.nodes == ["a", "b", "g"] and not to_end.closed
    assert to_end.points[-1, 1] == pytest.approx(-50.0, abs=0.3)
    with pytest.raises(UserError, match="U-turn at node 'g'"):
        town.plan_route(["a", "g", "c"])
    scene = town.scene()
    g = scene.ground
    r = int((-51.5 - g.origin_xy[1]) / g.resolution)
    c = int((60.0 - g.origin_xy[0]) / g.resolution)
    assert g.raised[r, c]  # beyond the cap: kerb level


def test_footprints_batch_matches_single(town1):
    route = town1.route()
    x, y, yaw = route.pose_at(np.linspace(0.0, route.length, 60, endpoint=False))
    rng = np.random.default_rng(0)
    x = x + rng.normal(0, 1.0, len(x))
    y = y + rng.normal(0, 1.0, len(y))
    own, other, off = town1.footprints(x, y, yaw, route)
    singles = [town1.footprint(a, b, c, route) for a, b, c in zip(x, y, yaw, strict=True)]
    assert own.tolist() == [f.in_own_lane for f in singles]
    assert np.allclose(other, [f.other_lane_share for f in singles])
    assert np.allclose(off, [f.off_road_share for f in singles])
    assert 0 < own.sum() < len(own)  # the noise puts some cars out of lane


def test_roads_crossing_without_a_node_are_an_error(tmp_path):
    text = MINI.replace("  f: [0, 70]\n", "  f: [0, 70]\n  g: [20, -20]\n  h: [20, 40]\n")
    text = text.replace(
        "  - {id: cross, from: b, to: e}\n",
        "  - {id: cross, from: b, to: e}\n  - {from: g, to: h}\n",
    )
    with pytest.raises(UserError, match=r"key roads\.7: road 'r7' crosses or overlaps road 'r0'"):
        load_town(_write(tmp_path, text))


def test_top_view_map(mini_path):
    from slamsteer.sim.town_scene import top_view

    town = load_town(mini_path)
    img = top_view(town, metres_per_pixel=0.5)
    x0, y0, x1, y1 = town.scene().ground.extent
    assert img.shape == (int((y1 - y0) / 0.5), int((x1 - x0) / 0.5), 3) and img.dtype == np.uint8
    red = (img[..., 0] > 180) & (img[..., 1] < 80) & (img[..., 2] < 80)
    # the route (~340 m at 0.5 m/px, ~2 px wide) is drawn, north up: route point (30, -1.75)
    assert red.sum() > 600
    r = int((y1 - (-1.75)) / 0.5)
    c = int((30.0 - x0) / 0.5)
    assert red[r - 2 : r + 3, c].any()
