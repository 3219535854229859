"""Closed-loop episodes from a town's road graph, like the paper's CARLA 0.8 episodes.

An episode is a lane path through two or three nodes of the graph (a :class:`Route`), a stretch
of it to drive (arc lengths ``start_s`` .. ``end_s``, metres along the route's right-hand lane
centre) and a start variant. Manoeuvres:

- ``corner``: through a rounded degree-2 node (one left and one right turn per corner, by the
  direction of travel);
- ``intersection``: through a node of degree >= 3, every entry road to every other exit road
  (left, straight or right);
- ``straight``: along the middle of one road, each direction.

Turns start ``before_m`` metres before the node (along the route) and end ``after_m`` after it;
stretches are ``straight_m`` long. The command of every route sample comes from the route
planner by the rule the labels use (:mod:`slamsteer.labels.command`: the heading change of the
path over the next ``command_horizon_m``, thresholded at ``turn_threshold_deg``, the labels'
defaults). Start variants (``DriveConfig.variants``): on the lane centre (``centre``), moved
``start_offset_m`` to the ``left``/``right`` (positive left) or turned ``start_yaw_deg`` to the
left/right (``yaw_left``/``yaw_right``).

Frames: world xy metres, yaw rad counter-clockwise; the start pose is the REAR AXLE's (the
vehicle frame origin of :mod:`slamsteer.sim.vehicle`), placed on the lane centre point.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from slamsteer.drive.config import DriveConfig
from slamsteer.errors import UserError
from slamsteer.labels.command import COMMANDS, commands_from_heading, heading_change
from slamsteer.labels.config import LabelConfig
from slamsteer.labels.pairs import ArcPath
from slamsteer.sim import town_geom as tg
from slamsteer.sim.town import Route, Town
from slamsteer.sim.vehicle import VehicleParams, VehicleState


@dataclass
class Episode:
    """One closed-loop episode; see the module docstring.

    ``index``: position in the town's canonical episode list (with the config's seed it fixes
    ``seed``, the stream of the rendered noise and rain and of the perturbations).
    ``manoeuvre``: 'left', 'straight' or 'right' (the heading change over the episode's route
    stretch, at the labels' threshold). ``commands`` (N,) int8 per route sample.
    """

    index: int
    name: str
    kind: str
    manoeuvre: str
    nodes: list[str]
    route: Route = field(repr=False)
    start_s: float
    end_s: float
    variant: str
    start_offset_m: float
    start_yaw_rad: float
    seed: int
    commands: np.ndarray = field(repr=False)

    @property
    def length_m(self) -> float:
        return self.end_s - self.start_s

    def start_state(self, speed: float) -> VehicleState:
        """Rear axle on the lane centre at ``start_s`` moved ``start_offset_m`` left, heading the
        route's plus ``start_yaw_rad``, at ``speed`` m/s."""
        x, y, yaw = (float(v) for v in self.route.pose_at(self.start_s))
        x -= self.start_offset_m * math.sin(yaw)
        y += self.start_offset_m * math.cos(yaw)
        return VehicleState(x, y, math.remainder(yaw + self.start_yaw_rad, 2 * math.pi), speed)

    def command_at(self, s: np.ndarray | float) -> np.ndarray:
        """Command index (int) of the route sample at arc length(s) ``s`` (m)."""
        i = np.clip(np.searchsorted(self.route.s, s), 0, len(self.route.s) - 1)
        return self.commands[i]

    def summary(self) -> dict:
        return {
            "index": self.index,
            "name": self.name,
            "kind": self.kind,
            "manoeuvre": self.manoeuvre,
            "nodes": self.nodes,
            "start_s_m": self.start_s,
            "end_s_m": self.end_s,
            "variant": self.variant,
            "start_offset_m": self.start_offset_m,
            "start_yaw_deg": math.degrees(self.start_yaw_rad),
            "seed": self.seed,
        }


def route_commands(route: Route, labels: LabelConfig | None = None) -> np.ndarray:
    """(N,) int8 command of every sample of ``route`` by the labels' rule (heading change of the
    direction of motion over the next ``command_horizon_m``, chords of ``dx_m``)."""
    labels = labels or LabelConfig()
    path = ArcPath.from_xy(route.points)
    change = heading_change(path, path.s, labels.dx_m, labels.command_horizon_m)
    return commands_from_heading(change, labels.turn_threshold_deg)


def _lane_route(town: Town, nodes: list[str]) -> Route:
    pts, flags, closed = tg.route_polyline(town.net, nodes)
    return Route(pts, closed, flags, nodes=list(nodes))


def _turn_name(change_rad: float, threshold_deg: float) -> str:
    if change_rad > math.radians(threshold_deg):
        return "left"
    if change_rad < -math.radians(threshold_deg):
        return "right"
    return "straight"


def manoeuvres(town: Town, config: DriveConfig) -> list[dict]:
    """Every manoeuvre of the town (before start variants), in a canonical order: corners and
    intersections by node, then straight stretches by road. Each is a dict of kind, nodes,
    route, start_s, end_s and manoeuvre."""
    threshold = LabelConfig().turn_threshold_deg
    out: list[dict] = []
    net = town.net
    margin = 2.0
    for node in net.nodes:
        deg = net.degree(node)
        if deg < 2:
            continue
        kind = "corner" if deg == 2 else "intersection"
        if kind not in config.kinds:
            continue
        nbrs = []
        for k in net.incident[node]:
            r = net.roads[k]
            nbrs.append(r.b if r.a == node else r.a)
        for u, w in itertools.permutations(nbrs, 2):
            route = _lane_route(town, [u, node, w])
            s_node, _ = route.project(np.asarray(net.nodes[node], np.float64))
            s0 = max(float(s_node) - config.before_m, margin)
            s1 = min(float(s_node) + config.after_m, route.length - 10.0)
            if s1 - s0 < 10.0:
                continue
            h0 = route.pose_at(s0)[2]
            h1 = route.pose_at(s1)[2]
            change = math.remainder(float(h1 - h0), 2 * math.pi)
            out.append(
                {
                    "kind": kind,
                    "nodes": [u, node, w],
                    "route": route,
                    "start_s": s0,
                    "end_s": s1,
                    "manoeuvre": _turn_name(change, threshold),
                }
            )
    if "straight" in config.kinds:
        for road in net.roads:
            for a, b in ((road.a, road.b), (road.b, road.a)):
                route = _lane_route(town, [a, b])
                half = min(config.straight_m, route.length - 2 * margin - 10.0) / 2.0
                if half < 5.0:
                    continue
                mid = route.length / 2.0
                s0, s1 = mid - half, mid + half
                change = math.remainder(
                    float(route.pose_at(s1)[2] - route.pose_at(s0)[2]), 2 * math.pi
                )
                out.append(
                    {
                        "kind": "straight",
                        "nodes": [a, b],
                        "route": route,
                        "start_s": s0,
                        "end_s": s1,
                        "manoeuvre": _turn_name(change, threshold),
                    }
                )
    return out


def _interleave(items: list[dict], rng: np.random.Generator) -> list[int]:
    """Indices of ``items`` shuffled within each manoeuvre class, the classes taken in turn
    (left, right, straight, left, ...), so the first few episodes hold turns of both directions."""
    groups = {name: [i for i, m in enumerate(items) if m["manoeuvre"] == name] for name in COMMANDS}
    for g in groups.values():
        rng.shuffle(g)
    order: list[int] = []
    pos = {name: 0 for name in groups}
    while len(order) < len(items):
        for name in ("left", "right", "straight"):
            if pos[name] < len(groups[name]):
                order.append(groups[name][pos[name]])
                pos[name] += 1
    return order


def make_episodes(
    town: Town, config: DriveConfig, params: VehicleParams | None = None
) -> list[Episode]:
    """The episodes of ``town`` for ``config``: every manoeuvre in every start variant, ordered
    so that the first ``len(manoeuvres)`` episodes hold each manoeuvre once (variants rotating),
    kinds interleaved; the first ``config.episodes`` kept. Deterministic for (town, config).

    Raises :class:`UserError` when a start variant puts the car's box off the road."""
    params = params or VehicleParams()
    items = manoeuvres(town, config)
    if not items:
        raise UserError(
            f"town {town.name!r}: no episodes of kinds {config.kinds} in its road graph"
        )
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, 12]))
    order = _interleave(items, rng)
    variants = list(config.variants)
    yaw = math.radians(config.start_yaw_deg)
    offsets = {
        "centre": (0.0, 0.0),
        "left": (config.start_offset_m, 0.0),
        "right": (-config.start_offset_m, 0.0),
        "yaw_left": (0.0, yaw),
        "yaw_right": (0.0, -yaw),
    }
    commands_cache: dict[int, np.ndarray] = {}
    episodes: list[Episode] = []
    want = config.episodes or len(items) * len(variants)
    for rnd in range(len(variants)):
        for pos, i in enumerate(order):
            if len(episodes) >= want:
                break
            m = items[i]
            variant = variants[(rnd + pos) % len(variants)]
            canonical = i * len(variants) + variants.index(variant)
            off, dyaw = offsets[variant]
            if i not in commands_cache:
                commands_cache[i] = route_commands(m["route"])
            ep = Episode(
                index=canonical,
                name=f"{m['kind']}:{'-'.join(m['nodes'])}:{variant}",
                kind=m["kind"],
                manoeuvre=m["manoeuvre"],
                nodes=m["nodes"],
                route=m["route"],
                start_s=m["start_s"],
                end_s=m["end_s"],
                variant=variant,
                start_offset_m=off,
                start_yaw_rad=dyaw,
                seed=int(np.random.SeedSequence([config.seed, canonical]).generate_state(1)[0]),
                commands=commands_cache[i],
            )
            check_start(town, ep, params)
            episodes.append(ep)
    return episodes


def check_start(town: Town, episode: Episode, params: VehicleParams) -> None:
    """Raise :class:`UserError` if the episode's start pose puts any of the car's box off road."""
    st = episode.start_state(0.0)
    cx, cy, cyaw = st.footprint_center(params)
    fp = town.footprint(cx, cy, cyaw, episode.route, params.length, params.width)
    if fp.off_road_share > 0.0:
        raise UserError(
            f"episode {episode.name}: the start pose (offset {episode.start_offset_m:+.2f} m, "
            f"heading {math.degrees(episode.start_yaw_rad):+.1f} deg) puts "
            f"{100 * fp.off_road_share:.0f} % of the car off the road; use a smaller "
            f"--start-offset / --start-yaw"
        )
