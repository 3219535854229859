"""Unpaired CloudyNoon -> other-weather image translation (DESIGN.md section 3, weather
robustness; issue 14): the data with its pairing guard, three generator families, the training
loop of ``slamsteer train training/gan.yaml`` and :class:`Translator` for the student.

Images are uint8 RGB (B, S, S, 3) made by :func:`slamsteer.labels.observe.observation` (a labels
dataset's ``images/``); inside the networks they are float (B, 3, S, S) in [-1, 1]
(:func:`slamsteer.learn.model.to_tensor`). Domain 0 is the source weather (CloudyNoon), domains
1..n the target weathers, in the config's order.

**Unpaired by construction.** The simulator can render one pose in two weathers; such pairs may
only measure translation quality. Every image has a world position (x, y) in metres, the left
camera's ``world_from_cam`` translation from its run's ``gt/poses.txt`` (a file, used only to
keep the domains apart, never as a label). The ground plane is cut into square tiles of
``tile_m``; tile (i, j) with ``(i + j) mod 3`` = 0 gives source training images, 1 target
training images, 2 the held-out set (validation and the paired renders of the quality report).
:func:`refuse_shared_poses` then drops every target image within ``pair_radius_m`` of a source
training image (tile corners, and the route crossing itself), and :func:`check_unpaired` asserts
the result: no image of one domain's training set has a pose of the other's.

**Architectures** (``arch``; ``eval/bench_gan.py`` measures their image pairs/s here):

- ``conditional``: one ResNet generator for every direction, conditioned on the output domain
  by conditional instance norm (a scale and bias per domain in each norm layer, Dumoulin et al.
  2017), and one PatchGAN trunk with one output map per domain. Everything but the per-domain
  norm parameters sees every step.
- ``combogan``: ComboGAN (Anoosheh et al. 2018): one encoder and one decoder per domain,
  ``G_{a->b} = dec_b(enc_a(x))``, one PatchGAN per domain.
- ``cyclegan``: an independent CycleGAN (two generators, two PatchGANs) per target weather.

One step, every family: a batch of source images ``x`` and, per sample, a target weather ``w``
and a real image ``y`` of it (unpaired); ``x -> w -> source`` and ``y -> source -> w`` with the
LSGAN adversarial loss of each translation and ``lambda_cycle`` times the L1 of each cycle
(CycleGAN's objective), then the discriminators' LSGAN loss on real and (detached) fake images.
For ``combogan`` and ``cyclegan`` a batch holds one weather (their modules are per domain).

**Speed on a shared CPU.** A step costs about what a plain CycleGAN step does (``eval/bench_gan.py
speed`` runs one beside it); what made it 10-20x slower on the loaded 2-core machine was
libgomp's default wait policy: torch's threads spin at the barrier of every op, and with the
partner thread waiting for a core a 2-thread step burnt 6-8x the CPU of a 1-thread one.
``import slamsteer`` sets ``OMP_WAIT_POLICY=PASSIVE`` (:mod:`slamsteer.learn.runtime`; the
weights are the same bit for bit); :func:`train_gan` warns when it sees the bad combination.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import Field, model_validator
from torch import nn

from slamsteer.config import StageConfig
from slamsteer.errors import UserError
from slamsteer.io.atomic import atomic_open, write_text
from slamsteer.labels.observe import OBSERVATION_SIZE
from slamsteer.learn.config import check_resume_settings
from slamsteer.learn.model import to_tensor
from slamsteer.learn.runtime import set_threads
from slamsteer.learn.trainer import save_epoch

GAN_FORMAT = "slamsteer-gan-1"
#: The weathers of the paper's study (issue 14) besides CloudyNoon; ``all`` adds the rest.
PAPER_WEATHERS = (
    "HardRainNoon",
    "HardRainSunset",
    "WetCloudyNoon",
    "CloudySunset",
    "MidRainSunset",
    "ClearSunset",
    "ClearNoon",
    "WetSunset",
    "WetCloudySunset",
    "WetNoon",
)
#: Config keys that may differ between a run and its --resume.

Arch = Literal["conditional", "combogan", "cyclegan"]


class GANConfig(StageConfig):
    """Settings of one translation training run (``OUT/config.yaml`` holds the values used)."""

    model: Literal["gan"] = "gan"
    arch: Arch = Field("conditional", description="generator family (module docstring)")
    source: str | None = Field(None, description="labels dataset of the source weather")
    source_runs: str | None = Field(
        None, description="folder of the source dataset's run folders (their gt/poses.txt)"
    )
    data: str | None = Field(None, description="labels dataset of the target weathers")
    data_runs: str | None = Field(
        None, description="folder of the target dataset's run folders (their gt/poses.txt)"
    )
    source_weather: str = "CloudyNoon"
    weathers: list[str] = Field(
        list(PAPER_WEATHERS), min_length=1, description="target weathers, in domain order"
    )
    image_size: int = Field(OBSERVATION_SIZE, ge=32, description="side (px) the GAN trains at")
    ngf: int = Field(16, ge=1, description="generator width (channels of its first layer)")
    n_blocks: int = Field(6, ge=0, description="residual blocks at the generator's bottleneck")
    ndf: int = Field(16, ge=1, description="PatchGAN width")
    batch_size: int = Field(4, ge=1)
    epochs: int = Field(20, ge=1, description="epochs of steps_per_epoch steps")
    steps_per_epoch: int = Field(500, ge=1, description="steps between checkpoints")
    lr: float = Field(2e-4, gt=0.0, description="Adam learning rate (CycleGAN's)")
    beta1: float = Field(0.5, ge=0.0, lt=1.0)
    lambda_cycle: float = Field(10.0, ge=0.0)
    tile_m: float = Field(20.0, gt=0.0, description="side (m) of the domain-split tiles")
    pair_radius_m: float = Field(
        1.0, ge=0.0, description="a target image this close (m) to a source image is refused"
    )
    val_images: int = Field(64, ge=1, description="held-out source images scored each epoch")
    seed: int = Field(0, ge=0)
    threads: int | None = Field(None, ge=1, description="torch threads; null = all cores")
    progress: bool = True

    @model_validator(mode="after")
    def _check(self) -> GANConfig:
        if len(set(self.weathers)) != len(self.weathers):
            raise ValueError("weathers: a weather twice")
        if self.source_weather in self.weathers:
            raise ValueError(f"weathers: {self.source_weather} is the source weather")
        return self

    @property
    def domains(self) -> list[str]:
        """Domain names, index = domain id: the source weather, then the targets."""
        return [self.source_weather, *self.weathers]


# ----------------------------------------------------------------------------- networks


class CondInstanceNorm(nn.Module):
    """Instance norm with a learned scale and bias per domain: (B, C, H, W), (B,) domain ids."""

    def __init__(self, channels: int, n_domains: int):
        super().__init__()
        self.norm = nn.InstanceNorm2d(channels, affine=False)
        self.scale = nn.Parameter(torch.ones(n_domains, channels))
        self.bias = nn.Parameter(torch.zeros(n_domains, channels))

    def forward(self, x: torch.Tensor, domain: torch.Tensor) -> torch.Tensor:
        return self.norm(x) * self.scale[domain, :, None, None] + self.bias[domain, :, None, None]


class _Norm(nn.Module):
    """Plain or domain-conditioned instance norm behind one call signature."""

    def __init__(self, channels: int, n_domains: int):
        super().__init__()
        self.cond = n_domains > 1
        self.norm = (
            CondInstanceNorm(channels, n_domains)
            if self.cond
            else nn.InstanceNorm2d(channels, affine=True)
        )

    def forward(self, x: torch.Tensor, domain: torch.Tensor | None) -> torch.Tensor:
        return self.norm(x, domain) if self.cond else self.norm(x)


class _ConvNorm(nn.Module):
    def __init__(self, c_in, c_out, k, stride, n_domains, up=False, relu=True):
        super().__init__()
        if up:
            self.conv = nn.ConvTranspose2d(c_in, c_out, k, stride, padding=1, output_padding=1)
        else:
            pad = k // 2
            self.conv = nn.Conv2d(
                c_in, c_out, k, stride, padding=pad, padding_mode="reflect" if k > 3 else "zeros"
            )
        self.norm = _Norm(c_out, n_domains)
        self.relu = relu

    def forward(self, x, domain=None):
        x = self.norm(self.conv(x), domain)
        return torch.relu(x) if self.relu else x


class _ResBlock(nn.Module):
    def __init__(self, channels: int, n_domains: int):
        super().__init__()
        self.a = _ConvNorm(channels, channels, 3, 1, n_domains)
        self.b = _ConvNorm(channels, channels, 3, 1, n_domains, relu=False)

    def forward(self, x, domain=None):
        return x + self.b(self.a(x, domain), domain)


class Encoder(nn.Module):
    """(B, 3, S, S) -> (B, 4 ngf, S/4, S/4): c7s1, two stride-2 convs, ``n_res`` res blocks."""

    def __init__(self, ngf: int, n_res: int, n_domains: int = 1):
        super().__init__()
        self.stem = nn.ModuleList(
            [
                _ConvNorm(3, ngf, 7, 1, n_domains),
                _ConvNorm(ngf, 2 * ngf, 3, 2, n_domains),
                _ConvNorm(2 * ngf, 4 * ngf, 3, 2, n_domains),
            ]
        )
        self.blocks = nn.ModuleList([_ResBlock(4 * ngf, n_domains) for _ in range(n_res)])

    def forward(self, x, domain=None):
        for layer in [*self.stem, *self.blocks]:
            x = layer(x, domain)
        return x


class Decoder(nn.Module):
    """(B, 4 ngf, S/4, S/4) -> (B, 3, S, S) in [-1, 1]: ``n_res`` res blocks, two transposed
    stride-2 convs, c7s1 to RGB, tanh."""

    def __init__(self, ngf: int, n_res: int, n_domains: int = 1):
        super().__init__()
        self.blocks = nn.ModuleList([_ResBlock(4 * ngf, n_domains) for _ in range(n_res)])
        self.up = nn.ModuleList(
            [
                _ConvNorm(4 * ngf, 2 * ngf, 3, 2, n_domains, up=True),
                _ConvNorm(2 * ngf, ngf, 3, 2, n_domains, up=True),
            ]
        )
        self.out = nn.Conv2d(ngf, 3, 7, 1, padding=3, padding_mode="reflect")

    def forward(self, x, domain=None):
        for layer in [*self.blocks, *self.up]:
            x = layer(x, domain)
        return torch.tanh(self.out(x))


class ResnetGenerator(nn.Module):
    """CycleGAN's ResNet generator (``n_blocks`` residual blocks in all), optionally conditioned
    on the output domain (``n_domains`` > 1: conditional instance norm). (B, 3, S, S) in [-1, 1]
    and (B,) output-domain ids -> (B, 3, S, S) in [-1, 1]; S a multiple of 4."""

    def __init__(self, ngf: int = 16, n_blocks: int = 6, n_domains: int = 1):
        super().__init__()
        self.enc = Encoder(ngf, n_blocks - n_blocks // 2, n_domains)
        self.dec = Decoder(ngf, n_blocks // 2, n_domains)

    def forward(self, x: torch.Tensor, domain: torch.Tensor | None = None) -> torch.Tensor:
        return self.dec(self.enc(x, domain), domain)


class PatchDiscriminator(nn.Module):
    """70x70 PatchGAN (3 stride-2 layers): (B, 3, S, S) -> (B, heads, S/8 - 2, S/8 - 2) scores
    (LSGAN: 1 real, 0 fake), one map per head (per domain for the conditional family)."""

    def __init__(self, ndf: int = 16, heads: int = 1):
        super().__init__()
        layers: list[nn.Module] = [nn.Conv2d(3, ndf, 4, 2, 1), nn.LeakyReLU(0.2, True)]
        c = ndf
        for stride in (2, 2, 1):
            layers += [
                nn.Conv2d(c, 2 * c, 4, stride, 1),
                nn.InstanceNorm2d(2 * c, affine=True),
                nn.LeakyReLU(0.2, True),
            ]
            c *= 2
        layers.append(nn.Conv2d(c, heads, 4, 1, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor, head: torch.Tensor | None = None) -> torch.Tensor:
        """Scores of ``head`` (B,) per sample (B, 1, h, w); all heads when None."""
        out = self.net(x)
        if head is None:
            return out
        return out.gather(1, head.view(-1, 1, 1, 1).expand(-1, 1, *out.shape[2:]))


class Translation(nn.Module):
    """The generators and discriminators of one family over ``n_domains`` (domain 0 = source).

    ``translate(x, src, dst)``: (B, 3, S, S) images of domain ``src`` into domain ``dst``
    ((B,) ids; for the per-domain families one value per batch). ``score(y, dom)``: the
    discriminator of ``dom`` on (B, 3, S, S) images."""

    def __init__(self, arch: str, n_domains: int, ngf: int, n_blocks: int, ndf: int):
        super().__init__()
        self.arch, self.n_domains = arch, n_domains
        if arch == "conditional":
            self.g = ResnetGenerator(ngf, n_blocks, n_domains)
            self.d = PatchDiscriminator(ndf, heads=n_domains)
        elif arch == "combogan":
            half = n_blocks - n_blocks // 2
            self.enc = nn.ModuleList([Encoder(ngf, half) for _ in range(n_domains)])
            self.dec = nn.ModuleList([Decoder(ngf, n_blocks // 2) for _ in range(n_domains)])
            self.ds = nn.ModuleList([PatchDiscriminator(ndf) for _ in range(n_domains)])
        elif arch == "cyclegan":  # pair k (target domain k + 1): to_target[k], to_source[k]
            pairs = n_domains - 1
            self.to_target = nn.ModuleList([ResnetGenerator(ngf, n_blocks) for _ in range(pairs)])
            self.to_source = nn.ModuleList([ResnetGenerator(ngf, n_blocks) for _ in range(pairs)])
            self.ds = nn.ModuleList([PatchDiscriminator(ndf) for _ in range(2 * pairs)])
        else:
            raise ValueError(f"arch {arch!r}: expected conditional, combogan or cyclegan")

    def generator_parameters(self) -> list[nn.Parameter]:
        if self.arch == "conditional":
            return list(self.g.parameters())
        if self.arch == "combogan":
            return [*self.enc.parameters(), *self.dec.parameters()]
        return [*self.to_target.parameters(), *self.to_source.parameters()]

    def discriminator_parameters(self) -> list[nn.Parameter]:
        return list((self.d if self.arch == "conditional" else self.ds).parameters())

    def translate(self, x: torch.Tensor, src: torch.Tensor, dst: torch.Tensor) -> torch.Tensor:
        if self.arch == "conditional":
            return self.g(x, dst)
        s, d = int(src[0]), int(dst[0])
        if self.arch == "combogan":
            return self.dec[d](self.enc[s](x))
        if s == 0 and d > 0:
            return self.to_target[d - 1](x)
        if d == 0 and s > 0:
            return self.to_source[s - 1](x)
        raise ValueError(f"cyclegan: no generator from domain {s} to {d}")

    def score(self, y: torch.Tensor, dom: torch.Tensor, pair: int | None = None) -> torch.Tensor:
        """Discriminator scores; ``pair`` (cyclegan) = the target domain of the pair whose
        discriminators judge (its source-side one for ``dom`` 0)."""
        if self.arch == "conditional":
            return self.d(y, dom)
        d = int(dom[0])
        if self.arch == "combogan":
            return self.ds[d](y)
        k = (pair if d == 0 else d) - 1
        return self.ds[2 * k + (1 if d == 0 else 0)](y)


def generator_macs(ngf: int, n_blocks: int, size: int = 128) -> float:
    """Multiply-accumulates of one ResNet generator pass on a (3, size, size) image."""
    s2 = size * size
    macs = 49 * 3 * ngf * s2  # c7s1
    macs += 9 * ngf * 2 * ngf * s2 / 4 + 9 * 2 * ngf * 4 * ngf * s2 / 16  # two downsamples
    macs += n_blocks * 2 * 9 * (4 * ngf) ** 2 * s2 / 16
    macs += 9 * 4 * ngf * 2 * ngf * s2 / 4 + 9 * 2 * ngf * ngf * s2  # two transposed convs
    macs += 49 * ngf * 3 * s2
    return float(macs)


# ----------------------------------------------------------------------------- data


def run_positions(runs_dir: str | os.PathLike, runs: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """(N, 2) world (x, y) metres of the left camera of row i = (``runs[i]``, ``frames[i]``),
    from ``RUNS/<run>/gt/poses.txt``; UserError (one line) for a run without it."""
    from slamsteer.io.poses import read_kitti_poses

    runs_dir = Path(runs_dir)
    out = np.full((len(runs), 2), np.nan)
    for name in sorted(set(runs.tolist())):
        path = runs_dir / name / "gt" / "poses.txt"
        if not path.is_file():
            raise UserError(f"{path}: no ground-truth poses (needed to keep the domains unpaired)")
        poses = read_kitti_poses(path)
        sel = np.flatnonzero(runs == name)
        idx = frames[sel].astype(np.int64)
        if len(idx) and int(idx.max()) >= len(poses):
            raise UserError(f"{path}: {len(poses)} poses but the dataset needs frame {idx.max()}")
        out[sel] = poses[idx, :2, 3]
    return out


def tile_role(xy: np.ndarray, tile_m: float) -> np.ndarray:
    """(N,) role of each (x, y) metres: 0 source training, 1 target training, 2 held-out."""
    cells = np.floor(np.asarray(xy, np.float64) / tile_m).astype(np.int64)
    return np.mod(cells[:, 0] + cells[:, 1], 3)


def _near(xy: np.ndarray, other: np.ndarray, radius_m: float) -> np.ndarray:
    """(N,) whether each point of ``xy`` lies within ``radius_m`` of a point of ``other``."""
    from scipy.spatial import cKDTree

    if len(other) == 0 or len(xy) == 0:
        return np.zeros(len(xy), dtype=bool)
    dist, _ = cKDTree(np.asarray(other, np.float64)).query(np.asarray(xy, np.float64), k=1)
    return dist <= radius_m


def refuse_shared_poses(xy: np.ndarray, other_xy: np.ndarray, radius_m: float) -> np.ndarray:
    """(N,) keep-mask: False for each image of ``xy`` whose pose lies within ``radius_m`` (m)
    of a pose in ``other_xy`` (the other domain's training set)."""
    return ~_near(xy, other_xy, radius_m)


def check_unpaired(a_xy: np.ndarray, b_xy: np.ndarray, radius_m: float, what: str = "") -> None:
    """UserError (one line) if an image of ``a_xy`` has a pose within ``radius_m`` of one of
    ``b_xy``: the two training sets would hold paired renders."""
    near = _near(a_xy, b_xy, radius_m)
    if near.any():
        i = int(np.flatnonzero(near)[0])
        raise UserError(
            f"pairing guard{what}: {int(near.sum())} images share a pose (within {radius_m:g} m) "
            f"with the other domain's training set, e.g. at x={a_xy[i, 0]:.1f} y={a_xy[i, 1]:.1f}"
        )


def write_image_dataset(runs: list[str | os.PathLike], out_dir: str | os.PathLike) -> dict:
    """A dataset of images only, for the translation: ``OUT/images/<run>.npy`` (every left
    image through :func:`slamsteer.labels.observe.observation`, by
    :func:`slamsteer.labels.dataset.write_images`) and ``OUT/labels.parquet`` with ``run``,
    ``frame``, ``image_index``, ``weather`` (from ``meta.json``). Unlike ``slamsteer labels-gt``
    it needs no fixed-dx pairs, so sparse recordings (1-2 fps) keep every frame. Returns
    {weather: images}."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from slamsteer.io.sequence import open_sequence
    from slamsteer.labels.config import LabelConfig
    from slamsteer.labels.dataset import write_images

    paths = [Path(r) for r in runs]
    names = [p.name for p in paths]
    if len(set(names)) != len(names):
        raise UserError("image dataset: two runs with the same folder name")
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    cols: dict[str, list] = {"run": [], "frame": [], "image_index": [], "weather": []}
    counts: dict[str, int] = {}
    for path, name in zip(paths, names, strict=True):
        meta = path / "meta.json"
        if not meta.is_file():
            raise UserError(f"{path}: not a recorded run (no meta.json)")
        weather = json.loads(meta.read_text()).get("weather", "unknown")
        n = len(open_sequence(path))
        write_images(name, path, np.arange(n), out, LabelConfig(), progress=False)
        cols["run"] += [name] * n
        cols["frame"] += list(range(n))
        cols["image_index"] += list(range(n))
        cols["weather"] += [weather] * n
        counts[weather] = counts.get(weather, 0) + n
    with atomic_open(out / "labels.parquet", "wb") as handle:
        pq.write_table(pa.table(cols), handle)
    return counts


def _dataset_sha(data_dir: Path) -> str:
    digest = hashlib.sha256()
    with open(data_dir / "labels.parquet", "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


@dataclass
class DomainImages:
    """Images of one labels dataset with their positions: ``images_of(rows)`` -> uint8 (B, S, S,
    3); ``xy`` (N, 2) m; ``weather`` (N,); ``role`` (N,) tile role."""

    dir: Path
    runs: list[str]
    run_id: np.ndarray
    image_index: np.ndarray
    weather: np.ndarray
    xy: np.ndarray
    role: np.ndarray
    stacks: list[np.ndarray]

    @classmethod
    def open(cls, data_dir, runs_dir, tile_m: float) -> DomainImages:
        from slamsteer.learn.data import read_labels

        data_dir = Path(data_dir)
        cols = read_labels(data_dir, ("run", "frame", "image_index", "weather"))
        runs = sorted(set(cols["run"].tolist()))
        pos = {r: i for i, r in enumerate(runs)}
        run_id = np.array([pos[r] for r in cols["run"]], dtype=np.int64)
        xy = run_positions(runs_dir, cols["run"], cols["frame"])
        stacks = []
        for r in runs:
            path = data_dir / "images" / f"{r}.npy"
            if not path.is_file():
                raise UserError(f"{path}: missing image array of run {r}")
            try:
                stacks.append(np.load(path, mmap_mode="r"))
            except (ValueError, OSError) as exc:
                raise UserError(f"{path}: unreadable image array ({exc})") from None
        return cls(
            data_dir,
            runs,
            run_id,
            cols["image_index"].astype(np.int64),
            cols["weather"].astype(str),
            xy,
            tile_role(xy, tile_m),
            stacks,
        )

    def images_of(self, rows: np.ndarray) -> np.ndarray:
        rows = np.asarray(rows, dtype=np.int64)
        first = self.stacks[0]
        out = np.empty((len(rows), *first.shape[1:]), dtype=np.uint8)
        for k, r in enumerate(rows):
            out[k] = self.stacks[self.run_id[r]][self.image_index[r]]
        return out


class GANData:
    """The unpaired training sets of a :class:`GANConfig` (module docstring).

    ``source_train``, ``source_val``: rows of ``source``; ``target_train[k]``: rows of ``target``
    of target weather k (domain k + 1); ``refused[w]``: images of weather w dropped by the
    pairing guard."""

    def __init__(self, config: GANConfig):
        if config.source is None or config.data is None:
            raise UserError("gan: give source (the source weather's dataset) and data")
        if config.source_runs is None or config.data_runs is None:
            raise UserError("gan: give source_runs and data_runs (the run folders, for poses)")
        self.source = DomainImages.open(config.source, config.source_runs, config.tile_m)
        self.target = DomainImages.open(config.data, config.data_runs, config.tile_m)
        s = self.source
        is_src = s.weather == config.source_weather
        if not is_src.any():
            raise UserError(f"{s.dir}: no images of the source weather {config.source_weather}")
        self.source_train = np.flatnonzero(is_src & (s.role == 0))
        self.source_val = np.flatnonzero(is_src & (s.role == 2))
        if len(self.source_train) == 0 or len(self.source_val) == 0:
            raise UserError(f"{s.dir}: tiles of {config.tile_m:g} m leave no source images")
        src_xy = s.xy[self.source_train]
        t = self.target
        have = sorted(set(t.weather.tolist()))
        self.target_train: list[np.ndarray] = []
        self.refused: dict[str, int] = {}
        for w in config.weathers:
            rows = np.flatnonzero((t.weather == w) & (t.role == 1))
            if not (t.weather == w).any():
                raise UserError(
                    f"{t.dir}: no recorded images of weather {w} (it has {', '.join(have)})"
                )
            keep = refuse_shared_poses(t.xy[rows], src_xy, config.pair_radius_m)
            self.refused[w] = int((~keep).sum())
            rows = rows[keep]
            if len(rows) == 0:
                raise UserError(f"{t.dir}: no images of weather {w} left after the pairing guard")
            check_unpaired(t.xy[rows], src_xy, config.pair_radius_m, f" ({w})")
            self.target_train.append(rows)
        self.identity = {
            "source": {"path": str(s.dir.resolve()), "labels_sha256": _dataset_sha(s.dir)},
            "data": {"path": str(t.dir.resolve()), "labels_sha256": _dataset_sha(t.dir)},
        }

    def summary(self) -> dict:
        return {
            "source_train": len(self.source_train),
            "source_val": len(self.source_val),
            "target_train": {
                w: len(r) for w, r in zip(self.refused, self.target_train, strict=True)
            },
            "refused_by_pairing_guard": self.refused,
        }


# ----------------------------------------------------------------------------- training


def _lsgan(scores: torch.Tensor, real: bool) -> torch.Tensor:
    return ((scores - (1.0 if real else 0.0)) ** 2).mean()


def _resize(x: torch.Tensor, size: int) -> torch.Tensor:
    if x.shape[-1] == size:
        return x
    return nn.functional.interpolate(x, size=(size, size), mode="bilinear", antialias=True)


def generator_loss(
    net: Translation, x: torch.Tensor, y: torch.Tensor, w: torch.Tensor, lambda_cycle: float
) -> tuple[torch.Tensor, dict]:
    """The generators' CycleGAN objective on source images ``x`` and target images ``y``
    (B, 3, S, S) in [-1, 1] of target domains ``w`` (B,) ids >= 1: LSGAN of both translations
    plus ``2 lambda_cycle`` times the mean L1 of both cycles. Returns (loss, parts) with parts
    ``g_adv``, ``cycle`` (floats) and ``fake_y``, ``fake_x`` (the translations, detached)."""
    src = torch.zeros_like(w)
    fake_y = net.translate(x, src, w)
    fake_x = net.translate(y, w, src)
    rec_x = net.translate(fake_y, w, src)
    rec_y = net.translate(fake_x, src, w)
    g_adv = _lsgan(net.score(fake_y, w), True) + _lsgan(net.score(fake_x, src, int(w[0])), True)
    cycle = 0.5 * ((rec_x - x).abs().mean() + (rec_y - y).abs().mean())
    parts = {"g_adv": g_adv.detach(), "cycle": cycle.detach()}
    parts.update(fake_y=fake_y.detach(), fake_x=fake_x.detach())
    return g_adv + 2.0 * lambda_cycle * cycle, parts


def discriminator_loss(
    net: Translation,
    x: torch.Tensor,
    y: torch.Tensor,
    w: torch.Tensor,
    fake_y: torch.Tensor,
    fake_x: torch.Tensor,
) -> torch.Tensor:
    """The discriminators' LSGAN loss: real ``x`` / ``y``, fake ``fake_x`` / ``fake_y``."""
    src = torch.zeros_like(w)
    pair = int(w[0])
    return 0.5 * (
        _lsgan(net.score(y, w), True)
        + _lsgan(net.score(fake_y, w), False)
        + _lsgan(net.score(x, src, pair), True)
        + _lsgan(net.score(fake_x, src, pair), False)
    )


def gan_step(
    net: Translation,
    opt_g: torch.optim.Optimizer,
    opt_d: torch.optim.Optimizer,
    x: torch.Tensor,
    y: torch.Tensor,
    w: torch.Tensor,
    lambda_cycle: float,
) -> dict[str, float]:
    """One CycleGAN step (:func:`generator_loss`, then :func:`discriminator_loss` on the
    detached translations). Returns the losses before the update: ``g_adv``, ``cycle`` (L1,
    mean of both cycles), ``d``."""
    loss_g, parts = generator_loss(net, x, y, w, lambda_cycle)
    d_params = net.discriminator_parameters()
    for p in d_params:
        p.requires_grad_(False)
    opt_g.zero_grad(set_to_none=True)
    loss_g.backward()
    opt_g.step()
    for p in d_params:
        p.requires_grad_(True)
    loss_d = discriminator_loss(net, x, y, w, parts["fake_y"], parts["fake_x"])
    opt_d.zero_grad(set_to_none=True)
    loss_d.backward()
    opt_d.step()
    return {
        "g_adv": float(parts["g_adv"]),
        "cycle": float(parts["cycle"]),
        "d": float(loss_d.detach()),
    }


def build(config: GANConfig) -> Translation:
    """The (untrained) networks of ``config``, in channels_last layout."""
    net = Translation(config.arch, len(config.domains), config.ngf, config.n_blocks, config.ndf)
    return net.to(memory_format=torch.channels_last)


def _optimizers(net: Translation, config: GANConfig):
    betas = (config.beta1, 0.999)
    opt_g = torch.optim.Adam(net.generator_parameters(), lr=config.lr, betas=betas)
    opt_d = torch.optim.Adam(net.discriminator_parameters(), lr=config.lr, betas=betas)
    return opt_g, opt_d


def _sample(rng, data: GANData, config: GANConfig):
    """Rows of one step: source rows (B,), target domain ids (B,), target rows (B,)."""
    b = config.batch_size
    src = data.source_train[rng.integers(len(data.source_train), size=b)]
    n = len(config.weathers)
    if config.arch == "conditional":
        k = rng.integers(n, size=b)
    else:
        k = np.full(b, rng.integers(n))
    tgt = np.array([data.target_train[j][rng.integers(len(data.target_train[j]))] for j in k])
    return src, k + 1, tgt


def device() -> torch.device:
    """The GPU where one exists, else the CPU (the same config runs on both)."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def _tensor(images: np.ndarray, size: int, dev: torch.device | None = None) -> torch.Tensor:
    x = to_tensor(images).to(dev or "cpu")
    return _resize(x, size).contiguous(memory_format=torch.channels_last)


@torch.no_grad()
def _validate(net: Translation, data: GANData, config: GANConfig) -> dict[str, float]:
    """Cycle L1 of held-out source images through every target weather (mean), and the mean
    absolute change the translation makes (0 = identity; a collapsed generator shows here)."""
    net.eval()
    rows = data.source_val[:: max(1, len(data.source_val) // config.val_images)]
    rows = rows[: config.val_images]
    dev = next(net.parameters()).device
    x = _tensor(data.source.images_of(rows), config.image_size, dev)
    cyc, change = 0.0, 0.0
    for d in range(1, len(config.domains)):
        dst = torch.full((len(rows),), d, dtype=torch.int64, device=dev)
        src = torch.zeros_like(dst)
        fake = net.translate(x, src, dst)
        cyc += float((net.translate(fake, dst, src) - x).abs().mean())
        change += float((fake - x).abs().mean())
    net.train()
    n = len(config.domains) - 1
    return {"val_cycle_l1": cyc / n, "val_change_l1": change / n}


def _load_checkpoint(path: Path) -> dict:
    if not path.is_file():
        raise UserError(f"{path}: no such GAN checkpoint")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise UserError(f"{path}: unreadable checkpoint ({exc.__class__.__name__})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != GAN_FORMAT:
        raise UserError(f"{path}: not a slamsteer GAN checkpoint")
    return ckpt


def train_gan(config: GANConfig, out_dir: str | os.PathLike, resume: bool = False) -> dict:
    """Train the translation of ``config``, writing ``OUT/``: ``config.yaml``, ``data.json``
    (training-set sizes, images the pairing guard refused), ``metrics.jsonl`` (per epoch:
    ``g_adv``, ``cycle``, ``d`` (means over the epoch), ``val_cycle_l1``, ``val_change_l1``,
    ``pairs_per_s`` (source-target image pairs a second), ``epoch_s``) and ``last.pt`` (every
    epoch: networks, optimizers, epoch, config, domains, data identity, history). A crash loses
    at most the current epoch; ``resume`` continues ``OUT/last.pt`` and ends with the same
    weights as an uninterrupted run (one thread; sampling is seeded by (seed, epoch)).
    Returns the last metrics line."""
    from tqdm import tqdm

    from slamsteer.learn.trainer import _check_out

    out = Path(out_dir)
    _check_out(out, resume)
    set_threads(config.threads)
    data = GANData(config)
    torch.manual_seed(config.seed)
    dev = device()
    net = build(config).to(dev)
    opt_g, opt_d = _optimizers(net, config)
    history: list[dict] = []
    start = 0
    if resume:
        ckpt = _load_checkpoint(out / "last.pt")
        check_resume_settings(out / "last.pt", ckpt["config"], config)
        if ckpt["data"] != data.identity:
            raise UserError(f"{out / 'last.pt'}: --resume on other datasets")
        net.load_state_dict(ckpt["model"])
        opt_g.load_state_dict(ckpt["opt_g"])
        opt_d.load_state_dict(ckpt["opt_d"])
        start, history = ckpt["epoch"], ckpt["history"]
    out.mkdir(parents=True, exist_ok=True)
    config.save(out / "config.yaml")
    write_text(out / "data.json", json.dumps(data.summary(), indent=1) + "\n")
    show = config.progress and sys.stderr.isatty()
    last = history[-1] if history else {}
    net.train()
    for epoch in range(start, config.epochs):
        rng = np.random.default_rng([config.seed, epoch])
        sums = {"g_adv": 0.0, "cycle": 0.0, "d": 0.0}
        t0 = time.perf_counter()
        bar = tqdm(
            range(config.steps_per_epoch),
            desc=f"epoch {epoch + 1}/{config.epochs}",
            disable=not show,
            leave=False,
        )
        for _ in bar:
            src, dom, tgt = _sample(rng, data, config)
            x = _tensor(data.source.images_of(src), config.image_size, dev)
            y = _tensor(data.target.images_of(tgt), config.image_size, dev)
            w = torch.from_numpy(dom).to(dev)
            losses = gan_step(net, opt_g, opt_d, x, y, w, config.lambda_cycle)
            for k in sums:
                sums[k] += losses[k]
            bar.set_postfix(cycle=f"{losses['cycle']:.3f}", d=f"{losses['d']:.3f}")
        train_s = time.perf_counter() - t0
        last = {
            "epoch": epoch + 1,
            **{k: v / config.steps_per_epoch for k, v in sums.items()},
            **_validate(net, data, config),
            "pairs_per_s": config.steps_per_epoch * config.batch_size / train_s,
            "epoch_s": time.perf_counter() - t0,
        }
        history.append(last)
        ckpt = {
            "format": GAN_FORMAT,
            "model": net.state_dict(),
            "opt_g": opt_g.state_dict(),
            "opt_d": opt_d.state_dict(),
            "epoch": epoch + 1,
            "config": config.model_dump(mode="json"),
            "domains": config.domains,
            "data": data.identity,
            "history": history,
        }
        save_epoch(out, ckpt, history)
        if show:
            tqdm.write(
                f"epoch {epoch + 1}: g_adv {last['g_adv']:.3f} cycle {last['cycle']:.4f} "
                f"d {last['d']:.3f} val cycle {last['val_cycle_l1']:.4f}, "
                f"{last['pairs_per_s']:.1f} pairs/s"
            )
    return last


class Translator:
    """A trained translation behind one call: uint8 source-weather images -> uint8 images of a
    target weather (what the student trains on; the same resolution path as the dataset's)."""

    def __init__(self, net: Translation, config: GANConfig, source: str = ""):
        self.net = net.eval()
        self.config = config
        self.domains = config.domains
        self.source = source

    @classmethod
    def load(cls, path: str | os.PathLike) -> Translator:
        """The translation of a ``slamsteer train training/gan.yaml`` checkpoint (``last.pt``);
        UserError (one line) for a missing, unreadable or foreign file."""
        path = Path(path)
        ckpt = _load_checkpoint(path)
        config = GANConfig.from_dict(ckpt["config"], source=str(path))
        net = build(config)
        try:
            net.load_state_dict(ckpt["model"])
        except RuntimeError as exc:
            first = str(exc).strip().splitlines()[0]
            raise UserError(f"{path}: weights do not fit the networks ({first})") from None
        return cls(net.to(device()), config, str(path))

    def domain_id(self, weather: str) -> int:
        if weather not in self.domains[1:]:
            raise UserError(
                f"{self.source}: a GAN of the weathers {', '.join(self.domains[1:])}, not {weather}"
            )
        return self.domains.index(weather)

    @torch.inference_mode()
    def translate(self, images: np.ndarray, weathers: str | list[str]) -> np.ndarray:
        """uint8 (B, S, S, 3) source-weather images -> uint8 (B, S, S, 3) in ``weathers`` (one
        name, or one per image); the GAN runs at its ``image_size`` and the result is resized
        back to S."""
        images = np.asarray(images)
        if isinstance(weathers, str):
            weathers = [weathers] * len(images)
        if len(weathers) != len(images):
            raise ValueError(f"translate: {len(images)} images but {len(weathers)} weathers")
        out = np.empty_like(images)
        ids = np.array([self.domain_id(w) for w in weathers], dtype=np.int64)
        groups = (
            [np.arange(len(images))]
            if self.config.arch == "conditional"
            else [np.flatnonzero(ids == d) for d in np.unique(ids)]
        )
        side = images.shape[1]
        for sel in groups:
            if len(sel) == 0:
                continue
            dev = next(self.net.parameters()).device
            x = _tensor(images[sel], self.config.image_size, dev)
            dst = torch.from_numpy(ids[sel]).to(dev)
            y = _resize(self.net.translate(x, torch.zeros_like(dst), dst), side)
            y = ((y.clamp(-1, 1) + 1.0) * 127.5).round().to(torch.uint8)
            out[sel] = y.permute(0, 2, 3, 1).cpu().numpy()
        return out


# ----------------------------------------------------------------------------- quality


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR (dB) of uint8 images ``a`` against ``b`` (any equal shapes), peak 255."""
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return math.inf if mse == 0 else 10.0 * math.log10(255.0**2 / mse)


def ssim(a: np.ndarray, b: np.ndarray) -> float:
    """Mean SSIM (Wang et al. 2004: 11x11 Gaussian window, sigma 1.5, K1 0.01, K2 0.03) of
    uint8 RGB images (H, W, 3) or (B, H, W, 3), per channel, then averaged."""
    import cv2

    a = np.asarray(a, np.float64).reshape(-1, *np.shape(a)[-3:])
    b = np.asarray(b, np.float64).reshape(-1, *np.shape(b)[-3:])
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    vals = []
    for x, y in zip(a, b, strict=True):

        def blur(z):
            return cv2.GaussianBlur(z, (11, 11), 1.5, borderType=cv2.BORDER_REFLECT)

        mx, my = blur(x), blur(y)
        sxx, syy, sxy = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
        m = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx**2 + my**2 + c1) * (sxx + syy + c2))
        vals.append(float(m[5:-5, 5:-5].mean()))
    return float(np.mean(vals))
