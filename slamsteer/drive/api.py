"""The Python API the studies call: run a list of episodes for a controller, get the metrics.

>>> from slamsteer.drive import DriveConfig, make_episodes, run_episodes, load_controller
>>> config = DriveConfig(town="town1", episodes=20)
>>> town = load_town(config.town)
>>> episodes = make_episodes(town, config)
>>> result = run_episodes(load_controller("pure-pursuit"), episodes, config, town)
>>> result.metrics["aggregate"]["in_lane"]      # {"value": ..., "low": ..., "high": ...}
"""

from __future__ import annotations

from dataclasses import dataclass, field

from slamsteer.drive.config import DriveConfig
from slamsteer.drive.episodes import Episode
from slamsteer.drive.loop import EpisodeResult, LoopStats, step_episodes
from slamsteer.drive.metrics import aggregate


@dataclass
class DriveResult:
    """``results`` per episode (with their step logs), ``metrics`` (:func:`aggregate`'s dict),
    ``stats`` the loop's timing."""

    results: list[EpisodeResult] = field(repr=False)
    metrics: dict = field(repr=False)
    stats: LoopStats


def run_episodes(
    controller,
    episodes: list[Episode],
    config: DriveConfig,
    town=None,
    renderer=None,
    progress=None,
) -> DriveResult:
    """Drive ``episodes`` with ``controller`` (an image controller or a reference; see
    :mod:`slamsteer.drive.controllers`) and compute the metrics with bootstrap intervals.
    ``town``: the loaded town (default ``load_town(config.town)``); ``renderer``: reuse one
    made by :class:`slamsteer.drive.observe.Camera` for ``config.observation``."""
    if town is None:
        from slamsteer.sim.town import load_town

        town = load_town(config.town)
    results, stats = step_episodes(
        controller, episodes, config, town, renderer=renderer, progress=progress
    )
    mark_building_collisions(town, results)
    metrics = aggregate(
        results, config.intervention_m, config.intervention_cost_s, config.bootstrap, config.seed
    )
    return DriveResult(results, metrics, stats)


def mark_building_collisions(town, results: list[EpisodeResult]) -> None:
    """Add a ``building`` column (bool per step) to the logs of episodes whose box went off the
    road: True where a point of the box lies on a building's footprint (the roofs of the
    scene's mesh rasterised at 0.25 m). Built only when some box left the road."""
    if not any((r.log["off_road_share"] > 0).any() for r in results):
        return
    import numpy as np

    from slamsteer.drive.footprint import box_points, building_mask
    from slamsteer.sim.vehicle import VehicleParams

    params = VehicleParams()
    grid = building_mask(town)
    for r in results:
        log = r.log
        hit = np.zeros(len(log["x"]), bool)
        sel = np.nonzero(log["off_road_share"] > 0)[0]
        if len(sel):
            d = params.footprint_offset
            cx = log["x"][sel] + d * np.cos(log["yaw"][sel])
            cy = log["y"][sel] + d * np.sin(log["yaw"][sel])
            pts = box_points(cx, cy, log["yaw"][sel], params.length, params.width)
            hit[sel] = grid.contains(pts).reshape(len(sel), -1).any(axis=1)
        log["building"] = hit
