"""A map's fused mesh as a world the drive loop can drive in (``slamsteer drive --world MAP``).

Frames
------
- MAP frame: the base run's first left camera, OpenCV axes (:mod:`slamsteer.mapping.store`).
- GROUND frame (the replay's world; :class:`GroundFrame`): z up along the normal of the plane
  of all runs' camera positions (:func:`slamsteer.paths.estimate_ground_plane`), x along the
  base run's first view direction, origin on the road under the base run's first rear axle
  (``cam_height_m`` below its camera). The drive loop's 2-D states (x, y, yaw of the rear
  axle) live here; ``world_from_vehicle @ vehicle_from_cam`` gives the camera pose the mesh is
  rendered from.
- The mount ``vehicle_from_cam`` is the recording's (``meta.json`` ``camera_rig``); a run
  without one (KITTI) gets the default rig's mount at the road plane's camera height.

The world offers the drive loop what a town does (:class:`slamsteer.drive.world.World`):
``footprints`` (the in-lane metric on the :class:`~slamsteer.replay.corridor.Corridor`),
``make_renderer`` (:class:`~slamsteer.replay.render.MeshRenderer`), ``episodes`` (corners and
straight stretches along the corridor, the town's start variants) and ``draw_lanes``. A box that
leaves the mapped corridor ends its episode as ``left_road`` with the reason
:data:`OFF_MAP_REASON`.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slamsteer.errors import UserError
from slamsteer.replay.corridor import (
    Corridor,
    CorridorConfig,
    band_from_runs,
    lane_from_road,
    road_edges,
    road_raster,
)

OFF_MAP_REASON = "left the mapped corridor (the map has no road there)"


@dataclass
class GroundFrame:
    """``ground_from_map`` (4x4) and the mount ``vehicle_from_cam`` (4x4); see the module
    docstring."""

    ground_from_map: np.ndarray
    vehicle_from_cam: np.ndarray

    def vehicle_poses(self, map_from_cam: np.ndarray) -> np.ndarray:
        """(N, 4, 4) ``ground_from_vehicle`` of camera poses ``map_from_cam`` (N, 4, 4)."""
        return (
            self.ground_from_map @ np.asarray(map_from_cam) @ np.linalg.inv(self.vehicle_from_cam)
        )

    def to_ground(self, points_map: np.ndarray) -> np.ndarray:
        """(P, 3) map-frame points -> ground frame."""
        p = np.asarray(points_map, np.float64)
        return p @ self.ground_from_map[:3, :3].T + self.ground_from_map[:3, 3]


def recording_mount(run_path: Path, cam_height_m: float | None = None) -> np.ndarray:
    """The left camera's ``vehicle_from_cam`` of a run (its ``meta.json``), else the default
    rig's mount at ``cam_height_m`` (when given) above the road."""
    from slamsteer.camera import StereoRig
    from slamsteer.io.recording import read_meta

    rig = read_meta(run_path).get("camera_rig", {})
    if "vehicle_from_cam" in rig:
        return np.array(rig["vehicle_from_cam"], np.float64)
    mount = StereoRig().vehicle_from_cam.copy()
    if cam_height_m is not None:
        mount[2, 3] = cam_height_m
    return mount


def ground_frame(m, height: float | None = None) -> GroundFrame:
    """The :class:`GroundFrame` of a loaded map (:class:`slamsteer.mapping.store.Map`);
    ``height``: the camera's height above the road (m; the densified map's median road plane),
    None: the recording's mount."""
    from slamsteer.paths import estimate_ground_plane

    base = m.base
    plane = estimate_ground_plane([r.world_from_cam for r in m.runs.values()])
    mount = recording_mount(base.path, height)
    cam_height = float(mount[2, 3]) if height is None else height
    R = np.stack([plane.e1, plane.e2, plane.up])
    ground_from_map = np.eye(4)
    ground_from_map[:3, :3] = R
    origin_cam = R @ base.world_from_cam[0][:3, 3]
    # the rear axle under the first camera: the mount's offsets along x (forward), y (left)
    ground_from_map[:3, 3] = -origin_cam + np.array([mount[0, 3], mount[1, 3], cam_height])
    frame = GroundFrame(ground_from_map, mount)
    # put the first rear axle at the origin exactly, facing +x
    first = frame.vehicle_poses(base.world_from_cam[:1])[0]
    yaw = math.atan2(first[1, 0], first[0, 0])
    c, s = math.cos(-yaw), math.sin(-yaw)
    turn = np.eye(4)
    turn[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    shift = np.eye(4)
    shift[:2, 3] = -(turn[:3, :3] @ first[:3, 3])[:2]
    frame.ground_from_map = shift @ turn @ ground_from_map
    return frame


def _tilts(ground_from_vehicle_R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) yaw-free parts ``R @ Rz(yaw)^T`` of vehicle orientations (N, 3, 3) (yaw from the
    heading of the vehicle's x axis)."""
    R = np.asarray(ground_from_vehicle_R, np.float64)
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.zeros_like(R)
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
    return R @ np.transpose(Rz, (0, 2, 1))


class ReplayWorld:
    """A densified map as a drive world (see the module docstring). ``corridor_config`` builds
    the :class:`Corridor`; ``range_m`` the renderer's view distance; ``lod_m``: cells farther
    than this are drawn from the renderer's simplified copy (None: the full mesh everywhere;
    on the 3-lap town1 map 15 m draws 95 cameras per CPU second instead of 39, its images
    33 dB from the full mesh's: ``python -m eval.bench_replay --parts renderers``; with the
    ground textured the far cells change the images less, so 8 m: 10.35 ms of CPU per 256
    camera against 14.32 at 15 m, its observations 42.7 dB from 15 m's, gt_labels' dy 0.22 cm
    median apart, 1.25 max, 64 stations; without the texture 8 m was 35.1 dB; 4 m: 6.04 ms
    against main's 8.75 at 8 m, 90 shifted and turned cameras, its images 47.9 dB from 8 m's,
    main's renderer and this one alternately in one process, load 16-18);
    ``ground_texture``: draw the ground from the map's :class:`~slamsteer.mapping.dense.
    GroundTexture` where it has one (False: the mesh's vertex colours everywhere);
    ``far_views``: paint the mesh's holes from the map's nearest recorded view
    (:class:`~slamsteer.mapping.dense.FarViews`) where it has them (False: the row colours);
    ``ground_decimated``: draw the textured ground from the map's decimated copy where it has
    one (:func:`~slamsteer.mapping.dense.decimate_ground`; False: the fused triangles). The
    corridor is always made from the fused mesh (``positions``, ``colors``, ``triangles``)."""

    kind = "replay"
    off_road_reason = OFF_MAP_REASON

    def __init__(
        self,
        map_path: str | os.PathLike,
        corridor_config: CorridorConfig | None = None,
        range_m: float = 40.0,
        lod_m: float | None = 4.0,
        ground_texture: bool = True,
        far_views: bool = True,
        ground_decimated: bool = True,
    ) -> None:
        from slamsteer.mapping.dense import (
            load_far_views,
            load_ground_texture,
            load_mesh,
            mesh_path,
        )
        from slamsteer.mapping.store import load_map
        from slamsteer.sim.town import Route
        from slamsteer.sim.vehicle import VehicleParams

        self.path = Path(map_path)
        mesh_path(self.path)  # a map without dense geometry says how to make it, before work
        self.map = load_map(self.path)
        mesh = load_mesh(self.path)
        self.frame = ground_frame(self.map, mesh.camera_height_m)
        self.backdrop_rgb, self.backdrop_K = mesh.backdrop_rgb, mesh.backdrop_K
        self.positions = self.frame.to_ground(mesh.positions).astype(np.float32)
        self.colors = mesh.colors
        self.triangles = mesh.triangles
        self.ground = load_ground_texture(self.path) if ground_texture else None
        self.render_mesh = (self.positions, self.colors, self.triangles)
        g = self.ground
        if ground_decimated and g is not None and g.replaced is not None:
            if len(g.replaced) != len(self.triangles):
                raise UserError(
                    f"{self.path}: dense/ground.npz belongs to another mesh; make it again with: "
                    f"slamsteer densify {self.path} --ground-only"
                )
            self.render_mesh = (
                np.concatenate([self.positions, self.frame.to_ground(g.ground_positions)]).astype(
                    np.float32
                ),
                np.concatenate([self.colors, g.ground_colors]).astype(np.float32),
                np.concatenate(
                    [self.triangles[~g.replaced], g.ground_triangles + len(self.positions)]
                ).astype(np.int32),
            )
        far = load_far_views(self.path) if far_views else None
        self.far_views = (
            None
            if far is None
            else (far.images, self.frame.ground_from_map @ far.map_from_cam, far.K)
        )
        self.tex_from_ground = (
            None
            if self.ground is None
            else self.ground.tex_from_map @ np.linalg.inv(self.frame.ground_from_map)
        )
        self.range_m = range_m
        self.lod_m = lod_m
        self.config = corridor_config or CorridorConfig()
        cfg = self.config
        vehicles = {n: self.frame.vehicle_poses(r.world_from_cam) for n, r in self.map.runs.items()}
        ok = {
            n: np.asarray(self.map.runs[n].status) != "lost" for n in vehicles
        }  # lost frames have no pose worth a lane
        ref = vehicles[self.map.reference_run][ok[self.map.reference_run]]
        from slamsteer.paths import ArcPath

        path = ArcPath.from_xy(ref[:, :2, 3])
        closed = bool(np.linalg.norm(path.xy[-1] - path.xy[0]) < cfg.closed_gap_m)
        length = path.length
        if closed:  # drop the tail that overlaps the start (the lap's closing step)
            length -= float(np.linalg.norm(path.xy[-1] - path.xy[0]))
        s = np.arange(0.0, length, cfg.step_m)
        pts = path.at(s)
        self.route = Route(pts, closed, np.zeros(len(pts), bool), nodes=[])
        self.ground_z = ground_z = np.interp(s, path.s, ref[:, 2, 3])
        self.tilt = _tilts(ref[:, :3, :3])[np.searchsorted(path.s, s).clip(0, len(ref) - 1)]
        self.params = VehicleParams()
        left, right = band_from_runs(
            self.route, [v[ok[n]][:, :2, 3] for n, v in vehicles.items()], cfg, self.params.width
        )
        road = road_raster(self.positions, self.route, cfg, ground_z, self.colors)
        if cfg.lane_from_road:
            lane_left, lane_right, valid = lane_from_road(*road_edges(self.route, road, cfg), cfg)
            left = np.where(valid, np.maximum(left, lane_left), left)
            right = np.where(valid, np.maximum(right, lane_right), right)
        self.corridor = Corridor(self.route, left, right, road, cfg)
        self.vehicles = vehicles

    # -- the World interface --------------------------------------------------------------
    @property
    def name(self) -> str:
        return f"map:{self.path.name}"

    @property
    def lane_width(self) -> float:
        return self.corridor.lane_width

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        p = self.route.points
        return (
            float(p[:, 0].min()),
            float(p[:, 1].min()),
            float(p[:, 0].max()),
            float(p[:, 1].max()),
        )

    def footprints(self, x, y, yaw, route=None, length=4.5, width=1.9, nx=9, ny=5):
        """See :meth:`Corridor.footprints`."""
        return self.corridor.footprints(x, y, yaw, route, length, width, nx, ny)

    def footprint(self, x, y, yaw, route=None, length=4.5, width=1.9, nx=9, ny=5):
        """One box: a :class:`slamsteer.sim.town.Footprint`."""
        from slamsteer.sim.town import Footprint

        own, other, off = self.footprints([x], [y], [yaw], route, length, width, nx, ny)
        return Footprint(bool(own[0]), float(other[0]), float(off[0]))

    def make_renderer(self, size: int, K: np.ndarray):
        """A :class:`~slamsteer.replay.render.MeshRenderer` of the mesh (``size``, ``K`` are the
        camera's; the renderer takes them per call)."""
        from slamsteer.replay.render import MeshRenderer

        return MeshRenderer(
            *self.render_mesh,
            range_m=self.range_m,
            backdrop=(self.backdrop_rgb, self.backdrop_K, self.far_views),
            height_at=self.height_at,
            tilt_at=self.tilt_at,
            lod_m=self.lod_m,
            ground=None if self.ground is None else (self.ground, self.tex_from_ground),
        )

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """(M,) road height (m, ground frame) at positions (M, 2): the reference run's rear-axle
        height at the nearest corridor sample."""
        i, _, _ = self.route._nearest(np.asarray(xy, np.float64).reshape(-1, 2))
        return self.ground_z[i]

    def tilt_at(self, xy: np.ndarray) -> np.ndarray:
        """(M, 3, 3) rotations (ground frame) taking a level car to the reference run's attitude
        at the nearest corridor sample to positions (M, 2): its roll and pitch (the road's slope,
        the recorded car's lean), yaw left out."""
        i, _, _ = self.route._nearest(np.asarray(xy, np.float64).reshape(-1, 2))
        return self.tilt[i]

    def episodes(self, config):
        """The episodes of a :class:`slamsteer.drive.config.DriveConfig` on the corridor."""
        from slamsteer.replay.episodes import corridor_episodes

        return corridor_episodes(self, config)

    def draw_lanes(self, ax) -> None:
        """The corridor's band edges and centre on a matplotlib axis."""
        r = self.route
        n = np.stack([-np.sin(r.heading), np.cos(r.heading)], axis=1)
        for half, sign in ((self.corridor.left_m, 1), (self.corridor.right_m, -1)):
            e = r.points + sign * half[:, None] * n
            ax.plot(e[:, 0], e[:, 1], color="0.35", lw=0.8)
        ax.plot(r.points[:, 0], r.points[:, 1], color="0.75", lw=0.6, ls="--")


def open_world(path_or_name: str | os.PathLike):
    """A :class:`ReplayWorld` of a map folder; UserError when it is not a map."""
    path = Path(path_or_name)
    if not (path / "map.json").is_file():
        raise UserError(f"--world {path}: not a map folder (no map.json)")
    return ReplayWorld(path)
