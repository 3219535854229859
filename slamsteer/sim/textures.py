"""Procedural textures of the town, as one texture array for the renderer.

Deterministic numpy: the same code gives the same texels on every machine (fixed seeds, no
randomness from the clock). Every layer is a seamless ``TEX_SIZE`` x ``TEX_SIZE`` RGBA8 tile; the
renderer samples it with trilinear + anisotropic mip-mapping, so that distant texture is filtered
by its screen footprint and does not shimmer from frame to frame.

Layers and what they mean (``LAYERS`` lists them, ``material_table()`` maps scene materials):

- ground detail (asphalt grain, paving, grass, kerb concrete): grey-level modulation, value 128 is
  "no change" (the shader multiplies the ground raster albedo by ``2 * detail``);
- facades, styles 0..7, upper floors and a ground-floor variant (doors, shop windows): colour in
  RGB, alpha = 1 where the wall is tinted by the building's vertex colour, 0 on glass/frames;
- roof, bark, foliage, pole metal, sign faces 0..3: colour, alpha = tint mask as for facades;
- ``puddles`` and ``clouds``: low-frequency masks in R (wet patches on the road, cloud cover).

Texture coordinates are metres along the surface (``Mesh.uv``); each layer declares the
physical size (u, v metres) of one tile.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy import ndimage

from slamsteer.sim.scene import Material

TEX_SIZE = 256


@dataclass(frozen=True)
class Layer:
    """One tile of the texture array: its name and the physical size of the tile (metres)."""

    name: str
    scale_u: float
    scale_v: float


N_FACADE_STYLES = 8
N_SIGN_STYLES = 4

LAYERS: tuple[Layer, ...] = (
    Layer("asphalt", 2.0, 2.0),
    Layer("paving", 1.6, 1.6),
    Layer("grass", 2.5, 2.5),
    Layer("curb", 1.0, 0.3),
    *(Layer(f"facade{k}", 6.0, 6.0) for k in range(N_FACADE_STYLES)),
    *(Layer(f"facade{k}_ground", 6.0, 3.5) for k in range(N_FACADE_STYLES)),
    Layer("roof", 3.0, 3.0),
    Layer("bark", 0.8, 1.6),
    Layer("foliage", 1.5, 1.5),
    Layer("pole", 0.5, 1.0),
    *(Layer(f"sign{k}", 0.7, 0.7) for k in range(N_SIGN_STYLES)),  # the town's 0.7 m plates
    Layer("puddles", 24.0, 24.0),
    Layer("clouds", 1.0, 1.0),
)
LAYER_INDEX: dict[str, int] = {layer.name: i for i, layer in enumerate(LAYERS)}

#: Height (m) below which a facade shows its ground-floor layer.
GROUND_FLOOR_HEIGHT = 3.5


def material_table() -> tuple[np.ndarray, np.ndarray]:
    """Per :class:`Material` id: (first layer index, number of style layers), int32 arrays (16,).

    Facades pick ``first + style % count`` (ground floor: + ``N_FACADE_STYLES``); signs likewise.
    """
    base = np.full(16, LAYER_INDEX["curb"], np.int32)
    count = np.ones(16, np.int32)
    pairs = {
        Material.ASPHALT: "asphalt",
        Material.MARKING: "asphalt",
        Material.SIDEWALK: "paving",
        Material.CURB: "curb",
        Material.GRASS: "grass",
        Material.FACADE: "facade0",
        Material.ROOF: "roof",
        Material.TRUNK: "bark",
        Material.FOLIAGE: "foliage",
        Material.POLE: "pole",
        Material.SIGN: "sign0",
    }
    for mat, name in pairs.items():
        base[int(mat)] = LAYER_INDEX[name]
    count[int(Material.FACADE)] = N_FACADE_STYLES
    count[int(Material.SIGN)] = N_SIGN_STYLES
    return base, count


# ----------------------------------------------------------------------------- noise helpers


def _periodic_noise(
    rng: np.random.Generator, cells: int, size: int = TEX_SIZE, order: int = 3
) -> np.ndarray:
    """Seamless value noise in [0, 1]-ish: a random ``cells`` x ``cells`` grid, upsampled with
    wrap."""
    grid = rng.random((cells, cells))
    out = ndimage.zoom(grid, size / cells, order=order, mode="grid-wrap", grid_mode=True)
    return out[:size, :size]


def _fbm(
    rng: np.random.Generator,
    base_cells: int = 4,
    octaves: int = 5,
    gain: float = 0.5,
    size: int = TEX_SIZE,
) -> np.ndarray:
    """Fractal sum of periodic noises, normalised to [0, 1]."""
    total = np.zeros((size, size))
    amp, norm = 1.0, 0.0
    cells = base_cells
    for _ in range(octaves):
        if cells > size:
            break
        total += amp * _periodic_noise(rng, cells, size, order=3 if cells < size else 0)
        norm += amp
        amp *= gain
        cells *= 2
    total /= norm
    lo, hi = total.min(), total.max()
    return (total - lo) / max(hi - lo, 1e-9)


def _coords(size: int = TEX_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """Texel centres in [0, 1): (u, v) arrays (size, size), v = row (upwards on the surface)."""
    t = (np.arange(size) + 0.5) / size
    v, u = np.meshgrid(t, t, indexing="ij")
    return u, v


def _rgba(rgb: np.ndarray, alpha: np.ndarray | float = 1.0) -> np.ndarray:
    out = np.empty(rgb.shape[:2] + (4,), np.uint8)
    out[..., :3] = np.clip(rgb * 255.0 + 0.5, 0, 255)
    out[..., 3] = np.clip(np.broadcast_to(alpha, rgb.shape[:2]) * 255.0 + 0.5, 0, 255)
    return out


def _grey(detail: np.ndarray) -> np.ndarray:
    """Detail modulation layer: 0.5 (=128) means "unchanged"."""
    return _rgba(np.repeat(np.clip(detail, 0, 1)[..., None], 3, axis=2))


# ----------------------------------------------------------------------------- ground details


def _asphalt(rng: np.random.Generator) -> np.ndarray:
    grain = rng.random((TEX_SIZE, TEX_SIZE))
    speck = (rng.random((TEX_SIZE, TEX_SIZE)) > 0.93) * rng.uniform(-0.5, 0.6, (TEX_SIZE, TEX_SIZE))
    blotch = _fbm(rng, 4, 4)
    detail = 0.5 + 0.16 * (grain - 0.5) + 0.18 * speck + 0.14 * (blotch - 0.5)
    # a few cracks: thin dark random walks
    for _ in range(3):
        y, x = rng.integers(0, TEX_SIZE, 2)
        direction = rng.uniform(0, 2 * np.pi)
        for _ in range(160):
            direction += rng.normal(0, 0.35)
            x = (x + np.cos(direction)) % TEX_SIZE
            y = (y + np.sin(direction)) % TEX_SIZE
            detail[int(y), int(x)] *= 0.55
    return _grey(detail)


def _paving(rng: np.random.Generator) -> np.ndarray:
    u, v = _coords()
    tiles = 4  # 0.4 m slabs over a 1.6 m tile
    su, sv = (u * tiles) % 1.0, (v * tiles) % 1.0
    ij = (np.floor(u * tiles) + tiles * np.floor(v * tiles)).astype(int)
    slab_tone = rng.uniform(-0.08, 0.08, tiles * tiles)[ij]
    joint = np.minimum(np.minimum(su, 1 - su), np.minimum(sv, 1 - sv)) < 0.035
    detail = 0.5 + slab_tone + 0.1 * (rng.random(u.shape) - 0.5) + 0.1 * (_fbm(rng, 8, 4) - 0.5)
    detail = np.where(joint, 0.3, detail)
    return _grey(detail)


def _grass(rng: np.random.Generator) -> np.ndarray:
    blades = rng.random((TEX_SIZE, TEX_SIZE))
    blades = ndimage.uniform_filter1d(blades, 5, axis=0, mode="wrap")  # vertical-ish streaks
    clumps = _fbm(rng, 4, 5)
    detail = 0.5 + 0.35 * (blades - 0.5) * 2 + 0.2 * (clumps - 0.5)
    return _grey(detail)


def _curb(rng: np.random.Generator) -> np.ndarray:
    u, _ = _coords()
    joint = (u * 1.0) % 1.0 < 0.02  # one joint per metre
    detail = 0.55 + 0.12 * (rng.random(u.shape) - 0.5) + 0.12 * (_fbm(rng, 4, 4) - 0.5)
    detail = np.where(joint, 0.3, detail)
    return _grey(detail)


# ----------------------------------------------------------------------------- facades

_WALL_BASE = (  # per style: base wall grey (tinted by vertex colour), pattern kind
    (0.80, "brick"),
    (0.85, "brick_fine"),
    (0.78, "panels"),
    (0.90, "plaster"),
    (0.55, "glass"),
    (0.75, "stone"),
    (0.82, "siding"),
    (0.70, "strips"),
)


def _wall_pattern(kind: str, rng: np.random.Generator, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Grey wall pattern in [0, 1] for a 6 m x 6 m (or 6 x 3.5 m) tile; u, v in [0, 1)."""
    noise = 0.06 * (rng.random(u.shape) - 0.5) + 0.1 * (_fbm(rng, 6, 4) - 0.5)
    if kind.startswith("brick"):
        rows = 60 if kind == "brick" else 80  # 10 cm / 7.5 cm courses on 6 m
        cols = 24 if kind == "brick" else 30
        r = np.floor(v * rows)
        uu = u * cols + 0.5 * (r % 2)
        ij = (np.floor(uu) % cols + cols * r).astype(int)
        tone = rng.uniform(-0.12, 0.12, rows * cols + cols)[ij % (rows * cols + cols)]
        mortar = ((v * rows) % 1.0 < 0.14) | (uu % 1.0 < 0.06)
        return np.where(mortar, 0.95, 0.75 + tone) + noise
    if kind == "panels":
        mortar = ((u * 4) % 1.0 < 0.015) | ((v * 4) % 1.0 < 0.015)
        ij = (np.floor(u * 4) + 4 * np.floor(v * 4)).astype(int)
        tone = rng.uniform(-0.06, 0.06, 16)[ij]
        return np.where(mortar, 0.45, 0.85 + tone) + noise
    if kind == "plaster":
        return 0.9 + 1.5 * noise
    if kind == "glass":
        mullion = ((u * 8) % 1.0 < 0.05) | ((v * 4) % 1.0 < 0.05)
        return np.where(mullion, 0.9, 0.6) + noise
    if kind == "stone":
        rows = 15
        r = np.floor(v * rows)
        uu = u * 8 + 0.37 * (r % 3)
        ij = (np.floor(uu) % 8 + 8 * r).astype(int)
        tone = rng.uniform(-0.15, 0.15, rows * 8)[ij]
        joint = ((v * rows) % 1.0 < 0.06) | (uu % 1.0 < 0.03)
        return np.where(joint, 0.5, 0.8 + tone) + noise
    if kind == "siding":
        board = (v * 40) % 1.0
        return 0.8 + 0.15 * board - 0.25 * (board < 0.08) + noise
    # strips
    band = (v * 6) % 1.0 < 0.3
    return np.where(band, 0.55, 0.9) + noise


def _windows(
    rng: np.random.Generator,
    u: np.ndarray,
    v: np.ndarray,
    style: int,
    ground: bool,
    rgb: np.ndarray,
    tint: np.ndarray,
) -> None:
    """Paint windows (and on the ground floor a door or shop window) into ``rgb``/``tint``."""
    if ground:
        spans = [(0.08, 0.30, 0.05, 0.62, "door"), (0.40, 0.92, 0.22, 0.78, "shop")]
        if style % 2:
            spans = [(0.06, 0.46, 0.18, 0.78, "shop"), (0.60, 0.80, 0.03, 0.63, "door")]
    else:
        n_cols = 2 if style % 3 else 3
        width = 0.55 / n_cols
        spans = []
        for floor in range(2):
            for col in range(n_cols):
                u0 = (col + 0.5) / n_cols - width / 2
                v0 = floor * 0.5 + 0.15
                spans.append((u0, u0 + width, v0, v0 + 0.24, "window"))
    frame = 0.012
    for u0, u1, v0, v1, kind in spans:
        inside = (u >= u0) & (u < u1) & (v >= v0) & (v < v1)
        if not inside.any():
            continue
        core = (u >= u0 + frame) & (u < u1 - frame) & (v >= v0 + frame) & (v < v1 - frame)
        frame_col = np.array([0.92, 0.92, 0.9]) if style % 2 == 0 else np.array([0.25, 0.22, 0.2])
        rgb[inside & ~core] = frame_col
        tint[inside] = 0.0
        if kind == "door":
            wood = np.array([0.35, 0.22, 0.12]) * (0.8 + 0.4 * rng.random())
            grainv = 0.85 + 0.15 * np.sin(u[core] * 900.0 + 3 * rng.random())
            rgb[core] = wood * grainv[:, None]
            knob = core & (np.abs(u - (u1 - 0.03)) < 0.006) & (np.abs(v - (v0 + v1) / 2) < 0.01)
            rgb[knob] = (0.85, 0.75, 0.3)
            continue
        sky = np.clip((v[core] - v0) / (v1 - v0), 0, 1)
        glass = np.stack([0.15 + 0.25 * sky, 0.2 + 0.3 * sky, 0.28 + 0.35 * sky], axis=1)
        glass *= 0.8 + 0.4 * rng.random()
        rgb[core] = glass
        # muntins: a cross in every window, or a shop sign band
        if kind == "window":
            mid_u, mid_v = (u0 + u1) / 2, (v0 + v1) / 2
            cross = core & ((np.abs(u - mid_u) < frame * 0.6) | (np.abs(v - mid_v) < frame * 0.6))
            rgb[cross] = frame_col
            # curtains on some windows
            if rng.random() < 0.5:
                curtain = core & (u < u0 + (u1 - u0) * rng.uniform(0.15, 0.35))
                rgb[curtain] = rng.uniform(0.4, 0.9, 3)
        else:
            band = (u >= u0) & (u < u1) & (v >= v1) & (v < v1 + 0.08)
            rgb[band] = rng.uniform(0.2, 0.9, 3)
            tint[band] = 0.0
            letters = band & ((np.floor(u * 120) % 3) == 0) & (((v - v1) * 100) % 8 > 2)
            rgb[letters] = (0.95, 0.95, 0.95)


def _facade(style: int, ground: bool) -> np.ndarray:
    rng = np.random.default_rng(1000 + 17 * style + (7 if ground else 0))
    u, v = _coords()  # the ground-floor tile is 6 m x 3.5 m, the upper one 6 m x 6 m
    base, kind = _WALL_BASE[style]
    wall = np.clip(_wall_pattern(kind, rng, u, v) * base / 0.8, 0, 1)
    rgb = np.repeat(wall[..., None], 3, axis=2)
    tint = np.ones(u.shape)
    _windows(rng, u, v, style, ground, rgb, tint)
    # row k holds texture t = (k + 0.5) / size: row 0 is the bottom of the wall, as GL samples it
    return _rgba(np.clip(rgb, 0, 1), tint)


# ----------------------------------------------------------------------------- props


def _roof(rng: np.random.Generator) -> np.ndarray:
    u, v = _coords()
    shingle = (v * 20) % 1.0
    rowv = np.floor(v * 20)
    jt = ((u * 12 + 0.5 * (rowv % 2)) % 1.0) < 0.05
    g = 0.55 + 0.25 * shingle - 0.3 * jt + 0.1 * (_fbm(rng, 8, 4) - 0.5)
    return _rgba(np.repeat(np.clip(g, 0, 1)[..., None], 3, axis=2))


def _bark(rng: np.random.Generator) -> np.ndarray:
    u, _ = _coords()
    n = _periodic_noise(rng, 16)
    ridges = np.sin(2 * np.pi * (u * 10 + 0.6 * n)) * 0.5 + 0.5
    ridges = np.clip(ridges, 0, 1) ** 2
    g = 0.45 + 0.45 * ridges + 0.15 * (_fbm(rng, 8, 4) - 0.5)
    rgb = np.stack([g * 0.55, g * 0.42, g * 0.3], axis=2)
    return _rgba(np.clip(rgb, 0, 1), 0.3)


def _foliage(rng: np.random.Generator) -> np.ndarray:
    leaves = _fbm(rng, 16, 4, gain=0.7)
    dots = ndimage.uniform_filter(rng.random((TEX_SIZE, TEX_SIZE)), 3, mode="wrap")
    g = np.clip(0.35 + 0.7 * (leaves - 0.5) + 1.5 * (dots - 0.5), 0, 1)
    rgb = np.stack([0.25 + 0.35 * g, 0.45 + 0.5 * g, 0.18 + 0.25 * g], axis=2)
    return _rgba(np.clip(rgb, 0, 1), 1.0)


def _pole(rng: np.random.Generator) -> np.ndarray:
    u, v = _coords()
    g = (
        0.7
        + 0.1 * np.cos(2 * np.pi * u)
        + 0.08 * (_fbm(rng, 4, 4) - 0.5)
        - 0.2 * ((v * 4) % 1.0 < 0.03)
    )
    return _rgba(np.repeat(np.clip(g, 0, 1)[..., None], 3, axis=2), 1.0)


def _sign(style: int) -> np.ndarray:
    """Sign faces: 0 stop-like red octagon, 1 blue disc with arrow, 2 speed limit, 3 warning."""
    u, v = _coords()
    x, y = 2 * u - 1, 2 * v - 1
    r = np.hypot(x, y)
    rgb = np.full(u.shape + (3,), 0.55)
    if style == 0:
        octa = np.maximum(np.maximum(np.abs(x), np.abs(y)), (np.abs(x) + np.abs(y)) / np.sqrt(2))
        rgb[octa < 0.95] = (0.95, 0.95, 0.95)
        rgb[octa < 0.88] = (0.8, 0.08, 0.08)
        bar = (np.abs(y) < 0.14) & (np.abs(x) < 0.6) & (((x + 1) * 8).astype(int) % 2 == 0)
        rgb[bar & (octa < 0.88)] = (0.95, 0.95, 0.95)
    elif style == 1:
        rgb[r < 0.92] = (0.1, 0.25, 0.75)
        arrow = ((np.abs(x) < 0.12) & (y > -0.6) & (y < 0.3)) | (
            (y >= 0.3) & (y < 0.7) & (np.abs(x) < (0.7 - y))
        )
        rgb[arrow & (r < 0.92)] = (0.97, 0.97, 0.97)
    elif style == 2:
        rgb[r < 0.95] = (0.85, 0.1, 0.1)
        rgb[r < 0.78] = (0.97, 0.97, 0.97)
        digits = (np.abs(y) < 0.35) & (np.abs(x) < 0.45) & (((x + 0.45) * 10).astype(int) % 3 == 0)
        rgb[digits] = (0.05, 0.05, 0.05)
    else:
        tri = (y > -0.8) & (np.abs(x) < (0.9 - (y + 0.8) * 0.55))
        rgb[tri] = (0.95, 0.8, 0.1)
        bang = (np.abs(x) < 0.07) & (((y > -0.15) & (y < 0.45)) | ((y > -0.45) & (y < -0.3)))
        rgb[bang & tri] = (0.05, 0.05, 0.05)
    return _rgba(rgb, 0.0)


def _puddles(rng: np.random.Generator) -> np.ndarray:
    p = _fbm(rng, 4, 5, gain=0.55)
    mask = np.clip((p - 0.45) * 4.0, 0, 1)
    return _grey(mask)


def _clouds(rng: np.random.Generator) -> np.ndarray:
    c = _fbm(rng, 4, 6, gain=0.6)
    return _grey(c)


@lru_cache(maxsize=1)
def build_texture_array() -> np.ndarray:
    """All layers, (len(LAYERS), TEX_SIZE, TEX_SIZE, 4) uint8; row 0 is texture t = 0 (bottom).

    Deterministic; cached per process (about a second of numpy on first use).
    """
    out = np.empty((len(LAYERS), TEX_SIZE, TEX_SIZE, 4), np.uint8)

    def rng(k: int) -> np.random.Generator:
        return np.random.default_rng(7919 * (k + 1))

    makers = {
        "asphalt": lambda: _asphalt(rng(0)),
        "paving": lambda: _paving(rng(1)),
        "grass": lambda: _grass(rng(2)),
        "curb": lambda: _curb(rng(3)),
        "roof": lambda: _roof(rng(4)),
        "bark": lambda: _bark(rng(5)),
        "foliage": lambda: _foliage(rng(6)),
        "pole": lambda: _pole(rng(7)),
        "puddles": lambda: _puddles(rng(8)),
        "clouds": lambda: _clouds(rng(9)),
    }
    for i, layer in enumerate(LAYERS):
        name = layer.name
        if name.startswith("facade"):
            style = int(name[6])
            out[i] = _facade(style, name.endswith("_ground"))
        elif name.startswith("sign"):
            out[i] = _sign(int(name[4:]))
        else:
            out[i] = makers[name]()
    return out


def layer_scales() -> np.ndarray:
    """(len(LAYERS), 2) float32: metres covered by one tile along u and v."""
    return np.array([(layer.scale_u, layer.scale_v) for layer in LAYERS], np.float32)
