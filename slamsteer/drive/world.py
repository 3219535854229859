"""The world the drive loop drives in: a town of the simulator or a replayed map.

Both offer what the loop, the episodes and the outputs use (:class:`World`); a
:class:`slamsteer.sim.town.Town` does so as it is, a :class:`slamsteer.replay.world.ReplayWorld`
(``slamsteer drive --world MAP``) on its corridor and mesh. The few places where they differ go
through the functions here: :func:`world_camera`, :func:`make_renderer`, :func:`draw_lanes`,
:func:`world_episodes`, :func:`load_world`.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class World(Protocol):
    """What the drive loop needs of a world. Frames: world xy metres, yaw rad counter-clockwise;
    boxes are centred at ``x``, ``y`` (M,) with headings ``yaw`` (M,)."""

    @property
    def name(self) -> str: ...

    @property
    def lane_width(self) -> float: ...

    @property
    def bounds(self) -> tuple[float, float, float, float]: ...

    def footprints(
        self, x, y, yaw, route=None, length: float = 4.5, width: float = 1.9, nx=9, ny=5
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(in_own_lane (M,) bool, other_lane_share (M,), off_road_share (M,))."""
        ...

    def footprint(self, x, y, yaw, route=None, length: float = 4.5, width: float = 1.9):
        """One box's :class:`slamsteer.sim.town.Footprint`."""
        ...


def is_replay(world) -> bool:
    """True for a replayed map (it has no road graph and no building list)."""
    return getattr(world, "kind", "") == "replay"


def world_camera(world, config):
    """The :class:`slamsteer.drive.observe.Camera` of ``config`` (observation path, test-time
    camera changes) in ``world``: a town's is the recorder's rig; a replayed map's is the map's
    own recording, its mount (``world.frame.vehicle_from_cam``) and intrinsics (the map's
    calibration, e.g. KITTI's), so that the replay renders what that car's camera saw."""
    from slamsteer.drive.observe import Camera, camera_mount

    yaw, pitch, y = config.camera_yaw_deg, config.camera_pitch_deg, config.camera_y_m
    if not is_replay(world):
        return Camera(config.observation, camera_mount(yaw, pitch, y))
    calib = world.map.calib
    return Camera(
        config.observation,
        camera_mount(yaw, pitch, y, base=world.frame.vehicle_from_cam),
        image_K=calib.K,
        image_size=(calib.width, calib.height),
    )


def make_renderer(world, camera):
    """A renderer of ``world`` for a :class:`slamsteer.drive.observe.Camera` (its
    ``render(world_from_cam, weather, seed=, frame=, K=, width=, height=, eye=)`` returns an
    object with ``rgb`` (B, H, W, 3) uint8; ``close()`` frees it)."""
    if is_replay(world):
        return world.make_renderer(camera.size, camera.K)
    return camera.renderer(world)


def world_episodes(world, config):
    """The episodes of ``config`` in ``world`` (the town's road graph or the map's corridor)."""
    if is_replay(world):
        return world.episodes(config)
    from slamsteer.drive.episodes import make_episodes

    return make_episodes(world, config)


def draw_lanes(world, ax) -> None:
    """The lane geometry of ``world`` on a matplotlib axis: a town's road edges, centre lines
    and intersections, or a map's corridor."""
    if is_replay(world):
        world.draw_lanes(ax)
        return
    from slamsteer.sim import town_geom as tg

    w = world.lane_width
    for road in world.net.roads:
        c = road.centreline
        n = tg.left_normals(c)
        for side in (-1, 1):
            e = c + side * w * n
            ax.plot(e[:, 0], e[:, 1], color="0.35", lw=0.8)
        ax.plot(c[:, 0], c[:, 1], color="0.75", lw=0.6, ls="--")
    for ix in world.net.intersections.values():
        p = np.vstack([ix.polygon, ix.polygon[:1]])
        ax.plot(p[:, 0], p[:, 1], color="0.55", lw=0.6)


def load_world(town: str | None = None, world: str | None = None):
    """The town ``town`` (a name or .yaml) or, when ``world`` is given, the replayed map in that
    folder (:class:`slamsteer.replay.world.ReplayWorld`)."""
    if world is not None:
        from slamsteer.replay.world import open_world

        return open_world(world)
    from slamsteer.sim.town import load_town

    return load_town(town or "town1")
