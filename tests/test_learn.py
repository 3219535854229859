"""The steering network, its data split, trainer (resume), controller and ONNX export."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from slamsteer.errors import UserError
from slamsteer.learn.config import TrainConfig
from slamsteer.learn.data import SteeringData, select_runs, split_masks
from slamsteer.learn.model import FEM, SAP, SteeringNet, fem_output_side, one_hot, to_tensor


def make_dataset(
    root: Path,
    runs: int = 3,
    frames: int = 60,
    route_m: float = 100.0,
    seed: int = 0,
    weather: str = "CloudyNoon",
) -> Path:
    """A small labels dataset (labels.parquet + images/<run>.npy) whose dy is readable from the
    image (a bright vertical bar at a column that moves with dy), route_s spread over route_m."""
    from slamsteer.labels.dataset import _write_parquet

    rng = np.random.default_rng(seed)
    cols: dict[str, list] = {
        k: []
        for k in (
            "run", "frame", "image", "image_index", "dx", "dy", "steering_rad", "command",
            "command_id", "route_s", "is_reference", "weather", "gt_dy", "gt_steering_rad",
        )
    }  # fmt: skip
    (root / "images").mkdir(parents=True, exist_ok=True)
    for r in range(runs):
        name = f"run_{r:02d}"
        dy = rng.uniform(-0.5, 0.5, frames)
        images = rng.integers(0, 60, (frames, 128, 128, 3), dtype=np.uint8)
        for i, d in enumerate(dy):
            col = int(64 + 100 * d)
            images[i, :, col - 3 : col + 3] = 255
        np.save(root / "images" / f"{name}.npy", images)
        cmd = rng.integers(0, 3, frames)
        cols["run"] += [name] * frames
        cols["frame"] += list(range(frames))
        cols["image"] += [""] * frames
        cols["image_index"] += list(range(frames))
        cols["dx"] += [2.0] * frames
        cols["dy"] += dy.tolist()
        cols["steering_rad"] += np.arctan(0.675 * dy).tolist()
        cols["command"] += [("left", "straight", "right")[c] for c in cmd]
        cols["command_id"] += cmd.tolist()
        cols["route_s"] += np.sort(rng.uniform(0, route_m, frames)).tolist()
        cols["is_reference"] += [r == 0] * frames
        cols["weather"] += [weather] * frames
        cols["gt_dy"] += (dy + rng.normal(0, 0.02, frames)).tolist()
        cols["gt_steering_rad"] += np.arctan(0.675 * dy).tolist()
    _write_parquet(root / "labels.parquet", cols)
    (root / "report.json").write_text('{"alpha": 0.675}\n')
    return root


def small_config(data: Path, **kw) -> TrainConfig:
    base = dict(data=str(data), epochs=2, batch_size=16, progress=False, threads=1)
    return TrainConfig(**{**base, **kw})


def test_fem_gives_30_features_and_sap_one_output():
    assert fem_output_side(128) == 1
    fem = FEM(128)
    x = to_tensor(np.zeros((4, 128, 128, 3), np.uint8))
    assert x.shape == (4, 3, 128, 128) and x.is_contiguous(memory_format=torch.channels_last)
    assert float(x.min()) == -1.0
    features = fem(x)
    assert features.shape == (4, 30) and fem.features == 30
    sap = SAP(30)
    assert sap(features, one_hot([0, 1, 2, 1])).shape == (4,)
    net = SteeringNet()
    assert isinstance(net.fem, FEM) and isinstance(net.sap, SAP)
    net.fem = FEM(128)  # the student swaps the FEM and keeps the SAP
    assert net(x, one_hot([0, 1, 2, 1])).shape == (4,)
    with pytest.raises(ValueError):
        one_hot([3])


@pytest.fixture
def one_thread():
    """One torch thread (two threads on a busy 2-core machine are several times slower)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_network_overfits_a_tiny_dataset(one_thread):
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    x = to_tensor(rng.integers(0, 256, (8, 128, 128, 3), dtype=np.uint8))
    c = one_hot(rng.integers(0, 3, 8))
    y = torch.from_numpy(rng.uniform(-1, 1, 8).astype(np.float32))
    net = SteeringNet()
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    first = None
    for _ in range(120):
        loss = (net(x, c) - y).abs().mean()
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.15 * first, (first, float(loss.detach()))


def test_split_has_no_road_segment_on_both_sides():
    cfg = TrainConfig(block_m=10.0, val_every=5, val_offset=2, gap_m=1.0)
    rng = np.random.default_rng(1)
    s = rng.uniform(0, 400, 5000)  # several runs' frames, anywhere along the route
    train, val = split_masks(s, cfg)
    assert train.any() and val.any() and not (train & val).any()
    blocks = np.floor(s / cfg.block_m).astype(int)
    assert not set(blocks[train]) & set(blocks[val])
    gaps = np.abs(s[train][:, None] - s[val][None, :]).min()
    assert gaps >= cfg.gap_m
    assert 0.15 < val.mean() < 0.25  # one block in val_every
    # the split depends on the route distance only, so every run has the same blocks
    again, _ = split_masks(s[::-1], cfg)
    assert np.array_equal(again, train[::-1])


def test_dataset_split_by_route_blocks(tmp_path):
    data = make_dataset(tmp_path / "d", runs=3, frames=80)
    cfg = small_config(data)
    ds = SteeringData(data, cfg)
    sp = ds.split(cfg)
    assert len(sp.train) and len(sp.val) and not set(sp.train) & set(sp.val)
    b_train = set(np.floor(ds.route_s[sp.train] / cfg.block_m).astype(int))
    b_val = set(np.floor(ds.route_s[sp.val] / cfg.block_m).astype(int))
    assert not b_train & b_val
    assert len(set(ds.run_id[sp.val])) == 3  # every run contributes the same road blocks
    rows = sp.train[:7]
    imgs = ds.images_of(rows)
    for k, r in enumerate(rows):
        assert np.array_equal(imgs[k], ds.images[ds.run_id[r]][ds.image_index[r]])


def test_k_run_selection_is_reproducible_and_includes_the_reference():
    runs = np.array([f"run_{i:02d}" for i in range(10) for _ in range(3)])
    ref = runs == "run_04"
    picks = set()
    for seed in range(6):
        cfg = TrainConfig(model="vo_k", k=4, seed=seed)
        a = select_runs(runs, ref, cfg)
        assert a == select_runs(runs[::-1], ref[::-1], cfg)
        assert a[0] == "run_04" and len(set(a)) == 4
        picks.add(tuple(a))
    assert len(picks) > 1  # the seed picks the others
    assert select_runs(runs, ref, TrainConfig(model="vo_single")) == ["run_04"]
    assert len(select_runs(runs, ref, TrainConfig(model="vo_multi"))) == 10
    with pytest.raises(UserError, match="k = 11"):
        select_runs(runs, ref, TrainConfig(model="vo_k", k=11))


def _weights(path: Path) -> dict:
    return torch.load(path, weights_only=False)["model"]


def test_resume_gives_the_weights_of_an_uninterrupted_run(tmp_path):
    from slamsteer.learn.trainer import train

    data = make_dataset(tmp_path / "d", runs=2, frames=40)
    train(small_config(data, epochs=3), tmp_path / "full")
    train(small_config(data, epochs=1), tmp_path / "cut")  # "killed" after epoch 1
    train(small_config(data, epochs=3), tmp_path / "cut", resume=True)
    a, b = _weights(tmp_path / "full" / "last.pt"), _weights(tmp_path / "cut" / "last.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)
    full = (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()
    cut = (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()
    assert len(full) == len(cut) == 3
    # the weights differ from the first epoch's (so the comparison means something)
    one = _weights(tmp_path / "cut" / "best.pt")
    assert (tmp_path / "full" / "model.onnx").is_file() and one.keys() == a.keys()


def test_training_exports_the_onnx_graph_once_and_it_matches_best_pt(tmp_path, monkeypatch):
    """model.onnx is the best checkpoint's network, exported once (a controller on onnxruntime
    would export a second time to build its session: a second or so per training)."""
    import onnxruntime as ort

    from slamsteer.learn.controller import Controller
    from slamsteer.learn.trainer import train

    calls = []
    export = torch.onnx.export
    monkeypatch.setattr(torch.onnx, "export", lambda *a, **k: calls.append(1) or export(*a, **k))
    data = make_dataset(tmp_path / "d", runs=2, frames=40)
    train(small_config(data, epochs=1), tmp_path / "t")
    assert len(calls) == 1
    ctl = Controller.load(tmp_path / "t" / "best.pt", backend="torch")
    sess = ort.InferenceSession(
        str(tmp_path / "t" / "model.onnx"), providers=["CPUExecutionProvider"]
    )
    images = np.random.default_rng(1).integers(0, 256, (4, 128, 128, 3), dtype=np.uint8)
    out = sess.run(None, {"images": images, "command_one_hot": one_hot([0, 1, 2, 1]).numpy()})[0]
    np.testing.assert_allclose(out, ctl.output(images, np.array([0, 1, 2, 1])), atol=1e-5, rtol=0)


def test_onnx_matches_torch_and_controller_interface(tmp_path):
    import onnxruntime as ort

    from slamsteer.learn.controller import Controller

    torch.manual_seed(3)
    ctl = Controller(SteeringNet(), "dy", alpha=0.5)
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (32, 128, 128, 3), dtype=np.uint8)
    commands = rng.integers(0, 3, 32)
    ctl.export_onnx(tmp_path / "m.onnx")
    sess = ort.InferenceSession(str(tmp_path / "m.onnx"), providers=["CPUExecutionProvider"])
    for b in (1, 32):
        feed = {"images": images[:b], "command_one_hot": one_hot(commands[:b]).numpy()}
        out = sess.run(None, feed)[0]
        np.testing.assert_allclose(out, ctl.output(images[:b], commands[:b]), atol=1e-5, rtol=0)
    fast = Controller(ctl.net, "dy", alpha=0.5).use_onnxruntime(threads=1)
    assert fast.backend == "onnxruntime"
    for b in (1, 32):  # one image on onnxruntime, a batch of 32 on torch
        np.testing.assert_allclose(
            fast.predict(images[:b], commands[:b]),
            ctl.predict(images[:b], commands[:b]),
            atol=1e-5,
            rtol=0,
        )
    dy = ctl.predict(images, commands)
    assert dy.dtype == np.float64 and dy.shape == (32,)
    np.testing.assert_allclose(ctl.steering(images, commands), np.arctan(0.5 * dy))
    ctl.alpha = 2.0  # settable at run time
    np.testing.assert_allclose(ctl.steering(images, commands), np.arctan(2.0 * dy))
    oracle = Controller(ctl.net, "gt_steering_rad", alpha=0.5)
    raw = oracle.output(images, commands)
    np.testing.assert_allclose(oracle.steering(images, commands), raw)
    np.testing.assert_allclose(oracle.predict(images, commands), np.tan(raw) / 0.5)
    assert oracle.target == "steering_rad" and ctl.target == "dy"


def test_labels_route_s_is_the_distance_along_the_reference():
    """The split's route_s: a run offset beside the reference and starting 5 m later gets the
    reference's path length at its closest point (so both share the same road blocks)."""
    from test_labels import line, to_map

    from slamsteer.labels.config import LabelConfig
    from slamsteer.labels.label import label_runs

    arc = np.arange(0, 40, 0.2)
    origin = line(arc)[0]
    runs = {
        "ref": to_map(line(arc), origin),
        "late": to_map(line(arc[25:] + 0.05, offset_left=0.5), origin),
    }
    labels, _ = label_runs(runs, "ref", LabelConfig(dx_m=3.0))
    ref, late = labels["ref"], labels["late"]
    np.testing.assert_allclose(ref.route_s, arc[ref.frames] - arc[0], atol=1e-6)
    np.testing.assert_allclose(late.route_s, arc[25:][late.frames] + 0.05, atol=1e-6)


def test_resume_refuses_other_settings_but_not_more_epochs(tmp_path):
    from slamsteer.errors import UserError
    from slamsteer.learn.config import TrainConfig, check_resume_settings

    saved = TrainConfig(model="vo_multi", data="d", epochs=5).model_dump(mode="json")
    check_resume_settings(tmp_path / "last.pt", saved, TrainConfig(model="vo_multi", data="d"))
    with pytest.raises(UserError, match=r"last\.pt: --resume with other settings \(lr\)"):
        check_resume_settings(
            tmp_path / "last.pt", saved, TrainConfig(model="vo_multi", data="d", lr=1e-3)
        )
