"""The weather-robust student (DESIGN.md section 3; issue 14): ``slamsteer train
training/student.yaml``.

The teacher is a steering checkpoint trained in the source weather (CloudyNoon ``vo_multi``).
The student is the same network: its SAP is the teacher's, copied and frozen (bit for bit the
teacher's after training); its FEM starts from the teacher's and minimises

    MSE( FEM_teacher(I_A), FEM_student(G(I_A, w)) )

over source images ``I_A`` of a labels dataset and target weathers ``w`` drawn uniformly per
sample (with ``keep_source`` the source weather itself is one more choice, ``G`` the identity,
so the student keeps seeing CloudyNoon as it is). ``G`` is a trained
:class:`slamsteer.learn.gan.Translator`; its output is a uint8 image, as a camera's would be,
and goes through :func:`slamsteer.learn.model.to_tensor` like any training image. The teacher's
features (30 per image) are computed once for every row.

Validation (per epoch, on the route blocks :func:`slamsteer.learn.data.split_masks` gives
validation with the trainer's default split, a fixed subset): per weather, the feature MSE and
the MAE (m) between the student's dy on the translation and the teacher's dy on the source image.
``val_mae`` (best.pt's criterion) is the feature MSE averaged over the weathers.

The output is a training run like any other (``slamsteer.learn.trainer``'s checkpoint format,
the teacher's ``arch``, ``target`` and ``alpha``), so ``Controller.load`` and ``slamsteer drive``
run it unchanged; checkpoints add ``student`` (teacher and GAN paths, weathers).
"""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import Field

from slamsteer.config import StageConfig
from slamsteer.errors import UserError
from slamsteer.learn.config import check_resume_settings
from slamsteer.learn.gan import device as gan_device
from slamsteer.learn.model import SteeringNet, one_hot, to_tensor
from slamsteer.learn.runtime import set_threads

#: Config keys that may differ between a run and its --resume.


class StudentConfig(StageConfig):
    """Settings of one student run (``OUT/config.yaml`` holds the values used)."""

    model: Literal["student"] = "student"
    data: str | None = Field(None, description="labels dataset of the source weather")
    teacher: str | None = Field(None, description="the teacher's best.pt (source-weather model)")
    gan: str | None = Field(None, description="the translation's last.pt (slamsteer train gan)")
    weathers: list[str] | None = Field(None, description="target weathers; null = the GAN's")
    keep_source: bool = Field(True, description="the untranslated source image is one choice")
    epochs: int = Field(6, ge=1, description="epochs of steps_per_epoch steps")
    steps_per_epoch: int = Field(200, ge=1)
    batch_size: int = Field(32, ge=1)
    lr: float = Field(1e-4, gt=0.0, description="Adam learning rate of the FEM")
    val_images: int = Field(128, ge=1, description="validation images per weather and epoch")
    seed: int = Field(0, ge=0)
    threads: int | None = Field(None, ge=1, description="torch threads; null = all cores")
    progress: bool = True


def load_teacher(path: str | os.PathLike) -> tuple[SteeringNet, dict]:
    """The teacher's network (eval mode) and its checkpoint; UserError (one line) for a missing
    file, a foreign file or another architecture (``Controller.load``'s checks)."""
    from slamsteer.learn.controller import Controller

    ctl = Controller.load(path, backend="torch")
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    return ctl.net, ckpt


def _resolve(config: StudentConfig):
    from slamsteer.learn.gan import Translator

    for key in ("data", "teacher", "gan"):
        if getattr(config, key) is None:
            raise UserError(f"student: give {key} (config key or --set {key}=PATH)")
    teacher, tckpt = load_teacher(config.teacher)
    tr = Translator.load(config.gan)
    have = tr.domains[1:]
    weathers = list(config.weathers) if config.weathers is not None else list(have)
    missing = [w for w in weathers if w not in have]
    if missing:
        raise UserError(
            f"{config.gan}: a GAN of the weathers {', '.join(have)}, not {', '.join(missing)}"
        )
    return teacher, tckpt, tr, weathers


def train_student(config: StudentConfig, out_dir: str | os.PathLike, resume: bool = False) -> dict:
    """Train the student of ``config`` into ``OUT`` (module docstring; files as the trainer's:
    ``config.yaml``, ``metrics.jsonl``, ``last.pt``, ``best.pt``, ``model.onnx``). Returns the
    last metrics line."""
    from tqdm import tqdm

    from slamsteer.learn.config import TrainConfig
    from slamsteer.learn.controller import Controller
    from slamsteer.learn.data import dataset_identity, read_labels, split_masks
    from slamsteer.learn.trainer import CHECKPOINT_FORMAT, _check_out, save_epoch

    out = Path(out_dir)
    _check_out(out, resume)
    set_threads(config.threads)
    teacher, tckpt, tr, weathers = _resolve(config)
    data_dir = Path(config.data)
    cols = read_labels(data_dir, ("run", "image_index", "weather", "command_id", "route_s"))
    source = tr.domains[0]
    is_src = cols["weather"] == source
    if not is_src.any():
        raise UserError(f"{data_dir}: no images of the GAN's source weather {source}")
    runs = sorted(set(cols["run"][is_src].tolist()))
    stacks = [np.load(data_dir / "images" / f"{r}.npy", mmap_mode="r") for r in runs]
    rid = np.array([runs.index(r) if r in runs else -1 for r in cols["run"]])
    img_idx = cols["image_index"].astype(np.int64)
    command = cols["command_id"].astype(np.int64)

    def images_of(rows: np.ndarray) -> np.ndarray:
        return np.stack([stacks[rid[r]][img_idx[r]] for r in rows])

    train_mask, val_mask = split_masks(cols["route_s"], TrainConfig())
    train_rows = np.flatnonzero(train_mask & is_src)
    val_all = np.flatnonzero(val_mask & is_src)
    val_rows = val_all[:: max(1, len(val_all) // config.val_images)][: config.val_images]
    choices = [source, *weathers] if config.keep_source else list(weathers)

    dev = gan_device()
    teacher = teacher.to(dev)
    with torch.no_grad():  # the teacher's features of every source row used, once
        used = np.union1d(train_rows, val_rows)
        t_feat = np.zeros((len(cols["run"]), teacher.fem.features), np.float32)
        for s in range(0, len(used), 256):
            r = used[s : s + 256]
            t_feat[r] = teacher.fem(to_tensor(images_of(r)).to(dev)).cpu().numpy()
    t_feat = torch.from_numpy(t_feat).to(dev)

    torch.manual_seed(config.seed)
    net = SteeringNet(image_size=teacher.fem.image_size, sap_hidden=teacher.sap.fc1.out_features)
    net.load_state_dict(teacher.state_dict())
    net = net.to(dev)
    for p in net.sap.parameters():
        p.requires_grad_(False)
    optimizer = torch.optim.Adam(net.fem.parameters(), lr=config.lr)
    history: list[dict] = []
    best, start = math.inf, 0
    if resume:
        ckpt = torch.load(out / "last.pt", map_location="cpu", weights_only=False)
        check_resume_settings(out / "last.pt", ckpt["config"], config)
        net.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        start, history, best = ckpt["epoch"], ckpt["history"], ckpt["best_val_mae"]
    out.mkdir(parents=True, exist_ok=True)
    config.save(out / "config.yaml")
    show = config.progress and sys.stderr.isatty()

    def view(rows: np.ndarray, names: list[str]) -> np.ndarray:
        """uint8 images of ``rows`` as seen in ``names`` (one weather each)."""
        images = images_of(rows)
        names = np.asarray(names)
        moved = names != source
        if moved.any():
            images[moved] = tr.translate(images[moved], names[moved].tolist())
        return images

    identity = dataset_identity(data_dir)
    last = history[-1] if history else {}
    for epoch in range(start, config.epochs):
        net.fem.train()
        rng = np.random.default_rng([config.seed, epoch])
        loss_sum, t0 = 0.0, time.perf_counter()
        bar = tqdm(
            range(config.steps_per_epoch),
            desc=f"epoch {epoch + 1}/{config.epochs}",
            disable=not show,
            leave=False,
        )
        for _ in bar:
            rows = train_rows[rng.integers(len(train_rows), size=config.batch_size)]
            names = [choices[k] for k in rng.integers(len(choices), size=config.batch_size)]
            x = to_tensor(view(rows, names)).to(dev)
            loss = ((net.fem(x) - t_feat[rows]) ** 2).mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            step = float(loss.detach())
            loss_sum += step
            bar.set_postfix(mse=f"{step:.4f}")
        train_s = time.perf_counter() - t0
        val = _validate(net, teacher, val_rows, choices, view, t_feat, command, dev)
        last = {
            "epoch": epoch + 1,
            "train_feature_mse": loss_sum / config.steps_per_epoch,
            "val_mae": float(np.mean([v["feature_mse"] for v in val.values()])),
            "val_dy_mae_vs_teacher_m": float(np.mean([v["dy_mae_m"] for v in val.values()])),
            "val": val,
            "samples_per_s": config.steps_per_epoch * config.batch_size / train_s,
            "epoch_s": time.perf_counter() - t0,
        }
        history.append(last)
        improved = last["val_mae"] < best
        best = min(best, last["val_mae"])
        ckpt = {
            "format": CHECKPOINT_FORMAT,
            "model": {k: v.cpu() for k, v in net.state_dict().items()},
            "optimizer": optimizer.state_dict(),
            "epoch": epoch + 1,
            "config": config.model_dump(mode="json"),
            "dataset": identity,
            "arch": net.arch,
            "target": tckpt["target"],
            "alpha": float(tckpt["alpha"]),
            "history": history,
            "best_val_mae": best,
            "student": {"teacher": config.teacher, "gan": config.gan, "weathers": weathers},
        }
        save_epoch(out, ckpt, history, improved)
        if show:
            tqdm.write(
                f"epoch {epoch + 1}: train feature MSE {last['train_feature_mse']:.4f}, val "
                f"{last['val_mae']:.4f}, dy vs teacher {last['val_dy_mae_vs_teacher_m']:.4f} m, "
                f"{last['samples_per_s']:.0f} samples/s"
            )
    if (out / "best.pt").is_file():
        Controller.load(out / "best.pt", backend="torch").export_onnx(out / "model.onnx")
    return last


@torch.no_grad()
def _validate(net, teacher, rows, choices, view, t_feat, command, dev) -> dict[str, dict]:
    """Per weather: ``feature_mse`` (student on the translation vs teacher on the source) and
    ``dy_mae_m`` (student dy on the translation vs teacher dy on the source, metres)."""
    net.eval()
    c = one_hot(command[rows]).to(dev)
    t_dy = teacher.sap(t_feat[rows], c)
    out = {}
    for name in choices:
        f = net.fem(to_tensor(view(rows, [name] * len(rows))).to(dev))
        out[name] = {
            "feature_mse": float(((f - t_feat[rows]) ** 2).mean()),
            "dy_mae_m": float((net.sap(f, c) - t_dy).abs().mean()),
        }
    net.train()
    return out
