"""Benchmark of ``slamsteer record``: recording frames/s and the disk size of a 1 km lap at 30 fps.

    python -m eval.bench_record [--size 512] [--frames 12] [--town town1]
                                          [--weather CloudyNoon] [--json out.json]

What it measures (wall clock, on whatever else the machine is running; say so when you quote it):

1. planning: simulating the whole lap of the route (autopilot + bicycle, no rendering), which
   the recorder does before every run and again on resume;
2. recording ``--frames`` frames with the real renderer through :func:`slamsteer.sim.record.record`
   (the pipelined path: PNG writes on a thread pool while the next batch renders), split into
   time inside ``Renderer.render`` and the rest; renderer start-up (scene build, GL context) is
   reported apart;
3. PNG encoding of the recorded frames at zlib levels 0, 1, 3, 6, 9: ms per image and bytes;
4. disk size of one lap: the measured bytes per frame of the short run scaled LINEARLY to the
   lap's frame count (an extrapolation: the images of the measured stretch stand for the lap),
   plus the lap's exact text files (times, gt) generated from the full plan.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from slamsteer.io.sequence import open_sequence
from slamsteer.sim.record import (
    RecordConfig,
    _write_run_files,
    default_renderer,
    folder_bytes,
    identity,
    make_rig,
    plan_run,
    record,
)
from slamsteer.sim.town import load_town


class TimedRenderer:
    """Wraps the real renderer and sums the seconds spent in ``render``."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.seconds = 0.0
        self.calls = 0

    def render(self, *args, **kwargs):
        t0 = time.perf_counter()
        out = self.inner.render(*args, **kwargs)
        self.seconds += time.perf_counter() - t0
        self.calls += 1
        return out

    def close(self) -> None:
        self.inner.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--town", default="town1")
    ap.add_argument("--weather", default="CloudyNoon")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--frames", type=int, default=12, help="frames to record (the run is short)")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--png-compression", type=int, default=1)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = ap.parse_args()

    town = load_town(args.town)
    route = town.route()
    lap_cfg = RecordConfig(
        town=args.town,
        runs=1,
        weather=args.weather,
        size=args.size,
        fps=args.fps,
        png_compression=args.png_compression,
        batch=args.batch,
        workers=args.workers,
    )
    rig = make_rig(lap_cfg)
    t0 = time.perf_counter()
    lap = plan_run(lap_cfg, 0, town, route, rig)
    plan_s = time.perf_counter() - t0
    lap_frames = lap.frames
    lap_m = float(lap.log.route_s[-1] - lap.log.route_s[0])
    print(
        f"route {route.length:.0f} m; one lap at {args.fps:g} fps = {lap_frames} frames "
        f"({lap_m:.0f} m driven); planning the lap (no rendering): {plan_s:.2f} s"
    )

    timed: dict[str, TimedRenderer] = {}
    init_s = [0.0]

    def factory(town_, w, h, K):
        t = time.perf_counter()
        timed["r"] = TimedRenderer(default_renderer(town_, w, h, K))
        init_s[0] = time.perf_counter() - t
        return timed["r"]

    cfg = lap_cfg.model_copy(update={"seconds": args.frames / args.fps})
    with tempfile.TemporaryDirectory(prefix="bench_record_") as tmp:
        t0 = time.perf_counter()
        [res] = record(cfg, tmp, town=town, renderer_factory=factory, progress=False)
        total_s = time.perf_counter() - t0
        run_dir = Path(tmp) / "run_000"
        n = res.frames
        render_s = timed["r"].seconds
        record_s = res.seconds
        print(f"renderer start-up (scene build + GL context): {init_s[0]:.1f} s")
        print(
            f"recorded {n} stereo frames at {args.size}x{args.size}, png level "
            f"{args.png_compression}, batch {args.batch}, {args.workers} writer threads: "
            f"{record_s:.2f} s -> {n / record_s:.3f} frames/s (stereo pairs); inside "
            f"Renderer.render {render_s:.2f} s ({n / render_s:.3f} pairs/s), everything else "
            f"(queueing, waiting for writes) {record_s - render_s:.2f} s; whole call incl. "
            f"planning and start-up {total_s:.1f} s"
        )

        seq = open_sequence(run_dir)
        images = [seq[k].left for k in range(n)] + [seq[k].right for k in range(n)]
        levels = {}
        for level in (0, 1, 3, 6, 9):
            t = time.perf_counter()
            sizes = [
                len(cv2.imencode(".png", im[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, level])[1])
                for im in images
            ]
            ms = (time.perf_counter() - t) / len(images) * 1e3
            levels[level] = {"ms_per_image": ms, "bytes_per_image": float(np.mean(sizes))}
            print(
                f"  png level {level}: {ms:6.1f} ms/image (one thread), "
                f"{np.mean(sizes) / 1e3:7.1f} kB/image"
            )

        image_bytes = sum(
            p.stat().st_size for d in ("image_2", "image_3") for p in (run_dir / d).glob("*.png")
        )
        run_bytes = folder_bytes(run_dir)
    per_frame = image_bytes / n
    with tempfile.TemporaryDirectory(prefix="bench_record_lap_") as tmp:
        # the lap's text files (meta, calib, times, gt) exactly as the recorder writes them
        _write_run_files(Path(tmp), lap_cfg, lap, town, route, rig, identity(lap_cfg, 0, town))
        text_bytes = folder_bytes(Path(tmp))
    lap_bytes = per_frame * lap_frames + text_bytes
    print(
        f"disk: measured {run_bytes / 1e6:.2f} MB for {n} frames ({per_frame / 1e3:.0f} kB a "
        f"stereo frame); EXTRAPOLATED linearly to the {lap_frames}-frame lap: "
        f"{lap_bytes / 1e9:.2f} GB (images {per_frame * lap_frames / 1e9:.2f} GB + text "
        f"{text_bytes / 1e6:.1f} MB)"
    )
    for level, v in levels.items():
        print(
            f"  at png level {level}: ~{2 * v['bytes_per_image'] * lap_frames / 1e9:.2f} GB of "
            "images a lap"
        )
    hours = lap_frames / (n / record_s) / 3600
    print(f"a whole lap at the measured rate would take {hours:.1f} h")
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "size": args.size,
                    "frames": n,
                    "record_s": record_s,
                    "render_s": render_s,
                    "frames_per_s": n / record_s,
                    "renderer_init_s": init_s[0],
                    "plan_lap_s": plan_s,
                    "lap_frames": lap_frames,
                    "bytes_per_frame": per_frame,
                    "lap_bytes_extrapolated": lap_bytes,
                    "png_levels": levels,
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
