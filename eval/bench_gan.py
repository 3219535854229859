"""Benchmark and quality report of the weather translation and the student (issue 14).

``speed``: image pairs/s of one CycleGAN-objective step (``slamsteer.learn.gan.gan_step``: both
directions, cycle and LSGAN losses, generator and discriminator updates) for each generator
family at 128x128, batch 4, on a fixed random batch, beside a plain reference CycleGAN step
(:class:`ReferenceCycleGAN`, the issue's measurement: the peer ratio = family / reference in
the same variant and round). Each ``--variant`` (OpenMP wait policy, torch threads, memory
layout) runs as its own worker process; variants alternate round by round so other jobs' load
hits them alike. Wall pairs/s depend on the load (printed per round); process CPU seconds per
pair much less. It prints what ``--schedule-pairs`` (training/gan.yaml's 40,000 pairs over all
weathers; the per-pair CycleGAN gives each pair its share) costs at this load and on an idle
2-core machine (the issue's 6.7 reference pairs/s times the peer ratio), and the student's
training rate (translation + teacher + student FEM) at batch 32.

Why the variants: with libgomp's default wait policy, torch's threads spin at every op's
barrier; on this shared machine (load 13-21 on 2 cores) a spinning thread holds a core while its
partner waits for one, and a 2-thread step cost 6-8x the CPU of a 1-thread step and ran 8-11x
slower than with ``OMP_WAIT_POLICY=PASSIVE`` (``before`` vs ``after``, one run). That policy (set
before torch loads) or one thread removes it; neither changes what is computed.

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
true render); ``OUT/quality.json``, ``OUT/sheets/<weather>.png`` and ``OUT/overview.jpg`` (every
weather a row of three poses, for a report).

    python -m eval.bench_gan speed [--steps 2] [--rounds 2] [--variant t1:default:1:contiguous]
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
from torch import nn

from slamsteer.learn import gan as G

ARCHS = ("conditional", "combogan", "cyclegan")
#: The issue's measurement of the plain reference step on an otherwise idle 2-core machine
#: (ngf 16, 6 blocks, batch 4, 128x128): pairs/s, used to project idle-machine hours.
ISSUE_REFERENCE_PAIRS_S = 6.7


def load_average() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


# ----------------------------------------------------------------------------- speed


def _reference_generator(ngf: int, n_blocks: int) -> nn.Module:
    """Plain CycleGAN ResNet generator (reflection pads, InstanceNorm2d, NCHW)."""

    class Res(nn.Module):
        def __init__(self, c):
            super().__init__()
            self.body = nn.Sequential(
                nn.ReflectionPad2d(1),
                nn.Conv2d(c, c, 3),
                nn.InstanceNorm2d(c),
                nn.ReLU(True),
                nn.ReflectionPad2d(1),
                nn.Conv2d(c, c, 3),
                nn.InstanceNorm2d(c),
            )

        def forward(self, x):
            return x + self.body(x)

    layers = [nn.ReflectionPad2d(3), nn.Conv2d(3, ngf, 7), nn.InstanceNorm2d(ngf), nn.ReLU(True)]
    c = ngf
    for _ in range(2):
        layers += [nn.Conv2d(c, 2 * c, 3, 2, 1), nn.InstanceNorm2d(2 * c), nn.ReLU(True)]
        c *= 2
    layers += [Res(c) for _ in range(n_blocks)]
    for _ in range(2):
        up = nn.ConvTranspose2d(c, c // 2, 3, 2, 1, output_padding=1)
        layers += [up, nn.InstanceNorm2d(c // 2), nn.ReLU(True)]
        c //= 2
    layers += [nn.ReflectionPad2d(3), nn.Conv2d(c, 3, 7), nn.Tanh()]
    return nn.Sequential(*layers)


def _reference_discriminator(ndf: int) -> nn.Module:
    layers = [nn.Conv2d(3, ndf, 4, 2, 1), nn.LeakyReLU(0.2, True)]
    c = ndf
    for stride in (2, 2, 1):
        layers += [nn.Conv2d(c, 2 * c, 4, stride, 1), nn.InstanceNorm2d(2 * c)]
        layers.append(nn.LeakyReLU(0.2, True))
        c *= 2
    return nn.Sequential(*layers, nn.Conv2d(c, 1, 4, 1, 1))


class ReferenceCycleGAN:
    """The issue's measurement, written plainly and independently of ``slamsteer.learn.gan``:
    two generators, two PatchGANs, one step = LSGAN + 10 x cycle L1 for the generators, then
    LSGAN on real and detached fake images for the discriminators; Adam 2e-4, beta1 0.5."""

    def __init__(self, ngf: int, n_blocks: int, ndf: int):
        self.ga, self.gb = _reference_generator(ngf, n_blocks), _reference_generator(ngf, n_blocks)
        self.da, self.db = _reference_discriminator(ndf), _reference_discriminator(ndf)
        g = [*self.ga.parameters(), *self.gb.parameters()]
        self.d_params = [*self.da.parameters(), *self.db.parameters()]
        self.opt_g = torch.optim.Adam(g, lr=2e-4, betas=(0.5, 0.999))
        self.opt_d = torch.optim.Adam(self.d_params, lr=2e-4, betas=(0.5, 0.999))

    def step(self, x: torch.Tensor, y: torch.Tensor) -> None:
        fake_y, fake_x = self.ga(x), self.gb(y)
        rec_x, rec_y = self.gb(fake_y), self.ga(fake_x)
        for p in self.d_params:
            p.requires_grad_(False)
        adv = ((self.db(fake_y) - 1) ** 2).mean() + ((self.da(fake_x) - 1) ** 2).mean()
        cycle = (rec_x - x).abs().mean() + (rec_y - y).abs().mean()
        self.opt_g.zero_grad(set_to_none=True)
        (adv + 10.0 * cycle).backward()
        self.opt_g.step()
        for p in self.d_params:
            p.requires_grad_(True)
        fy, fx = fake_y.detach(), fake_x.detach()
        loss_d = ((self.db(y) - 1) ** 2).mean() + (self.db(fy) ** 2).mean()
        loss_d = 0.5 * (loss_d + ((self.da(x) - 1) ** 2).mean() + (self.da(fx) ** 2).mean())
        self.opt_d.zero_grad(set_to_none=True)
        loss_d.backward()
        self.opt_d.step()


def speed_worker(args) -> dict:
    """One round in this process (its OpenMP settings fixed at start): per family, one
    untimed warm-up step, then ``steps`` timed steps on a fixed random batch; per-step wall
    and process CPU seconds."""
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    s, b, n_domains = args.size, args.batch, 1 + args.weathers
    fmt = torch.channels_last if args.layout == "channels_last" else torch.contiguous_format
    x = (torch.rand(b, 3, s, s) * 2 - 1).contiguous(memory_format=fmt)
    y = (torch.rand(b, 3, s, s) * 2 - 1).contiguous(memory_format=fmt)
    policy = os.environ.get("OMP_WAIT_POLICY", "default").lower()
    out = {"threads": torch.get_num_threads(), "omp_wait_policy": policy, "families": {}}
    for arch in args.archs:
        if arch == "reference":
            ref = ReferenceCycleGAN(args.ngf, args.n_blocks, args.ndf)

            def step(r, ref=ref):  # always NCHW, as the issue's
                ref.step(x, y)
        else:
            net = G.Translation(arch, n_domains, args.ngf, args.n_blocks, args.ndf)
            net = net.to(memory_format=fmt)
            opts = G._optimizers(net, G.GANConfig(arch=arch))

            def step(r, net=net, opts=opts, arch=arch):
                if arch == "conditional":
                    w = torch.from_numpy(1 + (np.arange(b) + r) % args.weathers)
                else:
                    w = torch.full((b,), 1 + r % args.weathers, dtype=torch.int64)
                G.gan_step(net, *opts, x, y, w, 10.0)

        step(0)
        wall, cpu = [], []
        for r in range(args.steps):
            t0, c0 = time.perf_counter(), time.process_time()
            step(r + 1)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        out["families"][arch] = {"wall_s": wall, "cpu_s": cpu}
    return out


def _parse_variant(text: str) -> dict:
    """``NAME:POLICY:THREADS:LAYOUT``, e.g. ``before:default:0:channels_last`` (POLICY
    default, passive or active = OMP_WAIT_POLICY unset or set; THREADS 0 = all cores)."""
    try:
        name, policy, threads, layout = text.split(":")
        threads = int(threads)
    except ValueError:
        raise argparse.ArgumentTypeError(f"variant {text!r}: NAME:POLICY:THREADS:LAYOUT") from None
    if policy not in ("default", "passive", "active"):
        raise argparse.ArgumentTypeError(f"variant {text!r}: POLICY default, passive or active")
    if layout not in ("channels_last", "contiguous"):
        raise argparse.ArgumentTypeError(f"variant {text!r}: LAYOUT channels_last or contiguous")
    return {"name": name, "policy": policy, "threads": threads, "layout": layout}


def _schedule_pairs() -> int:
    """Image pairs of training/gan.yaml's schedule (epochs x steps_per_epoch x batch_size)."""
    path = Path(__file__).resolve().parents[1] / "training" / "gan.yaml"
    cfg = G.GANConfig.load(path) if path.is_file() else G.GANConfig()
    return cfg.epochs * cfg.steps_per_epoch * cfg.batch_size


DEFAULT_VARIANTS = ("before:default:0:channels_last", "after:passive:0:channels_last")


def bench_speed(args) -> dict:
    """Every variant (OpenMP wait policy, threads, layout: each a fresh worker process, since
    libgomp reads OMP_WAIT_POLICY once) and family, variants alternating round by round so
    other jobs' load hits them alike. Medians over rounds x steps."""
    import subprocess
    import sys

    variants = args.variant or [_parse_variant(v) for v in DEFAULT_VARIANTS]
    archs = args.archs or ["reference", *ARCHS]
    samples = {v["name"]: {a: {"wall_s": [], "cpu_s": []} for a in archs} for v in variants}
    threads = {}
    load = [load_average()]
    for r in range(args.rounds):
        for v in variants:
            env = dict(os.environ)
            env.pop("OMP_WAIT_POLICY", None)
            if v["policy"] != "default":
                env["OMP_WAIT_POLICY"] = v["policy"].upper()
            cmd = [sys.executable, "-m", "eval.bench_gan", "speed-worker", "--archs", *archs]
            cmd += ["--threads", str(v["threads"]), "--layout", v["layout"]]
            for k in ("size", "batch", "ngf", "n_blocks", "ndf", "weathers", "steps"):
                cmd += [f"--{k.replace('_', '-')}", str(getattr(args, k))]
            done = subprocess.run(cmd, env=env, capture_output=True, text=True)
            if done.returncode:
                raise SystemExit(f"speed worker failed: {done.stderr.strip().splitlines()[-1]}")
            res = json.loads(done.stdout.strip().splitlines()[-1])
            if res["omp_wait_policy"] != v["policy"]:
                raise SystemExit(f"speed worker ran {res['omp_wait_policy']}, not {v['policy']}")
            threads[v["name"]] = res["threads"]
            for a in archs:
                for k in ("wall_s", "cpu_s"):
                    samples[v["name"]][a][k] += res["families"][a][k]
            print(f"  round {r + 1} {v['name']} done, load average {load_average()}", flush=True)
        load.append(load_average())
    b = args.batch
    result = {
        "size": args.size,
        "batch": b,
        "ngf": args.ngf,
        "n_blocks": args.n_blocks,
        "target_weathers": args.weathers,
        "generator_gmac": G.generator_macs(args.ngf, args.n_blocks, args.size) / 1e9,
        "schedule_pairs": args.schedule_pairs,
        "load_average_each_round": load,
        "rounds": args.rounds,
        "steps": args.steps,
        "variants": {},
    }
    for v in variants:
        fams = {}
        for a in archs:
            wall = float(np.median(samples[v["name"]][a]["wall_s"])) / b
            cpu = float(np.median(samples[v["name"]][a]["cpu_s"])) / b
            fams[a] = {"pairs_per_s": 1.0 / wall, "cpu_s_per_pair": cpu}
        if "reference" in fams:
            ref = fams["reference"]["pairs_per_s"]
            for f in fams.values():
                f["peer_ratio"] = f["pairs_per_s"] / ref
                # idle 2 cores: the issue's reference figure times this family's peer ratio
                f["idle_hours"] = args.schedule_pairs / (args.reference_pairs_s * f["peer_ratio"])
                f["idle_hours"] /= 3600.0
        for f in fams.values():
            f["hours_at_this_load"] = args.schedule_pairs / f["pairs_per_s"] / 3600.0
        result["variants"][v["name"]] = {**v, "threads": threads[v["name"]], "families": fams}
    result["reference_pairs_s"] = args.reference_pairs_s
    if args.student:
        net = G.Translation("conditional", 1 + args.weathers, args.ngf, args.n_blocks, args.ndf)
        result["student"] = bench_student_rate(net.to(memory_format=torch.channels_last), args)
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
    return {
        "samples_per_s": 1.0 / per,
        "batch": b,
        "threads": torch.get_num_threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default").lower(),
        "load_average": load_average(),
    }


def print_speed(result: dict) -> None:
    print(
        f"{result['size']}x{result['size']} batch {result['batch']}, ngf {result['ngf']}, "
        f"{result['n_blocks']} blocks ({result['generator_gmac']:.2f} GMAC a generator pass), "
        f"{result['target_weathers']} target weathers, {result['rounds']} rounds x "
        f"{result['steps']} steps; load average by round: "
        + " | ".join(result["load_average_each_round"])
    )
    n = result["schedule_pairs"]
    print(
        f"schedule {n} pairs over all weathers; idle h = {n} / ({result['reference_pairs_s']} "
        "pairs/s (the issue's idle reference) x peer ratio) / 3600"
    )
    for name, v in result["variants"].items():
        print(f"{name}: OMP_WAIT_POLICY {v['policy']}, {v['threads']} threads, {v['layout']}")
        for arch, f in v["families"].items():
            line = (
                f"  {arch:12s} {f['pairs_per_s']:6.3f} pairs/s, {f['cpu_s_per_pair']:6.3f} "
                f"CPU s/pair, {f['hours_at_this_load']:7.1f} h at this load"
            )
            if "peer_ratio" in f:
                line += f"; peer ratio {f['peer_ratio']:.2f}, idle 2 cores {f['idle_hours']:.2f} h"
            print(line)
    if "student" in result:
        s = result["student"]
        print(
            f"student (translate + FEM step, batch 32): {s['samples_per_s']:.1f} samples/s "
            f"(this process: OMP_WAIT_POLICY {s['omp_wait_policy']}, {s['threads']} threads)"
        )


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
    strips = []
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
        strips.append(np.concatenate([np.concatenate(t, 1) for t in zip(src, fake, true)][:3], 1))
    if strips:
        overview(out / "overview.jpg", strips)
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


def overview(path: Path, strips: list[np.ndarray]) -> None:
    """JPEG for a report: one row a weather (the order of ``strips``), each row three poses of
    (source input, translation, true render)."""
    import cv2

    from slamsteer.io.atomic import write_bytes

    sheet = np.concatenate(strips, axis=0)
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 80]
    )
    write_bytes(path, buf.tobytes())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="mode", required=True)
    s = sub.add_parser("speed")
    w = sub.add_parser("speed-worker", help="one round of `speed` (run by it)")
    for q in (s, w):
        q.add_argument("--size", type=int, default=128)
        q.add_argument("--batch", type=int, default=4)
        q.add_argument("--ngf", type=int, default=16)
        q.add_argument("--n-blocks", type=int, default=6)
        q.add_argument("--ndf", type=int, default=16)
        q.add_argument("--weathers", type=int, default=14)
        q.add_argument("--steps", type=int, default=2, help="timed steps a round and family")
        q.add_argument("--archs", nargs="+", choices=["reference", *ARCHS])
    s.add_argument("--rounds", type=int, default=2)
    s.add_argument(
        "--variant",
        action="append",
        type=_parse_variant,
        help="NAME:POLICY:THREADS:LAYOUT, repeatable; default " + " and ".join(DEFAULT_VARIANTS),
    )
    s.add_argument(
        "--schedule-pairs",
        type=int,
        default=_schedule_pairs(),
        help="image pairs of the whole schedule, all weathers (training/gan.yaml's)",
    )
    s.add_argument("--reference-pairs-s", type=float, default=ISSUE_REFERENCE_PAIRS_S)
    s.add_argument("--student", action=argparse.BooleanOptionalAction, default=True)
    s.add_argument("--json", type=Path)
    w.add_argument("--threads", type=int, default=0, help="0 = all cores")
    w.add_argument("--layout", choices=["channels_last", "contiguous"], default="channels_last")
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
    if args.mode == "speed-worker":
        args.archs = args.archs or ["reference", *ARCHS]
        print(json.dumps(speed_worker(args)))
    elif args.mode == "speed":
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
