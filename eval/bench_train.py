"""Benchmark of ``slamsteer train`` and of the controller (issue 11's targets).

1. Training throughput (samples/s, batch 64) of the slamsteer trainer (``learn.trainer.train``,
   its own per-epoch ``samples_per_s``: memmapped uint8 batches, one fancy index per run, one
   uint8 -> float conversion a batch, channels_last) beside a plain PyTorch loop of the same
   network on the same rows in the same run (a ``Dataset`` returning one float CHW tensor per
   item from the same memmap, ``DataLoader(batch_size=64, shuffle=True)``, NCHW, default
   threads). The two alternate epoch by epoch, so load from other jobs hits both alike.
2. Data loading alone: the trainer's batch assembly (memmap gather + :func:`to_tensor`) without
   the network, in samples/s; it must be far above the training rate for loading not to be the
   bottleneck.
3. Controller latency for one image on one thread (torch and onnxruntime), and throughput at
   batch 32.
4. ``--profile``: where a training step's time goes on a real dataset (the trainer's own
   steps: memmap gather, uint8 -> float, forward with the loss, backward, Adam), wall and CPU
   seconds (``time.process_time``: all threads) per batch, for each torch thread count and
   precision asked, interleaved in rounds of 10 batches so that the load from other jobs hits
   every setting alike; then one validation pass (fp32, batches of 256, as the trainer's).
   Measured (``--k 10`` on the studies' town1 labels, nice 10, load 20): 1 thread bf16 940
   samples per CPU second (240/s wall), 2 threads 813 (239/s); fp32 606 and 546. Forward and
   backward are 88 % of a step's CPU, gather 2 %, to_tensor 7 %, Adam 2 %; validation 7-9 % of
   an epoch. With ``OMP_WAIT_POLICY=ACTIVE`` (torch imported before slamsteer) 2 threads fall
   to 176 samples per CPU second (61/s wall): this module imports slamsteer first for that.

Without ``--data`` a synthetic dataset (random images, 3 runs) is written to a temp folder.

    python -m eval.bench_train [--data DATASET] [--epochs 3] [--frames 1500]
    python -m eval.bench_train --memory 10x6000   # peak RSS of a 60,000-frame dataset
    python -m eval.bench_train --profile --data /tmp/studies/town1/ds --k 10 --threads 1,2
"""

from __future__ import annotations

# slamsteer first: it sets OMP_WAIT_POLICY=PASSIVE before torch loads, as for the trainer's CLI
import slamsteer  # noqa: F401

# isort: split
import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from slamsteer.learn.config import TrainConfig
from slamsteer.learn.controller import Controller
from slamsteer.learn.data import SteeringData
from slamsteer.learn.model import SteeringNet, one_hot, to_tensor
from slamsteer.learn.trainer import train


def synthetic_dataset(root: Path, runs: int, frames: int) -> Path:
    """A labels dataset of random images (enough for timing; see tests/test_learn.py for one
    that carries its label in the image)."""
    from slamsteer.labels.dataset import _write_parquet

    rng = np.random.default_rng(0)
    cols: dict[str, list] = {
        k: [] for k in ("run", "image_index", "dx", "dy", "command_id", "route_s", "is_reference")
    }
    cols["weather"] = []
    (root / "images").mkdir(parents=True)
    for r in range(runs):
        name = f"run_{r:03d}"
        np.save(
            root / "images" / f"{name}.npy",
            rng.integers(0, 256, (frames, 128, 128, 3), dtype=np.uint8),
        )
        cols["run"] += [name] * frames
        cols["image_index"] += list(range(frames))
        cols["dx"] += [3.0] * frames
        cols["dy"] += rng.normal(0, 0.2, frames).tolist()
        cols["command_id"] += rng.integers(0, 3, frames).tolist()
        cols["route_s"] += np.linspace(0, max(200.0, frames / 6), frames).tolist()
        cols["is_reference"] += [r == 0] * frames
        cols["weather"] += ["CloudyNoon"] * frames
    _write_parquet(root / "labels.parquet", cols)
    (root / "report.json").write_text('{"alpha": 0.3}\n')
    return root


class PlainDataset(torch.utils.data.Dataset):
    """The textbook way: one (image, command, target) item at a time."""

    def __init__(self, data: SteeringData, rows: np.ndarray):
        self.data, self.rows = data, rows

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int):
        r = self.rows[i]
        img = self.data.images[self.data.run_id[r]][self.data.image_index[r]]
        x = torch.from_numpy(np.array(img)).permute(2, 0, 1).float() / 127.5 - 1.0
        c = torch.nn.functional.one_hot(torch.tensor(int(self.data.command[r])), 3).float()
        return x, c, torch.tensor(float(self.data.target[r]))


def plain_epoch(data: SteeringData, rows: np.ndarray, net, opt, batch: int) -> float:
    loader = torch.utils.data.DataLoader(PlainDataset(data, rows), batch_size=batch, shuffle=True)
    n, t0 = 0, time.perf_counter()
    for x, c, y in loader:
        loss = (net(x, c) - y).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        n += len(y)
    return n / (time.perf_counter() - t0)


def loading_rate(data: SteeringData, rows: np.ndarray, batch: int) -> float:
    perm = np.random.default_rng(0).permutation(rows)
    n, t0 = 0, time.perf_counter()
    for s in range(0, len(perm), batch):
        r = perm[s : s + batch]
        to_tensor(data.images_of(r))
        one_hot(data.command[r])
        torch.from_numpy(data.target[r])
        n += len(r)
    return n / (time.perf_counter() - t0)


def memory_check(root: Path, runs: int, frames: int, batch: int) -> None:
    """Peak RSS of one epoch of ``slamsteer train`` (the trainer itself: memmapped images,
    model, optimizer, validation) on a ``runs`` x ``frames`` dataset (memmapped pages that were
    read count in RSS; the kernel may drop them)."""
    import resource

    data_dir = synthetic_dataset(root, runs, frames)
    cfg = TrainConfig(data=str(data_dir), weathers=None, epochs=1, batch_size=batch)
    t0 = time.perf_counter()
    last = train(cfg.model_copy(update={"progress": False}), root / "train")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    print(f"memory: {runs * frames} rows ({runs} runs), one training epoch "
          f"({last['train_samples']} samples, {last['samples_per_s']:.0f} samples/s) in "
          f"{time.perf_counter() - t0:.0f} s, peak RSS {peak:.2f} GB (target: 6 GB)")  # fmt: skip


STAGES = ("gather", "to_tensor", "forward", "backward", "optimizer")


def profile(
    data_dir: Path,
    k: int | None,
    batches: int,
    threads: list[int],
    precisions: list[str],
    batch: int = 64,
    round_size: int = 10,
) -> dict:
    """Per-stage wall and CPU seconds of ``batches`` training steps for each (threads,
    precision) setting on ``data_dir`` (``vo_k`` with ``k`` runs, or every run), the settings
    interleaved ``round_size`` batches at a time, each with its own network and Adam seeded
    alike and the same batches in the same order; then a validation pass per thread count."""
    model = {"model": "vo_k", "k": k} if k else {"model": "vo_multi"}
    cfg = TrainConfig(data=str(data_dir), weathers=None, progress=False, **model)
    data = SteeringData(data_dir, cfg)
    split = data.split(cfg)
    perm = split.train[np.random.default_rng(0).permutation(len(split.train))]
    settings = [(t, p) for t in threads for p in precisions]
    nets = {}
    for s in settings:
        torch.manual_seed(0)
        net = SteeringNet().to(memory_format=torch.channels_last)
        nets[s] = (net, torch.optim.Adam(net.parameters(), lr=1e-4))
    times = {s: {st: [0.0, 0.0] for st in STAGES} for s in settings}
    n_batches = dict.fromkeys(settings, 0)
    # every page the steps read, read once before timing (the trainer's first epoch pays that)
    for r in range(len(data.images)):
        np.asarray(data.images[r]).sum()
    print(f"{_load()}; {len(perm)} training rows, {len(split.val)} validation rows; "
          f"{len(settings)} settings x {batches} batches of {batch}")  # fmt: skip
    done = 0
    while done < batches:
        todo = min(round_size, batches - done)
        for s in settings:
            nthreads, precision = s
            torch.set_num_threads(nthreads)
            net, opt = nets[s]
            dtype = torch.bfloat16 if precision == "bf16" else None
            acc = times[s]
            for b in range(done, done + todo):
                start = (b * batch) % max(len(perm) - batch, 1)
                rows = perm[start : start + batch]
                marks = [(time.perf_counter(), time.process_time())]
                images = data.images_of(rows)
                marks.append((time.perf_counter(), time.process_time()))
                x, c = to_tensor(images), one_hot(data.command[rows])
                y = torch.from_numpy(data.target[rows])
                marks.append((time.perf_counter(), time.process_time()))
                with torch.autocast("cpu", dtype=dtype, enabled=dtype is not None):
                    pred = net(x, c)
                loss = (pred.float() - y).abs().sum() / len(rows)
                marks.append((time.perf_counter(), time.process_time()))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                marks.append((time.perf_counter(), time.process_time()))
                opt.step()
                float(loss.detach())
                marks.append((time.perf_counter(), time.process_time()))
                for i, st in enumerate(STAGES):
                    acc[st][0] += marks[i + 1][0] - marks[i][0]
                    acc[st][1] += marks[i + 1][1] - marks[i][1]
            n_batches[s] += todo
        done += todo
    out: dict = {"load_before": os.getloadavg(), "settings": {}}
    for s in settings:
        acc, n = times[s], n_batches[s] * batch
        wall = sum(v[0] for v in acc.values())
        cpu = sum(v[1] for v in acc.values())
        per = {st: (1e3 * v[0] / n_batches[s], 1e3 * v[1] / n_batches[s]) for st, v in acc.items()}
        out["settings"][f"threads={s[0]},{s[1]}"] = {
            "samples_per_s": n / wall,
            "samples_per_cpu_s": n / cpu,
            "ms_per_batch_wall_cpu": per,
        }
        split_txt = ", ".join(f"{st} {w:.1f}/{c:.1f}" for st, (w, c) in per.items())
        print(f"threads {s[0]}, {s[1]}: {n / wall:.0f} samples/s wall, {n / cpu:.0f} samples per "
              f"CPU second; ms per batch (wall/CPU): {split_txt}")  # fmt: skip
    for nthreads in threads:
        torch.set_num_threads(nthreads)
        net = nets[(nthreads, precisions[0])][0].eval()
        t0, c0 = time.perf_counter(), time.process_time()
        with torch.no_grad():
            for start in range(0, len(split.val), 256):
                r = split.val[start : start + 256]
                net(to_tensor(data.images_of(r)), one_hot(data.command[r]))
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        train_cpu = (
            len(perm) / out["settings"][f"threads={nthreads},{precisions[0]}"]["samples_per_cpu_s"]
        )
        out[f"validation_threads={nthreads}"] = {"wall_s": wall, "cpu_s": cpu}
        print(f"validation, threads {nthreads}: {len(split.val)} rows in {wall:.1f} s wall, "
              f"{cpu:.1f} s CPU ({100 * cpu / (cpu + train_cpu):.0f} % of an epoch's CPU at "
              f"{precisions[0]})")  # fmt: skip
    out["load_after"] = os.getloadavg()
    print(_load())
    return out


def _load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f}"


def latency(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, help="a labels dataset (default: synthetic)")
    ap.add_argument("--epochs", type=int, default=3, help="epochs of each loop (alternating)")
    ap.add_argument("--frames", type=int, default=1500, help="synthetic frames per run (3 runs)")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--json", type=Path, help="also write the figures here")
    ap.add_argument(
        "--memory", metavar="RUNSxFRAMES", help="only the memory check, e.g. 10x6000 (2.9 GB)"
    )
    ap.add_argument("--profile", action="store_true", help="per-stage time of training steps")
    ap.add_argument("--k", type=int, default=None, help="--profile: vo_k runs (default: all)")
    ap.add_argument("--batches", type=int, default=60, help="--profile: batches per setting")
    ap.add_argument("--threads", default="1,2", help="--profile: torch thread counts")
    ap.add_argument("--precision", default="bf16,fp32", help="--profile: precisions")
    args = ap.parse_args()
    if args.profile:
        if args.data is None:
            ap.error("--profile needs --data (a labels dataset)")
        res = profile(
            args.data,
            args.k,
            args.batches,
            [int(t) for t in args.threads.split(",")],
            args.precision.split(","),
            args.batch,
        )
        if args.json:
            args.json.write_text(json.dumps(res, indent=2))
        return
    torch.set_num_threads(os.cpu_count() or 1)
    tmp = tempfile.TemporaryDirectory(prefix="bench_train.")
    if args.memory:
        runs, frames = (int(v) for v in args.memory.lower().split("x"))
        memory_check(Path(tmp.name) / "big", runs, frames, args.batch)
        return
    data_dir = args.data or synthetic_dataset(Path(tmp.name) / "data", 3, args.frames)
    cfg = TrainConfig(
        data=str(data_dir), epochs=1, batch_size=args.batch, progress=False, weathers=None
    )
    data = SteeringData(data_dir, cfg)
    rows = data.split(cfg).train
    print(f"load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f}; "
          f"{os.cpu_count()} cores; {len(rows)} training rows; batch {args.batch}")  # fmt: skip

    torch.manual_seed(0)
    plain_net = SteeringNet()
    plain_opt = torch.optim.Adam(plain_net.parameters(), lr=1e-4)
    ours, plain = [], []
    for e in range(args.epochs):
        plain.append(plain_epoch(data, rows, plain_net, plain_opt, args.batch))
        out = Path(tmp.name) / f"train{e}"
        ours.append(train(cfg, out)["samples_per_s"])
        print(f"epoch {e + 1}: slamsteer trainer {ours[-1]:.0f} samples/s, "
              f"plain loop {plain[-1]:.0f} samples/s")  # fmt: skip
    load = loading_rate(data, rows, args.batch)
    print(f"training: slamsteer {statistics.median(ours):.0f} samples/s (median of {len(ours)}), "
          f"plain PyTorch loop {statistics.median(plain):.0f}, ratio "
          f"{statistics.median(ours) / statistics.median(plain):.2f}; target >= 1500")  # fmt: skip
    print(f"data loading alone (memmap gather + to_tensor): {load:.0f} samples/s, "
          f"{load / statistics.median(ours):.1f}x the training rate")  # fmt: skip

    ctl = Controller.load(Path(tmp.name) / "train0" / "best.pt", backend="torch")
    fast = Controller.load(Path(tmp.name) / "train0" / "best.pt", backend="onnxruntime")
    rng = np.random.default_rng(1)
    one = rng.integers(0, 256, (1, 128, 128, 3), dtype=np.uint8)
    b32 = rng.integers(0, 256, (32, 128, 128, 3), dtype=np.uint8)
    c1, c32 = np.array([1]), rng.integers(0, 3, 32)
    torch.set_num_threads(1)
    lat = latency(lambda: ctl.steering(one, c1), 300)
    t32 = latency(lambda: ctl.steering(b32, c32), 30)
    olat = latency(lambda: fast.steering(one, c1), 300)
    o32 = latency(lambda: fast.steering(b32, c32), 30)
    print(f"controller, one thread: one image {1e3 * lat:.3f} ms (torch), {1e3 * olat:.3f} ms "
          f"(onnxruntime); target < 1 ms. batch 32: {32 / t32:.0f} images/s (torch), "
          f"{32 / o32:.0f} (onnxruntime)")  # fmt: skip
    print(f"load average after {os.getloadavg()[0]:.2f} (shared machine: figures are noisy)")
    if args.json:
        args.json.write_text(json.dumps({
            "train_samples_per_s": ours, "plain_samples_per_s": plain,
            "loading_samples_per_s": load, "latency_ms_torch": 1e3 * lat,
            "latency_ms_onnx": 1e3 * olat, "batch32_per_s_torch": 32 / t32,
            "batch32_per_s_onnx": 32 / o32, "loadavg": os.getloadavg(),
        }, indent=2))  # fmt: skip


if __name__ == "__main__":
    main()
