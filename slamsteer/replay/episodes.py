"""Closed-loop episodes on a replayed map's corridor (:mod:`slamsteer.replay.corridor`).

A map has no road graph, so the manoeuvres come from the corridor's centre (the reference
run's path, in the direction it was driven): a ``corner`` around every turn of the path
(:meth:`slamsteer.sim.town.Route.turns`, heading change of at least ``TURN_MIN_DEG``) from
``before_m`` before the turn's middle to ``after_m`` after it, and a ``straight`` stretch of
``straight_m`` in the middle of every gap between turns that holds one (a corridor too short
for any: one straight stretch as long as it allows, at least 10 m). Episodes never cross
the lap's start (arc length 0 of the route). Start variants, order and seeds are the town's
(:func:`slamsteer.drive.episodes.make_episodes`).
"""

from __future__ import annotations

import math

from slamsteer.drive.config import DriveConfig
from slamsteer.drive.episodes import _turn_name, make_episodes
from slamsteer.labels.config import LabelConfig

#: Heading change (deg) of a turn of the corridor that makes a corner episode.
TURN_MIN_DEG = 45.0
#: Arc length (m) kept clear of the route's ends.
END_MARGIN_M = 2.0


def corridor_manoeuvres(world, config: DriveConfig) -> list[dict]:
    """The manoeuvres (dicts of kind, nodes, route, start_s, end_s, manoeuvre) of a replay
    world's corridor, in the order of the route."""
    route = world.route
    threshold = LabelConfig().turn_threshold_deg
    turns = route.turns(min_angle_deg=TURN_MIN_DEG)
    lo, hi = END_MARGIN_M, route.length - END_MARGIN_M
    items: list[dict] = []

    def add(kind: str, s0: float, s1: float) -> None:
        if s0 < lo or s1 > hi or s1 - s0 < 10.0:
            return
        change = math.remainder(float(route.pose_at(s1)[2] - route.pose_at(s0)[2]), 2 * math.pi)
        items.append(
            {
                "kind": kind,
                "nodes": [f"{kind[0]}{len(items)}"],
                "route": route,
                "start_s": s0,
                "end_s": s1,
                "manoeuvre": _turn_name(change, threshold),
            }
        )

    if "corner" in config.kinds or "intersection" in config.kinds:
        for s_mid, _ in turns:
            add("corner", s_mid - config.before_m, s_mid + config.after_m)
    if "straight" in config.kinds:
        ends = [0.0] + [t[0] for t in turns] + [route.length]
        for a, b in zip(ends[:-1], ends[1:]):
            g0 = a + (config.after_m if a > 0 else 0.0)
            g1 = b - (config.before_m if b < route.length else 0.0)
            if g1 - g0 >= config.straight_m:
                mid = (g0 + g1) / 2
                add("straight", mid - config.straight_m / 2, mid + config.straight_m / 2)
    if not items and "straight" in config.kinds:  # a short map: one stretch as long as it has
        half = min(config.straight_m, hi - lo) / 2
        add("straight", route.length / 2 - half, route.length / 2 + half)
    items.sort(key=lambda m: m["start_s"])
    return items


def corridor_episodes(world, config: DriveConfig):
    """The :class:`slamsteer.drive.episodes.Episode` list of ``world`` for ``config``."""
    return make_episodes(world, config, world.params, items=corridor_manoeuvres(world, config))
