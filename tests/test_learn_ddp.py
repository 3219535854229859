"""``slamsteer train`` under ``torchrun --nproc_per_node 2`` (DDP, gloo on CPU) ends with the
weights of one process, up to floating point."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch
from test_learn import make_dataset, small_config

REPO = Path(__file__).resolve().parents[1]


def test_two_process_ddp_equals_one_process(tmp_path):
    from slamsteer.learn.model import SteeringNet
    from slamsteer.learn.trainer import train

    data = make_dataset(tmp_path / "d", runs=2, frames=30)
    cfg = small_config(data, epochs=2, batch_size=10)  # 10 per step: 5 on each rank
    train(cfg, tmp_path / "one")
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
        "-m", "slamsteer.cli", "train", str(REPO / "training" / "vo_multi.yaml"),
        "--data", str(data), "--out", str(tmp_path / "two"), "--epochs", "2",
        "--set", "batch_size=10", "--set", "threads=1", "--set", "progress=false",
    ]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    one = torch.load(tmp_path / "one" / "last.pt", weights_only=False)
    two = torch.load(tmp_path / "two" / "last.pt", weights_only=False)
    assert one["epoch"] == two["epoch"] == 2
    h1, h2 = one["history"], two["history"]
    # the ranks split each batch (samples summed over ranks = one process's), same losses
    assert [h["train_samples"] for h in h1] == [h["train_samples"] for h in h2]
    for a, b in zip(h1, h2):
        assert abs(a["train_loss"] - b["train_loss"]) < 1e-5
        assert abs(a["val_mae"] - b["val_mae"]) < 1e-4
    # Adam's first steps are close to lr * sign(gradient): a gradient element at rounding level
    # can move its weight by up to lr in one run and not the other, so the bound is lr, while
    # training moves the weights by many lr (checked against the initial weights)
    torch.manual_seed(cfg.seed)
    init = SteeringNet(sap_hidden=cfg.sap_hidden).state_dict()
    moved = max(float((one["model"][k] - init[k]).abs().max()) for k in init)
    diff = max(float((one["model"][k] - two["model"][k]).abs().max()) for k in init)
    assert diff <= cfg.lr < moved / 3, (diff, moved)
