"""Headless CPU renderer of a town :class:`~slamsteer.sim.scene.Scene`: moderngl on EGL (Mesa
llvmpipe).

Why GL and not ray casting: on this class of machine (2 cores, no GPU) Open3D's Embree
``RaycastingScene`` casts about 7.5 M rays/s, i.e. at most ~14 stereo pairs/s at 512x512 before any
shading, while llvmpipe rasterises the same town, fully shaded, several times faster
(``eval/bench_render.py`` measures both on the same triangles and prints the ratio).

Geometry and conventions
------------------------
- Poses are 4x4 float64 ``world_from_cam``; the camera frame is OpenCV (x right, y down,
  z forward). A point ``X_cam = (x, y, z)`` lands on pixel ``u = fx x / z + cx``,
  ``v = fy y / z + cy``, with the centre of pixel (0, 0) at (0, 0), exactly: the GL projection maps
  it to window coordinate ``(u + 0.5, v + 0.5)`` and window row ``v`` is image row ``v`` (the
  framebuffer is read bottom-up, so no row flip is needed and none is done).
- ``depth`` is metric depth along the camera z axis (float32 metres, ``inf`` on the sky), from
  the depth buffer; ``material`` the :class:`~slamsteer.sim.scene.Material` id per pixel
  (0 = sky), from a second colour attachment sampled nearest.
- Textures are filtered by distance: trilinear mip-mapping (``LINEAR_MIPMAP_LINEAR``, mip levels
  chosen from the pixel footprint), so distant texture does not shimmer from frame to frame; the
  ground raster is mip-mapped the same way. Anisotropic filtering is available
  (``Renderer(anisotropy=16)``) but off by default: llvmpipe's anisotropic path costs tens of
  times the whole frame on grazing road views (``eval/bench_render.py`` measures it), so
  far road texture is blurrier than a GPU would draw it. The material/kerb rasters are read
  nearest, so kerb steps and ids stay crisp.

Speed
-----
Cameras are batched: a ``(B, 4, 4)`` stack of poses renders into one tall framebuffer (tile ``b``
in rows ``b*H .. (b+1)*H``, each instance clipped to its tile with ``gl_ClipDistance``) and
comes back with ONE ``glReadPixels`` into a preallocated buffer, so the fixed per-frame cost of
llvmpipe is shared. A stereo pair is a batch of two. The mesh is sorted into ``CULL_CELL``
squares and each camera draws only the cells in its frustum: vertex processing and triangle
setup run on the calling thread only, and cost about as much as shading at 128x128. Cameras are
drawn in groups of ``FLUSH_PIXELS`` pixels with a ``glFlush`` after each, so llvmpipe's
rasteriser threads shade one group while this thread processes the next. Only the ground
prepass of the kerb level uses ``discard`` (the raster says where the ground is raised); the
kerb level is then shaded with depth test EQUAL and the road level with LESS, so llvmpipe keeps
its early depth test and each visible pixel is shaded once. Faces are flat, so the sun and sky
terms, the texture layer and the tint are per-face (``flat``) outputs of the vertex shader, and
shadow-map coordinates are interpolated; the fog distance comes from ``1/w``. The material
attachment is written only when a caller asks for ``material`` (``depth`` and ``material`` are
read back only when asked).

Weather (``weather.py``): sun/sky/ambient lighting, a sun shadow map (rendered once per sun
direction, 2x2 PCF), wet roads (darker albedo, Fresnel sky reflection and a Blinn-Phong sun
highlight on sealed ground texels, puddle patches), haze by distance; a post pass adds blur,
contrast loss, screen-space rain streaks and sensor noise, both deterministic from
``(seed, frame, eye)`` (so rain differs between the left and right image, as real rain does).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from slamsteer.camera import StereoRig, scale_intrinsics
from slamsteer.sim import textures as tx
from slamsteer.sim.scene import Mesh, Scene
from slamsteer.sim.weather import Weather, get_weather

#: Cameras per instanced draw call (uniform arrays in the shaders have this size).
MAX_TILES = 32
#: Largest framebuffer height in pixels (llvmpipe allows 16384; keep memory moderate).
MAX_STACK_PIXELS = 8192
#: Most tiles stacked in one framebuffer.
MAX_STACK = 256
#: Texels per side of the sun's shadow map (it covers the whole scene's bounds).
SHADOW_MAP_SIZE = 4096
NEAR = 0.1
FAR = 3000.0
GL_CLIP_DISTANCE0 = 0x3000
GL_CLIP_DISTANCE1 = 0x3001
_GROUND_ROAD = 254.0
_GROUND_KERB = 255.0


# ----------------------------------------------------------------------------- camera model


def gl_projection(
    K: np.ndarray, width: int, height: int, near: float = NEAR, far: float = FAR
) -> np.ndarray:
    """4x4 clip_from_cam of an OpenCV pinhole ``K`` (3x3 pixels) for a ``width`` x ``height`` image.

    Maps the OpenCV camera frame (x right, y down, z forward) so that pixel ``(u, v)`` of
    ``u = fx x/z + cx`` has window coordinates ``(u + 0.5, v + 0.5)`` (GL pixel centres), window
    y growing with v; depth in [near, far] metres goes to NDC z in [-1, 1].
    """
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * fx / width
    P[0, 1] = 2.0 * skew / width
    P[0, 2] = (2.0 * cx + 1.0) / width - 1.0
    P[1, 1] = 2.0 * fy / height
    P[1, 2] = (2.0 * cy + 1.0) / height - 1.0
    P[2, 2] = (far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = 1.0
    return P


def depth_from_window_z(d: np.ndarray, near: float = NEAR, far: float = FAR) -> np.ndarray:
    """Metric depth along camera z (float32 metres) from window depth in [0, 1]; 1 -> inf."""
    z_ndc = 2.0 * d.astype(np.float64) - 1.0
    with np.errstate(divide="ignore"):
        z = 2.0 * far * near / ((far + near) - z_ndc * (far - near))
    z = z.astype(np.float32)
    z[d >= 1.0] = np.inf
    return z


@dataclass
class RenderOutput:
    """Images of a batch of B cameras.

    ``rgb`` (B, H, W, 3) uint8; ``depth`` (B, H, W) float32 metres along camera z (inf on sky) or
    None; ``material`` (B, H, W) uint8 Material ids (0 sky) or None.
    """

    rgb: np.ndarray
    depth: np.ndarray | None = None
    material: np.ndarray | None = None


# ----------------------------------------------------------------------------- helpers


def _shader_source(name: str) -> str:
    return resources.files("slamsteer.sim").joinpath("shaders", name).read_text()


def _stream_hash(seed: np.ndarray, frame: np.ndarray, eye: np.ndarray) -> np.ndarray:
    """uint32 random stream id per tile from (seed, frame, eye) (splitmix-like, numpy)."""
    x = (
        seed.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
        ^ frame.astype(np.uint64) * np.uint64(0xBF58476D1CE4E5B9)
        ^ eye.astype(np.uint64) * np.uint64(0x94D049BB133111EB)
    )
    x ^= x >> np.uint64(31)
    x *= np.uint64(0xD6E8FEB86659FD93)
    x ^= x >> np.uint64(32)
    return (x & np.uint64(0xFFFFFFFF)).astype(np.uint32)


def _ground_vertices(scene: Scene) -> np.ndarray:
    """Two quads over the ground raster: road level (z=0) and kerb level (z=curb_height)."""
    x0, y0, x1, y1 = scene.ground.extent
    out = []
    for z, code in ((0.0, _GROUND_ROAD), (scene.curb_height, _GROUND_KERB)):
        corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y0), (x1, y1), (x0, y1)]
        for x, y in corners:
            out.append([x, y, z, 0, 0, 1, x, y, 1, 1, 1, code, 0])
    return np.asarray(out, np.float32)


def _vertex_data(scene: Scene) -> tuple[np.ndarray, int]:
    """Interleaved (N, 13) float32 vertices: pos3 normal3 uv2 colour3 material layer (the texture
    array layer of the material and style, :func:`textures.material_table`; uv in tiles of that
    layer); and the number of mesh vertices (the ground quads follow them)."""
    m = scene.mesh
    n = len(m.positions)
    mesh = np.empty((n, 13), np.float32)
    if n:
        # orient every triangle counter-clockwise seen from the side its normals point to
        # (outward), so back faces can be culled whatever order the builder wrote
        tri = m.positions.reshape(-1, 3, 3).astype(np.float64)
        geo = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        flip = np.einsum("ij,ij->i", geo, m.normals.reshape(-1, 3, 3).sum(axis=1)) < 0
        order = np.tile(np.arange(3), (len(tri), 1))
        order[flip] = (0, 2, 1)
        idx = (np.arange(len(tri))[:, None] * 3 + order).reshape(-1)
        m = Mesh(
            *(
                getattr(m, f)[idx]
                for f in ("positions", "normals", "uv", "material", "style", "color")
            )
        )
        mesh[:, 0:3] = m.positions
        mesh[:, 3:6] = m.normals
        base, count = tx.material_table()
        mat = m.material.astype(np.int64) & 15
        layer = base[mat] + m.style.astype(np.int64) % count[mat]
        mesh[:, 6:8] = m.uv / tx.layer_scales()[layer]
        mesh[:, 8:11] = m.color
        mesh[:, 11] = m.material
        mesh[:, 12] = layer
    return np.concatenate([mesh, _ground_vertices(scene)]), n


def _scene_bounds(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    x0, y0, x1, y1 = scene.ground.extent
    lo = np.array([x0, y0, 0.0])
    hi = np.array([x1, y1, scene.curb_height])
    if len(scene.mesh.positions):
        lo = np.minimum(lo, scene.mesh.positions.min(axis=0))
        hi = np.maximum(hi, scene.mesh.positions.max(axis=0))
    return lo, hi


#: Pixels of the cameras drawn between two glFlush calls (at least one camera): the rasteriser
#: threads shade a group while this thread processes the next group's vertices.
FLUSH_PIXELS = 65536
#: Mesh vertices drawn between two glFlush calls within a group (so that even one camera's
#: shading starts while the rest of its mesh is processed).
FLUSH_VERTICES = 4096
#: Side (m) of the square cells the mesh is sorted into for per-camera frustum culling.
CULL_CELL = 12.0


def _cull_cells(scene: Scene, cell: float = CULL_CELL) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sort the mesh triangles into square world cells (row-major, so cells adjacent along x are
    adjacent in the buffer). Returns (triangle order (T,), per-cell [first_vertex, n_vertices]
    (C, 2) int64, per-cell AABB (C, 2, 3) float64) for the non-empty cells in buffer order."""
    pos = scene.mesh.positions.reshape(-1, 3, 3).astype(np.float64)
    if not len(pos):
        return np.zeros(0, np.int64), np.zeros((0, 2), np.int64), np.zeros((0, 2, 3))
    centre = pos.mean(axis=1)
    ij = np.floor((centre[:, :2] - centre[:, :2].min(axis=0)) / cell).astype(np.int64)
    key = ij[:, 1] * (ij[:, 0].max() + 1) + ij[:, 0]
    order = np.argsort(key, kind="stable")
    key_sorted = key[order]
    starts = np.flatnonzero(np.r_[True, key_sorted[1:] != key_sorted[:-1]])
    counts = np.diff(np.r_[starts, len(key_sorted)])
    lo = np.minimum.reduceat(pos[order].min(axis=1), starts, axis=0)
    hi = np.maximum.reduceat(pos[order].max(axis=1), starts, axis=0)
    ranges = np.stack([starts * 3, counts * 3], axis=1)
    return order, ranges, np.stack([lo, hi], axis=1)


def _visible_cells(clip_from_world: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(B, C) bool: whether each AABB ``boxes`` (C, 2, 3) may intersect each camera's frustum
    (``clip_from_world`` (B, 4, 4), planes of Gribb and Hartmann, conservative)."""
    M = clip_from_world
    planes = np.stack(
        [
            M[:, 3] + M[:, 0],
            M[:, 3] - M[:, 0],
            M[:, 3] + M[:, 1],
            M[:, 3] - M[:, 1],
            M[:, 3] + M[:, 2],
            M[:, 3] - M[:, 2],
        ],
        axis=1,
    )
    # the AABB corner furthest along each plane normal
    far = np.where(planes[..., None, :3] >= 0, boxes[None, None, :, 1], boxes[None, None, :, 0])
    dist = np.einsum("bpcx,bpx->bpc", far, planes[..., :3]) + planes[..., 3:4]
    return (dist >= 0).all(axis=1)


_GL_FLUSH: list = []


def _gl_flush() -> None:
    """glFlush of the current context (moderngl has none): llvmpipe starts rasterising what was
    drawn so far on its threads while this thread goes on."""
    if not _GL_FLUSH:
        import ctypes

        fn = None
        for lib in ("libOpenGL.so.0", "libGL.so.1"):
            try:
                fn = ctypes.CDLL(lib).glFlush
                break
            except (OSError, AttributeError):
                continue
        _GL_FLUSH.append(fn)
    if _GL_FLUSH[0] is not None:
        _GL_FLUSH[0]()


def sun_direction(weather: Weather) -> np.ndarray:
    """Unit vector toward the sun in the world frame (z up; azimuth from +x counter-clockwise)."""
    el, az = np.radians(weather.sun_elevation_deg), np.radians(weather.sun_azimuth_deg)
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


class _Target:
    """Framebuffers and readback buffers for a stack of ``tiles`` images of ``width`` x
    ``height``."""

    def __init__(self, ctx, width: int, height: int, tiles: int):
        size = (width, height * tiles)
        self.width, self.height, self.tiles = width, height, tiles
        self.color = ctx.texture(size, 4)
        self.color.filter = (ctx.LINEAR, ctx.LINEAR)  # bilinear blur taps
        self.color.repeat_x = self.color.repeat_y = False
        self.material = ctx.texture(size, 1)
        self.depth = ctx.depth_texture(size)
        self.scene_fbo = ctx.framebuffer([self.color, self.material], self.depth)
        self.rgb_fbo = ctx.framebuffer([self.color], self.depth)  # when no material is asked
        self.out = ctx.texture(size, 4)
        self.out_fbo = ctx.framebuffer([self.out])
        self.rgb = np.empty((tiles, height, width, 3), np.uint8)

    def release(self) -> None:
        for obj in (
            self.scene_fbo,
            self.rgb_fbo,
            self.out_fbo,
            self.color,
            self.material,
            self.depth,
            self.out,
        ):
            obj.release()


class Renderer:
    """Renders a :class:`Scene` headless on the CPU (moderngl + EGL + llvmpipe); one per process.

    ``width``, ``height`` (pixels) and ``K`` (3x3 OpenCV intrinsics) are the defaults of
    :meth:`render`; other sizes and intrinsics can be passed per call (framebuffers are cached per
    size). Deterministic: the same (scene, poses, weather, seed, frame, eye) give the same pixels.

    ``shadows``: sun shadow map (rendered once per sun direction). ``anisotropy``: GL anisotropic
    filtering on top of trilinear mip-mapping; 1 (off) by default because llvmpipe's anisotropic
    path costs several times the whole frame here (``eval/bench_render.py`` measures it).
    ``cull``: draw for each camera only the mesh cells (``CULL_CELL`` m squares) that meet its
    frustum, and cull back faces (triangles are oriented by their outward normals at upload, so a
    mesh must be closed or two-sided where it can be seen from behind); triangle setup is
    llvmpipe's main cost at 128x128. Same pixels either way.
    """

    def __init__(
        self,
        scene: Scene,
        width: int = 128,
        height: int = 128,
        K: np.ndarray | None = None,
        shadows: bool = True,
        anisotropy: float = 1.0,
        cull: bool = True,
    ):
        import moderngl

        self.scene = scene
        self.width, self.height = int(width), int(height)
        if K is None:
            f = self.width / 2.0
            K = np.array([[f, 0, (self.width - 1) / 2], [0, f, (self.height - 1) / 2], [0, 0, 1]])
        self.K = np.asarray(K, np.float64)
        self.shadows = shadows
        self.anisotropy = float(anisotropy)
        self.cull = cull
        #: pixels drawn between two flushes to the rasteriser threads (0: one flush at the end)
        self.flush_pixels = FLUSH_PIXELS
        #: mesh vertices drawn between two flushes (0: flush per camera group only)
        self.flush_vertices = FLUSH_VERTICES
        self._lock = threading.Lock()
        try:
            self.ctx = moderngl.create_context(standalone=True, backend="egl")
        except Exception as exc:  # no EGL / Mesa on this machine
            from slamsteer.errors import UserError

            raise UserError(
                f"cannot create a headless OpenGL context through EGL ({exc}); "
                "install Mesa's EGL and llvmpipe (Debian: libegl1 libgl1-mesa-dri)"
            ) from None
        with self.ctx:
            self.ctx.enable_direct(GL_CLIP_DISTANCE0)
            self.ctx.enable_direct(GL_CLIP_DISTANCE1)
            self._build_programs()
            self._upload_scene()
        self._targets: dict[tuple[int, int, int], _Target] = {}
        self._weather: Weather | None = None
        self._shadow_sun: tuple | None = None

    # ------------------------------------------------------------------ setup
    def _program(self, vert: str, frag: str, defines: dict[str, int]):
        head = "#version 410 core\n" + "".join(f"#define {k} {v}\n" for k, v in defines.items())
        common = _shader_source("common.glsl")
        return self.ctx.program(
            vertex_shader=head + common + _shader_source(vert),
            fragment_shader=head + common + _shader_source(frag),
        )

    def _build_programs(self) -> None:
        defs = {"MAX_TILES": MAX_TILES, "LAYER_COUNT": len(tx.LAYERS), "MAX_STACK": MAX_STACK}

        def scene(pass_: int, material: int):
            return self._program(
                "scene_vert.glsl",
                "scene_frag.glsl",
                {**defs, "PASS": pass_, "MATERIAL": int(material)},
            )

        # programs by "writes the material id" (only when a caller asks for it: one colour
        # attachment less to write per pixel otherwise)
        self.mesh_progs = {m: scene(0, m) for m in (False, True)}
        self.ground_progs = {m: scene(2, m) for m in (False, True)}
        self.sky_progs = {
            m: self._program("sky_vert.glsl", "sky_frag.glsl", {**defs, "MATERIAL": int(m)})
            for m in (False, True)
        }
        self.scene_prog = self.mesh_progs[True]
        self.ground_depth_prog = scene(1, 0)
        self.sky_prog = self.sky_progs[True]
        #: the programs of the geometry pass share every scene uniform; the scene program stands
        #: for all of them in _set/_write, the sky program for both sky programs
        self._scene_progs = (
            *self.mesh_progs.values(),
            self.ground_depth_prog,
            *self.ground_progs.values(),
        )
        self.post_prog = self._program("post_vert.glsl", "post_frag.glsl", defs)
        self.shadow_prog = self.ctx.program(
            vertex_shader="#version 410 core\n" + _shader_source("shadow_vert.glsl"),
            fragment_shader="#version 410 core\n" + _shader_source("shadow_frag.glsl"),
        )

    def _progs(self, prog) -> tuple:
        if prog is self.scene_prog:
            return self._scene_progs
        if prog is self.sky_prog:
            return tuple(self.sky_progs.values())
        return (prog,)

    def _set(self, prog, name: str, value) -> None:
        """Set a uniform where the shader uses it (the GLSL compiler drops unused ones); the
        scene program stands for the programs of the geometry pass, the sky program for both
        sky programs."""
        for p in self._progs(prog):
            if name in p:
                p[name].value = value

    def _write(self, prog, name: str, data: np.ndarray) -> None:
        raw = np.ascontiguousarray(data).tobytes()
        for p in self._progs(prog):
            if name in p:
                p[name].write(raw)

    def _upload_scene(self) -> None:
        ctx, scene = self.ctx, self.scene
        g = scene.ground
        gh, gw = g.material.shape
        limit = ctx.info["GL_MAX_TEXTURE_SIZE"]
        if max(gh, gw) > limit:
            from slamsteer.errors import UserError

            raise UserError(
                f"scene {scene.name!r}: ground raster {gw}x{gh} exceeds the GL "
                f"texture limit {limit}; use a coarser resolution"
            )
        verts, self._n_mesh_vertices = _vertex_data(scene)
        order, self._cell_ranges, self._cell_boxes = _cull_cells(scene)
        if len(order):  # triangles sorted by culling cell (the ground quads stay at the end)
            mesh_part = verts[: self._n_mesh_vertices].reshape(-1, 3, verts.shape[1])[order]
            verts[: self._n_mesh_vertices] = mesh_part.reshape(-1, verts.shape[1])
        self._n_vertices = len(verts)
        self.vbo = ctx.buffer(np.ascontiguousarray(verts).tobytes())
        attribs = [
            ("in_pos", 3),
            ("in_normal", 3),
            ("in_uv", 2),
            ("in_color", 3),
            ("in_matlayer", 2),
        ]

        def vao(prog):
            fmt, names = [], []
            for name, k in attribs:  # attributes the compiler dropped become padding
                fmt.append(f"{k}f" if name in prog else f"{4 * k}x")
                names += [name] if name in prog else []
            return ctx.vertex_array(prog, [(self.vbo, " ".join(fmt), *names)])

        self.mesh_vaos = {m: vao(p) for m, p in self.mesh_progs.items()}
        self.ground_vaos = {m: vao(p) for m, p in self.ground_progs.items()}
        self.ground_depth_vao = vao(self.ground_depth_prog)
        self.shadow_vao = ctx.vertex_array(self.shadow_prog, [(self.vbo, "3f 40x", "in_pos")])
        self.sky_vaos = {m: ctx.vertex_array(p, []) for m, p in self.sky_progs.items()}
        self.empty_vao_post = ctx.vertex_array(self.post_prog, [])

        # texture array: trilinear + anisotropic
        layers = tx.build_texture_array()
        self.tex = ctx.texture_array((tx.TEX_SIZE, tx.TEX_SIZE, len(layers)), 4, layers.tobytes())
        self.tex.build_mipmaps()
        self.tex.filter = (0x2703, 0x2601)  # LINEAR_MIPMAP_LINEAR, LINEAR
        self.tex.anisotropy = self.anisotropy
        # ground raster: albedo (sRGB) + sealed mask, mip-mapped; id raster nearest
        albedo = np.empty((gh, gw, 4), np.uint8)
        albedo[..., :3] = g.albedo
        albedo[..., 3] = g.wet
        self.ground_albedo = ctx.texture((gw, gh), 4, albedo.tobytes())
        self.ground_albedo.build_mipmaps()
        self.ground_albedo.filter = (0x2703, 0x2601)
        self.ground_albedo.anisotropy = self.anisotropy
        self.ground_albedo.repeat_x = self.ground_albedo.repeat_y = False
        ids = np.empty((gh, gw, 2), np.uint8)
        ids[..., 0] = g.material
        ids[..., 1] = g.raised.astype(np.uint8) * 255
        self.ground_id = ctx.texture((gw, gh), 2, ids.tobytes())
        self.ground_id.filter = (0x2600, 0x2600)  # NEAREST

        # shadow map
        self.shadow_size = SHADOW_MAP_SIZE
        self.shadow_tex = ctx.depth_texture((self.shadow_size, self.shadow_size))
        self.shadow_tex.compare_func = "<="
        self.shadow_tex.filter = (0x2601, 0x2601)
        self.shadow_fbo = ctx.framebuffer(depth_attachment=self.shadow_tex)

        base, _ = tx.material_table()
        sp = self.scene_prog
        scales = tx.layer_scales()
        facades = [tx.LAYER_INDEX[f"facade{k}"] for k in range(tx.N_FACADE_STYLES)]
        ratio = scales[facades] / scales[np.asarray(facades) + tx.N_FACADE_STYLES]
        assert np.allclose(ratio, ratio[0]), "facade styles share their tile sizes"
        self._set(sp, "u_floor_layer", (float(tx.N_FACADE_STYLES), *map(float, ratio[0]), 0.0))
        detail = np.c_[base.astype(np.float32), 1.0 / scales[base]]
        self._write(sp, "u_ground_detail", detail.astype(np.float32))
        self._set(sp, "u_puddle_layer", tx.LAYER_INDEX["puddles"])
        self._set(sp, "u_puddle_inv_scale", float(1.0 / scales[tx.LAYER_INDEX["puddles"], 0]))
        self._set(sp, "u_ground_floor_height", tx.GROUND_FLOOR_HEIGHT)
        self._set(sp, "u_ground_origin", tuple(float(v) for v in g.origin_xy))
        self._set(sp, "u_ground_inv_size", (1.0 / (gw * g.resolution), 1.0 / (gh * g.resolution)))
        self._set(sp, "u_ground_texels", (gw, gh))
        for prog in (sp, self.sky_prog):
            self._set(prog, "u_clouds_layer", tx.LAYER_INDEX["clouds"])
        # texture units: 0 array, 1 ground albedo, 2 ground ids, 3 shadow, 4 scene colour
        for prog in (sp, self.sky_prog):
            self._set(prog, "u_tex", 0)
        self._set(sp, "u_ground_albedo", 1)
        self._set(sp, "u_ground_id", 2)
        self._set(sp, "u_shadow", 3)
        self._set(self.post_prog, "u_scene", 4)

    def _target(self, width: int, height: int, tiles: int) -> _Target:
        key = (width, height, tiles)
        if key not in self._targets:
            if len(self._targets) > 8:
                for t in self._targets.values():
                    t.release()
                self._targets.clear()
            self._targets[key] = _Target(self.ctx, width, height, tiles)
        return self._targets[key]

    # ------------------------------------------------------------------ weather
    def _apply_weather(self, w: Weather) -> None:
        if w == self._weather:
            return
        sun = sun_direction(w)
        sun_rgb = tuple(float(c) * w.sun_intensity for c in w.sun_color)
        for prog in (self.scene_prog, self.sky_prog):
            self._set(prog, "u_sun_dir", tuple(float(v) for v in sun))
            self._set(prog, "u_sun_color", sun_rgb)
            self._set(prog, "u_ambient", float(w.ambient_intensity))
            self._set(prog, "u_sky_zenith", tuple(w.sky_zenith))
            self._set(prog, "u_sky_horizon", tuple(w.sky_horizon))
            self._set(prog, "u_cloudiness", float(w.cloudiness))
            self._set(prog, "u_cloud_color", tuple(w.cloud_color))
            self._set(prog, "u_fog_density", float(w.fog_density))
            fog_rgb = np.asarray(w.fog_color) * (0.35 + 0.5 * w.ambient_intensity)
            self._set(prog, "u_fog_rgb", tuple(float(v) for v in fog_rgb))
            self._set(prog, "u_exposure", float(w.exposure))
        self._set(self.sky_prog, "u_sky_haze", float((1.0 - np.exp(-w.fog_density * 600.0)) * 0.85))
        self._set(self.scene_prog, "u_wetness", float(w.wetness))
        self._set(self.scene_prog, "u_puddles", float(w.puddles))
        grey = np.sqrt(np.clip(np.asarray(w.fog_color) * (0.35 + 0.5 * w.ambient_intensity), 0, 1))
        # camera effects: in the post pass when one runs (blur/rain), else in the geometry pass
        self._post = w.rain > 0.0 or w.blur_px > 0.0
        for prog in (self.scene_prog, self.sky_prog, self.post_prog):
            active = (prog is self.post_prog) == self._post
            self._set(prog, "u_contrast", float(w.contrast) if active else 1.0)
            self._set(prog, "u_grey", tuple(float(v) for v in grey))
            self._set(prog, "u_noise", float(w.noise_sigma) / 255.0 if active else 0.0)
        self._set(self.post_prog, "u_rain", float(w.rain))
        use_shadow = self.shadows and w.sun_intensity > 0.2 and len(self.scene.mesh.positions) > 0
        self._set(self.scene_prog, "u_shadow_on", 1.0 if use_shadow else 0.0)
        if use_shadow:
            self._render_shadow_map(sun)
        self._weather = w

    def _render_shadow_map(self, sun: np.ndarray) -> None:
        key = tuple(np.round(sun, 9))
        if key == self._shadow_sun:
            return
        lo, hi = _scene_bounds(self.scene)
        corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        fwd = -sun
        up = np.array([0.0, 0.0, 1.0]) if abs(fwd[2]) < 0.99 else np.array([1.0, 0.0, 0.0])
        e1 = np.cross(fwd, up)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(e1, fwd)
        basis = np.stack([e1, e2, fwd])
        p = corners @ basis.T
        pmin, pmax = p.min(axis=0) - 1.0, p.max(axis=0) + 1.0
        scale = 2.0 / (pmax - pmin)
        M = np.eye(4)
        M[:3, :3] = basis * scale[:, None]
        M[:3, 3] = -(pmin + pmax) / 2.0 * scale
        self._shadow_from_world = M
        self._write(self.shadow_prog, "u_shadow_from_world", M.T.astype(np.float32))
        self._write(self.scene_prog, "u_shadow_from_world", M.T.astype(np.float32))
        # 6 cm of bias in depth units ([0, 1] covers pmax - pmin metres), more at grazing suns
        bias = 0.06 / (pmax[2] - pmin[2]) / max(abs(sun[2]), 0.15)
        self._set(self.scene_prog, "u_shadow_bias", float(bias))
        self.shadow_fbo.use()
        self.shadow_fbo.clear(depth=1.0)
        self.ctx.enable(self.ctx.DEPTH_TEST)
        self.ctx.depth_func = "<"
        self.shadow_vao.render(vertices=self._n_mesh_vertices)
        self.ctx.finish()
        self._shadow_sun = key

    # ------------------------------------------------------------------ rendering
    def render(
        self,
        world_from_cam: np.ndarray,
        weather: str | Weather = "ClearNoon",
        seed: int | Sequence[int] = 0,
        frame: int | Sequence[int] = 0,
        depth: bool = False,
        material: bool = False,
        K: np.ndarray | None = None,
        width: int | None = None,
        height: int | None = None,
        eye: int | Sequence[int] = 0,
    ) -> RenderOutput:
        """Render B cameras in one pass.

        ``world_from_cam``: (4, 4) or (B, 4, 4) float64 poses (OpenCV camera frame).
        ``weather``: a CARLA 0.8 name or a :class:`Weather`. ``seed``, ``frame``, ``eye``: ints or
        (B,) sequences; rain streaks and sensor noise of tile b are a function of
        ``(seed[b], frame[b], eye[b])`` only. ``K`` (3x3), ``width``, ``height``: override the
        renderer's defaults (a new size without ``K`` scales the default ``K`` to the same field
        of view). Returns :class:`RenderOutput` with arrays of leading size B.
        """
        w = get_weather(weather)
        poses = np.asarray(world_from_cam, np.float64)
        if poses.shape == (4, 4):
            poses = poses[None]
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise ValueError(f"world_from_cam must be (4,4) or (B,4,4), got {poses.shape}")
        B = len(poses)
        W = int(width or self.width)
        H = int(height or self.height)
        if K is None:
            K = scale_intrinsics(self.K, W / self.width, H / self.height)
        K = np.asarray(K, np.float64)
        seeds = np.broadcast_to(np.asarray(seed, np.int64), (B,))
        frames = np.broadcast_to(np.asarray(frame, np.int64), (B,))
        eyes = np.broadcast_to(np.asarray(eye, np.int64), (B,))
        if not np.isfinite(poses).all():
            raise ValueError("world_from_cam holds non-finite values")
        per_stack = max(1, min(MAX_STACK_PIXELS // H, MAX_STACK))
        with self._lock, self.ctx:  # make this renderer's context current (several may exist)
            self._apply_weather(w)
            rgb = np.empty((B, H, W, 3), np.uint8)
            dep = np.empty((B, H, W), np.float32) if depth else None
            mat = np.empty((B, H, W), np.uint8) if material else None
            for s0 in range(0, B, per_stack):
                s1 = min(B, s0 + per_stack)
                self._render_stack(
                    poses[s0:s1],
                    w,
                    K,
                    W,
                    H,
                    seeds[s0:s1],
                    frames[s0:s1],
                    eyes[s0:s1],
                    rgb[s0:s1],
                    None if dep is None else dep[s0:s1],
                    None if mat is None else mat[s0:s1],
                )
        return RenderOutput(rgb, dep, mat)

    def _render_stack(
        self, poses, w: Weather, K, W, H, seeds, frames, eyes, rgb_out, depth_out, mat_out
    ) -> None:
        ctx = self.ctx
        n = len(poses)
        want_mat = mat_out is not None
        tgt = self._target(W, H, n)
        fbo = tgt.scene_fbo if want_mat else tgt.rgb_fbo
        proj = gl_projection(K, W, H)
        cam_from_world = np.linalg.inv(poses)
        clip_from_world = proj[None] @ cam_from_world
        sp, sky = self.scene_prog, self.sky_prog

        streams = np.zeros(MAX_STACK, np.uint32)
        streams[:n] = _stream_hash(seeds, frames, eyes)
        for prog in (sp, sky, self.post_prog):
            self._write(prog, "u_streams", streams)
            self._set(prog, "u_tile_height", H)
        self._set(sky, "u_width", W)
        fbo.use()
        ctx.viewport = (0, 0, W, H * n)
        fbo.clear(0.0, 0.0, 0.0, 1.0, depth=1.0)
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE)
        self.tex.use(0)
        self.ground_albedo.use(1)
        self.ground_id.use(2)
        self.shadow_tex.use(3)
        intr = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], np.float32)
        for prog in (sp, sky):
            self._set(prog, "u_intrinsics", tuple(float(v) for v in intr))
        self._set(sp, "u_tiles_total", n)
        self._set(sky, "u_tiles_total", n)
        for c0 in range(0, n, MAX_TILES):
            c1 = min(n, c0 + MAX_TILES)
            m = c1 - c0
            cfw = np.zeros((MAX_TILES, 4, 4), np.float32)
            cfw[:m] = clip_from_world[c0:c1]
            self._write(sp, "u_clip_from_world", np.ascontiguousarray(cfw.transpose(0, 2, 1)))
            cam = np.zeros((MAX_TILES, 3), np.float32)
            cam[:m] = poses[c0:c1, :3, 3]
            self._write(sp, "u_cam_pos", cam)
            self._set(sp, "u_tile_offset", c0)
            rot = np.zeros((MAX_TILES, 3, 3), np.float32)
            rot[:m] = poses[c0:c1, :3, :3]
            self._write(sky, "u_world_from_cam_rot", np.ascontiguousarray(rot.transpose(0, 2, 1)))
            self._set(sky, "u_tile_offset", c0)
            visible = _visible_cells(clip_from_world[c0:c1], self._cell_boxes)
            if not self.cull:
                visible[:] = True
            # groups of cameras, each flushed to llvmpipe's rasteriser threads as soon as it is
            # drawn, so the next group's vertex work on this thread overlaps their shading
            group = max(1, self.flush_pixels // (W * H)) if self.flush_pixels else m
            for g0 in range(0, m, group):
                g1 = min(m, g0 + group)
                ctx.depth_func = "<"
                self._draw_geometry(visible, g0, g1, fbo, want_mat)
                # sky behind everything (depth test LEQUAL at the far plane)
                ctx.depth_func = "<="
                self._set(sky, "u_first_instance", g0)
                self.sky_vaos[want_mat].render(vertices=3, instances=g1 - g0)
                if g1 < m or c1 < n:
                    _gl_flush()

        if self._post:  # blur, rain, contrast and noise over the whole stack
            ctx.disable(ctx.DEPTH_TEST)
            tgt.out_fbo.use()
            ctx.viewport = (0, 0, W, H * n)
            tgt.color.use(4)
            pp = self.post_prog
            self._set(pp, "u_blur", float(w.blur_px) * H / 512.0)
            self._set(pp, "u_scale", H / 512.0)
            self.empty_vao_post.render(vertices=3)
            tgt.out_fbo.read_into(rgb_out, components=3)
        else:
            fbo.read_into(rgb_out, components=3, attachment=0)
        if depth_out is not None:
            fbo.read_into(depth_out, attachment=-1, dtype="f4")
            depth_out[:] = depth_from_window_z(depth_out)
        if want_mat:
            tgt.scene_fbo.read_into(mat_out, components=1, attachment=1)

    def _draw_geometry(self, visible: np.ndarray, g0: int, g1: int, fbo, want_mat: bool) -> None:
        """Draw the mesh for cameras ``g0 .. g1`` of the chunk (instance b = camera b), only the
        cells ``visible`` (chunk cameras, cells) in its frustum as merged contiguous ranges; then
        the ground quads for these cameras at once."""
        m = g1 - g0
        if len(self._cell_ranges):
            mesh_prog, mesh_vao = self.mesh_progs[want_mat], self.mesh_vaos[want_mat]
            first, count = self._cell_ranges[:, 0], self._cell_ranges[:, 1]
            if self.cull:
                # outward faces are CCW seen from outside; the OpenCV row order (window y grows
                # with v) mirrors the image, so front faces are clockwise in window space
                self.ctx.enable(self.ctx.CULL_FACE)
                self.ctx.front_face = "cw"
                self.ctx.cull_face = "back"
            first_instance = mesh_prog["u_first_instance"]
            pending = 0
            for b in range(g0, g1):
                cells = np.flatnonzero(visible[b])
                if not len(cells):
                    continue
                # merge runs of consecutive cells into one draw
                breaks = np.flatnonzero(np.diff(cells) != 1)
                run_starts = cells[np.r_[0, breaks + 1]]
                run_ends = cells[np.r_[breaks, len(cells) - 1]]
                first_instance.value = b
                for c0, c1 in zip(run_starts.tolist(), run_ends.tolist()):
                    start = int(first[c0])
                    n_vert = int(first[c1] + count[c1]) - start
                    mesh_vao.render(vertices=n_vert, first=start, instances=1)
                    pending += n_vert
                    if self.flush_vertices and pending >= self.flush_vertices:
                        _gl_flush()
                        pending = 0
            first_instance.value = 0
        ctx = self.ctx
        ctx.disable(ctx.CULL_FACE)
        road, kerb = self._n_mesh_vertices, self._n_mesh_vertices + 6  # two quads, 6 vertices
        # ground: a depth prepass of the kerb level keeps it where the raster is raised (discard);
        # the kerb level is then shaded with depth test EQUAL and the road level with LESS (it
        # lies below the kerb level, and the curb walls of the mesh hide it under raised
        # ground), so each visible ground pixel is shaded once, with early depth test
        off, on = (False,) * 4, (True,) * 4
        fbo.color_mask = (off, off) if want_mat else off
        self._set(self.ground_depth_prog, "u_first_instance", g0)
        self.ground_depth_vao.render(vertices=6, first=kerb, instances=m)
        fbo.color_mask = (on, on) if want_mat else on
        self._set(self.ground_progs[want_mat], "u_first_instance", g0)
        ctx.depth_func = "=="
        self.ground_vaos[want_mat].render(vertices=6, first=kerb, instances=m)
        ctx.depth_func = "<"
        self.ground_vaos[want_mat].render(vertices=6, first=road, instances=m)

    def render_stereo(
        self,
        rig: StereoRig,
        world_from_vehicle: np.ndarray,
        weather: str | Weather = "ClearNoon",
        seed: int = 0,
        frame: int = 0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Left and right (H, W, 3) uint8 images of ``rig`` on the car at ``world_from_vehicle``
        (4x4), rendered as one batch of two (one pass, one readback)."""
        poses = np.stack(
            [rig.world_from_left(world_from_vehicle), rig.world_from_right(world_from_vehicle)]
        )
        out = self.render(
            poses, weather, seed, frame, K=rig.K, width=rig.width, height=rig.height, eye=(0, 1)
        )
        return out.rgb[0], out.rgb[1]

    def close(self) -> None:
        """Release the GL context and its buffers."""
        if self.ctx is None:
            return
        with self.ctx:
            for t in self._targets.values():
                t.release()
            self._targets.clear()
        self.ctx.release()
        self.ctx = None

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ----------------------------------------------------------------------------- a small scene


def box_mesh(
    lo: Sequence[float],
    hi: Sequence[float],
    material: int,
    style: int = 0,
    color: Sequence[float] = (1.0, 1.0, 1.0),
) -> Mesh:
    """An axis-aligned box (world metres) as 12 triangles, outward normals, uv in metres
    (u along the face, v = height above the box bottom on the side faces)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    faces = [  # corners counter-clockwise seen from outside, normal
        ([(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)], (0, -1, 0)),
        ([(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)], (1, 0, 0)),
        ([(x1, y1, z0), (x0, y1, z0), (x0, y1, z1), (x1, y1, z1)], (0, 1, 0)),
        ([(x0, y1, z0), (x0, y0, z0), (x0, y0, z1), (x0, y1, z1)], (-1, 0, 0)),
        ([(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)], (0, 0, 1)),
        ([(x0, y1, z0), (x1, y1, z0), (x1, y0, z0), (x0, y0, z0)], (0, 0, -1)),
    ]
    pos, nrm, uv = [], [], []
    for corners, n in faces:
        c = np.asarray(corners)
        if n[2] == 0:
            along = np.linalg.norm(c[1, :2] - c[0, :2])
            quad_uv = [(0, 0), (along, 0), (along, z1 - z0), (0, z1 - z0)]
        else:
            quad_uv = [tuple(p[:2]) for p in c]
        for i in (0, 1, 2, 0, 2, 3):
            pos.append(c[i])
            nrm.append(n)
            uv.append(quad_uv[i])
    k = len(pos)
    return Mesh(
        np.asarray(pos, np.float32),
        np.asarray(nrm, np.float32),
        np.asarray(uv, np.float32),
        np.full(k, material, np.uint8),
        np.full(k, style, np.uint8),
        np.tile(np.asarray(color, np.float32), (k, 1)),
    )


def synthetic_scene(size_m: float = 80.0, resolution: float = 0.1, seed: int = 0) -> Scene:
    """A small deterministic street scene for tests and benchmarks, independent of the town:
    a 10 m wide road along world x through the centre (y = 0), raised sidewalks, grass beyond,
    a row of facade boxes on both sides, a few poles and signs. Ground raster centred on (0, 0).
    """
    from slamsteer.sim.scene import GroundRaster, Material

    rng = np.random.default_rng(seed)
    n = int(round(size_m / resolution))
    half = size_m / 2.0
    y = -half + (np.arange(n) + 0.5) * resolution
    x = -half + (np.arange(n) + 0.5) * resolution
    Y, X = np.meshgrid(y, x, indexing="ij")
    material = np.full((n, n), int(Material.GRASS), np.uint8)
    material[np.abs(Y) < 9.0] = Material.SIDEWALK
    material[np.abs(Y) < 5.0] = Material.ASPHALT
    dash = (np.abs(Y) < 0.08) & ((X % 6.0) < 3.0)
    material[dash] = Material.MARKING
    edge = np.abs(np.abs(Y) - 4.6) < 0.07
    material[edge] = Material.MARKING
    raised = np.abs(Y) >= 5.0
    albedo = np.zeros((n, n, 3), np.uint8)
    palette = {
        Material.ASPHALT: (70, 70, 72),
        Material.MARKING: (225, 225, 220),
        Material.SIDEWALK: (160, 155, 150),
        Material.GRASS: (70, 110, 45),
    }
    for mat, col in palette.items():
        albedo[material == mat] = col
    wet = np.where(material == Material.GRASS, 0, 255).astype(np.uint8)
    ground = GroundRaster((-half, -half), resolution, albedo, wet, material, raised)

    meshes = [
        box_mesh((-half, -5.0, 0.0), (half, -4.9, 0.15), Material.CURB),
        box_mesh((-half, 4.9, 0.0), (half, 5.0, 0.15), Material.CURB),
    ]
    for side in (-1, 1):
        xs = -half + 2.0
        style = 0
        while xs < half - 6.0:
            length = float(rng.uniform(8.0, 16.0))
            height = float(rng.uniform(6.0, 18.0))
            y0 = side * 10.0
            y1 = side * (10.0 + rng.uniform(8.0, 12.0))
            color = rng.uniform(0.55, 1.0, 3)
            meshes.append(
                box_mesh(
                    (xs, min(y0, y1), 0.0),
                    (xs + length, max(y0, y1), height),
                    Material.FACADE,
                    style % 8,
                    color,
                )
            )
            xs += length + float(rng.uniform(1.0, 4.0))
            style += 1
        for px in np.arange(-half + 6.0, half - 6.0, 15.0):
            meshes.append(
                box_mesh(
                    (px - 0.06, side * 7.0 - 0.06, 0.15),
                    (px + 0.06, side * 7.0 + 0.06, 3.0),
                    Material.POLE,
                )
            )
            meshes.append(
                box_mesh(
                    (px - 0.4, side * 7.0 - 0.03, 2.2),
                    (px + 0.4, side * 7.0 + 0.03, 3.0),
                    Material.SIGN,
                    int(px) % 4,
                )
            )
    return Scene("synthetic", ground, Mesh.concat(meshes), curb_height=0.15, seed=seed)


def town_contact_sheet(
    out: str | os.PathLike,
    town: str = "town1",
    s: float = 120.0,
    size: int = 256,
    seed: int = 0,
    frame: int = 0,
    cols: int = 5,
) -> tuple[Any, tuple[float, float, float]]:
    """Write the contact sheet of ``town`` (a name or .yaml path) to ``out`` (.png or .jpg): the
    left camera of the car's default :class:`~slamsteer.camera.StereoRig` at ``size`` x ``size``,
    on the route at arc length ``s`` (m), in every weather (:func:`weather_contact_sheet`).
    Returns the town and the rear-axle pose ``(x, y, yaw)`` (m, m, rad) it was drawn at."""
    from slamsteer.errors import UserError
    from slamsteer.geometry import world_from_vehicle
    from slamsteer.io.atomic import write_image
    from slamsteer.sim.town import load_town

    if Path(out).suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise UserError(f"{out}: the contact sheet must be a .png or .jpg file")
    town_ = load_town(town)
    x, y, yaw = (float(v) for v in town_.route().pose_at(s))
    rig = StereoRig(width=size, height=size)
    pose = rig.world_from_left(world_from_vehicle(x, y, yaw))
    with Renderer(town_.scene(), size, size, rig.K) as renderer:
        sheet = weather_contact_sheet(renderer, pose, size, rig.K, seed, frame, cols)
    write_image(Path(out), sheet, png_compression=9)
    return town_, (x, y, yaw)


def weather_contact_sheet(
    renderer: Renderer,
    world_from_cam: np.ndarray,
    size: int = 256,
    K: np.ndarray | None = None,
    seed: int = 0,
    frame: int = 0,
    cols: int = 5,
    weathers: Sequence[str] | None = None,
) -> np.ndarray:
    """One pose in every weather, as a labelled grid: (rows*(size+label), cols*size, 3) uint8 RGB.

    ``world_from_cam`` 4x4 (OpenCV camera); ``K`` the intrinsics at ``size`` x ``size`` (default:
    the renderer's, scaled to the size).
    """
    import cv2

    from slamsteer.sim.weather import WEATHER_NAMES

    names = list(weathers or WEATHER_NAMES)
    label_h = max(14, size // 12)
    rows = (len(names) + cols - 1) // cols
    sheet = np.full((rows * (size + label_h), cols * size, 3), 255, np.uint8)
    scale = label_h / 30.0
    for i, name in enumerate(names):
        img = renderer.render(
            world_from_cam, name, seed=seed, frame=frame, K=K, width=size, height=size
        ).rgb[0]
        r, c = divmod(i, cols)
        y0, x0 = r * (size + label_h), c * size
        sheet[y0 + label_h : y0 + label_h + size, x0 : x0 + size] = img
        cv2.putText(
            sheet,
            name,
            (x0 + 4, y0 + int(label_h * 0.75)),
            cv2.FONT_HERSHEY_SIMPLEX,
            scale,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    return sheet
