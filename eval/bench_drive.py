"""Benchmark of the closed loop (``slamsteer.drive``) and of its observation paths.

Three parts (the machine is shared: the load average is printed beside every figure, and the
numbers are noisy at a high load):

- ``--fidelity``: over N poses of a town1 recording drive (evenly spaced over one lap), the
  per-pixel difference between each observation path of :mod:`slamsteer.drive.observe` and
  the dataset's image of the same pose (the recorder's 512x512 left render, drawn exactly as
  the recorder draws it, in batches of 4 stereo pairs, then ``observation()``), and the render
  speed of each path;
- ``--checkpoint PATH`` (with ``--fidelity``, repeatable): each controller's dy difference
  between each path's image and the dataset's image (the issue's criterion: median under
  1 cm); ``--cache DIR`` keeps the dataset's images between runs;
- ``--speed`` (default): control steps/s of the loop for each observation path at each batch
  size (episodes per batch = cameras per render call), all in the same run, and of one
  unbatched episode, with a stand-in network of the paper's architecture (random weights; the
  network's cost, not its driving); per step the wall and the CPU time (all threads) of each
  stage, what 2 free cores would give at those CPU costs, and how long study (a) of issue 13
  would take at the measured speed;
- ``--identity CHECKPOINT``: a drive of the first ``--episodes`` town1 episodes with a trained
  checkpoint (the studies' DriveConfig defaults, ``--batch`` episodes per render call): control
  steps/s, the per-step wall/CPU split, and SHA-256 digests of every observation the network
  saw (in order) and of every episode's status and step log, so that a change meant to be
  speed-only is checked by running this before and after it (the digests must match).

    python -m eval.bench_drive [--speed --batches 1,8,32,64 --observations render256,native128]
    python -m eval.bench_drive --fidelity --poses 500 --checkpoint A.pt --checkpoint B.pt \\
        [--paths render256,native128] [--cache /tmp/speed/cache]
    python -m eval.bench_drive --identity /tmp/lap3/t_vo_multi/best.pt --episodes 34
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def _load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f}"


# ----------------------------------------------------------------------------- fidelity


def dataset_images(town, weather: str, poses: int, record_seed: int = 0, batch: int = 4):
    """The dataset's 128x128 images of ``poses`` frames of recording run 0 (one whole lap of
    ``town``'s route, frames evenly spaced), made as the recorder and the labels stage make
    them. Returns (frames (N,), world_from_vehicle (N, 4, 4), seed, images (N, 128, 128, 3))."""
    from slamsteer.labels.observe import observation
    from slamsteer.sim.record import RecordConfig, make_rig, plan_run
    from slamsteer.sim.render import Renderer
    from slamsteer.sim.weather import get_weather

    config = RecordConfig(town=town.name, weather=weather, seed=record_seed, batch=batch)
    rig = make_rig(config)
    plan = plan_run(config, 0, town, town.route(), rig)
    frames = np.unique(np.linspace(0, plan.frames - 1, poses).round().astype(int))
    images = np.empty((len(frames), 128, 128, 3), np.uint8)
    w = get_weather(weather)
    with Renderer(town.scene(), rig.width, rig.height, rig.K) as renderer:
        for i, k in enumerate(frames):
            # The recorder's batch holding frame k, drawn as the recorder draws it (the pixels
            # depend by a grey level on a tile's place in its batch).
            k0 = k - k % batch
            ks = np.arange(k0, min(k0 + batch, plan.frames))
            p = np.empty((2 * len(ks), 4, 4))
            p[0::2], p[1::2] = plan.world_from_left[ks], plan.world_from_right[ks]
            out = renderer.render(
                p,
                w,
                seed=plan.seed,
                frame=np.repeat(ks, 2),
                K=rig.K,
                width=rig.width,
                height=rig.height,
                eye=np.tile([0, 1], len(ks)),
            )
            images[i] = observation(out.rgb[2 * int(k - k0)])
    return frames, plan.world_from_vehicle[frames], plan.seed, images


def path_images(town, path: str, weather: str, wfv, seed: int, frames, batch: int = 32):
    """The drive loop's observations of the same poses along ``path``; also the seconds taken."""
    from slamsteer.drive.observe import Camera, observe

    camera = Camera(path)
    out = np.empty((len(frames), 128, 128, 3), np.uint8)
    renderer = camera.renderer(town)
    try:
        observe(renderer, camera, wfv[:batch], weather, seed, frames[:batch])  # warm-up
        t0 = time.perf_counter()
        for b0 in range(0, len(frames), batch):
            sl = slice(b0, b0 + batch)
            out[sl] = observe(renderer, camera, wfv[sl], weather, seed, frames[sl])
        seconds = time.perf_counter() - t0
    finally:
        renderer.close()
    return out, seconds


def pixel_difference(a: np.ndarray, b: np.ndarray) -> dict:
    """Per-pixel differences (grey levels, over all channels) of two image stacks (N, H, W, 3)."""
    d = a.astype(np.int16) - b.astype(np.int16)
    per_pose = np.abs(d).mean(axis=(1, 2, 3))
    return {
        "mean_abs": float(np.abs(d).mean()),
        "median_pose_mean_abs": float(np.median(per_pose)),
        "max_pose_mean_abs": float(per_pose.max()),
        "p95_abs": float(np.percentile(np.abs(d), 95)),
        "p99_abs": float(np.percentile(np.abs(d), 99)),
        "share_over_8": float(np.mean(np.abs(d) > 8)),
        "mean_signed": float(d.mean()),
    }


def dy_difference(checkpoint: str, images: dict[str, np.ndarray], reference: np.ndarray) -> dict:
    """The controller's |dy| difference (m) between each path's images and the dataset's images
    of the same poses (command 'straight' for all, the same for both sides)."""
    from slamsteer.drive.controllers import load_controller
    from slamsteer.labels.command import STRAIGHT

    controller = load_controller(checkpoint)
    commands = np.full(len(reference), STRAIGHT, np.int64)
    ref = np.asarray(controller.predict(reference, commands), np.float64)
    out = {}
    for name, imgs in images.items():
        dy = np.asarray(controller.predict(imgs, commands), np.float64)
        diff = np.abs(dy - ref)
        out[name] = {
            "median_abs_dy_m": float(np.median(diff)),
            "p95_abs_dy_m": float(np.percentile(diff, 95)),
        }
    return out


def cached_dataset_images(town, weather: str, poses: int, cache: str | None):
    """:func:`dataset_images`, kept in ``cache/dataset_<weather>_<poses>.npz`` when a cache
    folder is given (the dataset's images of a pose do not change between runs)."""
    if not cache:
        return dataset_images(town, weather, poses)
    from pathlib import Path

    path = Path(cache) / f"dataset_{weather}_{poses}.npz"
    if path.exists():
        z = np.load(path)
        return z["frames"], z["wfv"], int(z["seed"]), z["images"]
    frames, wfv, seed, images = dataset_images(town, weather, poses)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, frames=frames, wfv=wfv, seed=seed, images=images)
    os.replace(tmp, path)
    return frames, wfv, seed, images


def fidelity(
    poses: int,
    weathers: list[str],
    checkpoints: list[str] | None = None,
    paths: list[str] | None = None,
    cache: str | None = None,
) -> dict:
    from slamsteer.drive.observe import PATHS
    from slamsteer.sim.town import load_town

    town = load_town("town1")
    town.scene()
    result: dict = {"poses": poses, "town": "town1", "weathers": {}}
    for weather in weathers:
        t0 = time.perf_counter()
        frames, wfv, seed, ref = cached_dataset_images(town, weather, poses, cache)
        print(
            f"{weather}: dataset images of {len(frames)} poses in {time.perf_counter() - t0:.0f} s"
        )
        entry: dict = {"poses": len(frames), "paths": {}}
        images = {}
        for path in paths or PATHS:
            imgs, seconds = path_images(town, path, weather, wfv, seed, frames)
            images[path] = imgs
            diff = pixel_difference(imgs, ref)
            diff["frames_per_s"] = len(frames) / seconds
            diff["load"] = _load()
            entry["paths"][path] = diff
            print(
                f"  {path:17s} mean |diff| {diff['mean_abs']:.2f} grey levels (median pose "
                f"{diff['median_pose_mean_abs']:.2f}, worst {diff['max_pose_mean_abs']:.2f}), "
                f"p95 {diff['p95_abs']:.0f}, p99 {diff['p99_abs']:.0f}, > 8 levels "
                f"{100 * diff['share_over_8']:.2f} %, bias {diff['mean_signed']:+.2f}; "
                f"{diff['frames_per_s']:.0f} obs/s at 32 per call ({_load()})",
                flush=True,
            )
        entry["dy"] = {}
        for checkpoint in checkpoints or []:
            entry["dy"][checkpoint] = dy_difference(checkpoint, images, ref)
            print(f"  controller {checkpoint}:")
            for path, d in entry["dy"][checkpoint].items():
                print(
                    f"  {path:17s} dy difference median {100 * d['median_abs_dy_m']:.2f} cm, "
                    f"p95 {100 * d['p95_abs_dy_m']:.2f} cm",
                    flush=True,
                )
        result["weathers"][weather] = entry
    return result


# ----------------------------------------------------------------------------- proxy model


def _offset_poses(town, n: int, seed: int, max_offset: float = 1.0, max_yaw_deg: float = 8.0):
    """n rear-axle poses along town's route, offset up to ``max_offset`` m and ``max_yaw_deg``
    from the lane centre, and their ground-truth dy (m, positive left): the lateral component,
    in the car's frame, of the lane-centre point 3 m (the labels' dx) ahead."""
    from slamsteer.geometry import world_from_vehicle

    rng = np.random.default_rng(seed)
    route = town.route()
    s = rng.uniform(0.0, route.length, n)
    off = rng.uniform(-max_offset, max_offset, n)
    dyaw = np.radians(rng.uniform(-max_yaw_deg, max_yaw_deg, n))
    x, y, yaw = route.pose_at(s)
    x, y, yaw = x - off * np.sin(yaw), y + off * np.cos(yaw), yaw + dyaw
    tx, ty, _ = route.pose_at(s + 3.0)
    dy = -np.sin(yaw) * (tx - x) + np.cos(yaw) * (ty - y)
    wfv = np.stack([world_from_vehicle(a, b, c) for a, b, c in zip(x, y, yaw)])
    return wfv, dy


def proxy_dy(train: int, test: int, epochs: int, weather: str = "CloudyNoon") -> dict:
    """A PROXY for the issue's dy criterion while no trained checkpoint exists on this branch:
    the paper's network (:class:`PaperNet`) trained here for ``epochs`` on ``train`` reference
    images (render512 + observation(), the dataset's path) with ground-truth dy, then its dy on
    ``test`` other poses through each observation path against its dy on the reference image.
    Not the learn helper's model: its sensitivity to the paths' differences may differ."""
    import torch

    from slamsteer.drive.observe import PATHS
    from slamsteer.sim.town import load_town

    town = load_town("town1")
    town.scene()
    wfv, dy = _offset_poses(town, train + test, seed=5)
    frames = np.arange(train + test)
    t0 = time.perf_counter()
    ref, _ = path_images(town, "render512", weather, wfv, 77, frames)
    print(f"proxy: {train + test} reference images in {time.perf_counter() - t0:.0f} s ({_load()})")
    net = PaperNet(seed=1)
    params = list(net.fem.parameters()) + list(net.sap.parameters())
    opt = torch.optim.Adam(params, lr=1e-3)
    x = torch.from_numpy(ref[:train]).permute(0, 3, 1, 2).float() / 255.0
    yt = torch.from_numpy(dy[:train]).float()
    onehot = torch.zeros(train, 3)
    onehot[:, 1] = 1.0
    net.fem.train()
    net.sap.train()
    for ep in range(epochs):
        perm = torch.randperm(train)
        total = 0.0
        for b0 in range(0, train, 32):
            idx = perm[b0 : b0 + 32]
            f = net.fem(x[idx]).flatten(1)
            pred = net.sap(torch.cat([f, onehot[idx]], 1))[:, 0]
            loss = (pred - yt[idx]).abs().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        print(f"  epoch {ep}: train L1 {total / train:.3f} m", flush=True)
    net.fem.eval()
    net.sap.eval()

    def predict(imgs):
        with torch.no_grad():
            xx = torch.from_numpy(imgs).permute(0, 3, 1, 2).float() / 255.0
            oh = torch.zeros(len(imgs), 3)
            oh[:, 1] = 1.0
            return net.sap(torch.cat([net.fem(xx).flatten(1), oh], 1))[:, 0].double().numpy()

    test_wfv, test_frames = wfv[train:], frames[train:]
    ref_dy = predict(ref[train:])
    out = {
        "train": train,
        "test": test,
        "epochs": epochs,
        "test_mae_vs_gt_m": float(np.abs(ref_dy - dy[train:]).mean()),
        "paths": {},
    }
    print(f"  proxy model test MAE vs ground truth dy: {100 * out['test_mae_vs_gt_m']:.1f} cm")
    for path in PATHS:
        imgs = ref[train:] if path == "render512" else None
        if imgs is None:
            imgs, _ = path_images(town, path, weather, test_wfv, 77, test_frames)
        d = np.abs(predict(imgs) - ref_dy)
        out["paths"][path] = {
            "median_abs_dy_m": float(np.median(d)),
            "p95_abs_dy_m": float(np.percentile(d, 95)),
        }
        print(
            f"  {path:17s} proxy dy difference: median {100 * np.median(d):.2f} cm, p95 "
            f"{100 * np.percentile(d, 95):.2f} cm ({_load()})",
            flush=True,
        )
    return out


# ----------------------------------------------------------------------------- speed


class PaperNet:
    """A stand-in image controller with the paper's network (FEM: 3 x [conv 5x5 stride 2, 30
    kernels, max-pool 2, ReLU] on 128x128 RGB; SAP: the one-hot command, FC 100, ReLU, FC 1)
    and RANDOM weights: it costs what the trained network costs, it does not drive. Outputs
    are scaled small so the car stays near its lane for the timing."""

    target = "dy"
    alpha = 0.3

    def __init__(self, seed: int = 0) -> None:
        import torch
        from torch import nn

        torch.manual_seed(seed)
        layers = []
        c = 3
        for _ in range(3):
            layers += [nn.Conv2d(c, 30, 5, stride=2), nn.MaxPool2d(2, 2), nn.ReLU()]
            c = 30
        self.fem = nn.Sequential(*layers).eval()
        with torch.no_grad():
            n = self.fem(torch.zeros(1, 3, 128, 128)).numel()
        self.sap = nn.Sequential(nn.Linear(n + 3, 100), nn.ReLU(), nn.Linear(100, 1)).eval()
        self.torch = torch

    def predict(self, images: np.ndarray, commands: np.ndarray) -> np.ndarray:
        torch = self.torch
        with torch.no_grad():
            x = torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0
            f = self.fem(x).flatten(1)
            onehot = torch.nn.functional.one_hot(torch.from_numpy(commands).long(), 3).float()
            return 1e-3 * self.sap(torch.cat([f, onehot], 1))[:, 0].double().numpy()

    def steering(self, images: np.ndarray, commands: np.ndarray) -> np.ndarray:
        return np.arctan(self.alpha * self.predict(images, commands))


def study_a_estimate(steps_per_s: float, steps_per_cell: int) -> str:
    """Study (a) of issue 13: 5 models (oracle, VO multi, VO single, VO multi robust,
    gt_labels) x 15 weathers, one cell = one evaluation of the episode set."""
    cells = 5 * 15
    hours = cells * steps_per_cell / max(steps_per_s, 1e-9) / 3600.0
    return (
        f"study (a): {cells} cells x {steps_per_cell} control steps = "
        f"{cells * steps_per_cell} steps -> {hours:.1f} h at {steps_per_s:.0f} steps/s"
    )


def _split(st, label: str) -> dict:
    """Print one loop run's figures: steps/s, the per-stage split of wall and CPU time per
    step, and what 2 cores of its own would give at these CPU costs."""
    n = max(st.steps, 1)
    rest = st.seconds - st.render_s - st.controller_s - st.lane_s
    rest_cpu = st.cpu_s - st.render_cpu_s - st.controller_cpu_s - st.lane_cpu_s
    ms = 1e3 / n
    # the loop is serial: the render uses this thread and llvmpipe's rasteriser threads (at
    # most the 2 cores), the network (1 torch thread), lane queries and the rest one core
    serial = st.render_cpu_s / 2.0 + st.controller_cpu_s + st.lane_cpu_s + max(rest_cpu, 0.0)
    ceiling_serial = st.steps / serial if serial > 0 else 0.0
    ceiling_overlap = 2.0 * st.steps / st.cpu_s if st.cpu_s > 0 else 0.0
    print(
        f"{label}: {st.steps} steps in {st.seconds:.1f} s = {st.steps_per_s:.0f} control "
        f"steps/s ({_load()})\n"
        f"    per step, wall ms: render {st.render_s * ms:.2f} ({st.render_calls} calls), "
        f"network {st.controller_s * ms:.2f}, lane queries {st.lane_s * ms:.2f}, rest "
        f"{rest * ms:.2f}\n"
        f"    per step, CPU ms (all threads): render {st.render_cpu_s * ms:.2f}, network "
        f"{st.controller_cpu_s * ms:.2f}, lane queries {st.lane_cpu_s * ms:.2f}, rest "
        f"{rest_cpu * ms:.2f}, total {st.cpu_s * ms:.2f}\n"
        f"    on 2 free cores at these CPU costs: <= {ceiling_serial:.0f} steps/s as the loop "
        f"runs (serial stages), <= {ceiling_overlap:.0f} with every stage overlapped",
        flush=True,
    )
    return {
        **st.as_dict(),
        "ceiling_2_cores_serial": ceiling_serial,
        "ceiling_2_cores_overlap": ceiling_overlap,
        "load": _load(),
    }


def speed(
    episodes: int,
    batches: list[int],
    observations: list[str],
    torch_threads: int | None,
) -> dict:
    """Control steps/s of the loop for each observation path (the first is the one whose study
    (a) time is printed) at each number of episodes per batch (= cameras per render call),
    all in this run, and of one unbatched episode."""
    from slamsteer.drive import DriveConfig, load_controller, make_episodes, run_episodes
    from slamsteer.sim.town import load_town

    if torch_threads:
        import torch

        torch.set_num_threads(torch_threads)
    town = load_town("town1")
    town.scene()
    net = PaperNet()
    out: dict = {"episodes": episodes, "runs": {}}
    base = DriveConfig(episodes=episodes, bootstrap=200)
    eps = make_episodes(town, base)
    best: dict[str, float] = {}
    ceiling: dict[str, float] = {}
    for observation in observations:
        config = base.model_copy(update={"observation": observation})
        warm = config.model_copy(update={"before_m": 3.0, "after_m": 3.0})
        run_episodes(net, eps[:2], warm, town)
        for batch in batches:
            res = run_episodes(net, eps, config.model_copy(update={"batch": batch}), town)
            label = f"{observation}, {batch} episodes per batch ({len(eps)} episodes)"
            run = out["runs"][f"{observation}/{batch}"] = _split(res.stats, label)
            best[observation] = max(best.get(observation, 0.0), res.stats.steps_per_s)
            ceiling[observation] = max(ceiling.get(observation, 0.0), run["ceiling_2_cores_serial"])
        one = config.model_copy(update={"batch": 1})
        s1 = run_episodes(net, eps[:1], one, town).stats
        out["runs"][f"{observation}/unbatched_one_episode"] = _split(
            s1, f"{observation}, one unbatched episode"
        )
    pp = run_episodes(load_controller("pure-pursuit"), eps, base, town).stats
    out["pure_pursuit"] = pp.as_dict()
    print(f"pure-pursuit (no images): {pp.steps_per_s:.0f} control steps/s ({_load()})")
    full = make_episodes(town, DriveConfig())
    per_cell = int(sum(np.ceil(e.length_m / 5.5 * DriveConfig().control_hz) for e in full))
    rate = best[observations[0]]
    out["study_a"] = study_a_estimate(rate, per_cell)
    out["study_a_100"] = study_a_estimate(rate, per_cell * 100 // len(full))
    print(f"{observations[0]}, best batch:")
    print(out["study_a"] + f" (all {len(full)} episodes of town1 per cell)")
    print(out["study_a_100"] + " (100 episodes per cell)")
    out["study_a_ceiling"] = study_a_estimate(ceiling[observations[0]], per_cell)
    print(
        out["study_a_ceiling"] + " (all episodes per cell, at the loop's 2-free-core ceiling of "
        "its CPU costs, not measured wall time)"
    )
    return out


def identity(checkpoint: str, episodes: int, batch: int) -> dict:
    """Drive town1's first ``episodes`` episodes with ``checkpoint`` (module docstring): the
    loop's figures and the digests of what the network saw and of what happened."""
    import hashlib

    import slamsteer.drive.observe as observe_module
    from slamsteer.drive import DriveConfig, load_controller, make_episodes, run_episodes
    from slamsteer.sim.town import load_town

    seen = hashlib.sha256()
    original = observe_module.observe
    main_thread = [0.0]  # CPU seconds of this thread in observe(): draw calls, readback, resize

    def observe(*args, **kwargs):
        t0 = time.thread_time()
        images = original(*args, **kwargs)
        main_thread[0] += time.thread_time() - t0
        seen.update(np.ascontiguousarray(images).tobytes())
        return images

    town = load_town("town1")
    town.scene()
    config = DriveConfig(episodes=episodes, batch=batch)
    eps = make_episodes(town, config)
    controller = load_controller(checkpoint, town.lane_width)
    observe_module.observe = observe  # the loop imports it from the module at each run
    try:
        res = run_episodes(controller, eps, config, town)
    finally:
        observe_module.observe = original
    logs = hashlib.sha256()
    for r in res.results:
        logs.update(f"{r.status}|{r.reason}|{r.nominal_steps}".encode())
        for name in sorted(r.log):
            logs.update(name.encode() + np.ascontiguousarray(r.log[name]).tobytes())
    out = _split(res.stats, f"{checkpoint}, {len(eps)} episodes, batch {batch}")
    steps = max(res.stats.steps, 1)
    out["render_main_thread_cpu_s"] = main_thread[0]
    print(f"    render CPU per step: {1e3 * main_thread[0] / steps:.2f} ms in this thread (draw "
          f"calls, vertex work, readback, downscale), "
          f"{1e3 * (res.stats.render_cpu_s - main_thread[0]) / steps:.2f} ms in llvmpipe's "
          "rasteriser threads (shading)")  # fmt: skip
    out.update(
        images_sha256=seen.hexdigest(),
        logs_sha256=logs.hexdigest(),
        in_lane=res.metrics["aggregate"].get("in_lane", {}).get("value"),
        statuses={
            s: sum(r.status == s for r in res.results) for s in {r.status for r in res.results}
        },
    )
    print(f"    observations sha256 {out['images_sha256'][:16]}, episode logs sha256 "
          f"{out['logs_sha256'][:16]}, in-lane {out['in_lane']}, {out['statuses']}")  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fidelity", action="store_true", help="measure the observation paths")
    parser.add_argument("--poses", type=int, default=500)
    parser.add_argument("--weathers", default="CloudyNoon,HardRainNoon")
    parser.add_argument(
        "--checkpoint",
        action="append",
        default=None,
        help="controller for the dy difference (repeat for several)",
    )
    parser.add_argument("--paths", default=None, help="observation paths to measure (all)")
    parser.add_argument("--cache", default=None, help="folder keeping the dataset's images")
    parser.add_argument("--json", default=None, help="also write the results here")
    parser.add_argument("--speed", action="store_true", help="control steps/s (the default)")
    parser.add_argument(
        "--proxy", action="store_true", help="train a proxy network and measure its dy difference"
    )
    parser.add_argument("--proxy-train", type=int, default=1500)
    parser.add_argument("--proxy-epochs", type=int, default=12)
    parser.add_argument("--episodes", type=int, default=64, help="episodes of the speed run")
    parser.add_argument(
        "--batches", default="1,8,32,64", help="episodes per batch (= cameras per render call)"
    )
    parser.add_argument(
        "--observations",
        default="render256,native128",
        help="observation paths timed in the same run (the first: the study (a) estimate)",
    )
    parser.add_argument(
        "--torch-threads",
        type=int,
        default=1,
        help="torch threads of the stand-in network (1: llvmpipe's threads keep the cores)",
    )
    parser.add_argument(
        "--identity", default=None, metavar="CHECKPOINT", help="drive digests with a checkpoint"
    )
    parser.add_argument("--batch", type=int, default=32, help="--identity: episodes per batch")
    args = parser.parse_args(argv)
    print(_load())
    out = {}
    if args.identity:
        out["identity"] = identity(args.identity, args.episodes, args.batch)
    if args.fidelity:
        out["fidelity"] = fidelity(
            args.poses,
            args.weathers.split(","),
            args.checkpoint,
            args.paths.split(",") if args.paths else None,
            args.cache,
        )
    if args.proxy:
        out["proxy"] = proxy_dy(args.proxy_train, args.poses, args.proxy_epochs)
    if args.speed or not (args.fidelity or args.proxy or args.identity):
        out["speed"] = speed(
            args.episodes,
            [int(b) for b in args.batches.split(",")],
            args.observations.split(","),
            args.torch_threads,
        )
    if args.json:
        from slamsteer.io.atomic import write_json

        write_json(args.json, out)
    print(_load())


if __name__ == "__main__":
    main()
