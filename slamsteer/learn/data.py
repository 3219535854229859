"""Training data: ``labels.parquet`` rows and the per-run image stacks, memory-mapped.

A labels dataset (``slamsteer labels`` or ``slamsteer labels-gt``) holds ``labels.parquet`` (a row
per frame) and ``images/<run>.npy`` (uint8 (M, 128, 128, 3) RGB, row ``image_index``). Images are
never decoded per step: the stacks are opened with ``mmap_mode="r"`` and a batch is one fancy
index per run into them (the OS page cache keeps what fits in memory).

The train/validation split is by road segment: ``route_s`` (m along the reference path of the
frame's closest reference point, the same for every run) is cut into blocks of ``block_m``; every
``val_every``-th block (from ``val_offset``) is validation, for every run alike; training frames
within ``gap_m`` of a validation block are dropped, so no neighbouring frames sit on both sides.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slamsteer.errors import UserError
from slamsteer.labels.observe import OBSERVATION_SIZE
from slamsteer.learn.config import TrainConfig

COLUMNS = ("run", "image_index", "command_id", "is_reference", "weather", "route_s", "dx")


def dataset_identity(data_dir: str | os.PathLike) -> dict:
    """{"path": resolved folder, "labels_sha256": hash of labels.parquet's bytes}."""
    path = Path(data_dir).resolve() / "labels.parquet"
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return {"path": str(path.parent), "labels_sha256": digest.hexdigest()}


def read_labels(data_dir: str | os.PathLike, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The named columns of ``DATA/labels.parquet`` as numpy arrays (nulls as NaN); UserError
    (one line) for a missing folder, an unreadable table or a missing column."""
    import pyarrow.parquet as pq

    data_dir = Path(data_dir)
    path = data_dir / "labels.parquet"
    if not data_dir.is_dir():
        raise UserError(f"{data_dir}: no such dataset folder")
    if not path.is_file():
        raise UserError(f"{data_dir}: not a labels dataset (no labels.parquet)")
    try:
        table = pq.read_table(path)
    except Exception as exc:  # pyarrow raises several types for a damaged file
        raise UserError(f"{path}: unreadable ({exc.__class__.__name__})") from None
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        hint = " (re-run slamsteer labels: route_s is new)" if "route_s" in missing else ""
        raise UserError(f"{path}: no column {', '.join(missing)}{hint}")
    out = {}
    for name in columns:
        col = table.column(name)
        if col.type.__str__() in ("double", "float"):
            out[name] = col.to_numpy(zero_copy_only=False).astype(np.float64)
        else:
            out[name] = np.asarray(col.to_pylist())
    return out


def select_runs(runs: np.ndarray, is_reference: np.ndarray, config: TrainConfig) -> list[str]:
    """Runs a model of ``config.model`` trains on, reference first.

    vo_single: the reference run; vo_k: the reference and k - 1 others drawn with ``config.seed``
    (sorted names, so the pick depends only on the run names and the seed); other kinds: all.
    """
    names = sorted(set(runs.tolist()))
    refs = sorted(set(runs[is_reference.astype(bool)].tolist()))
    if config.model in ("vo_single", "vo_k") and len(refs) != 1:
        raise UserError(
            f"model {config.model}: the dataset marks {len(refs)} reference runs, not 1"
        )
    if config.model == "vo_single":
        return refs
    if config.model == "vo_k":
        if config.k > len(names):
            raise UserError(
                f"model vo_k: k = {config.k} but the dataset has only {len(names)} runs"
            )
        others = [n for n in names if n != refs[0]]
        rng = np.random.default_rng(config.seed)
        pick = rng.permutation(len(others))[: config.k - 1]
        return refs + [others[i] for i in sorted(pick)]
    return refs + [n for n in names if n not in refs]


def split_masks(route_s: np.ndarray, config: TrainConfig) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) bool masks over rows from their route distance (module docstring)."""
    s = np.asarray(route_s, dtype=np.float64)
    block = np.floor(s / config.block_m).astype(np.int64)
    val = np.mod(block, config.val_every) == config.val_offset
    # distance to the nearest validation block boundary, for frames outside validation blocks
    pos = np.mod(s, config.block_m * config.val_every)  # position within one cycle of blocks
    lo, hi = config.val_offset * config.block_m, (config.val_offset + 1) * config.block_m
    cycle = config.block_m * config.val_every
    d_lo = np.minimum(np.abs(pos - lo), cycle - np.abs(pos - lo))
    d_hi = np.minimum(np.abs(pos - hi), cycle - np.abs(pos - hi))
    near = np.minimum(d_lo, d_hi) < config.gap_m
    train = ~val & ~near & np.isfinite(s)
    return train, val & np.isfinite(s)


@dataclass
class Split:
    """Row indices (into :class:`SteeringData`'s arrays) of the training and validation sets."""

    train: np.ndarray
    val: np.ndarray


class SteeringData:
    """The rows a config trains on, with their images memory-mapped.

    Arrays (N,): ``run_id`` (index into ``runs``), ``image_index``, ``command`` int64, ``target``
    float32 (the config's target column), ``route_s`` m, ``weather``. ``images[r]`` is run r's
    uint8 (M, S, S, 3) memmap.
    """

    def __init__(self, data_dir: str | os.PathLike, config: TrainConfig):
        self.dir = Path(data_dir)
        target = config.target_column
        cols = read_labels(self.dir, COLUMNS + (target,))
        keep = np.ones(len(cols["run"]), dtype=bool)
        if config.weathers is not None:
            keep &= np.isin(cols["weather"], config.weathers)
            if not keep.any():
                have = ", ".join(sorted(set(cols["weather"].tolist())))
                raise UserError(
                    f"{self.dir}: no rows of weather {', '.join(config.weathers)} (it has {have})"
                )
        self.runs = select_runs(cols["run"][keep], cols["is_reference"][keep], config)
        keep &= np.isin(cols["run"], self.runs)
        y = np.asarray(cols[target], dtype=np.float64)
        finite = np.isfinite(y)
        if not (finite & keep).any():
            raise UserError(
                f"{self.dir}: column {target} has no finite value in the selected rows"
                + (" (labels without ground truth?)" if target.startswith("gt_") else "")
            )
        keep &= finite
        run_pos = {name: i for i, name in enumerate(self.runs)}
        self.run_id = np.array([run_pos[r] for r in cols["run"][keep]], dtype=np.int64)
        self.image_index = cols["image_index"][keep].astype(np.int64)
        self.command = cols["command_id"][keep].astype(np.int64)
        self.target = y[keep].astype(np.float32)
        self.route_s = cols["route_s"][keep]
        self.weather = cols["weather"][keep]
        self.target_name = target
        dx = cols["dx"][keep]
        self.dx_mean = float(np.nanmean(dx)) if np.isfinite(dx).any() else None
        self.images = [
            self._open_images(name, self.image_index[self.run_id == i])
            for i, name in enumerate(self.runs)
        ]

    def _open_images(self, run: str, needed: np.ndarray) -> np.ndarray:
        path = self.dir / "images" / f"{run}.npy"
        if not path.is_file():
            raise UserError(f"{path}: missing image array of run {run}")
        try:
            arr = np.load(path, mmap_mode="r")
        except (ValueError, OSError) as exc:
            raise UserError(f"{path}: unreadable or truncated image array ({exc})") from None
        size = OBSERVATION_SIZE
        if arr.dtype != np.uint8 or arr.ndim != 4 or arr.shape[1:] != (size, size, 3):
            raise UserError(
                f"{path}: expected uint8 (M, {size}, {size}, 3), got {arr.dtype} {arr.shape}"
            )
        if len(needed) and int(needed.max()) >= len(arr):
            raise UserError(
                f"{path}: {len(arr)} images but labels.parquet needs row {int(needed.max())}"
            )
        return arr

    def __len__(self) -> int:
        return len(self.target)

    def split(self, config: TrainConfig) -> Split:
        train, val = split_masks(self.route_s, config)
        if not train.any() or not val.any():
            raise UserError(
                f"{self.dir}: the split by route blocks of {config.block_m:g} m leaves "
                f"{int(train.sum())} training and {int(val.sum())} validation rows; "
                "change block_m / val_every"
            )
        return Split(np.flatnonzero(train), np.flatnonzero(val))

    def images_of(self, rows: np.ndarray) -> np.ndarray:
        """uint8 (B, S, S, 3) images of ``rows`` (one fancy index per run into the memmaps)."""
        rows = np.asarray(rows, dtype=np.int64)
        out = np.empty((len(rows), OBSERVATION_SIZE, OBSERVATION_SIZE, 3), dtype=np.uint8)
        rid = self.run_id[rows]
        for r in np.unique(rid):
            sel = np.flatnonzero(rid == r)
            idx = self.image_index[rows[sel]]
            order = np.argsort(idx, kind="stable")  # sequential reads of the memmap
            out[sel[order]] = self.images[r][idx[order]]
        return out
