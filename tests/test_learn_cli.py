"""``slamsteer train`` and ``slamsteer labels-gt`` on good and bad input: each bad input is one
line on stderr, exit code 1, and nothing written or overwritten."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_learn import make_dataset

from slamsteer.cli import main

REPO = Path(__file__).resolve().parents[1]
VO_MULTI = str(REPO / "training" / "vo_multi.yaml")
FAST = ["--set", "batch_size=16", "--set", "progress=false", "--set", "threads=1"]


def cli(monkeypatch, capsys, *args: str) -> tuple[int, str, str]:
    monkeypatch.setattr(sys, "argv", ["slamsteer", *args])
    with pytest.raises(SystemExit) as exc:
        main()
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


def snapshot(folder: Path) -> dict:
    if not folder.exists():
        return {}
    return {p: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def assert_refused(monkeypatch, capsys, folder: Path, match: str, *args: str) -> None:
    before = snapshot(folder)
    code, _, err = cli(monkeypatch, capsys, *args)
    assert code == 1, err
    assert err.count("\n") == 1 and err.startswith("error: ") and match in err, err
    assert snapshot(folder) == before


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("learn") / "data", runs=3, frames=40)


def test_train_writes_outputs_with_the_values_used(dataset, tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    code, stdout, _ = cli(
        monkeypatch, capsys, "train", VO_MULTI, "--data", str(dataset), "--out", str(out),
        "--epochs", "1", "--set", "lr=0.001", *FAST,
    )  # fmt: skip
    assert code in (0, None)
    assert "val MAE dy" in stdout
    used = (out / "config.yaml").read_text()
    assert "lr: 0.001" in used and "epochs: 1" in used and str(dataset) in used
    line = json.loads((out / "metrics.jsonl").read_text().splitlines()[0])
    assert {"train_loss", "val_mae_dy_m", "val_mae_steering_deg", "samples_per_s"} <= set(line)
    ckpt = torch.load(out / "best.pt", weights_only=False)
    assert {"model", "optimizer", "epoch", "config", "dataset"} <= set(ckpt)
    assert len(ckpt["dataset"]["labels_sha256"]) == 64 and ckpt["alpha"] == 0.675
    assert (out / "model.onnx").is_file()
    # a second run into the same folder without --resume is refused, nothing overwritten
    assert_refused(
        monkeypatch, capsys, out, "already holds a training run",
        "train", VO_MULTI, "--data", str(dataset), "--out", str(out), *FAST,
    )  # fmt: skip


def test_bad_configs_and_datasets_are_one_line(dataset, tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    base = ["--out", str(out), "--epochs", "1", *FAST]
    assert_refused(
        monkeypatch, capsys, out, "no such dataset folder",
        "train", VO_MULTI, "--data", str(tmp_path / "missing"), *base,
    )  # fmt: skip
    bad = tmp_path / "bad.yaml"
    bad.write_text("model: resnet50\n")
    assert_refused(
        monkeypatch, capsys, out, "model", "train", str(bad), "--data", str(dataset), *base
    )
    assert_refused(
        monkeypatch, capsys, out, "k = 5 but the dataset has only 3 runs",
        "train", str(REPO / "training" / "vo_k.yaml"), "--data", str(dataset),
        "--set", "k=5", *base,
    )  # fmt: skip
    assert_refused(
        monkeypatch, capsys, out, "learns dy or steering_rad",
        "train", VO_MULTI, "--data", str(dataset), "--set", "target=gt_dy", *base,
    )  # fmt: skip
    assert not out.exists()


@pytest.mark.parametrize("damage", ["missing", "truncated", "nan"])
def test_damaged_datasets_are_refused(damage, tmp_path, monkeypatch, capsys):
    import pyarrow.parquet as pq

    data = make_dataset(tmp_path / "d", runs=2, frames=30)
    npy = data / "images" / "run_01.npy"
    if damage == "missing":
        npy.unlink()
        match = "missing image array of run run_01"
    elif damage == "truncated":
        npy.write_bytes(npy.read_bytes()[: 128 * 1000])
        match = "truncated"
    else:
        table = pq.read_table(data / "labels.parquet")
        i = table.column_names.index("dy")
        nan = np.full(table.num_rows, np.nan)
        pq.write_table(table.set_column(i, "dy", [nan]), data / "labels.parquet")
        match = "column dy has no finite value"
    out = tmp_path / "out"
    assert_refused(
        monkeypatch, capsys, out, match,
        "train", VO_MULTI, "--data", str(data), "--out", str(out), "--epochs", "1", *FAST,
    )  # fmt: skip
    assert not out.exists()


def test_checkpoints_of_another_network_are_refused(tmp_path):
    from slamsteer.errors import UserError
    from slamsteer.learn.controller import Controller
    from slamsteer.learn.model import SteeringNet
    from slamsteer.learn.trainer import CHECKPOINT_FORMAT

    net = SteeringNet()
    good = {"format": CHECKPOINT_FORMAT, "model": net.state_dict(), "arch": net.arch,
            "target": "dy", "alpha": 0.5}  # fmt: skip
    torch.save(good, tmp_path / "ok.pt")
    assert Controller.load(tmp_path / "ok.pt").alpha == 0.5
    cases = {
        "size.pt": ({**good, "arch": {**net.arch, "image_size": 96}}, "input size"),
        "arch.pt": ({**good, "arch": {**net.arch, "name": "resnet"}}, "another architecture"),
        "weights.pt": ({**good, "model": SteeringNet(sap_hidden=8).state_dict()}, "do not fit"),
        "other.pt": ({"state_dict": {}}, "not a slamsteer"),
    }
    for name, (obj, match) in cases.items():
        torch.save(obj, tmp_path / name)
        with pytest.raises(UserError, match=match) as exc:
            Controller.load(tmp_path / name)
        assert "\n" not in str(exc.value)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(UserError, match="unreadable"):
        Controller.load(tmp_path / "junk.pt")


def test_labels_gt_refuses_a_run_without_ground_truth(tmp_path, monkeypatch, capsys):
    run = tmp_path / "run_000"
    (run / "image_2").mkdir(parents=True)
    out = tmp_path / "gt"
    out.mkdir()
    (out / "labels.parquet").write_bytes(b"previous")
    assert_refused(
        monkeypatch, capsys, out, "no gt/ folder", "labels-gt", str(run), "--out", str(out),
        "--overwrite",
    )  # fmt: skip


def test_labels_gt_writes_the_labels_schema_from_ground_truth(tmp_path, monkeypatch, capsys):
    import pyarrow.parquet as pq
    from test_labels import circle, write_run

    from slamsteer.learn.config import TrainConfig
    from slamsteer.learn.data import SteeringData

    radius, arc = 15.0, np.arange(0, 20, 0.25)
    true_steer = np.full(len(arc), np.arctan(2.7 / radius))
    runs = [
        write_run(tmp_path / f"run_{i}", circle(radius, arc), true_steer, weather)
        for i, weather in enumerate(("CloudyNoon", "HardRainNoon"))
    ]
    out = tmp_path / "gt"
    code, stdout, err = cli(
        monkeypatch, capsys, "labels-gt", *map(str, runs), "--out", str(out), "--dx", "3"
    )
    assert code in (0, None), err
    assert "HardRainNoon" in stdout
    table = pq.read_table(out / "labels.parquet")
    labels_columns = (
        "run frame timestamp image image_index dx dy steering_rad command command_id "
        "heading_change_rad lateral_to_reference_m route_s status is_reference weather gt_dy "
        "gt_steering_rad"
    ).split()
    assert table.column_names == labels_columns
    col = {n: np.asarray(table.column(n).to_pylist()) for n in ("dy", "steering_rad", "route_s")}
    np.testing.assert_allclose(col["steering_rad"], true_steer[0])
    # a left circle of radius R, local frame of the motion: dy = dx^2 / R (the bicycle's
    # tan(delta) = L / R = alpha dy with alpha = L / dx^2), to within the chord geometry
    np.testing.assert_allclose(col["dy"], 3.0**2 / radius, atol=0.015)
    assert col["route_s"].min() >= 0 and np.all(np.diff(col["route_s"][: len(col["dy"]) // 2]) > 0)
    images = np.load(out / "images" / "run_1.npy", mmap_mode="r")
    assert images.shape[1:] == (128, 128, 3)
    cfg = TrainConfig(model="oracle", target="gt_steering_rad", ground_truth=True, data=str(out))
    assert len(SteeringData(out, cfg)) == table.num_rows
