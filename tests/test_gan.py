"""Weather translation (learn.gan) and the student (learn.student), issue 14."""

from __future__ import annotations

import copy
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from slamsteer.errors import UserError
from slamsteer.learn import gan as G
from slamsteer.learn.model import SteeringNet
from slamsteer.learn.student import StudentConfig, train_student
from slamsteer.learn.trainer import CHECKPOINT_FORMAT

TINY = dict(image_size=32, ngf=4, n_blocks=2, ndf=4, batch_size=2, threads=1, progress=False)


def _images(n: int, seed: int, tint: tuple) -> np.ndarray:
    """(n, 128, 128, 3) uint8 smooth random images with a colour cast."""
    rng = np.random.default_rng(seed)
    small = rng.uniform(0, 255, (n, 8, 8, 3))
    big = small.repeat(16, axis=1).repeat(16, axis=2) * np.asarray(tint)
    return np.clip(big, 0, 255).astype(np.uint8)


def _write_dataset(root: Path, runs: dict[str, tuple[str, np.ndarray]], seed: int) -> tuple:
    """A labels dataset ``root/ds`` and run folders ``root/runs/<run>/gt/poses.txt``;
    ``runs[name] = (weather, xy (N, 2) camera positions m)``."""
    ds, run_root = root / "ds", root / "runs"
    (ds / "images").mkdir(parents=True)
    cols = {k: [] for k in ("run", "frame", "image_index", "weather", "command_id", "route_s")}
    for k, (name, (weather, xy)) in enumerate(runs.items()):
        n = len(xy)
        tint = (1.0, 0.9, 0.8) if weather == "CloudyNoon" else (0.5, 0.6, 1.0)
        np.save(ds / "images" / f"{name}.npy", _images(n, seed + k, tint))
        poses = np.tile(np.eye(4)[:3].reshape(1, 12), (n, 1))
        poses[:, 3], poses[:, 7] = xy[:, 0], xy[:, 1]
        (run_root / name / "gt").mkdir(parents=True)
        np.savetxt(run_root / name / "gt" / "poses.txt", poses)
        cols["run"] += [name] * n
        cols["frame"] += list(range(n))
        cols["image_index"] += list(range(n))
        cols["weather"] += [weather] * n
        cols["command_id"] += [1] * n
        cols["route_s"] += list(np.arange(n) * 0.5)
    pq.write_table(pa.table(cols), ds / "labels.parquet")
    return ds, run_root


def _line(n: int, y: float = 0.5, x0: float = 0.0) -> np.ndarray:
    return np.stack([x0 + np.arange(n) * 0.5, np.full(n, y)], axis=1)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("gan")
    src, src_runs = _write_dataset(root / "src", {"run_000": ("CloudyNoon", _line(140))}, seed=0)
    tgt, tgt_runs = _write_dataset(
        root / "tgt",
        {"rain": ("HardRainNoon", _line(90, x0=0.25)), "wet": ("WetNoon", _line(90, x0=0.1))},
        seed=10,
    )
    cfg = G.GANConfig(
        source=str(src),
        source_runs=str(src_runs),
        data=str(tgt),
        data_runs=str(tgt_runs),
        weathers=["HardRainNoon", "WetNoon"],
        tile_m=5.0,
        epochs=1,
        steps_per_epoch=2,
        val_images=4,
        **TINY,
    )
    torch.manual_seed(1234)  # not the student's seed: a copied SAP is not a re-drawn one
    teacher = SteeringNet()
    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "model": teacher.state_dict(),
        "arch": teacher.arch,
        "target": "dy",
        "alpha": 0.3,
        "config": {},
    }
    torch.save(ckpt, root / "teacher.pt")
    G.train_gan(cfg, root / "g")
    return {"root": root, "cfg": cfg, "src": src, "teacher": root / "teacher.pt"}


@pytest.mark.parametrize("arch", ["conditional", "combogan", "cyclegan"])
def test_generators_keep_shape_and_range(arch):
    torch.manual_seed(0)
    net = G.Translation(arch, 3, ngf=4, n_blocks=2, ndf=4)
    for m in net.modules():  # push the raw RGB output out of [-1, 1]: the range must still hold
        if isinstance(m, torch.nn.Conv2d) and m.out_channels == 3:
            m.bias.data.fill_(3.0)
    x = torch.rand(2, 3, 32, 32) * 8 - 4
    w = torch.tensor([2, 2])
    for src, dst in ((torch.zeros_like(w), w), (w, torch.zeros_like(w))):
        with torch.no_grad():
            y = net.translate(x, src, dst)
        assert y.shape == x.shape
        assert float(y.min()) >= -1.0 and float(y.max()) <= 1.0


def test_translator_uint8_shape(world):
    tr = G.Translator.load(world["root"] / "g" / "last.pt")
    images = _images(3, 5, (1, 1, 1))
    out = tr.translate(images, ["WetNoon", "HardRainNoon", "WetNoon"])
    assert out.dtype == np.uint8 and out.shape == images.shape
    assert not np.array_equal(out, images)


@pytest.mark.parametrize("arch", ["conditional", "combogan"])
def test_one_step_lowers_losses(arch):
    torch.manual_seed(0)
    net = G.Translation(arch, 3, ngf=4, n_blocks=1, ndf=4)
    cfg = G.GANConfig(arch=arch, weathers=["HardRainNoon", "WetNoon"], lr=1e-3)
    opt_g, opt_d = G._optimizers(net, cfg)
    gen = torch.Generator().manual_seed(1)
    x = torch.rand(2, 3, 32, 32, generator=gen) * 2 - 1
    y = torch.rand(2, 3, 32, 32, generator=gen) * 2 - 1
    w = torch.tensor([1, 1])
    before = copy.deepcopy(net)
    g0, _ = G.generator_loss(before, x, y, w, 10.0)
    G.gan_step(net, opt_g, opt_d, x, y, w, 10.0)
    # the generators' objective under the old discriminators, the discriminators' on the new fakes
    g_new = copy.deepcopy(net)
    d_src = before.d if arch == "conditional" else before.ds
    d_dst = g_new.d if arch == "conditional" else g_new.ds
    d_dst.load_state_dict(d_src.state_dict())
    g1, parts = G.generator_loss(g_new, x, y, w, 10.0)
    assert float(g1.detach()) < float(g0.detach())
    fy, fx = parts["fake_y"], parts["fake_x"]
    with torch.no_grad():
        d0 = G.discriminator_loss(g_new, x, y, w, fy, fx)  # old discriminators
        d1 = G.discriminator_loss(net, x, y, w, fy, fx)
    assert float(d1) < float(d0)


def test_pairing_guard_refuses_shared_poses():
    src = np.array([[0.0, 0.0], [10.0, 0.0]])
    tgt = np.array([[0.5, 0.5], [5.0, 0.0], [10.0, 0.9], [20.0, 0.0]])
    keep = G.refuse_shared_poses(tgt, src, 1.0)
    assert keep.tolist() == [False, True, False, True]
    G.check_unpaired(tgt[keep], src, 1.0)
    with pytest.raises(UserError, match="share a pose"):
        G.check_unpaired(tgt, src, 1.0)


def test_gan_data_is_unpaired(world):
    data = G.GANData(world["cfg"])
    src_xy = data.source.xy[data.source_train]
    for rows in data.target_train:
        xy = data.target.xy[rows]
        d = np.linalg.norm(xy[:, None] - src_xy[None], axis=2).min(axis=1)
        assert d.min() > 1.0
    # the target runs lie on the source's line: images across a tile edge are refused
    assert all(n > 0 for n in data.refused.values())


def test_gan_resume_equals_uninterrupted(world, tmp_path):
    cfg = world["cfg"].model_copy(update={"epochs": 2, "steps_per_epoch": 1})
    G.train_gan(cfg, tmp_path / "a")
    G.train_gan(cfg.model_copy(update={"epochs": 1}), tmp_path / "b")
    G.train_gan(cfg, tmp_path / "b", resume=True)
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=False)["model"]
    b = torch.load(tmp_path / "b" / "last.pt", weights_only=False)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_student_sap_bit_identical_and_loads(world, tmp_path):
    from slamsteer.learn.controller import Controller

    cfg = StudentConfig(
        data=str(world["src"]),
        teacher=str(world["teacher"]),
        gan=str(world["root"] / "g" / "last.pt"),
        epochs=1,
        steps_per_epoch=3,
        batch_size=4,
        val_images=4,
        threads=1,
        progress=False,
        lr=1e-3,
    )
    last = train_student(cfg, tmp_path / "s")
    assert np.isfinite(last["val_mae"])
    teacher = torch.load(world["teacher"], weights_only=False)["model"]
    student = torch.load(tmp_path / "s" / "best.pt", weights_only=False)["model"]
    sap = [k for k in teacher if k.startswith("sap.")]
    assert sap and all(torch.equal(teacher[k], student[k]) for k in sap)
    assert any(not torch.equal(teacher[k], student[k]) for k in teacher if k.startswith("fem."))
    ctl = Controller.load(tmp_path / "s" / "best.pt", backend="torch")
    assert ctl.predict(_images(2, 1, (1, 1, 1)), np.array([0, 2])).shape == (2,)


def test_bad_weather_without_images(world):
    cfg = world["cfg"].model_copy(update={"weathers": ["HardRainNoon", "ClearSunset"]})
    with pytest.raises(UserError, match="no recorded images of weather ClearSunset") as exc:
        G.GANData(cfg)
    assert "\n" not in str(exc.value)


def test_bad_teacher_of_another_architecture(world, tmp_path):
    ckpt = torch.load(world["teacher"], weights_only=False)
    ckpt["arch"] = {**ckpt["arch"], "image_size": 64}
    torch.save(ckpt, tmp_path / "t64.pt")
    cfg = StudentConfig(
        data=str(world["src"]),
        teacher=str(tmp_path / "t64.pt"),
        gan=str(world["root"] / "g" / "last.pt"),
    )
    with pytest.raises(UserError, match="another architecture") as exc:
        train_student(cfg, tmp_path / "s")
    assert "\n" not in str(exc.value)


def test_bad_gan_of_another_weather_set(world, tmp_path):
    cfg = StudentConfig(
        data=str(world["src"]),
        teacher=str(world["teacher"]),
        gan=str(world["root"] / "g" / "last.pt"),
        weathers=["HardRainNoon", "ClearSunset"],
    )
    with pytest.raises(UserError, match="not ClearSunset") as exc:
        train_student(cfg, tmp_path / "s")
    assert "\n" not in str(exc.value)
    assert not (tmp_path / "s").exists()


def test_train_cli_dispatches_gan_and_student(world, tmp_path, monkeypatch, capsys):
    """``slamsteer train`` reads gan and student configs by their model key and trains them; a
    bad one is one line on stderr and exit 1."""
    import sys

    from slamsteer.cli import main

    def cli(*args):
        monkeypatch.setattr(sys, "argv", ["slamsteer", *args])
        with pytest.raises(SystemExit) as exc:
            main()
        return exc.value.code, capsys.readouterr()

    path = tmp_path / "gan.yaml"
    world["cfg"].save(path)
    code, out = cli("train", str(path), "--out", str(tmp_path / "o"))
    assert code in (0, None), out.err
    assert (tmp_path / "o" / "last.pt").is_file() and "gan epoch 1" in out.out
    code, out = cli("train", str(path), "--out", str(tmp_path / "p"), "--set", "weathers=[Nope]")
    assert (
        code == 1 and out.err.count("\n") == 1 and "no recorded images of weather Nope" in out.err
    )
    student = ["--set", f"teacher={world['teacher']}", "--set", f"data={world['src']}"]
    student += ["--set", f"gan={tmp_path / 'o' / 'last.pt'}", "--set", "progress=false"]
    student += ["--set", "steps_per_epoch=1", "--set", "batch_size=2", "--set", "val_images=2"]
    repo = Path(__file__).resolve().parents[1]
    code, out = cli(
        "train",
        str(repo / "training" / "student.yaml"),
        "--out",
        str(tmp_path / "s"),
        "--epochs",
        "1",
        *student,
    )
    assert code in (0, None), out.err
    assert "student epoch 1" in out.out and (tmp_path / "s" / "best.pt").is_file()


def test_spin_warning_only_for_spinning_threads_on_a_loaded_machine(monkeypatch):
    from slamsteer.learn import runtime as R

    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    monkeypatch.setattr(R.os, "cpu_count", lambda: 2)
    assert "OMP_WAIT_POLICY=PASSIVE" in R.spin_warning(threads=2, load=9.0)
    assert R.spin_warning(threads=1, load=9.0) is None
    assert R.spin_warning(threads=2, load=1.5) is None
    monkeypatch.setenv("OMP_WAIT_POLICY", "passive")
    assert R.spin_warning(threads=2, load=9.0) is None


def test_import_slamsteer_makes_openmp_wait_passive_unless_told_or_too_late():
    import subprocess
    import sys

    def policy(code: str, env_policy: str | None = None) -> str:
        env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
        if env_policy is not None:
            env["OMP_WAIT_POLICY"] = env_policy
        show = "import os; print(os.environ.get('OMP_WAIT_POLICY', 'unset'))"
        run = subprocess.run([sys.executable, "-c", f"{code}; {show}"], env=env, text=True,
                             capture_output=True, check=True)  # fmt: skip
        return run.stdout.strip()

    assert policy("import slamsteer") == "PASSIVE"
    assert policy("import slamsteer", "ACTIVE") == "ACTIVE"  # an explicit setting wins
    assert policy("import torch, slamsteer") == "unset"  # libgomp already read it


def test_bench_speed_worker_times_every_family():
    from types import SimpleNamespace

    from eval import bench_gan as B

    args = SimpleNamespace(
        threads=1,
        size=32,
        batch=2,
        ngf=4,
        n_blocks=2,
        ndf=4,
        weathers=3,
        steps=1,
        layout="contiguous",
    )
    args.archs = ["reference", *B.ARCHS]
    out = B.speed_worker(args)
    assert out["threads"] == torch.get_num_threads()
    assert out["omp_wait_policy"] == os.environ.get("OMP_WAIT_POLICY", "default").lower()
    for arch in args.archs:
        assert len(out["families"][arch]["wall_s"]) == 1
        assert out["families"][arch]["wall_s"][0] > 0
    assert B._parse_variant("a:passive:0:contiguous")["policy"] == "passive"
    with pytest.raises(Exception, match="POLICY"):
        B._parse_variant("a:spin:0:contiguous")


def test_quality_report_scores_every_paired_weather_and_draws_the_overview(world, tmp_path):
    from types import SimpleNamespace

    import cv2

    from eval import bench_gan as B

    src = _images(4, 20, (1.0, 0.9, 0.8))
    rain = _images(4, 20, (0.5, 0.6, 1.0))  # the same content in another cast: "the true render"
    np.savez(tmp_path / "paired.npz", CloudyNoon=src, HardRainNoon=rain)
    args = SimpleNamespace(
        gan=world["root"] / "g" / "last.pt",
        teacher=world["teacher"],
        paired=tmp_path / "paired.npz",
        out=tmp_path / "q",
        sheet_columns=2,
    )
    report = B.quality(args)
    assert set(report["weathers"]) == {"HardRainNoon"}  # WetNoon has no paired renders
    q = report["weathers"]["HardRainNoon"]
    assert q["psnr_db_untranslated"] == pytest.approx(G.psnr(src, rain))
    assert np.isfinite(q["psnr_db"]) and 0 <= q["ssim"] <= 1 and q["feature_l2"] >= 0
    sheet = cv2.imread(str(tmp_path / "q" / "overview.jpg"))
    assert sheet.shape == (128, 9 * 128, 3)  # one weather, three poses of three images
    assert (tmp_path / "q" / "sheets" / "HardRainNoon.png").is_file()
