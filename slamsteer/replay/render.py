"""Renderers of a map's fused mesh (:mod:`slamsteer.mapping.dense`) at arbitrary camera poses.

Two back ends draw the same vertex-coloured triangles through the same pinhole model (OpenCV
camera frame, the centre of pixel (0, 0) at (0, 0); :func:`slamsteer.sim.render.gl_projection`):

- :class:`MeshRenderer`: moderngl on EGL (Mesa llvmpipe on a machine without a GPU), cameras
  batched into one tall framebuffer (one viewport per camera), triangles sorted into
  ``cell_m`` squares of the ground plane so each camera draws only the cells whose boxes meet
  its frustum cut at ``range_m`` (the town renderer's frustum test), a glFlush after each
  camera so llvmpipe shades it while the next is set up, colours interpolated per vertex, no
  lighting (the colours are the recorded images'); one ``glReadPixels`` per batch; with a
  map's ground texture (``ground``: :class:`slamsteer.mapping.dense.GroundTexture`) the
  ground's triangles take their colour from it per pixel (trilinear) instead;
- :class:`RaycastRenderer`: Open3D's Embree ``RaycastingScene``, the colour of a hit
  interpolated from its triangle's vertices by the hit's barycentric coordinates.

``python -m eval.bench_replay --parts renderers`` times both on the same mesh and poses: on
the 3-lap town1 map (2.23 M triangles, 256x256) GL draws 47 cameras per CPU second, ray
casting 25 (the town's renderer 129); the replay world uses :class:`MeshRenderer`, with the
cells beyond 15 m drawn from a copy merged into 0.6 m cubes (``lod_m``): 95 cameras per CPU
second against 39 for the full mesh in the same run, its images 33 dB from the full mesh's
(with the ground textured the world's default is 8 m: :class:`slamsteer.replay.world.
ReplayWorld`).
In the drive loop a camera costs about 10 ms of CPU in the GL draw (llvmpipe's geometry work
for the ~54 k triangles it draws: the bound; the vertices numbered in first-use order save 10-12 %
of it) and 1.9 ms in the backdrop of its holes (``eval/bench_replay.py``, the speed part).
Since: the backdrop's view pixels by one nearest-neighbour homography warp per camera (0.65 ms
against 1.59 for the per-pixel version, 90 cameras, 13 of 5.9 M pixels apart: rounding ties),
the readback split into RGB and holes by OpenCV (0.05 ms against 0.38), and the world's far
cells from 4 m: 6.04 ms of CPU per 256 camera against 8.75 (main's code, far cells from 8 m),
the same 90 shifted and turned cameras alternately in one process, load 16-18. llvmpipe's CPU
splits about 46 % on the calling thread (vertex work, triangle setup and binning) and 54 % on
its two rasteriser threads (``perf``); a 64x64 render of the same cameras costs 60 % of a
256 one, drawing the cells front to back saves nothing (early depth test is not the bound).

Why the texture and the views (``python -m eval.bench_replay --parts fidelity``, a learned
controller's dy on the replay against on the town render at the closed loop's stations): the
fused mesh's vertex colours (one per 0.2 m voxel, smeared along grazing rays) lose the lane
markings, and the row-mean backdrop turns the sky and the scene beyond the fused 15 m into a
grey band; both bias dy and halve its answer to an offset. Painting the holes from the nearest
recorded keyframe (:class:`Backdrop`'s views) and the ground from its top-down texture remove
most of it (the figures are in ``eval/bench_replay.py``).

Both return :class:`ReplayImages`: ``rgb`` (B, H, W, 3) uint8 and ``hole`` (B, H, W) bool, the
pixels no triangle covers (they show the :class:`Backdrop` when the renderer has one, else
:data:`BACKGROUND`). Poses are ``world_from_cam`` (B, 4, 4) in
the mesh's frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slamsteer.mapping.dense import ground_weights

#: Background of the pixels no triangle covers (RGB uint8): a mid grey.
BACKGROUND = (128, 128, 128)

_VERTEX = """
#version 330
uniform mat4 clip_from_world;
in vec3 in_position;
in vec3 in_color;
out vec3 v_color;
void main() {
    v_color = in_color;
    gl_Position = clip_from_world * vec4(in_position, 1.0);
}
"""

_FRAGMENT = """
#version 330
in vec3 v_color;
out vec4 f_color;
void main() {
    f_color = vec4(v_color, 1.0);
}
"""


#: The same program with the ground drawn from a top-down texture
#: (:class:`slamsteer.mapping.dense.GroundTexture`, colours premultiplied by their alpha): a
#: vertex's ``in_ground`` (1 on the ground, 0 elsewhere, interpolated over its triangles)
#: blends the texture over its vertex colour where the texture has one.
_VERTEX_GROUND = """
#version 330
uniform mat4 clip_from_world;
uniform mat4 uv_from_world;
in vec3 in_position;
in vec3 in_color;
in float in_ground;
out vec3 v_color;
out vec2 v_uv;
out float v_ground;
void main() {
    v_color = in_color;
    v_ground = in_ground;
    v_uv = (uv_from_world * vec4(in_position, 1.0)).xy;
    gl_Position = clip_from_world * vec4(in_position, 1.0);
}
"""

_FRAGMENT_GROUND = """
#version 330
uniform sampler2D ground;
in vec3 v_color;
in vec2 v_uv;
in float v_ground;
out vec4 f_color;
void main() {
    vec4 t = texture(ground, v_uv);
    f_color = vec4(v_color * (1.0 - v_ground * t.a) + v_ground * t.rgb, 1.0);
}
"""

#: The backdrop's views (:class:`Backdrop`): how many nearest by position are candidates, and
#: the largest angle (deg) between a candidate's optical axis and the camera's.
VIEW_CANDIDATES = 8
VIEW_MAX_DEG = 40.0


@dataclass
class ReplayImages:
    """``rgb`` (B, H, W, 3) uint8 renders and ``hole`` (B, H, W) bool (no mesh there)."""

    rgb: np.ndarray
    hole: np.ndarray


def sort_into_cells(
    positions: np.ndarray, triangles: np.ndarray, cell_m: float, axes: tuple[int, int] = (0, 1)
):
    """Triangles (T, 3) sorted by the ground cell (``cell_m`` squares of coordinates ``axes`` of
    their first vertex). Returns (sorted triangles, cell keys (C, 2) int, start (C,), count (C,)
    in triangles, the cells' bounding boxes (C, 2, 3) of their triangles)."""
    xy = positions[triangles[:, 0]][:, list(axes)]
    cells = np.floor(xy / cell_m).astype(np.int64)
    order = np.lexsort((cells[:, 1], cells[:, 0]))
    cells = cells[order]
    keys, start, count = np.unique(cells, axis=0, return_index=True, return_counts=True)
    tri = positions[triangles[order]]  # (T, 3, 3)
    lo = np.minimum.reduceat(tri.min(axis=1), start, axis=0)
    hi = np.maximum.reduceat(tri.max(axis=1), start, axis=0)
    return triangles[order], keys, start, count, np.stack([lo, hi], axis=1).astype(np.float64)


def first_use_order(triangles: np.ndarray, vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertices renumbered in the order the triangles (T, 3) first use them (the vertices no
    triangle uses last): (the triangles renumbered (T, 3), ``order`` (V,): new vertex ``i`` is
    old vertex ``order[i]``). The same triangles in the same order, the vertices of nearby
    triangles near each other in memory (llvmpipe's vertex fetch and cache: 10-12 % less CPU per
    camera on the 3-lap town1 map, the same pixels)."""
    flat = np.asarray(triangles, np.int64).ravel()
    seen, first = np.unique(flat, return_index=True)
    used = seen[np.argsort(first, kind="stable")]
    unused = np.setdiff1d(np.arange(vertices), used, assume_unique=True)
    order = np.concatenate([used, unused])
    new = np.empty(vertices, np.int64)
    new[order] = np.arange(vertices)
    return new[flat].reshape(-1, 3), order


def simplify(
    positions: np.ndarray, colors: np.ndarray, triangles: np.ndarray, voxel_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mesh merged into ``voxel_m`` cubes (Open3D's vertex clustering, colours averaged):
    (positions (V', 3) float32, colours (V', 3) float32, triangles (T', 3) int32)."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(positions, np.float64)),
        o3d.utility.Vector3iVector(np.asarray(triangles, np.int32)),
    )
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64))
    out = mesh.simplify_vertex_clustering(voxel_m, o3d.geometry.SimplificationContraction.Average)
    return (
        np.asarray(out.vertices, np.float32),
        np.asarray(out.vertex_colors, np.float32),
        np.asarray(out.triangles, np.int32),
    )


class Backdrop:
    """What the holes of a render show: the recorded images' mean colour per image row of what
    the mesh left out (``rgb`` (H, 3), 0..255, rows of images of intrinsics ``K``; the sky and
    the far scene), looked up by each pixel's elevation above the camera's horizon (the
    recording's camera was level on the car, so a row is an elevation angle). With ``views``
    ((N, S, S, 3) uint8 recorded images, their ``world_from_cam`` (N, 4, 4), their intrinsics
    (3, 3); :class:`slamsteer.mapping.dense.FarViews`), a hole shows the pixel of the nearest
    view facing within :data:`VIEW_MAX_DEG` of the camera (among the :data:`VIEW_CANDIDATES`
    nearest by position) that looks the same way, as if the far scene were at infinity (beyond
    the view's edges its edge pixel; behind it, or with no such view, the row colour)."""

    def __init__(self, rgb: np.ndarray, K: np.ndarray, views=None) -> None:
        self.views = None
        if views is not None:  # (images (N, S, S, 3), world_from_cam (N, 4, 4), K (3, 3))
            from scipy.spatial import cKDTree

            images, poses, view_K = views
            self.views = (np.asarray(images), np.asarray(poses, np.float64), np.asarray(view_K))
            self._view_tree = cKDTree(self.views[1][:, :3, 3])
        self.rgb = np.asarray(rgb, np.float32).copy()
        empty = ~self.rgb.any(axis=1)  # rows where every recorded pixel was fused: no mean
        if empty.any() and not empty.all():  # take the nearest row that has one
            rows = np.flatnonzero(~empty)
            near = rows[np.abs(np.arange(len(self.rgb))[:, None] - rows[None, :]).argmin(axis=1)]
            self.rgb = self.rgb[near]
        self._rgb8 = np.rint(self.rgb).astype(np.uint8)  # (H, 3) the colours as drawn
        self.K = np.asarray(K, np.float64)
        self._cache: dict[tuple, np.ndarray] = {}
        self._rays: dict[tuple, np.ndarray] = {}

    def _key(self, K: np.ndarray, width: int, height: int, world_from_cam: np.ndarray):
        """The cache key of a camera (its intrinsics, size and up-row rounded to 1e-4) and
        the camera rotation (3, 3) that stands for every camera of that key: the first one
        seen (the elevation of a pixel does not change with the camera's yaw or position)."""
        R = np.asarray(world_from_cam)[:3, :3]
        tilt = np.round(R[2], 4)
        key = (np.asarray(K, np.float64).round(6).tobytes(), width, height, tilt.tobytes())
        if key not in self._cache:
            if len(self._cache) > 64:
                self._cache.clear()
            self._cache[key] = np.array(R, np.float64)
        return key, self._cache[key]

    def _grid(self, K: np.ndarray, width: int, height: int) -> np.ndarray:
        """(H, W, 3) float64 rays (x/z, y/z, 1) of the pixels of a camera of intrinsics ``K``."""
        key = (np.asarray(K, np.float64).round(6).tobytes(), width, height)
        if key not in self._rays:
            u, v = np.meshgrid(
                np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64)
            )
            ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
            self._rays = {key: ray}
        return self._rays[key]

    def _colours(self, ray: np.ndarray, R: np.ndarray) -> np.ndarray:
        """(..., 3) uint8 backdrop colours of camera rays ``ray`` (..., 3) of a camera of
        rotation ``R`` (world_from_cam, z up)."""
        d = ray @ R.T  # world directions (z up)
        tan_down = -d[..., 2] / np.maximum(np.hypot(d[..., 0], d[..., 1]), 1e-9)
        row = np.clip(np.rint(self.K[1, 2] + self.K[1, 1] * tan_down), 0, len(self.rgb) - 1)
        return self._rgb8[row.astype(np.int64)]

    def image(self, K: np.ndarray, width: int, height: int, world_from_cam: np.ndarray):
        """(H, W, 3) uint8 backdrop of a camera: only its tilt matters, so cameras whose
        up-rows ``world_from_cam[2, :3]`` agree to 1e-4 share one (:meth:`_key`)."""
        _, R = self._key(K, width, height, world_from_cam)
        return self._colours(self._grid(K, width, height), R)

    def fill(self, rgb: np.ndarray, hole: np.ndarray, poses: np.ndarray, K: np.ndarray) -> None:
        """Paint the ``hole`` pixels of ``rgb`` (B, H, W, 3) in place for cameras ``poses``
        (B, 4, 4 world_from_cam, z up) of intrinsics ``K``: the pixels of :meth:`image` (with
        ``views``: of the nearest view where it sees them), computed for the holes only."""
        b, h, w = hole.shape
        ray = self._grid(K, w, h).reshape(-1, 3)
        for i in range(b):
            mask = hole[i]
            if self.views is not None and mask.any():  # the view's pixels; rows for the rest
                mask = self._from_view(rgb[i], mask, K, np.asarray(poses[i], np.float64))
            where = np.flatnonzero(mask)
            if len(where):
                out = rgb[i].reshape(-1, 3)
                _, R = self._key(K, w, h, poses[i])
                out[where] = self._colours(ray[where], R)

    def nearest_view(self, pose: np.ndarray) -> int | None:
        """Index of the view for a camera ``pose`` (4, 4 world_from_cam): the nearest by
        position among :data:`VIEW_CANDIDATES` whose optical axis is within
        :data:`VIEW_MAX_DEG` of the camera's; None when none is."""
        _, idx = self._view_tree.query(pose[:3, 3], k=min(VIEW_CANDIDATES, len(self.views[1])))
        idx = np.atleast_1d(idx)
        cos = self.views[1][idx, :3, 2] @ pose[:3, 2]
        ok = np.flatnonzero(cos > np.cos(np.radians(VIEW_MAX_DEG)))
        return int(idx[ok[0]]) if len(ok) else None

    def _from_view(
        self, out: np.ndarray, hole: np.ndarray, K: np.ndarray, pose: np.ndarray
    ) -> np.ndarray:
        """Paint the ``hole`` pixels (H, W) bool of ``out`` (H, W, 3) of a camera ``pose`` of
        intrinsics ``K`` with the nearest view's pixels in the same world directions, where it
        sees them (in front of it; beyond its edges its edge pixel); returns the (H, W) bool
        mask of the holes it did not paint. A pixel's direction in the view's frame is
        ``Rv^T Rc K^-1 (u, v, 1)``, so the view's pixel is the homography ``Kv Rv^T Rc K^-1`` of
        it, rounded to the nearest (OpenCV's nearest-neighbour warp, its border replicated)."""
        import cv2

        k = self.nearest_view(pose)
        if k is None:
            return hole
        images, poses, vk = self.views
        R = poses[k, :3, :3].T @ pose[:3, :3]  # camera -> view directions
        K = np.asarray(K, np.float64)
        ray_from_pixel = np.array(
            [[1 / K[0, 0], 0, -K[0, 2] / K[0, 0]], [0, 1 / K[1, 1], -K[1, 2] / K[1, 1]], [0, 0, 1]]
        )
        H = np.asarray(vk, np.float64) @ R @ ray_from_pixel
        h, w = hole.shape
        seen = cv2.warpPerspective(
            images[k],
            H,
            (w, h),
            flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )
        front = _in_front(w, h, R[2] @ ray_from_pixel)  # the view's z of each pixel > 0
        paint = hole & front
        done = cv2.copyTo(seen, paint.view(np.uint8), out)  # in place when ``out`` fits
        if not np.shares_memory(done, out):
            out[...] = done
        return hole & ~front


def _in_front(width: int, height: int, row: np.ndarray) -> np.ndarray:
    """(H, W) bool: ``row @ (u, v, 1) > 0`` over the pixels (u, v) of a W x H image (which side
    of a plane through the camera each pixel's ray is)."""
    u = np.arange(width, dtype=np.float64) * row[0]
    v = np.arange(height, dtype=np.float64) * row[1] + row[2]
    return (v[:, None] + u[None, :]) > 0


class MeshRenderer:
    """Batched GL renderer of a vertex-coloured mesh (see the module docstring).

    ``positions`` (V, 3) float32 metres and ``colors`` (V, 3) float32 RGB in [0, 1] in a world
    frame whose ground is the plane of coordinates 0 and 1 (z up), ``triangles`` (T, 3).
    ``backdrop``: (rgb, K) or (rgb, K, views) of a :class:`Backdrop` for the holes;
    ``height_at``: a function of camera positions (B, 2) giving the road's height (B,) m there,
    added to the cameras' z (the drive loop's poses are planar; a map's road is not exactly);
    ``tilt_at``: a function of camera positions (B, 2) giving (B, 3, 3) rotations (world
    frame, no yaw) applied to the cameras' orientations, the road's slope and the recorded
    car's roll and pitch there;
    ``lod_m``: a cell whose box is farther than this from the camera is drawn from a copy of the
    mesh merged into ``lod_voxel_m`` cubes (:func:`simplify`; None: never); ``lod_far``:
    (distance m > ``lod_m``, voxel m) a second, coarser copy for the cells beyond that
    distance (None: none); ``ground``: (a
    :class:`slamsteer.mapping.dense.GroundTexture`, its ``tex_from_world`` (4, 4) from this
    world frame) draws the ground's triangles (:func:`ground_weights`) from that texture,
    trilinear, instead of their vertex colours (None: vertex colours everywhere)."""

    def __init__(
        self,
        positions: np.ndarray,
        colors: np.ndarray,
        triangles: np.ndarray,
        cell_m: float = 8.0,
        range_m: float = 40.0,
        max_stack_pixels: int = 8192,
        backdrop: tuple = (None, None),
        height_at=None,
        tilt_at=None,
        lod_m: float | None = None,
        lod_voxel_m: float = 0.6,
        ground=None,
        lod_far: tuple[float, float] | None = None,
    ) -> None:
        import moderngl

        from slamsteer.errors import UserError

        try:
            self.ctx = moderngl.create_context(standalone=True, backend="egl")
        except Exception as exc:  # noqa: BLE001 - any EGL failure is the same fix
            raise UserError(
                f"cannot create an EGL GL context ({exc}); install Mesa's EGL and llvmpipe "
                "(Debian: libegl1 libgl1-mesa-dri)"
            ) from None
        self.lod_m = lod_m
        levels = [] if lod_m is None else [(lod_m, lod_voxel_m)]
        if lod_far is not None:
            if lod_m is None or lod_far[0] <= lod_m:
                raise ValueError("MeshRenderer: lod_far needs lod_m and a farther distance")
            levels.append(tuple(lod_far))
        lod = [(m, simplify(positions, colors, triangles, v)) for m, v in levels]
        self.ground = None if ground is None else ground[0]
        self.tex_from_world = None if ground is None else np.asarray(ground[1], np.float64)
        with self.ctx:
            self._setup(positions, colors, triangles, cell_m, range_m, max_stack_pixels, lod)
        self.backdrop = Backdrop(*backdrop) if backdrop[0] is not None else None
        self.height_at = height_at
        self.tilt_at = tilt_at

    def _setup(self, positions, colors, triangles, cell_m, range_m, max_stack_pixels, lod) -> None:
        positions = np.ascontiguousarray(positions, np.float32)
        tri, keys, start, count, boxes = sort_into_cells(positions, np.asarray(triangles), cell_m)
        tri, order = first_use_order(tri, len(positions))
        positions, colors = positions[order], np.asarray(colors)[order]
        self.cell_boxes = boxes
        self.cell_m = cell_m
        self.range_m = range_m
        self.cell_keys = keys
        self.cell_start = start * 3
        self.cell_count = count * 3
        self.max_stack_pixels = max_stack_pixels
        g = self.ground
        if g is None:
            self.prog = self.ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
            layout, names = "3f 3f", ("in_position", "in_color")
        else:
            self.prog = self.ctx.program(
                vertex_shader=_VERTEX_GROUND, fragment_shader=_FRAGMENT_GROUND
            )
            layout, names = "3f 3f 1f", ("in_position", "in_color", "in_ground")
            self._upload_ground(g)
        data = np.concatenate([positions, np.asarray(colors, np.float32)], axis=1)
        if g is not None:
            weight = ground_weights(positions, tri, g, self.tex_from_world)
            self.ground_vertices = int(np.count_nonzero(weight))
            data = np.concatenate([data, weight[:, None]], axis=1)
        self.lod_m_levels = np.array([m for m, _ in lod])  # (L,) from these distances
        self.lod_starts = np.zeros((len(lod), len(keys)), np.int64)
        self.lod_counts = np.zeros((len(lod), len(keys)), np.int64)
        for level, (_, (lp, lc, lt)) in enumerate(lod):  # after the full mesh, in its cells
            ltri, lkeys, lstart, lcount, _ = sort_into_cells(lp, lt, cell_m)
            ltri, lorder = first_use_order(ltri, len(lp))
            lp, lc = lp[lorder], lc[lorder]
            if g is not None:
                lw = ground_weights(lp, ltri, g, self.tex_from_world)
                lc = np.concatenate([lc, lw[:, None]], axis=1)
            where = {tuple(k): j for j, k in enumerate(keys)}
            for k, s0, n in zip(lkeys, lstart, lcount):
                j = where.get(tuple(k))
                if j is not None:  # a simplified cell the full mesh has (else it is dropped)
                    self.lod_starts[level, j] = (len(tri) + s0) * 3
                    self.lod_counts[level, j] = n * 3
            tri = np.concatenate([tri, ltri + len(data)])
            data = np.concatenate([data, np.concatenate([lp, lc], axis=1)])
            if level == 0:
                self.lod_triangles = len(ltri)
        self.vbo = self.ctx.buffer(np.ascontiguousarray(data, np.float32).tobytes())
        self.ibo = self.ctx.buffer(np.ascontiguousarray(tri, np.int32).tobytes())
        self.vao = self.ctx.vertex_array(self.prog, [(self.vbo, layout, *names)], self.ibo, 4)
        self._targets: dict[tuple[int, int, int], tuple] = {}
        self.triangles = len(tri)

    def _upload_ground(self, g) -> None:
        """The ground texture (premultiplied RGBA, trilinear mip-mapped) and the matrix taking
        world points to its texture coordinates."""
        rows, cols = g.height.shape
        rgba = np.asarray(g.rgba, np.uint16)
        rgba[..., :3] = (rgba[..., :3] * rgba[..., 3:] + 127) // 255  # premultiplied
        self.ground_tex = self.ctx.texture((cols, rows), 4, rgba.astype(np.uint8).tobytes())
        self.ground_tex.build_mipmaps()
        self.ground_tex.filter = (self.ctx.LINEAR_MIPMAP_LINEAR, self.ctx.LINEAR)
        self.ground_tex.repeat_x = self.ground_tex.repeat_y = False
        uv = np.zeros((4, 4))
        uv[0] = self.tex_from_world[0] / (g.resolution_m * cols)
        uv[1] = self.tex_from_world[1] / (g.resolution_m * rows)
        uv[3, 3] = 1.0
        self.prog["uv_from_world"].write(uv.astype(np.float32).T.tobytes())
        self.prog["ground"].value = 0

    def _target(self, width: int, height: int, tiles: int):
        key = (width, height, tiles)
        if key not in self._targets:
            color = self.ctx.renderbuffer((width, height * tiles), components=4)
            depth = self.ctx.depth_renderbuffer((width, height * tiles))
            self._targets[key] = (self.ctx.framebuffer([color], depth), color, depth)
        return self._targets[key][0]

    def _ranges(self, cells: np.ndarray, far: np.ndarray | None = None) -> list[tuple[int, int]]:
        """Contiguous (first index, count) ranges of the index buffer covering ``cells``; for
        the cells where ``far`` (int, per cell of ``cells``: 0 the full mesh, ``l`` > 0 the
        ``l``-th simplified copy) is set, that copy's."""
        out: list[tuple[int, int]] = []
        for j, c in enumerate(cells):
            if far is not None and far[j]:
                level = int(far[j]) - 1
                s, n = int(self.lod_starts[level, c]), int(self.lod_counts[level, c])
            else:
                s, n = int(self.cell_start[c]), int(self.cell_count[c])
            if n == 0:
                continue
            if out and out[-1][0] + out[-1][1] == s:
                out[-1] = (out[-1][0], out[-1][1] + n)
            else:
                out.append((s, n))
        return out

    def render(
        self,
        world_from_cam: np.ndarray,
        weather=None,
        seed=None,
        frame=None,
        K: np.ndarray | None = None,
        width: int = 256,
        height: int = 256,
        eye: int = 0,
    ) -> ReplayImages:
        """(B, H, W) images of B poses (B, 4, 4) ``world_from_cam``, intrinsics ``K`` (3x3).
        ``weather``, ``seed``, ``frame``, ``eye`` are accepted for the drive loop's renderer
        interface and ignored: the replay shows whatever weather was recorded."""
        from slamsteer.sim.render import gl_projection

        poses = np.asarray(world_from_cam, np.float64).reshape(-1, 4, 4)
        if K is None:
            raise ValueError("MeshRenderer.render: K is required")
        if self.height_at is not None or self.tilt_at is not None:
            poses = poses.copy()
        if self.height_at is not None:
            poses[:, 2, 3] += self.height_at(poses[:, :2, 3])
        if self.tilt_at is not None:
            poses[:, :3, :3] = self.tilt_at(poses[:, :2, 3]) @ poses[:, :3, :3]
        P = gl_projection(np.asarray(K, np.float64), width, height, near=0.1, far=500.0)
        n = len(poses)
        per = max(1, min(n, self.max_stack_pixels // height))
        rgb = np.empty((n, height, width, 3), np.uint8)
        hole = np.empty((n, height, width), bool)
        bg = tuple(c / 255.0 for c in BACKGROUND)
        with self.ctx:  # make this renderer's context current (several may exist)
            self._draw(poses, P, K, width, height, per, bg, rgb, hole)
        if self.backdrop is not None:
            self.backdrop.fill(rgb, hole, poses, K)
        return ReplayImages(rgb, hole)

    def _draw(self, poses, P, K, width, height, per, bg, rgb, hole) -> None:
        import cv2

        from slamsteer.sim.render import _gl_flush, _visible_cells, gl_projection

        n = len(poses)
        cull = gl_projection(np.asarray(K, np.float64), width, height, 0.1, self.range_m)
        cam_from_world = np.linalg.inv(poses)
        visible = _visible_cells(cull @ cam_from_world, self.cell_boxes)
        for g0 in range(0, n, per):
            group = poses[g0 : g0 + per]
            fbo = self._target(width, height, per)
            fbo.use()
            self.ctx.enable(self.ctx.DEPTH_TEST)
            self.ctx.disable(self.ctx.CULL_FACE)
            fbo.clear(*bg, 0.0, depth=1.0)
            if self.ground is not None:
                self.ground_tex.use(0)
            for b in range(len(group)):
                fbo.viewport = (0, b * height, width, height)
                clip = (P @ cam_from_world[g0 + b]).astype(np.float32)
                self.prog["clip_from_world"].write(clip.T.tobytes())
                cells = np.flatnonzero(visible[g0 + b])
                far = None
                if len(self.lod_m_levels):  # the box's nearest point beyond each level's m
                    eye = poses[g0 + b, :3, 3]
                    box = self.cell_boxes[cells]
                    gap = np.maximum(box[:, 0] - eye, 0) + np.maximum(eye - box[:, 1], 0)
                    dist = np.linalg.norm(gap, axis=1)
                    far = (dist[:, None] > self.lod_m_levels[None, :]).sum(axis=1)
                for first, count in self._ranges(cells, far):
                    self.vao.render(self.ctx.TRIANGLES, vertices=count, first=first)
                _gl_flush()  # llvmpipe shades this camera while the next one's vertices go
            m = len(group)
            buf = self._readback(width, height, per)
            fbo.read_into(buf, viewport=(0, 0, width, height * per), components=4)
            img = buf[: m * height]  # (m * H, W, 4): the cameras' tiles, bottom first
            cv2.cvtColor(img, cv2.COLOR_RGBA2RGB, dst=rgb[g0 : g0 + m].reshape(-1, width, 3))
            np.equal(cv2.extractChannel(img, 3), 0, out=hole[g0 : g0 + m].reshape(-1, width))

    def _readback(self, width: int, height: int, tiles: int) -> np.ndarray:
        """A (tiles * H, W, 4) uint8 buffer for ``glReadPixels`` of a stack, kept per size."""
        key = (width, height, tiles)
        if getattr(self, "_buffers", {}).get(key) is None:
            self._buffers = {key: np.empty((tiles * height, width, 4), np.uint8)}
        return self._buffers[key]

    def close(self) -> None:
        with self.ctx:
            self._release()
        self.ctx.release()

    def _release(self) -> None:
        for fbo, color, depth in self._targets.values():
            fbo.release()
            color.release()
            depth.release()
        self._targets.clear()
        self.vao.release()
        if self.ground is not None:
            self.ground_tex.release()
        self.vbo.release()
        self.ibo.release()
        self.prog.release()


class RaycastRenderer:
    """Open3D ``RaycastingScene`` renderer of the same mesh (see the module docstring)."""

    def __init__(self, positions: np.ndarray, colors: np.ndarray, triangles: np.ndarray) -> None:
        import open3d as o3d
        import open3d.core as o3c

        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3c.Tensor(np.ascontiguousarray(positions, np.float32)),
            o3c.Tensor(np.ascontiguousarray(triangles, np.uint32)),
        )
        self.colors = np.asarray(colors, np.float32)
        self.triangles = np.asarray(triangles, np.int64)

    def render(
        self,
        world_from_cam: np.ndarray,
        weather=None,
        seed=None,
        frame=None,
        K: np.ndarray | None = None,
        width: int = 256,
        height: int = 256,
        eye: int = 0,
    ) -> ReplayImages:
        """As :meth:`MeshRenderer.render`."""
        import open3d.core as o3c

        poses = np.asarray(world_from_cam, np.float64).reshape(-1, 4, 4)
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        dirs_cam = np.stack(
            [(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1
        )
        rays = np.empty((len(poses), height, width, 6), np.float32)
        for b, pose in enumerate(poses):
            rays[b, ..., :3] = pose[:3, 3]
            rays[b, ..., 3:] = dirs_cam @ pose[:3, :3].T
        hits = self.scene.cast_rays(o3c.Tensor(rays))
        prim = hits["primitive_ids"].numpy().astype(np.int64)
        uv = hits["primitive_uvs"].numpy()
        hole = prim == self.scene.INVALID_ID
        prim[hole] = 0
        tri = self.triangles[prim]
        w1, w2 = uv[..., 0:1], uv[..., 1:2]
        c = (1 - w1 - w2) * self.colors[tri[..., 0]] + w1 * self.colors[tri[..., 1]]
        c += w2 * self.colors[tri[..., 2]]
        rgb = np.clip(np.rint(c * 255.0), 0, 255).astype(np.uint8)
        rgb[hole] = BACKGROUND
        return ReplayImages(rgb, hole)

    def close(self) -> None:
        pass
