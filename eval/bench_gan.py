"""Benchmark and quality report of the weather translation and the student (issue 14).

``speed``: image pairs/s of one CycleGAN-objective step (``slamsteer.learn.gan.gan_step``: both
directions, cycle and LSGAN losses, generator and discriminator updates) for each generator
family at 128x128, batch 4, all cores, on a fixed random batch; the three families alternate
round by round so other jobs' load hits them alike. It prints what a schedule of
``--pairs-per-weather`` pairs for every target weather would cost each (the per-pair CycleGAN
must run that schedule once per weather; ComboGAN and the conditional generator train every
weather in one schedule whose steps each serve one (source, weather) pair), and the student's
training rate (translation + teacher + student FEM) at batch 32.

``images``: an image-only dataset of recorded runs (``learn.gan.write_image_dataset``), the
target weathers' training images.

``paired``: renders held-out poses (tiles of role 2, see ``slamsteer.learn.gan``; poses from the
source dataset's runs) in the source weather and in each target weather, at the recorder's size,
downscaled with ``labels.observe.observation``; writes ``OUT/paired.npz`` (these pairs are never
training data).

``quality``: for a GAN checkpoint and a teacher, per weather: PSNR and SSIM of the translation of
the source render against the true render (and of the untranslated source render, the
baseline), the teacher's feature distance (L2 of the 30 FEM features) translation vs true
render and source vs true render; a contact sheet per weather (rows: source input, translation,
true render); ``OUT/quality.json`` and ``OUT/sheets/<weather>.png``.

    python -m eval.bench_gan speed [--steps 6] [--rounds 2]
    python -m eval.bench_gan images /tmp/gan/runs/* --out /tmp/gan/wx_ds
    python -m eval.bench_gan paired --gan-config training/gan.yaml --out /tmp/gan/paired
    python -m eval.bench_gan quality --gan /tmp/gan/g/last.pt --teacher T.pt \
        --paired /tmp/gan/paired/paired.npz --out /tmp/gan/quality
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from slamsteer.learn import gan as G

ARCHS = ("conditional", "combogan", "cyclegan")


def load_average() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def bench_speed(args) -> dict:
    n_domains = 1 + args.weathers
    nets, opts = {}, {}
    torch.manual_seed(0)
    for arch in ARCHS:
        net = G.Translation(arch, n_domains, args.ngf, args.n_blocks, args.ndf)
        nets[arch] = net.to(memory_format=torch.channels_last)
        opts[arch] = G._optimizers(nets[arch], G.GANConfig(arch=arch))
    s, b = args.size, args.batch
    x = (torch.rand(b, 3, s, s) * 2 - 1).contiguous(memory_format=torch.channels_last)
    y = (torch.rand(b, 3, s, s) * 2 - 1).contiguous(memory_format=torch.channels_last)
    times = {a: [] for a in ARCHS}
    for r in range(args.rounds + 1):  # round 0 warms up
        for arch in ARCHS:
            w = torch.full((b,), 1 + r % args.weathers, dtype=torch.int64)
            if arch == "conditional":
                w = torch.from_numpy(1 + (np.arange(b) + r) % args.weathers)
            t0 = time.perf_counter()
            for _ in range(args.steps):
                G.gan_step(nets[arch], *opts[arch], x, y, w, 10.0)
            if r:
                times[arch].append((time.perf_counter() - t0) / (args.steps * b))
    result = {
        "size": s,
        "batch": b,
        "ngf": args.ngf,
        "n_blocks": args.n_blocks,
        "target_weathers": args.weathers,
        "threads": torch.get_num_threads(),
        "generator_gmac": G.generator_macs(args.ngf, args.n_blocks, s) / 1e9,
        "load_average": load_average(),
        "archs": {},
    }
    for arch in ARCHS:
        per_pair = float(np.median(times[arch]))
        net = nets[arch]
        params = sum(p.numel() for p in net.generator_parameters())
        total_pairs = args.pairs_per_weather * args.weathers
        result["archs"][arch] = {
            "pairs_per_s": 1.0 / per_pair,
            "generator_params_all_weathers_M": params / 1e6,
            "hours_for_schedule": total_pairs * per_pair / 3600.0,
        }
    result["pairs_per_weather"] = args.pairs_per_weather
    result["student"] = bench_student_rate(nets["conditional"], args)
    return result


@torch.no_grad()
def _translate_batch(net, x, w):
    return net.translate(x, torch.zeros_like(w), w)


def bench_student_rate(net, args) -> dict:
    """Student samples/s at batch 32: translation (inference, uint8 round trip), teacher
    features (cached in training: not timed) and the student FEM's forward + backward."""
    from slamsteer.learn.model import FEM

    fem = FEM()
    opt = torch.optim.Adam(fem.parameters(), lr=1e-4)
    b = 32
    x = (torch.rand(b, 3, 128, 128) * 2 - 1).contiguous(memory_format=torch.channels_last)
    target = torch.rand(b, 30)
    w = torch.from_numpy(1 + np.arange(b) % args.weathers)
    net.eval()
    times = []
    for r in range(3):
        t0 = time.perf_counter()
        fake = _translate_batch(net, x, w)
        fake = ((fake + 1) * 127.5).round() / 127.5 - 1
        loss = ((fem(fake) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if r:
            times.append(time.perf_counter() - t0)
    net.train()
    per = float(np.median(times)) / b
    return {"samples_per_s": 1.0 / per, "batch": b, "load_average": load_average()}


def print_speed(result: dict) -> None:
    print(
        f"{result['size']}x{result['size']} batch {result['batch']}, ngf {result['ngf']}, "
        f"{result['n_blocks']} blocks "
        f"({result['generator_gmac']:.2f} GMAC a generator pass), {result['target_weathers']} "
        f"target weathers, {result['threads']} threads, load average {result['load_average']}"
    )
    n = result["pairs_per_weather"]
    for arch, r in result["archs"].items():
        print(
            f"  {arch:12s} {r['pairs_per_s']:5.2f} pairs/s, generators "
            f"{r['generator_params_all_weathers_M']:6.2f} M "
            f"params for all weathers; {n} pairs per weather x {result['target_weathers']} = "
            f"{r['hours_for_schedule']:.2f} h"
        )
    s = result["student"]
    print(f"  student (translate + FEM step, batch 32): {s['samples_per_s']:.1f} samples/s")


# ----------------------------------------------------------------------------- paired renders


def render_paired(args) -> Path:
    """Held-out poses of the source dataset rendered in every weather (module docstring)."""
    from slamsteer.io.poses import read_kitti_poses
    from slamsteer.io.sequence import open_sequence
    from slamsteer.labels.observe import observation
    from slamsteer.sim.render import Renderer
    from slamsteer.sim.town import load_town

    cfg = G.GANConfig.load(args.gan_config)
    if args.source_runs:
        cfg = cfg.model_copy(update={"source_runs": args.source_runs})
    if args.source:
        cfg = cfg.model_copy(update={"source": args.source})
    src = G.DomainImages.open(cfg.source, cfg.source_runs, cfg.tile_m)
    held = np.flatnonzero(src.role == 2)
    # away from the training tiles too (the route is dense in the source runs)
    held = held[G.refuse_shared_poses(src.xy[held], src.xy[src.role != 2], cfg.pair_radius_m)]
    rows = held[:: max(1, len(held) // args.poses)][: args.poses]
    run_dir = Path(cfg.source_runs) / src.runs[int(src.run_id[rows[0]])]
    meta = json.loads((run_dir / "meta.json").read_text())
    seq = open_sequence(run_dir)
    K = np.asarray(seq.calib.K, np.float64)
    h, w = seq.calib.height, seq.calib.width
    from slamsteer.learn.data import read_labels

    frames = read_labels(src.dir, ("frame",))["frame"]
    poses = []
    for r in rows:
        run = src.runs[int(src.run_id[r])]
        all_poses = read_kitti_poses(Path(cfg.source_runs) / run / "gt" / "poses.txt")
        poses.append(all_poses[int(frames[r])])
    poses = np.stack(poses)
    town = load_town(meta["town"])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    renders = {}
    with Renderer(town.scene(), w, h, K) as renderer:
        for weather in cfg.domains:
            rgb = renderer.render(poses, weather, seed=7, frame=np.arange(len(poses))).rgb
            renders[weather] = observation(rgb)
            print(f"  {weather}: {len(poses)} poses rendered")
    np.savez(out / "paired.npz", xy=src.xy[rows], **renders)
    return out / "paired.npz"


# ----------------------------------------------------------------------------- quality


def quality(args) -> dict:
    from slamsteer.io.atomic import write_json
    from slamsteer.learn.controller import Controller
    from slamsteer.learn.model import to_tensor

    tr = G.Translator.load(args.gan)
    teacher = Controller.load(args.teacher, backend="torch")
    paired = np.load(args.paired)
    src = paired[tr.domains[0]]
    out = Path(args.out)
    (out / "sheets").mkdir(parents=True, exist_ok=True)

    @torch.no_grad()
    def feats(images):
        return teacher.net.fem(to_tensor(images)).numpy()

    f_src = feats(src)
    report = {"gan": str(args.gan), "teacher": str(args.teacher), "poses": len(src), "weathers": {}}
    for weather in tr.domains[1:]:
        if weather not in paired:
            continue
        true = paired[weather]
        fake = tr.translate(src, weather)
        f_true, f_fake = feats(true), feats(fake)
        report["weathers"][weather] = {
            "psnr_db": G.psnr(fake, true),
            "ssim": G.ssim(fake, true),
            "feature_l2": float(np.linalg.norm(f_fake - f_true, axis=1).mean()),
            "psnr_db_untranslated": G.psnr(src, true),
            "ssim_untranslated": G.ssim(src, true),
            "feature_l2_untranslated": float(np.linalg.norm(f_src - f_true, axis=1).mean()),
        }
        contact_sheet(out / "sheets" / f"{weather}.png", src, fake, true, args.sheet_columns)
    write_json(out / "quality.json", report)
    print(f"{'weather':16s} {'PSNR dB':>14s} {'SSIM':>13s} {'teacher feat L2':>16s}")
    print(f"{'':16s} {'(untransl.)':>14s} {'(untransl.)':>13s} {'(untransl.)':>16s}")
    for weather, q in report["weathers"].items():
        print(
            f"{weather:16s} {q['psnr_db']:6.2f} ({q['psnr_db_untranslated']:5.2f}) "
            f"{q['ssim']:5.3f} ({q['ssim_untranslated']:5.3f}) "
            f"{q['feature_l2']:7.3f} ({q['feature_l2_untranslated']:6.3f})"
        )
    return report


def contact_sheet(path: Path, src, fake, true, columns: int) -> None:
    """PNG: rows source input, translation, true render; ``columns`` poses."""
    import cv2

    from slamsteer.io.atomic import write_bytes

    n = min(columns, len(src))
    rows = [np.concatenate(list(a[:n]), axis=1) for a in (src, fake, true)]
    sheet = np.concatenate(rows, axis=0)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    write_bytes(path, buf.tobytes())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="mode", required=True)
    s = sub.add_parser("speed")
    s.add_argument("--size", type=int, default=128)
    s.add_argument("--batch", type=int, default=4)
    s.add_argument("--ngf", type=int, default=16)
    s.add_argument("--n-blocks", type=int, default=6)
    s.add_argument("--ndf", type=int, default=16)
    s.add_argument("--weathers", type=int, default=14)
    s.add_argument("--steps", type=int, default=6)
    s.add_argument("--rounds", type=int, default=2)
    s.add_argument("--pairs-per-weather", type=int, default=4000)
    s.add_argument("--json", type=Path)
    r = sub.add_parser("paired")
    r.add_argument("--gan-config", type=Path, required=True)
    r.add_argument("--source")
    r.add_argument("--source-runs")
    r.add_argument("--poses", type=int, default=24)
    r.add_argument("--out", type=Path, required=True)
    q = sub.add_parser("quality")
    q.add_argument("--gan", type=Path, required=True)
    q.add_argument("--teacher", type=Path, required=True)
    q.add_argument("--paired", type=Path, required=True)
    q.add_argument("--sheet-columns", type=int, default=8)
    q.add_argument("--out", type=Path, required=True)
    d = sub.add_parser("images")
    d.add_argument("runs", nargs="+", type=Path)
    d.add_argument("--out", type=Path, required=True)
    args = p.parse_args()
    if args.mode == "speed":
        result = bench_speed(args)
        print_speed(result)
        if args.json:
            args.json.write_text(json.dumps(result, indent=1) + "\n")
    elif args.mode == "images":
        print(G.write_image_dataset(args.runs, args.out))
    elif args.mode == "paired":
        print(render_paired(args))
    else:
        quality(args)


if __name__ == "__main__":
    main()
