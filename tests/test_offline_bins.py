"""eval.offline_bins: a checkpoint's error by |target| on its own training and validation rows."""

from __future__ import annotations

import numpy as np

from eval.offline_bins import error_by_magnitude
from slamsteer.learn.controller import Controller
from slamsteer.learn.data import SteeringData
from slamsteer.learn.trainer import train
from tests.test_learn import make_dataset, small_config


def test_bins_count_every_validation_row_and_match_a_direct_computation(tmp_path):
    data = make_dataset(tmp_path / "ds", runs=2, frames=40)
    cfg = small_config(data, epochs=1, block_m=10.0, val_every=3, val_offset=1, gap_m=0.0)
    train(cfg, tmp_path / "t")
    ckpt = tmp_path / "t" / "best.pt"
    res = error_by_magnitude(ckpt, data, bins=(0.0, 0.2, 1.0), train_stride=1)
    assert res["target"] == "dy" and res["unit"] == "m"
    ds = SteeringData(data, cfg)
    split = ds.split(cfg)
    val, tr = res["splits"]["val"], res["splits"]["train"]
    assert sum(c["rows"] for c in val) == len(split.val)  # |dy| < 0.5 here: all in the bins
    assert sum(c["rows"] for c in tr) == len(split.train)
    # the large-|dy| validation bin, computed directly from the controller
    rows = split.val[np.abs(ds.target[split.val]) >= 0.2]
    pred = Controller.load(ckpt).output(ds.images_of(rows), ds.command[rows])
    t = ds.target[rows].astype(np.float64)
    assert val[1]["rows"] == len(rows) > 0
    assert np.isclose(val[1]["mae"], np.mean(np.abs(pred - t)))
    assert np.isclose(val[1]["mean_pred_along_sign"], np.mean(pred * np.sign(t)))
    assert np.isclose(val[1]["mean_abs_target"], np.mean(np.abs(t)))
