"""Benchmark of the closed loop (``slamsteer.drive``) and of its observation paths.

Three parts (the machine is shared: the load average is printed beside every figure, and the
numbers are noisy at a high load):

- ``--fidelity``: over N poses of a town1 recording drive (evenly spaced over one lap), the
  per-pixel difference between each observation path of :mod:`slamsteer.drive.observe` and
  the dataset's image of the same pose (the recorder's 512x512 left render, drawn exactly as
  the recorder draws it, in batches of 4 stereo pairs, then ``observation()``), and the render
  speed of each path;
- ``--checkpoint PATH`` (with ``--fidelity``): the controller's dy difference between each
  path's image and the dataset's image (the issue's criterion: median under 1 cm);
- ``--speed`` (default): control steps/s of the loop with the renderer batched (B cameras per
  call) and of one unbatched episode, with a stand-in network of the paper's architecture
  (random weights; the network's cost, not its driving), and how long study (a) of issue 13
  would take at that speed.

    python -m eval.bench_drive [--speed] [--fidelity --poses 500 --weathers CloudyNoon,HardRainNoon]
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


def fidelity(poses: int, weathers: list[str], checkpoint: str | None = None) -> dict:
    from slamsteer.drive.observe import PATHS
    from slamsteer.sim.town import load_town

    town = load_town("town1")
    town.scene()
    result: dict = {"poses": poses, "town": "town1", "weathers": {}}
    for weather in weathers:
        t0 = time.perf_counter()
        frames, wfv, seed, ref = dataset_images(town, weather, poses)
        print(
            f"{weather}: dataset images of {len(frames)} poses in {time.perf_counter() - t0:.0f} s"
        )
        entry: dict = {"poses": len(frames), "paths": {}}
        images = {}
        for path in PATHS:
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
        if checkpoint:
            entry["dy"] = dy_difference(checkpoint, images, ref)
            for path, d in entry["dy"].items():
                print(
                    f"  {path:17s} dy difference median {100 * d['median_abs_dy_m']:.2f} cm, "
                    f"p95 {100 * d['p95_abs_dy_m']:.2f} cm"
                )
        result["weathers"][weather] = entry
    return result


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fidelity", action="store_true", help="measure the observation paths")
    parser.add_argument("--poses", type=int, default=500)
    parser.add_argument("--weathers", default="CloudyNoon,HardRainNoon")
    parser.add_argument("--checkpoint", default=None, help="controller for the dy difference")
    parser.add_argument("--json", default=None, help="also write the results here")
    args = parser.parse_args(argv)
    print(_load())
    out = {}
    if args.fidelity:
        out["fidelity"] = fidelity(args.poses, args.weathers.split(","), args.checkpoint)
    if args.json:
        from slamsteer.io.atomic import write_json

        write_json(args.json, out)
    print(_load())


if __name__ == "__main__":
    main()
