"""The training loop of ``slamsteer train``: L1 loss, Adam, checkpoints, metrics, resume, DDP.

``OUT/`` holds ``config.yaml`` (the values used), ``metrics.jsonl`` (one JSON line per epoch:
``train_loss`` (target units), ``val_mae`` (target units), ``val_mae_dy_m``,
``val_mae_steering_deg``, ``val_std_dy_m`` and ``val_std_steering_deg`` (spread of the
validation labels: the MAE of a constant is about 0.8 of it), ``samples_per_s`` (training
samples a second over the epoch's training steps, all ranks), ``train_samples``,
``val_samples``, ``epoch_s``), ``last.pt`` (every epoch), ``best.pt`` (lowest ``val_mae``) and
``model.onnx`` (the controller's network, from ``best.pt``).

Checkpoints hold ``model``, ``optimizer``, ``epoch`` (epochs completed), ``config``,
``dataset`` (path and SHA-256 of ``labels.parquet``), ``arch``, ``target``, ``alpha``,
``history`` (the metrics lines so far) and ``best_val_mae``. They are written atomically after
every epoch, so a crash loses at most the current epoch. Shuffling draws from a generator seeded
by (seed, epoch), so ``--resume`` ends with the same weights as an uninterrupted run.

Under ``torchrun --nproc_per_node N`` (``WORLD_SIZE`` set) the same code runs as
DistributedDataParallel (gloo on CPU, NCCL on GPUs): every rank draws the same permutation and
takes its share of each global batch; the loss is scaled so that the averaged gradient is the
gradient of the global batch's mean, so N processes give one process's result up to floating
point. Rank 0 writes the outputs.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from slamsteer.errors import UserError
from slamsteer.io.atomic import atomic_open, write_text
from slamsteer.learn.config import TrainConfig, check_resume_settings
from slamsteer.learn.data import SteeringData, dataset_identity
from slamsteer.learn.model import SteeringNet, one_hot, to_tensor
from slamsteer.learn.runtime import set_threads

CHECKPOINT_FORMAT = "slamsteer-steering-1"


def dataset_alpha(data_dir: Path) -> float | None:
    """alpha (1/m) the labels were made with: ``report.json``'s ``alpha`` (the labels stage's
    steering_alpha(), from its dx and wheelbase), else ``config.yaml``'s LabelConfig; None."""
    report = data_dir / "report.json"
    if report.is_file():
        try:
            alpha = json.loads(report.read_text()).get("alpha")
        except json.JSONDecodeError:
            alpha = None
        if alpha:
            return float(alpha)
    cfg = data_dir / "config.yaml"
    if cfg.is_file():
        from slamsteer.labels.config import LabelConfig

        try:
            return LabelConfig.load(cfg).steering_alpha()
        except UserError:
            return None
    return None


class _Dist:
    """World size, rank and the collective sum (a no-op in one process)."""

    def __init__(self) -> None:
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        self.cuda = torch.cuda.is_available()
        if self.world > 1:
            import torch.distributed as dist

            if not dist.is_initialized():
                dist.init_process_group("nccl" if self.cuda else "gloo")
        self.device = torch.device(f"cuda:{self.local_rank}" if self.cuda else "cpu")

    def sum(self, values: list[float]) -> list[float]:
        if self.world == 1:
            return values
        import torch.distributed as dist

        t = torch.tensor(values, dtype=torch.float64, device=self.device)
        dist.all_reduce(t)
        return t.tolist()

    def barrier(self) -> None:
        if self.world > 1:
            import torch.distributed as dist

            dist.barrier()


def save_checkpoint(path: Path, obj: dict) -> None:
    """``torch.save`` of ``obj`` to ``path``, atomically (a crash never leaves half a file)."""
    with atomic_open(path, "wb") as handle:
        torch.save(obj, handle)


def save_epoch(out: Path, ckpt: dict, history: list[dict], improved: bool = False) -> None:
    """One epoch's outputs in ``out``, each atomic: ``last.pt``, ``best.pt`` when ``improved``,
    ``metrics.jsonl`` (one JSON line per epoch of ``history``)."""
    save_checkpoint(out / "last.pt", ckpt)
    if improved:
        save_checkpoint(out / "best.pt", ckpt)
    write_text(out / "metrics.jsonl", "".join(json.dumps(h) + "\n" for h in history))


def _check_out(out: Path, resume: bool) -> None:
    has_run = (out / "last.pt").exists()
    if resume and not has_run:
        raise UserError(f"{out}: --resume but no last.pt to continue from")
    if not resume and (has_run or (out / "metrics.jsonl").exists()):
        raise UserError(f"{out}: already holds a training run; pass --resume or another --out")


def _load_resume(path: Path, config: TrainConfig, identity: dict) -> dict:
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:
        raise UserError(f"{path}: unreadable checkpoint ({exc.__class__.__name__})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise UserError(f"{path}: not a slamsteer training checkpoint")
    check_resume_settings(path, ckpt["config"], config)
    if ckpt["dataset"]["labels_sha256"] != identity["labels_sha256"]:
        raise UserError(f"{path}: --resume on another labels table than {identity['path']}")
    return ckpt


def train(config: TrainConfig, out_dir: str | os.PathLike, resume: bool = False) -> dict:
    """Train ``config`` on ``config.data``, writing ``out_dir`` (module docstring). Returns the
    last metrics line (rank 0's; the same on every rank). A ``GANConfig`` or ``StudentConfig``
    (``model`` gan / student) goes to ``learn.gan.train_gan`` / ``learn.student.train_student``."""
    from tqdm import tqdm

    if config.model == "gan":  # the weather translation and its student (learn.gan, .student)
        from slamsteer.learn.gan import train_gan

        return train_gan(config, out_dir, resume)
    if config.model == "student":
        from slamsteer.learn.student import train_student

        return train_student(config, out_dir, resume)
    if config.data is None:
        raise UserError("no dataset: give --data or set data in the config")
    data_dir, out = Path(config.data), Path(out_dir)
    dist_ = _Dist()
    if dist_.rank == 0:
        _check_out(out, resume)
    if config.threads is None and dist_.world > 1 and not dist_.cuda:
        set_threads(max(1, (os.cpu_count() or 1) // dist_.world))
    else:
        set_threads(config.threads)
    config = config.model_copy(
        update={"precision": config.resolved_precision("cuda" if dist_.cuda else "cpu")}
    )
    autocast_dtype = torch.bfloat16 if config.precision == "bf16" else None
    data = SteeringData(data_dir, config)
    split = data.split(config)
    identity = dataset_identity(data_dir)
    alpha = config.alpha or dataset_alpha(data_dir)
    if alpha is None:
        raise UserError(f"{data_dir}: no alpha in report.json or config.yaml; set alpha")

    torch.manual_seed(config.seed)
    net = SteeringNet(sap_hidden=config.sap_hidden).to(
        dist_.device, memory_format=torch.channels_last
    )
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr)
    history: list[dict] = []
    best = math.inf
    start_epoch = 0
    if resume:
        ckpt = _load_resume(out / "last.pt", config, identity)
        net.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        start_epoch, history, best = ckpt["epoch"], ckpt["history"], ckpt["best_val_mae"]
    model = net
    if dist_.world > 1:
        model = torch.nn.parallel.DistributedDataParallel(
            net, device_ids=[dist_.local_rank] if dist_.cuda else None
        )
    if dist_.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        config.save(out / "config.yaml")
    show = config.progress and dist_.rank == 0 and sys.stderr.isatty()

    def batch(rows: np.ndarray):
        x = to_tensor(data.images_of(rows)).to(dist_.device)
        c = one_hot(data.command[rows]).to(dist_.device)
        y = torch.from_numpy(data.target[rows]).to(dist_.device)
        return x, c, y

    def to_dy(v: np.ndarray) -> np.ndarray:
        return np.tan(v) / alpha if config.target_is_steering else v

    def to_steer(v: np.ndarray) -> np.ndarray:
        return v if config.target_is_steering else np.arctan(alpha * v)

    last: dict = history[-1] if history else {}
    for epoch in range(start_epoch, config.epochs):
        model.train()
        perm = split.train[
            np.random.default_rng([config.seed, epoch]).permutation(len(split.train))
        ]
        starts = range(0, len(perm), config.batch_size)
        bar = tqdm(starts, desc=f"epoch {epoch + 1}/{config.epochs}", disable=not show, leave=False)
        abs_sum, n_seen, running = 0.0, 0, None
        t0 = time.perf_counter()
        for start in bar:
            rows = perm[start : start + config.batch_size]
            if len(rows) < dist_.world:
                continue  # too small a tail to give every rank a sample
            mine = np.array_split(rows, dist_.world)[dist_.rank]
            x, c, y = batch(mine)
            with torch.autocast(
                dist_.device.type, dtype=autocast_dtype, enabled=autocast_dtype is not None
            ):
                pred = model(x, c)
            err = (pred.float() - y).abs()
            loss = err.sum() * (dist_.world / len(rows))  # DDP averages: the global mean
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            err = err.detach()
            abs_sum += float(err.sum())
            n_seen += len(mine)
            step = float(err.mean())
            running = step if running is None else 0.95 * running + 0.05 * step
            bar.set_postfix(loss=f"{running:.4f}")
        train_time = time.perf_counter() - t0
        abs_sum, n_seen = dist_.sum([abs_sum, float(n_seen)])
        val = _validate(net, data, batch, split.val[dist_.rank :: dist_.world], to_dy, to_steer)
        v = dist_.sum(val)
        n_val = v[0]
        mean_dy, mean_dy2 = v[4] / n_val, v[5] / n_val
        last = {
            "epoch": epoch + 1,
            "train_loss": abs_sum / n_seen,
            "val_mae": v[1] / n_val,
            "val_mae_dy_m": v[2] / n_val,
            "val_mae_steering_deg": math.degrees(v[3] / n_val),
            "val_std_dy_m": math.sqrt(max(mean_dy2 - mean_dy**2, 0.0)),
            "val_std_steering_deg": math.degrees(
                math.sqrt(max(v[7] / n_val - (v[6] / n_val) ** 2, 0.0))
            ),
            "train_samples": int(n_seen),
            "val_samples": int(n_val),
            "samples_per_s": n_seen / train_time if train_time > 0 else None,
            "epoch_s": time.perf_counter() - t0,
        }
        history.append(last)
        if dist_.rank == 0:
            improved = last["val_mae"] < best
            best = min(best, last["val_mae"])
            ckpt = {
                "format": CHECKPOINT_FORMAT,
                "model": net.state_dict(),
                "optimizer": optimizer.state_dict(),
                "epoch": epoch + 1,
                "config": config.model_dump(mode="json"),
                "dataset": identity,
                "arch": net.arch,
                "target": config.target_column,
                "alpha": float(alpha),
                "history": history,
                "best_val_mae": best,
            }
            save_epoch(out, ckpt, history, improved)
            if show:
                tqdm.write(
                    f"epoch {epoch + 1}: train L1 {last['train_loss']:.4f}, val MAE dy "
                    f"{last['val_mae_dy_m']:.4f} m (std {last['val_std_dy_m']:.4f}), "
                    f"steering {last['val_mae_steering_deg']:.2f} deg, "
                    f"{last['samples_per_s']:.0f} samples/s"
                )
    if dist_.rank == 0 and (out / "best.pt").is_file():
        from slamsteer.learn.controller import Controller

        # torch backend: export once (onnxruntime would export a second time for its session)
        Controller.load(out / "best.pt", backend="torch").export_onnx(out / "model.onnx")
    dist_.barrier()
    return last


@torch.no_grad()
def _validate(net, data, batch, rows: np.ndarray, to_dy, to_steer, size: int = 256) -> list[float]:
    """Sums over ``rows``: [n, |err| target units, |err| dy m, |err| steering rad, dy, dy^2,
    steering, steering^2] (labels' dy in m and steering in rad)."""
    net.eval()
    sums = np.zeros(8)
    for start in range(0, len(rows), size):
        r = rows[start : start + size]
        x, c, y = batch(r)
        p = net(x, c).double().cpu().numpy()
        t = y.double().cpu().numpy()
        dy_t, st_t = to_dy(t), to_steer(t)
        sums += [
            len(r),
            np.abs(p - t).sum(),
            np.abs(to_dy(p) - dy_t).sum(),
            np.abs(to_steer(p) - to_steer(t)).sum(),
            dy_t.sum(),
            (dy_t**2).sum(),
            st_t.sum(),
            (st_t**2).sum(),
        ]
    return sums.tolist()
