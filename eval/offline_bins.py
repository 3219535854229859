"""A checkpoint's offline error by the size of its target, on its own training and validation rows.

The validation MAE ``slamsteer train`` reports is dominated by the many straight frames; a model
can fit the turns of its training road and miss those of the held-out road blocks, which is what
a car off its training path then sees. This tool rebuilds the checkpoint's own data selection and
split (its config: weathers, runs, target column, route blocks) on DATASET and prints, for each
bin of |target| (dy in m, or the true steering in deg for the oracle), per split: rows, MAE, the
mean |target| and the mean prediction along the target's sign (a shrink towards zero shows as a
smaller value than the mean |target|).

    python -m eval.offline_bins CHECKPOINT --data DATASET [--bins 0,2,5,10,40] [--train-stride 8]
        [--json FILE]
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

#: Default bin edges of |target|: metres of dy, or degrees of steering for a steering target.
DY_BINS = (0.0, 0.1, 0.3, 0.8, 3.0)
STEERING_BINS_DEG = (0.0, 2.0, 5.0, 10.0, 40.0)


def error_by_magnitude(
    checkpoint: str | os.PathLike,
    data: str | os.PathLike,
    bins: tuple[float, ...] | None = None,
    train_stride: int = 8,
    batch: int = 256,
) -> dict:
    """{"target", "unit", "bins", "splits": {"train"|"val": [{lo, hi, rows, mae, mean_abs_target,
    mean_pred_along_sign}]}} of ``checkpoint`` on ``data`` (every ``train_stride``-th training
    row, every validation row). Values in the target's unit (m, or deg for steering)."""
    import torch

    from slamsteer.learn.config import TrainConfig
    from slamsteer.learn.controller import Controller
    from slamsteer.learn.data import SteeringData

    ckpt = torch.load(checkpoint, map_location="cpu", weights_only=False)
    config = TrainConfig.model_validate({**ckpt["config"], "data": str(data)})
    steering = config.target_is_steering
    scale = float(np.degrees(1.0)) if steering else 1.0
    edges = tuple(bins) if bins else (STEERING_BINS_DEG if steering else DY_BINS)
    ds = SteeringData(data, config)
    split = ds.split(config)
    ctl = Controller.load(checkpoint)
    out: dict = {
        "checkpoint": str(checkpoint),
        "target": ds.target_name,
        "unit": "deg" if steering else "m",
        "bins": list(edges),
        "splits": {},
    }
    for name, rows in (("train", split.train[::train_stride]), ("val", split.val)):
        pred = np.concatenate(
            [
                ctl.output(ds.images_of(rows[i : i + batch]), ds.command[rows[i : i + batch]])
                for i in range(0, len(rows), batch)
            ]
        )
        p, t = pred * scale, ds.target[rows].astype(np.float64) * scale
        cells = []
        for lo, hi in zip(edges[:-1], edges[1:]):
            m = (np.abs(t) >= lo) & (np.abs(t) < hi)
            cells.append(
                {
                    "lo": lo,
                    "hi": hi,
                    "rows": int(m.sum()),
                    "mae": float(np.mean(np.abs(p[m] - t[m]))) if m.any() else None,
                    "mean_abs_target": float(np.mean(np.abs(t[m]))) if m.any() else None,
                    "mean_pred_along_sign": float(np.mean(p[m] * np.sign(t[m])))
                    if m.any()
                    else None,
                }
            )
        out["splits"][name] = cells
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--data", required=True, help="the labels dataset it was trained on")
    ap.add_argument("--bins", help="|target| bin edges, comma-separated (m, or deg for steering)")
    ap.add_argument("--train-stride", type=int, default=8, help="every Nth training row")
    ap.add_argument("--json", help="write the result here too")
    args = ap.parse_args(argv)
    from slamsteer.errors import UserError

    bins = tuple(float(v) for v in args.bins.split(",")) if args.bins else None
    try:
        res = error_by_magnitude(args.checkpoint, args.data, bins, args.train_stride)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    unit = res["unit"]
    print(f"{res['checkpoint']}: {res['target']} ({unit}), load {os.getloadavg()[0]:.1f}")
    for name, cells in res["splits"].items():
        for c in cells:
            if not c["rows"]:
                continue
            print(
                f"  {name:5s} |target| {c['lo']:g}-{c['hi']:g} {unit}: {c['rows']:6d} rows, "
                f"MAE {c['mae']:.3f}, mean |target| {c['mean_abs_target']:.3f}, "
                f"prediction along its sign {c['mean_pred_along_sign']:.3f}"
            )
    if args.json:
        from slamsteer.io.atomic import write_json

        write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
