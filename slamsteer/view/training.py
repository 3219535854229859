"""A training output (``metrics.jsonl``, ``config.yaml``) in rerun.

On the ``epoch`` timeline: ``plots/train/<name>/loss/<key>`` for the losses (keys with
``loss``), ``plots/train/<name>/val/<key>`` for the validation numbers (``val_*``) and
``plots/train/<name>/speed/<key>`` for the rest (samples/s, epoch seconds); ``<name>`` is the
output folder's name. ``info/train/<name>/config`` holds the config; a ``best.pt`` beside them
is not read (the curves say which epoch it is).
"""

from __future__ import annotations

import json
import numbers
from pathlib import Path

import numpy as np

from slamsteer.errors import UserError
from slamsteer.view.logger import PALETTE, RerunLogger


def read_metrics(path: Path) -> list[dict]:
    """The epochs of a ``metrics.jsonl`` (one JSON object a line); UserError naming the line
    that is not JSON."""
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            raise UserError(f"{path}:{n}: not a JSON line") from None
    return rows


def group_of(key: str) -> str:
    """'loss', 'val' or 'speed': the plot a metrics key goes to."""
    if "loss" in key:
        return "loss"
    if key.startswith("val"):
        return "val"
    return "speed"


def log_training(scene: RerunLogger, out: Path) -> list[str]:
    import rerun.blueprint as rrb

    rr = scene.rr
    rows = read_metrics(out / "metrics.jsonl")
    name = out.name
    epochs = np.array([int(r.get("epoch", i + 1)) for i, r in enumerate(rows)], np.int64)
    keys = sorted(
        {
            k
            for r in rows
            for k, v in r.items()
            if k != "epoch" and isinstance(v, numbers.Real) and not isinstance(v, bool)
        }
    )
    for i, key in enumerate(keys):
        values = np.array(
            [float(r[key]) if isinstance(r.get(key), numbers.Real) else np.nan for r in rows]
        )
        entity = f"plots/train/{name}/{group_of(key)}/{key}"
        scene.static(entity, rr.SeriesLines(names=[key], colors=[PALETTE[i % len(PALETTE)]]))
        ok = np.isfinite(values)
        if ok.any():
            scene.columns(
                entity, epochs[ok], rr.Scalars.columns(scalars=values[ok]), timeline="epoch"
            )
    config = out / "config.yaml"
    if config.is_file():
        scene.static(f"info/train/{name}/config", rr.TextDocument(config.read_text()))
    for group in ("loss", "val"):
        if any(group_of(k) == group for k in keys):
            scene.add_view(
                "plots",
                rrb.TimeSeriesView(name=f"{name} {group}", origin=f"plots/train/{name}/{group}"),
            )
    return [f"training {name}: {len(rows)} epochs, {len(keys)} curves ({', '.join(keys)})"]
