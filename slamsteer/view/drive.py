"""A drive output (:mod:`slamsteer.drive.output`) in rerun, in the simulator world (z up).

``world/town/lanes``: the town's road edges and centre lines, ``world/town/intersections``
(z = 0); for a drive on a replayed map (``DriveConfig.world``, :mod:`slamsteer.replay`)
``world/map/lanes``: its corridor's band edges and centre line instead. Per episode, under
``world/drive/<ctl>/<episode>`` (``<ctl>`` the output folder's name; names made entity-safe):
``path`` the rear axle's path (static, coloured by how the episode ended: completed green,
left_road red, timeout orange); ``car`` the rear axle per control step (Transform3D, timeline
``frame`` = step, ``time`` = s) with ``car/box`` the car's footprint coloured by its lane state
each step (in lane green, other lane orange, off road red).
``plots/drive/<ctl>/<episode>/dy_m/predicted`` (the controller's dy) and ``.../dy_m/true``
(the labels' definition on the car's true pose and the episode's lane centre: the label-law
reference replayed along the logged poses, ``dx`` the labels' default), ``steering_deg``,
``lateral_m``; ``state/drive/<ctl>/<episode>/lane`` and
``.../command``; ``images/drive/<ctl>/<episode>`` the observation the network saw at
``drive_images`` evenly spaced steps, re-rendered from the logged poses with the episode's
noise stream (as the drive's MP4 does) by the drive's own world: the town's renderer and camera,
or the map's mesh through the map's own camera (:func:`slamsteer.drive.world.world_camera`).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from slamsteer.view.logger import RerunLogger, every

LANE_COLOURS = {"in_lane": (60, 200, 90), "other_lane": (245, 160, 40), "off_road": (230, 60, 50)}
STATUS_COLOURS = {"completed": (60, 200, 90), "left_road": (230, 60, 50), "timeout": (245, 160, 40)}
COMMAND_COLOURS = {"left": (255, 170, 40), "straight": (200, 200, 200), "right": (60, 170, 255)}


def entity_part(name: str) -> str:
    """``name`` as one entity-path part (characters other than letters, digits, ``_-`` as ``_``)."""
    return re.sub(r"[^A-Za-z0-9_\-]", "_", name)


def true_dy(episode, x, y, yaw, dx_m: float) -> np.ndarray:
    """(N,) the labels' dy (m, positive left) at an episode's logged rear-axle poses (x, y m,
    yaw rad): the label-law reference (:class:`slamsteer.drive.controllers.LabelLaw`, frame
    'motion') replayed along them, with the rear axle's projection on the route as the loop
    gives it (``episodes.parquet``'s ``route_s`` is the car body's)."""
    from slamsteer.drive.controllers import LabelLaw, StepInput
    from slamsteer.sim.vehicle import VehicleState

    s_rear, _ = episode.route.project(np.stack([x, y], axis=1))
    law = LabelLaw(dx_m=dx_m)
    out = np.empty(len(x))
    for i in range(len(x)):
        state = VehicleState(float(x[i]), float(y[i]), float(yaw[i]))
        law.act(StepInput([episode], [state], np.array([s_rear[i]]), np.zeros(1, np.int64)))
        out[i] = law.last_dy[0]
    return out


def _lanes(scene: RerunLogger, town) -> None:
    from slamsteer.sim import town_geom as tg

    rr = scene.rr
    w = town.lane_width
    edges, centres = [], []
    for road in town.net.roads:
        c = road.centreline
        if len(c) < 2:
            continue
        n = tg.left_normals(c)
        for side in (-1, 1):
            edges.append(np.c_[c + side * w * n, np.zeros(len(c))])
        centres.append(np.c_[c, np.zeros(len(c))])
    scene.static(
        "world/town/lanes",
        rr.LineStrips3D(
            edges + centres,
            colors=[(90, 90, 90)] * len(edges) + [(170, 170, 170)] * len(centres),
            radii=rr.Radius.ui_points(1.0),
        ),
    )
    polys = [
        np.c_[np.vstack([ix.polygon, ix.polygon[:1]]), np.zeros(len(ix.polygon) + 1)]
        for ix in town.net.intersections.values()
    ]
    if polys:
        scene.static(
            "world/town/intersections",
            rr.LineStrips3D(polys, colors=[(130, 130, 130)], radii=rr.Radius.ui_points(0.75)),
        )


def _corridor(scene: RerunLogger, world) -> None:
    """A replayed map's corridor (:class:`slamsteer.replay.corridor.Corridor`): its band's left
    and right edges and the reference's centre line (z = 0), as ``world/map/lanes``."""
    rr = scene.rr
    r = world.route
    n = np.stack([-np.sin(r.heading), np.cos(r.heading)], axis=1)
    left = r.points + world.corridor.left_m[:, None] * n
    right = r.points - world.corridor.right_m[:, None] * n
    strips = [np.c_[e, np.zeros(len(e))] for e in (left, right, r.points)]
    scene.static(
        "world/map/lanes",
        rr.LineStrips3D(
            strips,
            colors=[(90, 90, 90), (90, 90, 90), (170, 170, 170)],
            radii=rr.Radius.ui_points(1.0),
        ),
    )


class _Observer:
    """Re-renders the 128x128 observation of logged poses (the drive MP4's way) in the drive's
    world, through that world's camera (:func:`slamsteer.drive.world.world_camera`: a replayed
    map's own intrinsics and mount) and renderer (:func:`slamsteer.drive.world.make_renderer`:
    the map's mesh), one renderer for every episode (and every drive of the same world and
    camera), made on first use."""

    def __init__(self, world, config) -> None:
        self.world, self.config, self.renderer, self.camera = world, config, None, None

    def __call__(self, episode, weather, x, y, yaw, steps) -> list[np.ndarray]:
        from slamsteer.drive.observe import observe
        from slamsteer.drive.world import make_renderer, world_camera
        from slamsteer.geometry import world_from_vehicle

        if self.renderer is None:
            self.camera = world_camera(self.world, self.config)
            self.renderer = make_renderer(self.world, self.camera)
        out = []
        for b0 in range(0, len(steps), 32):
            ks = np.asarray(steps[b0 : b0 + 32])
            wfv = np.stack([world_from_vehicle(x[k], y[k], yaw[k]) for k in ks])
            out += list(observe(self.renderer, self.camera, wfv, weather, episode.seed, ks))
        return out

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()


def log_drive(scene: RerunLogger, out: Path) -> list[str]:
    import pyarrow.parquet as pq
    import rerun.blueprint as rrb

    from slamsteer.drive.config import DriveConfig
    from slamsteer.drive.world import is_replay, load_world, world_episodes
    from slamsteer.labels.config import LabelConfig
    from slamsteer.sim.vehicle import VehicleParams
    from slamsteer.view.logger import Z_UP

    rr, cfg = scene.rr, scene.config
    summary = json.loads((out / "summary.json").read_text())
    config = DriveConfig.model_validate(summary["config"])
    key = ("world", config.town, config.world)
    world = scene.cache.get(key) or load_world(config.town, config.world)
    scene.cache[key] = world
    scene.set_world(Z_UP)
    if is_replay(world):
        _corridor(scene, world)
    else:
        _lanes(scene, world)
    episodes = {e.name: e for e in world_episodes(world, config)}
    status = {e["name"]: e.get("status", "") for e in summary.get("per_episode", [])}
    table = pq.read_table(out / "episodes.parquet").to_pandas()
    ctl = entity_part(out.name)
    params = VehicleParams()
    dx_m = LabelConfig().dx_m
    deg = 180.0 / math.pi
    images, first = 0, None
    camera = (config.observation, config.camera_yaw_deg, config.camera_pitch_deg)
    observer = scene.cache.setdefault(
        ("observer", *key, *camera, config.camera_y_m), _Observer(world, config)
    )
    for name, rows in table.groupby("episode_name", sort=False):
        rows = rows.sort_values("step")
        ep = entity_part(str(name))
        base, plots = f"world/drive/{ctl}/{ep}", f"plots/drive/{ctl}/{ep}"
        steps = rows["step"].to_numpy(np.int64)
        t = rows["time"].to_numpy(np.float64)
        x, y, yaw = (rows[c].to_numpy(np.float64) for c in ("x", "y", "yaw"))
        colour = STATUS_COLOURS.get(status.get(name, ""), (66, 135, 245))
        scene.static(
            f"{base}/path",
            rr.LineStrips3D([np.c_[x, y, np.full(len(x), 0.05)]], colors=[colour]),
        )
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.zeros((len(yaw), 3, 3))
        rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -s, s, c, 1
        scene.columns(
            f"{base}/car",
            steps,
            rr.Transform3D.columns(translation=np.c_[x, y, np.zeros(len(x))], mat3x3=rot),
            t,
        )
        scene.static(
            f"{base}/car/box",
            rr.Boxes3D(
                centers=[[params.length / 2 - params.rear_overhang, 0.0, 0.75]],
                half_sizes=[[params.length / 2, params.width / 2, 0.75]],
            ),
        )
        lane = rows["lane_state"].astype(str).to_numpy()
        scene.columns(
            f"{base}/car/box",
            steps,
            rr.Boxes3D.columns(
                colors=np.array([LANE_COLOURS.get(v, (255, 255, 255)) for v in lane], np.uint8)
            ),
            t,
        )
        scene.scalars(f"{plots}/dy_m/predicted", steps, rows["dy_m"], t, "predicted dy")
        episode = episodes.get(name)
        if episode is not None:
            truth = true_dy(episode, x, y, yaw, dx_m)
            scene.scalars(f"{plots}/dy_m/true", steps, truth, t, "true dy", (120, 200, 90))
        scene.scalars(f"{plots}/steering_deg", steps, rows["steering_rad"] * deg, t, "steering")
        scene.scalars(f"{plots}/lateral_m", steps, rows["lateral_m"], t, "lateral")
        scene.states(f"state/drive/{ctl}/{ep}/lane", steps, lane, t, LANE_COLOURS)
        if "command" in rows:
            scene.states(
                f"state/drive/{ctl}/{ep}/command",
                steps,
                rows["command"].astype(str),
                t,
                COMMAND_COLOURS,
            )
        k = every(len(steps), cfg.drive_images)
        if k and episode is not None:
            pick = np.arange(0, len(steps), k)
            rgb = observer(episode, config.weather, x, y, yaw, pick)
            blobs = scene.encoded_images(rgb, None)
            images += scene.image_column(f"images/drive/{ctl}/{ep}", steps[pick], blobs, t[pick])
            first = first or ep
    if first is not None:
        scene.add_view(
            "images", rrb.Spatial2DView(name=f"drive {first}", origin=f"images/drive/{ctl}/{first}")
        )
    scene.add_view("plots", rrb.TimeSeriesView(name=f"drive {ctl}", origin=f"plots/drive/{ctl}"))
    scene.add_view("states", rrb.StateTimelineView(name=f"lane {ctl}", origin=f"state/drive/{ctl}"))
    n_ep = table["episode_name"].nunique() if len(table) else 0
    return [
        f"drive {out.name}: {n_ep} episodes, {len(table)} control steps in "
        f"{getattr(world, 'name', config.town)}, "
        f"{images} observations re-rendered"
    ]
