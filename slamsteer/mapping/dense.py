"""Dense geometry of a map: stereo depth of every run's keyframes fused into one coloured mesh.

For each keyframe of each run (DESIGN.md section 5 map, the run's images and ``calib.txt``):

1. the left and right images, downscaled by ``DenseConfig.scale`` (``cv2.INTER_AREA``), give a
   disparity by OpenCV's semi-global matching (:func:`stereo_depth`), hence a depth
   ``z = fx * baseline / disparity`` (metres along the camera's z axis);
2. where stereo finds nothing (the textureless road), the pixel's ray is cut with the keyframe's
   fitted road plane (:func:`slamsteer.mapping.posegraph.ground_observations`, the planes of the
   pose graph's road factors; the run's median plane where a keyframe has none) up to
   ``road_max_m`` (:func:`road_depth`);
3. the depth and the left colours are integrated into Open3D's tensor ``VoxelBlockGrid`` (TSDF,
   weight, colour) along the keyframe's optimised pose ``map_from_cam``.

After the mesh (``DenseConfig.ground_texture``, ``far_views``): the ground's top-down texture
``dense/ground.npz`` (:func:`build_ground_texture`: every keyframe's full-size left image
projected onto the mesh's ground, unoccluded, the nearest views weighted most; and the ground's
triangles decimated, :func:`decimate_ground`) and the reference run's keyframe images, small,
``dense/far.npz`` (:func:`far_views`), which the replay draws the ground and the holes from.
``slamsteer densify MAP --ground-only`` makes just these two for a densified map.

The runs of a map fill each other's holes: one grid for all of them. Marching cubes then gives
a mesh in the MAP frame (the first left camera of the base run, OpenCV axes, metres), its
vertices and triangles sorted (:func:`canonical_order`: the same mesh is the same file), written
as ``<map>/dense/mesh.ply`` (float32 positions, RGB colours in [0, 1]) with ``dense.json``
(timings, counts, memory) and ``config.yaml``.

Resumable per run: after each run the grid is saved as ``dense/state/grid-<k>.npz`` (``k`` runs
integrated, map order; written to a temp name and renamed), so an interrupted ``slamsteer
densify`` starts after the last run it finished, if the config and runs are unchanged
(``dense/state/identity.json``); the state is removed once the mesh is written. Every output
is atomic. Mapping never imports the simulator:
only the map and the runs' images and calibration are read here.

Cost of a 1 km run (one town1 lap, 863 keyframes: run_000 of the 3-lap map alone; ``/usr/bin/
time slamsteer densify MAP``, main's code and this one side by side, load 18-19, nice 10, the
same files to the byte): 104 s of CPU in all (user 96.1, system 7.9; ``dense.json``'s
``cpu_seconds``: fusion 48.1, of which about 11 the keyframes' road planes, marching cubes 4.2,
the ground texture 24.1, its decimation 18.3, the far views 7.0), so under 3 minutes on 2
cores whenever it gets one of them; the wall time there was 12 min 22 s (the process got 14 %
of a core). Memory: the mesh 902,786 vertices and 1,575,690 triangles, 67 MiB (float32
positions, colours and normals, int32 indices), the grid 39,928 blocks, 234 MiB; the process
peaks at 2.2 GB (the texture's rasters over the map's 272 x 335 m box at 8 cm: 14.2 M texels,
the colour sums alone 341 MB in float64).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import Field

from slamsteer.camera import scale_intrinsics
from slamsteer.config import StageConfig
from slamsteer.errors import UserError
from slamsteer.io.atomic import atomic_open, write_json

#: Where a map keeps its dense geometry, and the mesh's file name there.
DENSE_DIR = "dense"
MESH_FILE = "mesh.ply"
#: The road planes of the fused keyframes and the backdrop colours (see :func:`densify`).
ROAD_FILE = "road.npz"
#: The ground's top-down colour raster (:func:`build_ground_texture`).
GROUND_FILE = "ground.npz"
#: The reference run's keyframe images, small, for what the mesh leaves out (:func:`far_views`).
FAR_FILE = "far.npz"


class DenseConfig(StageConfig):
    """Settings of ``slamsteer densify``.

    Stereo (at ``scale`` of the recorded size): ``num_disparities`` (multiple of 16, pixels at
    that scale) and ``block_size`` of OpenCV's SGBM, its uniqueness and speckle filters;
    disparities under ``min_disparity_px`` are dropped. Road fill: pixels without stereo whose
    ray meets the keyframe's road plane nearer than ``road_max_m`` take that depth. Fusion:
    ``voxel_m`` voxels in blocks of ``block_resolution``^3, truncation ``trunc_voxels`` voxels,
    depths beyond ``depth_max_m`` ignored, every ``keyframe_stride``-th keyframe; the mesh keeps
    surfaces of a weight MORE than ``min_weight`` (Open3D's test is strict: the default 1.0
    drops what a single keyframe saw; 0.5 keeps it). A real street (KITTI) wants more range
    than the town: :data:`REAL_STREET` (``eval/bench_replay.py --parts real``).

    Ground texture (:func:`build_ground_texture`, ``ground_texture``): the ground's colour as a
    top-down raster of ``texture_m`` texels, each texel the mean of the full-size left images
    that see it unoccluded within ``texture_max_m`` (weights ``depth ** -texture_power``: the
    nearest views, the sharpest, dominate), occluded when the mesh cuts the ray more than
    ``texture_occlusion_m`` before the texel. The fused mesh's vertex colours lose the lane
    markings (a colour per 0.2 m voxel, smeared along the grazing rays); the replay draws the
    ground from this raster instead. Far views (:func:`far_views`, ``far_views``): the reference
    run's keyframe images at ``far_size`` x ``far_size``, from which the replay paints the pixels
    the mesh leaves out (the sky, the scene beyond ``depth_max_m``) as seen from the nearest
    keyframe. ``ground_keep``: the textured ground's triangles are drawn from a quadric
    decimation to this share of them (:func:`decimate_ground`; 1: the fused triangles)."""

    scale: float = Field(0.5, gt=0.0, le=1.0)
    num_disparities: int = Field(64, ge=16, multiple_of=16)
    block_size: int = Field(5, ge=3)
    uniqueness_ratio: int = Field(10, ge=0)
    speckle_window: int = Field(50, ge=0)
    speckle_range: int = Field(2, ge=0)
    min_disparity_px: float = Field(1.0, gt=0.0)
    road_fill: bool = True
    road_max_m: float = Field(15.0, gt=0.0)
    voxel_m: float = Field(0.2, gt=0.0)
    block_resolution: int = Field(8, ge=4)
    trunc_voxels: float = Field(4.0, gt=1.0)
    depth_max_m: float = Field(15.0, gt=0.0)
    keyframe_stride: int = Field(1, ge=1)
    min_weight: float = Field(1.0, ge=0.0)
    block_count: int = Field(50_000, ge=1000, description="initial hash map capacity (grows)")
    ground_texture: bool = True
    texture_m: float = Field(0.08, gt=0.0)
    texture_max_m: float = Field(12.0, gt=0.0)
    texture_power: float = Field(3.0, ge=0.0)
    texture_occlusion_m: float = Field(0.5, ge=0.0)
    far_views: bool = True
    far_size: int = Field(128, ge=16)
    ground_keep: float = Field(0.15, gt=0.0, le=1.0)


#: DenseConfig overrides for a real street like the KITTI excerpt (buildings and trees 15-30 m
#: away, a single pass): 30 m of depth, 25 m of road fill, surfaces seen once kept. On the
#: excerpt's map the replay at the recorded poses has 36 % holes instead of 64 % and a PSNR of
#: 16.3 dB instead of 14.4 against the recorded frames (128x128 observations, all 51 frames;
#: ``python -m eval.bench_replay --parts real``, the defaults' map densified apart).
REAL_STREET = {"depth_max_m": 30.0, "road_max_m": 25.0, "min_weight": 0.5}


@dataclass
class DenseReport:
    """What :func:`densify` did: the mesh path, runs integrated now and resumed from disk,
    keyframes fused, seconds per run, the mesh's counts and bytes, the grid's blocks and bytes.
    ``seconds``: wall time of each run and step; ``cpu_seconds``: this process's CPU time (all
    threads, user + system) of each (on a shared machine the wall time is mostly waiting)."""

    mesh: Path
    runs_done: list[str]
    runs_resumed: list[str]
    keyframes: int
    seconds: dict[str, float] = field(default_factory=dict)
    cpu_seconds: dict[str, float] = field(default_factory=dict)
    vertices: int = 0
    triangles: int = 0
    mesh_bytes: int = 0
    blocks: int = 0
    grid_bytes: int = 0
    road_fill_share: float = 0.0
    texture_texels: int = 0

    def as_dict(self) -> dict:
        return {
            "mesh": str(self.mesh),
            "runs_done": self.runs_done,
            "runs_resumed": self.runs_resumed,
            "keyframes": self.keyframes,
            "seconds": self.seconds,
            "cpu_seconds": self.cpu_seconds,
            "vertices": self.vertices,
            "triangles": self.triangles,
            "mesh_bytes": self.mesh_bytes,
            "blocks": self.blocks,
            "grid_bytes": self.grid_bytes,
            "road_fill_share": self.road_fill_share,
            "texture_texels": self.texture_texels,
        }


# ------------------------------------------------------------------------------- depth


def make_matcher(config: DenseConfig):
    """The OpenCV ``StereoSGBM`` of ``config`` (grey images)."""
    import cv2

    b = config.block_size
    return cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=config.num_disparities,
        blockSize=b,
        P1=8 * b * b,
        P2=32 * b * b,
        disp12MaxDiff=1,
        uniquenessRatio=config.uniqueness_ratio,
        speckleWindowSize=config.speckle_window,
        speckleRange=config.speckle_range,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )


def stereo_depth(
    left_gray: np.ndarray, right_gray: np.ndarray, fx: float, baseline: float, matcher, config
) -> np.ndarray:
    """(H, W) float32 depth (m, camera z) of a rectified grey pair (H, W) uint8 from the SGBM
    ``matcher``; 0 where there is no disparity of at least ``config.min_disparity_px``."""
    disparity = matcher.compute(left_gray, right_gray).astype(np.float32) / 16.0
    ok = disparity >= config.min_disparity_px
    depth = np.zeros(disparity.shape, np.float32)
    depth[ok] = fx * baseline / disparity[ok]
    return depth


def road_depth(
    normal_cam: np.ndarray, height_m: float, K: np.ndarray, shape: tuple[int, int], max_m: float
) -> np.ndarray:
    """(H, W) float32 depth (m, camera z) where each pixel's ray meets the road plane
    ``normal_cam . x + height_m = 0`` (camera frame, normal up) in front of the camera and
    nearer than ``max_m`` (depth z); 0 elsewhere (above the horizon, too far)."""
    rx, ry = _pixel_rays(np.asarray(K, np.float64), tuple(shape))
    n = np.asarray(normal_cam, np.float64)
    denom = n[0] * rx + n[1] * ry + n[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = -height_m / denom
    ok = (denom < 0) & (z > 0) & (z < max_m)
    return np.where(ok, z, 0.0).astype(np.float32)


_RAYS: dict = {}


def _pixel_rays(K: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) float64 ``x/z`` and ``y/z`` of the pixels' rays of intrinsics ``K``, kept for the
    last (K, shape) asked (every keyframe of a run has the same)."""
    key = (K.tobytes(), shape)
    if key not in _RAYS:
        h, w = shape
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        _RAYS.clear()
        _RAYS[key] = ((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1])
    return _RAYS[key]


def keyframe_road_planes(keyframes, ground_config) -> tuple[np.ndarray, np.ndarray]:
    """Per keyframe (K,): the road plane in its camera frame, ``normals`` (K, 3) (up) and
    ``heights`` (K,) m, from :func:`slamsteer.mapping.posegraph.ground_observations` (the planes
    the pose graph's road factors use); the run's median plane where a keyframe has none (the
    camera is fixed to the car). UserError when the run has no road plane at all."""
    from slamsteer.mapping.posegraph import ground_observations

    config = ground_config.model_copy(update={"enabled": True})
    observations = {o.keyframe_id: o for o in ground_observations(keyframes, config)}
    if not observations:
        raise UserError("no road plane found in any keyframe; densify with road_fill: false")
    median_n = np.median([o.normal_cam for o in observations.values()], axis=0)
    median_n /= np.linalg.norm(median_n)
    median_h = float(np.median([o.height_m for o in observations.values()]))
    normals = np.empty((len(keyframes), 3))
    heights = np.empty(len(keyframes))
    for i, kf in enumerate(keyframes):
        o = observations.get(int(kf.id))
        normals[i], heights[i] = (o.normal_cam, o.height_m) if o else (median_n, median_h)
    return normals, heights


# ------------------------------------------------------------------------------ fusion


def _identity(m, config: DenseConfig) -> dict:
    runs = []
    for name, run in m.runs.items():
        poses = np.ascontiguousarray(run.world_from_cam, np.float64)
        runs.append(
            {"name": name, "path": str(run.path), "poses": hashlib.sha1(poses).hexdigest()[:16]}
        )
    return {"config": config.model_dump(mode="json"), "runs": runs}


def _new_grid(config: DenseConfig):
    import open3d as o3d
    import open3d.core as o3c

    return o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.uint16, o3c.uint16),
        attr_channels=((1), (1), (3)),
        voxel_size=config.voxel_m,
        block_resolution=config.block_resolution,
        block_count=config.block_count,
        device=o3c.Device("CPU:0"),
    )


def _bytes_per_block(config: DenseConfig) -> int:
    return config.block_resolution**3 * (4 + 2 + 3 * 2)  # tsdf f32, weight u16, colour 3 x u16


def _save_grid(grid, path: Path) -> None:
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.npz")
    try:
        grid.save(str(tmp))
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _state(dense: Path, identity: dict) -> tuple[int, Path | None]:
    """(runs already integrated, their grid file) from ``dense/state``; (0, None) when there is
    no state or it belongs to another config or other runs (the state is then cleared)."""
    state = dense / "state"
    ident = state / "identity.json"
    if ident.is_file():
        try:
            same = json.loads(ident.read_text()) == identity
        except (OSError, json.JSONDecodeError):
            same = False
        if same:
            grids = sorted(state.glob("grid-*.npz"), key=lambda p: int(p.stem.split("-")[1]))
            grids = [g for g in grids if (state / f"side-{g.stem.split('-')[1]}.npz").is_file()]
            if grids:
                return int(grids[-1].stem.split("-")[1]), grids[-1]
            return 0, None
    shutil.rmtree(state, ignore_errors=True)
    state.mkdir(parents=True, exist_ok=True)
    write_json(ident, identity)
    return 0, None


def map_ground_config(map_path: Path):
    """The road-plane settings (``MapConfig.graph.ground``) the map at ``map_path`` was built
    with (its ``config.yaml``; the defaults without one)."""
    from slamsteer.mapping.config import MapConfig

    cfg_path = Path(map_path) / "config.yaml"
    return (MapConfig.load(cfg_path) if cfg_path.is_file() else MapConfig()).graph.ground


def run_keyframes(run, config: DenseConfig, ground_config) -> dict:
    """The keyframes of one map run that densify fuses (every ``keyframe_stride``-th) and their
    road planes: ``keyframes`` (list), ``frame_index`` (K,) int64, ``normals`` (K, 3) and
    ``heights`` (K,) m (camera frame, :func:`keyframe_road_planes`)."""
    keyframes = run.keyframes[:: config.keyframe_stride]
    normals, heights = keyframe_road_planes(keyframes, ground_config)
    return {
        "keyframes": keyframes,
        "frame_index": np.array([kf.frame_index for kf in keyframes], np.int64),
        "normals": normals,
        "heights": heights,
    }


def keyframe_depths(run, calib, config: DenseConfig, planes: dict, sums: dict, progress=None):
    """The per-keyframe work of fusion that needs no grid (a fleet task can run it): yields,
    for each keyframe of ``planes`` (:func:`run_keyframes`) in order, ``(depth (H, W) float32 m
    camera z, stereo then road fill, colour (H, W, 3) uint8 left image, cam_from_map (4, 4))``
    at ``config.scale``. Adds to ``sums``: ``stereo_px``, ``road_px`` and the per-row colour
    sums ``backdrop_sum`` (H, 3) and counts ``backdrop_count`` (H,) of the pixels left out of
    the grid (no depth or beyond ``depth_max_m``: the sky and the far scene)."""
    import cv2

    from slamsteer.io.sequence import open_sequence

    seq = open_sequence(run.path, run.layout or None)
    size = (round(calib.width * config.scale), round(calib.height * config.scale))
    sums.setdefault("backdrop_sum", np.zeros((size[1], 3)))
    sums.setdefault("backdrop_count", np.zeros(size[1]))
    sums.setdefault("stereo_px", 0)
    sums.setdefault("road_px", 0)
    K = scale_intrinsics(calib.K, config.scale, config.scale)
    matcher = make_matcher(config)
    normals, heights = planes["normals"], planes["heights"]
    for i, kf in enumerate(planes["keyframes"]):
        frame = seq[int(kf.frame_index)]
        left, right = frame.left, frame.right
        if config.scale != 1.0:
            left = cv2.resize(left, size, interpolation=cv2.INTER_AREA)
            right = cv2.resize(right, size, interpolation=cv2.INTER_AREA)
        gray_l = left if left.ndim == 2 else cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
        gray_r = right if right.ndim == 2 else cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
        depth = stereo_depth(gray_l, gray_r, K[0, 0], calib.baseline, matcher, config)
        sums["stereo_px"] += int(np.count_nonzero(depth))
        if config.road_fill:
            road = road_depth(normals[i], heights[i], K, depth.shape, config.road_max_m)
            fill = (depth == 0) & (road > 0)
            depth[fill] = road[fill]
            sums["road_px"] += int(np.count_nonzero(fill))
        colour = left if left.ndim == 3 else np.repeat(left[..., None], 3, axis=2)
        unfused = (depth == 0) | (depth > config.depth_max_m)
        sums["backdrop_sum"] += np.einsum("hw,hwc->hc", unfused, colour.astype(np.float64))
        sums["backdrop_count"] += unfused.sum(1)
        cam_from_map = np.linalg.inv(run.world_from_cam[int(kf.frame_index)])
        yield depth, colour, cam_from_map
        if progress:
            progress(i + 1, len(planes["keyframes"]))


def integrate_keyframe(grid, depth, colour, cam_from_map, K, config: DenseConfig) -> None:
    """Integrate one keyframe (:func:`keyframe_depths`' depth, colour and pose; ``K`` (3, 3)
    at ``config.scale``) into the TSDF ``grid`` (Open3D tensor VoxelBlockGrid)."""
    import open3d as o3d
    import open3d.core as o3c

    intrinsic = o3c.Tensor(K, o3c.float64)
    trunc = config.trunc_voxels
    depth_im = o3d.t.geometry.Image(o3c.Tensor(depth))
    colour_im = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(colour, np.float32) / 255))
    extrinsic = o3c.Tensor(cam_from_map, o3c.float64)
    blocks = grid.compute_unique_block_coordinates(
        depth_im, intrinsic, extrinsic, 1.0, config.depth_max_m, trunc
    )
    grid.integrate(
        blocks, depth_im, colour_im, intrinsic, extrinsic, 1.0, config.depth_max_m, trunc
    )


def _counts(planes: dict, sums: dict) -> dict:
    return {
        "keyframes": len(planes["frame_index"]),
        "stereo_px": sums.get("stereo_px", 0),
        "road_px": sums.get("road_px", 0),
        "backdrop_sum": sums["backdrop_sum"],
        "backdrop_count": sums["backdrop_count"],
        "frame_index": planes["frame_index"],
        "normals": planes["normals"],
        "heights": planes["heights"],
    }


def integrate_run(grid, run, calib, config: DenseConfig, ground_config, progress=None) -> dict:
    """Fuse the keyframes of one map run (:class:`slamsteer.mapping.store.RunMap`) into
    ``grid`` along their optimised poses (map_from_cam): :func:`keyframe_depths` then
    :func:`integrate_keyframe`, one keyframe at a time. Returns counts (keyframes, pixels of
    stereo, pixels of road fill), the per-row colour sums ``backdrop_sum`` (H, 3) and counts
    ``backdrop_count`` (H,) of the pixels left out of the grid, and the road plane of every
    fused keyframe (``frame_index`` (K,), ``normals`` (K, 3), ``heights`` (K,), camera frame)."""
    K = scale_intrinsics(calib.K, config.scale, config.scale)
    planes = run_keyframes(run, config, ground_config)
    sums: dict = {}
    for depth, colour, cam_from_map in keyframe_depths(run, calib, config, planes, sums, progress):
        integrate_keyframe(grid, depth, colour, cam_from_map, K, config)
    return _counts(planes, sums)


#: A run's depth part (:func:`write_depth_part`): the keyframes' depths, colours and poses.
PART_DEPTH, PART_COLOUR, PART_SIDE = "depth.npy", "colour.npy", "side.npz"


def write_depth_part(run, calib, config: DenseConfig, ground_config, part: Path) -> dict:
    """The grid-free half of :func:`integrate_run` for one run, written into the folder
    ``part``: ``depth.npy`` (K, H, W) float32, ``colour.npy`` (K, H, W, 3) (the images' dtype,
    uint8; written one
    keyframe at a time, memory-mapped) and ``side.npz`` (``cam_from_map`` (K, 4, 4), the
    counts, backdrop sums and road planes). Returns the small counts."""
    planes = run_keyframes(run, config, ground_config)
    h, w = round(calib.height * config.scale), round(calib.width * config.scale)
    k = len(planes["keyframes"])
    part.mkdir(parents=True, exist_ok=True)
    depth = np.lib.format.open_memmap(part / PART_DEPTH, "w+", np.float32, (k, h, w))
    colour = None  # its dtype is the images' (uint8)
    poses = np.zeros((k, 4, 4))
    sums: dict = {}
    for i, (d, c, pose) in enumerate(keyframe_depths(run, calib, config, planes, sums)):
        if colour is None:
            colour = np.lib.format.open_memmap(part / PART_COLOUR, "w+", c.dtype, (k, *c.shape))
        depth[i], colour[i], poses[i] = d, c, pose
    depth.flush()
    colour.flush()
    del depth, colour
    counts = _counts(planes, sums)
    with atomic_open(part / PART_SIDE, "wb") as handle:
        np.savez(handle, cam_from_map=poses, **{a: np.asarray(b) for a, b in counts.items()})
    return {"keyframes": k, "stereo_px": counts["stereo_px"], "road_px": counts["road_px"]}


def integrate_part(grid, part: Path, calib, config: DenseConfig, progress=None) -> dict:
    """The in-order half: integrate a run's depth part (:func:`write_depth_part`) into
    ``grid``, one keyframe at a time (memory-mapped); returns :func:`integrate_run`'s dict."""
    side = dict(np.load(part / PART_SIDE))
    depth = np.load(part / PART_DEPTH, mmap_mode="r")
    colour = np.load(part / PART_COLOUR, mmap_mode="r")
    K = scale_intrinsics(calib.K, config.scale, config.scale)
    for i, pose in enumerate(side["cam_from_map"]):
        integrate_keyframe(grid, np.array(depth[i]), np.array(colour[i]), pose, K, config)
        if progress:
            progress(i + 1, len(side["cam_from_map"]))
    counts = {key: side[key] for key in side if key != "cam_from_map"}
    for key in ("keyframes", "stereo_px", "road_px"):
        counts[key] = int(counts[key])
    return counts


def canonical_order(mesh):
    """``mesh`` (Open3D tensor TriangleMesh: vertex positions, colors, normals; triangle
    indices) with its vertices sorted by position, colour, normal and its triangles sorted
    (each rotated to start at its smallest vertex, orientation kept): the same mesh in an order
    that does not depend on Open3D's parallel hash map, which differs from one integration to
    the next, so that equal meshes are equal files."""
    import open3d as o3d
    import open3d.core as o3c

    keys = [k for k in ("positions", "colors", "normals") if k in mesh.vertex]
    attrs = {k: mesh.vertex[k].numpy() for k in keys}
    if not len(attrs["positions"]) or "indices" not in mesh.triangle:
        return mesh
    order = np.lexsort(np.concatenate([attrs[k] for k in keys], axis=1).T[::-1])
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    tri = rank[mesh.triangle.indices.numpy()]
    first = np.argmin(tri, axis=1)
    tri = tri[np.arange(len(tri))[:, None], (first[:, None] + np.arange(3)) % 3]
    tri = tri[np.lexsort(tri.T[::-1])]
    out = o3d.t.geometry.TriangleMesh()
    for k in keys:
        out.vertex[k] = o3c.Tensor(np.ascontiguousarray(attrs[k][order]))
    out.triangle.indices = o3c.Tensor(np.ascontiguousarray(tri))
    return out


def densify(
    map_path: str | os.PathLike,
    config: DenseConfig | None = None,
    progress: bool = False,
    stop_after: int | None = None,
    parts: dict[str, Path] | None = None,
) -> DenseReport:
    """Fuse every run of the map at ``map_path`` into ``<map>/dense/mesh.ply`` (see the module
    docstring); resumes after the runs a previous call finished. ``stop_after``: integrate at
    most this many runs now and return without a mesh (an interruption, for tests).
    ``parts``: run name -> its depth part (:func:`write_depth_part`, made by a fleet task with
    the same config): those runs are integrated from it (:func:`integrate_part`), in map order,
    the same mesh as without."""
    import open3d as o3d

    from slamsteer.mapping.store import load_map

    config = config or DenseConfig()
    map_path = Path(map_path)
    m = load_map(map_path)
    ground = map_ground_config(map_path)
    dense = map_path / DENSE_DIR
    dense.mkdir(exist_ok=True)
    done, grid_file = _state(dense, _identity(m, config))
    if grid_file is not None:
        grid = o3d.t.geometry.VoxelBlockGrid.load(str(grid_file))
    else:
        grid = _new_grid(config)
    names = list(m.runs)
    report = DenseReport(dense / MESH_FILE, [], names[:done], 0)
    side: dict[str, np.ndarray] = {}
    if done:
        side = dict(np.load(dense / "state" / f"side-{done}.npz"))
    stereo_px = int(side.get("stereo_px", 0))
    road_px = int(side.get("road_px", 0))
    for k, name in enumerate(names[done:], start=done):
        if stop_after is not None and len(report.runs_done) >= stop_after:
            return report
        t0, c0 = time.perf_counter(), time.process_time()
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(desc=f"densify {name}", unit="kf", dynamic_ncols=True)

        def tick(i: int, total: int, bar=bar) -> None:
            bar.total = total
            bar.n = i
            bar.refresh()

        if parts and name in parts:
            counts = integrate_part(
                grid, Path(parts[name]), m.calib, config, tick if bar is not None else None
            )
        else:
            counts = integrate_run(
                grid, m.runs[name], m.calib, config, ground, tick if bar is not None else None
            )
        if bar is not None:
            bar.close()
        report.runs_done.append(name)
        report.keyframes += counts["keyframes"]
        stereo_px += counts["stereo_px"]
        road_px += counts["road_px"]
        side["backdrop_sum"] = side.get("backdrop_sum", 0) + counts["backdrop_sum"]
        side["backdrop_count"] = side.get("backdrop_count", 0) + counts["backdrop_count"]
        for key in ("frame_index", "normals", "heights"):
            side[f"{name}/{key}"] = counts[key]
        side["stereo_px"], side["road_px"] = np.int64(stereo_px), np.int64(road_px)
        state = dense / "state"
        with atomic_open(state / f"side-{k + 1}.npz", "wb") as handle:
            np.savez(handle, **side)
        _save_grid(grid, state / f"grid-{k + 1}.npz")  # last: it marks the run as done
        for old in [*state.glob("grid-*.npz"), *state.glob("side-*.npz")]:
            if old.stem.split("-")[1] != str(k + 1):
                old.unlink()
        report.seconds[name] = time.perf_counter() - t0
        report.cpu_seconds[name] = time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    mesh = canonical_order(grid.extract_triangle_mesh(weight_threshold=config.min_weight))
    report.seconds["extract"] = time.perf_counter() - t0
    report.cpu_seconds["extract"] = time.process_time() - c0
    positions = mesh.vertex.positions.numpy()
    report.vertices = len(positions)
    report.triangles = len(mesh.triangle.indices) if "indices" in mesh.triangle else 0
    if report.triangles == 0:
        raise UserError(f"{map_path}: the fused mesh is empty (no stereo depth in any keyframe)")
    report.mesh_bytes = int(
        sum(mesh.vertex[k].numpy().nbytes for k in ("positions", "colors", "normals"))
        + mesh.triangle.indices.numpy().nbytes
    )
    report.blocks = int(grid.hashmap().size())
    report.grid_bytes = report.blocks * _bytes_per_block(config)
    total_px = stereo_px + road_px
    report.road_fill_share = road_px / total_px if total_px else 0.0
    count = np.maximum(side["backdrop_count"], 1)[:, None]
    road = {k: v for k, v in side.items() if "/" in k}
    with atomic_open(dense / ROAD_FILE, "wb") as handle:
        np.savez(
            handle,
            backdrop_rgb=(side["backdrop_sum"] / count).astype(np.float32),
            backdrop_K=scale_intrinsics(m.calib.K, config.scale, config.scale),
            **road,
        )
    if config.ground_texture:
        t0, c0 = time.perf_counter(), time.process_time()
        colors = mesh.vertex.colors.numpy() if "colors" in mesh.vertex else np.zeros_like(positions)
        texture = build_ground_texture(
            m,
            positions,
            colors,
            mesh.triangle.indices.numpy(),
            config,
            progress=progress,
            timings=(report.seconds, report.cpu_seconds),
        )
        write_ground_texture(map_path, texture)
        report.seconds["ground_texture"] = time.perf_counter() - t0
        report.cpu_seconds["ground_texture"] = time.process_time() - c0
        report.texture_texels = int(np.count_nonzero(texture.rgba[..., 3]))
    else:
        (dense / GROUND_FILE).unlink(missing_ok=True)
    t0, c0 = time.perf_counter(), time.process_time()
    if config.far_views:
        write_far_views(map_path, far_views(m, config))
    else:
        (dense / FAR_FILE).unlink(missing_ok=True)
    report.seconds["far_views"] = time.perf_counter() - t0
    report.cpu_seconds["far_views"] = time.process_time() - c0
    config.save(dense / "config.yaml")
    write_json(dense / "dense.json", report.as_dict())
    tmp = dense / f".mesh.tmp-{os.getpid()}.ply"  # last: the mesh marks a finished densify
    try:
        o3d.t.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False)
        with open(tmp, "rb") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp, report.mesh)
    finally:
        if tmp.exists():
            tmp.unlink()
    shutil.rmtree(dense / "state", ignore_errors=True)  # the grid is only kept to resume
    return report


# ---------------------------------------------------------------------------- ground texture


#: A vertex is on the ground (textured) when its normal is within this angle (deg) of the
#: texture's up and it lies within ``GROUND_BAND_M`` of the texture's height there.
GROUND_NORMAL_DEG = 45.0
GROUND_BAND_M = 0.15


def vertex_normals(positions: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(V, 3) unit area-weighted vertex normals of a mesh (zero for unused vertices)."""
    p = np.asarray(positions, np.float64)
    tri = np.asarray(triangles, np.int64)
    face = np.cross(p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]])
    idx = tri.ravel()
    out = np.stack(
        [np.bincount(idx, np.repeat(face[:, c], 3), minlength=len(p)) for c in range(3)], 1
    )
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return out / np.maximum(norm, 1e-12)


def ground_weights(positions, triangles, texture, tex_from_world: np.ndarray) -> np.ndarray:
    """(V,) float32 1 for the vertices the ground texture draws (normal within
    :data:`GROUND_NORMAL_DEG` of its up, within :data:`GROUND_BAND_M` of its height, on a texel
    it has a colour for), else 0. ``texture``: a :class:`GroundTexture`;
    ``tex_from_world`` (4, 4) from the vertices' frame to its TEX frame."""
    T = np.asarray(tex_from_world, np.float64)
    p = np.asarray(positions, np.float64) @ T[:3, :3].T + T[:3, 3]
    n = vertex_normals(positions, triangles) @ T[:3, :3].T
    rows, cols = texture.height.shape
    i = np.floor(p[:, 1] / texture.resolution_m).astype(np.int64)
    j = np.floor(p[:, 0] / texture.resolution_m).astype(np.int64)
    inside = (i >= 0) & (i < rows) & (j >= 0) & (j < cols)
    i, j = i.clip(0, rows - 1), j.clip(0, cols - 1)
    with np.errstate(invalid="ignore"):
        near = np.abs(p[:, 2] - texture.height[i, j]) < GROUND_BAND_M
    up = np.abs(n[:, 2]) > np.cos(np.radians(GROUND_NORMAL_DEG))
    return (inside & near & up & (texture.rgba[i, j, 3] > 0)).astype(np.float32)


def decimate_ground(
    positions: np.ndarray,
    colors: np.ndarray,
    triangles: np.ndarray,
    texture,
    tex_from_world: np.ndarray,
    keep: float,
):
    """The ground's triangles (every vertex textured: :func:`ground_weights`) merged by Open3D's
    quadric decimation into ``keep`` of their number, their boundary held (weight 1e4) so they
    still meet the rest of the mesh; the texture gives the ground its colour, so only its
    shape must survive. Returns (``replaced`` (T,) bool: the triangles the copy stands for,
    positions (G, 3) float32 and colours (G, 3) float32 (the nearest original vertex's) of the
    copy, its triangles (Tg, 3) int32), in the frame of ``positions``."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    tri = np.asarray(triangles, np.int64)
    weight = ground_weights(positions, tri, texture, tex_from_world)
    replaced = weight[tri].min(axis=1) > 0
    used, inverse = np.unique(tri[replaced].ravel(), return_inverse=True)
    pos = np.asarray(positions, np.float64)[used]
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(pos),
        o3d.utility.Vector3iVector(inverse.reshape(-1, 3).astype(np.int32)),
    )
    out = mesh.simplify_quadric_decimation(
        max(1, int(keep * int(replaced.sum()))), boundary_weight=1e4
    )
    gp = np.asarray(out.vertices, np.float32)
    _, near = cKDTree(pos).query(gp)
    return (
        replaced,
        gp,
        np.asarray(colors, np.float32)[used][near],
        np.asarray(out.triangles, np.int32),
    )


#: The decimated ground's fields of a :class:`GroundTexture` (None without decimation).
GROUND_MESH_KEYS = ("replaced", "ground_positions", "ground_colors", "ground_triangles")


@dataclass
class GroundTexture:
    """The ground's colour seen from above (:func:`build_ground_texture`).

    TEX frame: x, y along the plane of all runs' camera positions
    (:func:`slamsteer.paths.estimate_ground_plane`: ``e1``, ``e2``), z up along its normal,
    origin at the raster's corner; ``tex_from_map`` (4, 4) takes MAP-frame points there. Texel
    (row i, column j) covers x in [j, j + 1) * ``resolution_m``, y in [i, i + 1) *
    ``resolution_m``. ``rgba`` (H, W, 4) uint8: the colour, alpha 255 where some keyframe saw
    the texel (0: no colour, rgb 0); ``height`` (H, W) float32 metres (TEX z) of the mesh's
    lowest upward-facing surface there (NaN where the mesh has none). With ``ground_keep`` < 1
    (:func:`decimate_ground`): ``replaced`` (T,) bool, the mesh's ground triangles, and the
    decimated copy that stands for them, ``ground_positions`` (G, 3) MAP frame,
    ``ground_colors`` (G, 3), ``ground_triangles`` (Tg, 3)."""

    rgba: np.ndarray
    height: np.ndarray
    tex_from_map: np.ndarray
    resolution_m: float
    replaced: np.ndarray | None = None
    ground_positions: np.ndarray | None = None
    ground_colors: np.ndarray | None = None
    ground_triangles: np.ndarray | None = None


def _tex_frame(m, margin_m: float, resolution_m: float) -> tuple[np.ndarray, tuple[int, int]]:
    """``tex_from_map`` (4, 4) and the raster's (rows, columns): every camera position of the
    map's runs at least ``margin_m`` inside it."""
    from slamsteer.paths import estimate_ground_plane

    plane = estimate_ground_plane([r.world_from_cam for r in m.runs.values()])
    R = np.stack([plane.e1, plane.e2, plane.up])
    p = np.concatenate([r.world_from_cam[:, :3, 3] for r in m.runs.values()]) @ R.T
    lo = p[:, :2].min(axis=0) - margin_m
    hi = p[:, :2].max(axis=0) + margin_m
    out = np.eye(4)
    out[:3, :3] = R
    out[:2, 3] = -lo
    cols, rows = np.ceil((hi - lo) / resolution_m).astype(int)
    return out, (int(rows), int(cols))


def _cast(scene, rays: np.ndarray, chunk: int = 1 << 20) -> tuple[np.ndarray, np.ndarray]:
    """Open3D ray casting of ``rays`` (N, 6) float32 in chunks: (t_hit (N,), normal z (N,))."""
    import open3d.core as o3c

    t = np.empty(len(rays), np.float32)
    nz = np.empty(len(rays), np.float32)
    for i in range(0, len(rays), chunk):
        hit = scene.cast_rays(o3c.Tensor(np.ascontiguousarray(rays[i : i + chunk])))
        t[i : i + chunk] = hit["t_hit"].numpy()
        nz[i : i + chunk] = hit["primitive_normals"].numpy()[:, 2]
    return t, nz


def build_ground_texture(
    m,
    positions: np.ndarray,
    colors: np.ndarray,
    triangles: np.ndarray,
    config: DenseConfig,
    progress: bool = False,
    timings: tuple[dict, dict] | None = None,
) -> GroundTexture:
    """The :class:`GroundTexture` of a loaded map ``m`` and its fused mesh (``positions`` (V, 3)
    MAP frame, ``colors`` (V, 3), ``triangles`` (T, 3)): the height of each texel within
    ``texture_max_m`` of a camera is the mesh's first hit of a ray cast upwards from 4 m below
    the lowest camera (kept where that surface faces up or down within 45 deg of the plane's
    normal); its colour the weighted mean over every ``keyframe_stride``-th keyframe of every
    run (see :class:`DenseConfig`) of the left image, bilinear, at the texel's projection; with
    ``ground_keep`` < 1 the decimated ground (:func:`decimate_ground`). ``timings``: (wall,
    CPU) dicts that get the decimation's seconds as ``ground_decimation``."""
    import cv2
    import open3d as o3d
    import open3d.core as o3c

    from slamsteer.io.sequence import open_sequence, read_image

    res = config.texture_m
    reach = config.texture_max_m
    tex_from_map, (rows, cols) = _tex_frame(m, reach + 1.0, res)
    R, t = tex_from_map[:3, :3], tex_from_map[:3, 3]
    verts = (np.asarray(positions, np.float64) @ R.T + t).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3c.Tensor(verts), o3c.Tensor(np.ascontiguousarray(triangles, np.uint32)))
    cams = {n: r.world_from_cam[:, :3, 3] @ R.T + t for n, r in m.runs.items()}
    allc = np.concatenate(list(cams.values()))
    near = np.zeros((rows, cols), np.uint8)  # texels within reach of a camera position
    ij = np.floor(allc[:, [1, 0]] / res).astype(int)
    near[ij[:, 0].clip(0, rows - 1), ij[:, 1].clip(0, cols - 1)] = 1
    dist = cv2.distanceTransform(1 - near, cv2.DIST_L2, 5) * res
    ii, jj = np.nonzero(dist <= reach)
    z0 = float(allc[:, 2].min()) - 4.0
    up = np.zeros((len(ii), 6), np.float32)
    up[:, 0], up[:, 1], up[:, 2], up[:, 5] = (jj + 0.5) * res, (ii + 0.5) * res, z0, 1.0
    hit_t, hit_nz = _cast(scene, up)
    height = np.full((rows, cols), np.nan, np.float32)
    ok = np.isfinite(hit_t) & (hit_t < 4.0) & (np.abs(hit_nz) > math.cos(math.radians(45)))
    height[ii[ok], jj[ok]] = z0 + hit_t[ok]
    acc = np.zeros((rows, cols, 3), np.float64)
    wsum = np.zeros((rows, cols), np.float64)
    K = m.calib.K
    cells = int(math.ceil(reach / res))
    bar = None
    if progress:
        from tqdm import tqdm

        total = sum(len(r.keyframes[:: config.keyframe_stride]) for r in m.runs.values())
        bar = tqdm(desc="ground texture", unit="kf", total=total, dynamic_ncols=True)
    for run in m.runs.values():
        seq = open_sequence(run.path, run.layout or None)
        for kf in run.keyframes[:: config.keyframe_stride]:
            f = int(kf.frame_index)
            tex_from_cam = tex_from_map @ run.world_from_cam[f]
            c = tex_from_cam[:3, 3]
            ci, cj = int(c[1] // res), int(c[0] // res)
            i0, i1 = max(ci - cells, 0), min(ci + cells + 1, rows)
            j0, j1 = max(cj - cells, 0), min(cj + cells + 1, cols)
            h = height[i0:i1, j0:j1]
            wi, wj = np.nonzero(np.isfinite(h))
            p = np.stack([(wj + j0 + 0.5) * res, (wi + i0 + 0.5) * res, h[wi, wj]], 1)
            pc = (p - c) @ tex_from_cam[:3, :3]  # camera frame
            z = pc[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = K[0, 0] * pc[:, 0] / z + K[0, 2]
                v = K[1, 1] * pc[:, 1] / z + K[1, 2]
            w, hgt = m.calib.width, m.calib.height
            sel = (z > 0.3) & (z < reach) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= hgt - 1)
            if not sel.any():
                continue
            p, z, u, v, wi, wj = p[sel], z[sel], u[sel], v[sel], wi[sel], wj[sel]
            ray = (p - c).astype(np.float32)
            length = np.linalg.norm(ray, axis=1)
            rays = np.concatenate([np.broadcast_to(c, ray.shape), ray / length[:, None]], 1)
            hit, _ = _cast(scene, rays.astype(np.float32))
            seen = hit >= length - config.texture_occlusion_m
            if not seen.any():
                continue
            image = read_image(seq.left_paths[f], color=True)
            colour = cv2.remap(
                image,
                u[seen].astype(np.float32)[None],
                v[seen].astype(np.float32)[None],
                cv2.INTER_LINEAR,
            )[0]
            weight = z[seen] ** -config.texture_power
            gi, gj = wi[seen] + i0, wj[seen] + j0
            wsum[gi, gj] += weight  # a keyframe's texels are distinct: no np.add.at needed
            acc[gi, gj] += colour * weight[:, None]
            if bar is not None:
                bar.update()
    if bar is not None:
        bar.close()
    rgba = np.zeros((rows, cols, 4), np.uint8)
    seen = wsum > 0
    rgba[seen, :3] = np.clip(np.rint(acc[seen] / wsum[seen, None]), 0, 255).astype(np.uint8)
    rgba[seen, 3] = 255
    texture = GroundTexture(rgba, height, tex_from_map, res)
    if config.ground_keep < 1.0:
        t0, c0 = time.perf_counter(), time.process_time()
        (
            texture.replaced,
            texture.ground_positions,
            texture.ground_colors,
            texture.ground_triangles,
        ) = decimate_ground(positions, colors, triangles, texture, tex_from_map, config.ground_keep)
        if timings is not None:
            timings[0]["ground_decimation"] = time.perf_counter() - t0
            timings[1]["ground_decimation"] = time.process_time() - c0
    return texture


@dataclass
class FarViews:
    """Small images of the reference run's keyframes: ``images`` (K, S, S, 3) uint8 (the left
    images resized to S x S, ``cv2.INTER_AREA``), ``map_from_cam`` (K, 4, 4) their optimised
    poses (MAP frame), ``K`` (3, 3) the intrinsics at that size."""

    images: np.ndarray
    map_from_cam: np.ndarray
    K: np.ndarray


def far_views(m, config: DenseConfig) -> FarViews:
    """The :class:`FarViews` of a loaded map: every ``keyframe_stride``-th keyframe of its
    reference run."""
    import cv2

    from slamsteer.io.sequence import open_sequence, read_image

    run = m.reference
    seq = open_sequence(run.path, run.layout or None)
    size = config.far_size
    frames = [int(kf.frame_index) for kf in run.keyframes[:: config.keyframe_stride]]
    images = np.stack(
        [
            cv2.resize(
                read_image(seq.left_paths[f], True), (size, size), interpolation=cv2.INTER_AREA
            )
            for f in frames
        ]
    )
    K = scale_intrinsics(m.calib.K, size / m.calib.width, size / m.calib.height)
    return FarViews(images, np.asarray(run.world_from_cam)[frames], K)


def write_far_views(map_path: str | os.PathLike, views: FarViews) -> Path:
    """``<map>/dense/far.npz`` (atomic) of a :class:`FarViews`."""
    path = Path(map_path) / DENSE_DIR / FAR_FILE
    with atomic_open(path, "wb") as handle:
        np.savez(handle, images=views.images, map_from_cam=views.map_from_cam, K=views.K)
    return path


def load_far_views(map_path: str | os.PathLike) -> FarViews | None:
    """The map's :class:`FarViews`, or None when it has none."""
    path = Path(map_path) / DENSE_DIR / FAR_FILE
    if not path.is_file():
        return None
    with np.load(path) as data:
        return FarViews(data["images"], data["map_from_cam"], data["K"])


def write_ground_texture(map_path: str | os.PathLike, texture: GroundTexture) -> Path:
    """``<map>/dense/ground.npz`` (atomic, compressed) of a :class:`GroundTexture`."""
    path = Path(map_path) / DENSE_DIR / GROUND_FILE
    with atomic_open(path, "wb") as handle:
        np.savez_compressed(
            handle,
            rgba=texture.rgba,
            height=texture.height,
            tex_from_map=texture.tex_from_map,
            resolution_m=np.float64(texture.resolution_m),
            **{k: getattr(texture, k) for k in GROUND_MESH_KEYS if getattr(texture, k) is not None},
        )
    return path


def texture_map(
    map_path: str | os.PathLike, config: DenseConfig | None = None, progress: bool = False
) -> tuple[Path, GroundTexture]:
    """(Re)make only ``<map>/dense/ground.npz`` (and ``far.npz``) of a densified map from its mesh
    (``slamsteer densify MAP --ground-only``): a map densified before them gets them without
    fusing again."""
    from slamsteer.mapping.store import load_map

    config = config or DenseConfig()
    mesh = load_mesh(map_path)
    m = load_map(map_path)
    texture = build_ground_texture(
        m, mesh.positions, mesh.colors, mesh.triangles, config, progress=progress
    )
    write_far_views(map_path, far_views(m, config))
    return write_ground_texture(map_path, texture), texture


def load_ground_texture(map_path: str | os.PathLike) -> GroundTexture | None:
    """The map's :class:`GroundTexture`, or None when it has none (densified before it or with
    ``ground_texture: false``)."""
    path = Path(map_path) / DENSE_DIR / GROUND_FILE
    if not path.is_file():
        return None
    with np.load(path) as data:
        return GroundTexture(
            data["rgba"],
            data["height"],
            data["tex_from_map"],
            float(data["resolution_m"]),
            **{k: data[k] for k in GROUND_MESH_KEYS if k in data.files},
        )


# ---------------------------------------------------------------------------------- load


@dataclass
class DenseMesh:
    """A map's fused mesh in the MAP frame (OpenCV axes of the base run's first left camera,
    metres): ``positions`` (V, 3) float32, ``colors`` (V, 3) float32 RGB in [0, 1],
    ``triangles`` (T, 3) int32; ``backdrop_rgb`` (H, 3) float32 0..255, the mean colour per
    image row of what the grid left out (sky, far scene) in the images of intrinsics
    ``backdrop_K``; ``camera_height_m`` the median camera height over the fused road planes."""

    positions: np.ndarray
    colors: np.ndarray
    triangles: np.ndarray
    backdrop_rgb: np.ndarray | None = None
    backdrop_K: np.ndarray | None = None
    camera_height_m: float | None = None


def mesh_path(map_path: str | os.PathLike) -> Path:
    """``<map>/dense/mesh.ply``, or a UserError saying how to make it."""
    path = Path(map_path) / DENSE_DIR / MESH_FILE
    if not path.is_file():
        raise UserError(
            f"{map_path}: the map has no dense geometry ({DENSE_DIR}/{MESH_FILE}); "
            f"make it with: slamsteer densify {map_path}"
        )
    return path


def load_mesh(map_path: str | os.PathLike) -> DenseMesh:
    """The :class:`DenseMesh` of a densified map (UserError naming ``slamsteer densify`` when the
    map has none)."""
    import open3d as o3d

    path = mesh_path(map_path)
    mesh = o3d.t.io.read_triangle_mesh(str(path))
    if "indices" not in mesh.triangle or len(mesh.triangle.indices) == 0:
        raise UserError(f"{path}: empty or unreadable mesh; run slamsteer densify again")
    colors = (
        mesh.vertex.colors.numpy().astype(np.float32)
        if "colors" in mesh.vertex
        else np.full((len(mesh.vertex.positions), 3), 0.5, np.float32)
    )
    if colors.max(initial=0.0) > 1.0:
        colors = colors / 255.0
    out = DenseMesh(
        mesh.vertex.positions.numpy().astype(np.float32),
        colors,
        mesh.triangle.indices.numpy().astype(np.int32),
    )
    road = path.parent / ROAD_FILE
    if road.is_file():
        with np.load(road) as data:
            out.backdrop_rgb = data["backdrop_rgb"]
            out.backdrop_K = data["backdrop_K"]
            heights = [data[k] for k in data.files if k.endswith("/heights")]
            if heights:
                out.camera_height_m = float(np.median(np.concatenate(heights)))
    return out


__all__ = [
    "DENSE_DIR",
    "MESH_FILE",
    "REAL_STREET",
    "DenseConfig",
    "DenseMesh",
    "DenseReport",
    "FarViews",
    "GroundTexture",
    "densify",
    "load_far_views",
    "load_ground_texture",
    "texture_map",
    "load_mesh",
    "mesh_path",
]
