"""Benchmark of the renderer on town1 (CPU, Mesa llvmpipe through EGL).

Prints frames/s of 128x128 cameras (batches B = 1, 8, 32; B = 32 with and without a glFlush per
group of cameras), stereo pairs/s at 512x512
(CloudyNoon and HardRainNoon, one pair per call and 4 pairs per call), Open3D ray casting on the
same triangles (rays/s and the pairs/s it implies before any shading, and the GL/Open3D ratio),
the cost of anisotropic filtering, the effect of LP_NUM_THREADS (child processes), and the peak
resident memory. The machine is shared: the load average is printed with the numbers.

    python -m eval.bench_render [--town town1] [--seconds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np

from eval import REPO


def _poses(town, rig, n: int, offset: float = 0.0) -> np.ndarray:
    """(n, 4, 4) world_from_cam of the left camera at n positions spread along the route."""
    from slamsteer.geometry import world_from_vehicle

    route = town.route()
    s = (offset + np.linspace(0.0, route.length, n, endpoint=False)) % route.length
    x, y, yaw = route.pose_at(s)
    return np.stack(
        [
            rig.world_from_left(world_from_vehicle(float(a), float(b), float(c)))
            for a, b, c in zip(x, y, yaw)
        ]
    )


#: items per CPU-second of the last :func:`_rate` (all threads of this process: llvmpipe's
#: rasteriser threads and the main thread); less sensitive to other jobs than wall time.
LAST_CPU_RATE = [0.0]


def _cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _rate(fn, seconds: float, per_call: int, min_calls: int = 3) -> float:
    """Calls ``fn(i)`` for about ``seconds`` (after one warm-up call); items per wall second."""
    fn(0)
    n, t0, c0 = 0, time.perf_counter(), _cpu()
    while True:
        fn(n + 1)
        n += 1
        dt = time.perf_counter() - t0
        if dt >= seconds and n >= min_calls:
            LAST_CPU_RATE[0] = n * per_call / max(_cpu() - c0, 1e-9)
            return n * per_call / dt


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench_mono(renderer, poses: np.ndarray, weather: str, batch: int, seconds: float) -> float:
    def step(i: int) -> None:
        k = (i * batch) % (len(poses) - batch)
        renderer.render(poses[k : k + batch], weather, seed=0, frame=i)

    return _rate(step, seconds, batch)


def bench_stereo(renderer, rig, town, weather: str, pairs: int, seconds: float) -> float:
    from slamsteer.geometry import world_from_vehicle

    route = town.route()
    s = np.linspace(0.0, route.length, 64, endpoint=False)
    x, y, yaw = route.pose_at(s)
    wfv = [world_from_vehicle(float(a), float(b), float(c)) for a, b, c in zip(x, y, yaw)]
    if pairs == 1:

        def step(i: int) -> None:
            renderer.render_stereo(rig, wfv[i % len(wfv)], weather, seed=0, frame=i)
    else:

        def step(i: int) -> None:
            k = (i * pairs) % (len(wfv) - pairs)
            poses = np.concatenate(
                [[rig.world_from_left(w), rig.world_from_right(w)] for w in wfv[k : k + pairs]]
            )
            renderer.render(
                poses,
                weather,
                seed=0,
                frame=i,
                K=rig.K,
                width=rig.width,
                height=rig.height,
                eye=np.tile([0, 1], pairs),
            )

    return _rate(step, seconds, pairs)


def bench_open3d(scene, rig, poses: np.ndarray, seconds: float) -> float:
    """Rays/s of Open3D's RaycastingScene (Embree) on the same triangles as the GL path."""
    import open3d as o3d

    from slamsteer.sim.render import _vertex_data

    verts, _ = _vertex_data(scene)
    positions = np.ascontiguousarray(verts[:, :3], np.float32)
    tris = np.arange(len(positions), dtype=np.uint32).reshape(-1, 3)
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(positions), o3d.core.Tensor(tris))
    W, H = rig.width, rig.height
    K = rig.K
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d_cam = d_cam.reshape(-1, 3)

    def step(i: int) -> None:
        pose = poses[i % len(poses)]
        d = d_cam @ pose[:3, :3].T
        rays = np.concatenate([np.broadcast_to(pose[:3, 3], d.shape), d], axis=1)
        rc.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))

    return _rate(step, seconds, W * H)


def child_threads(town_name: str, seconds: float) -> None:
    """Run in a child with LP_NUM_THREADS set: print 128x128 B=8 frames/s as JSON."""
    from slamsteer.camera import StereoRig
    from slamsteer.sim.render import Renderer
    from slamsteer.sim.town import load_town

    town = load_town(town_name)
    rig = StereoRig(width=128, height=128)
    poses = _poses(town, rig, 64)
    with Renderer(town.scene(), 128, 128, rig.K) as r:
        fps8 = bench_mono(r, poses, "CloudyNoon", 8, seconds)
    rig512 = StereoRig()
    with Renderer(town.scene(), 512, 512, rig512.K) as r:
        pairs = bench_stereo(r, rig512, town, "CloudyNoon", 1, seconds)
    print(json.dumps({"fps128_b8": fps8, "pairs512": pairs}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--town", default="town1")
    ap.add_argument("--seconds", type=float, default=3.0, help="time per measurement")
    ap.add_argument("--no-threads", action="store_true", help="skip the LP_NUM_THREADS sweep")
    ap.add_argument("--child-threads", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child_threads:
        child_threads(args.town, args.seconds)
        return

    from slamsteer.camera import StereoRig
    from slamsteer.sim.render import Renderer
    from slamsteer.sim.town import load_town

    print(
        f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores "
        f"(shared machine: other jobs run at the same time)"
    )
    t0 = time.perf_counter()
    town = load_town(args.town)
    scene = town.scene()
    print(
        f"town {town.name}: {scene.mesh.n_triangles} mesh triangles + 4 ground triangles, "
        f"ground raster {scene.ground.material.shape[1]}x{scene.ground.material.shape[0]} "
        f"at {scene.ground.resolution} m ({time.perf_counter() - t0:.1f} s to load)"
    )
    rss_scene = _rss_mb()

    rig128 = StereoRig(width=128, height=128)
    poses128 = _poses(town, rig128, 96)
    t0 = time.perf_counter()
    r128 = Renderer(scene, 128, 128, rig128.K)
    print(f"renderer init {time.perf_counter() - t0:.1f} s")
    results: dict[str, float] = {}
    for weather in ("CloudyNoon", "HardRainNoon"):
        for B in (1, 8, 32):
            fps = bench_mono(r128, poses128, weather, B, args.seconds)
            results[f"fps128_{weather}_B{B}"] = fps
            print(
                f"128x128 {weather:12s} B={B:2d}: {fps:7.1f} frames/s "
                f"({LAST_CPU_RATE[0]:6.1f} per CPU-second)",
                flush=True,
            )
    # glFlush per group of cameras (the default) against one flush at the end of the call
    for flush in (0, r128.flush_pixels):
        r128.flush_pixels = flush
        fps = bench_mono(r128, poses128, "CloudyNoon", 32, args.seconds)
        how = f"a glFlush per {flush} pixels" if flush else "one flush per call"
        print(
            f"128x128 CloudyNoon   B=32 {how}: {fps:7.1f} frames/s "
            f"({LAST_CPU_RATE[0]:6.1f} per CPU-second)",
            flush=True,
        )
    r128.close()

    rig = StereoRig()
    r512 = Renderer(scene, rig.width, rig.height, rig.K)
    for weather in ("CloudyNoon", "HardRainNoon"):
        for pairs in (1, 4):
            pps = bench_stereo(r512, rig, town, weather, pairs, args.seconds)
            results[f"pairs512_{weather}_{pairs}"] = pps
            results[f"pairs512cpu_{weather}_{pairs}"] = LAST_CPU_RATE[0]
            print(
                f"512x512 stereo {weather:12s} {pairs} pair(s)/call: {pps:6.1f} pairs/s "
                f"({LAST_CPU_RATE[0]:5.1f} per CPU-second)",
                flush=True,
            )
    r512.close()
    rss_render = _rss_mb()
    # anisotropic filtering, at 128x128 (at 512x512 one pair takes minutes)
    small = StereoRig(width=128, height=128)
    rates = {}
    for aniso in (1.0, 16.0):
        with Renderer(scene, 128, 128, small.K, anisotropy=aniso) as r_a:
            rates[aniso] = (bench_stereo(r_a, small, town, "CloudyNoon", 1, 1.0), LAST_CPU_RATE[0])
    print(
        f"128x128 stereo CloudyNoon: trilinear {rates[1.0][0]:.1f} pairs/s, with 16x "
        f"anisotropic filtering {rates[16.0][0]:.2f} pairs/s (per CPU-second "
        f"{rates[1.0][1]:.1f} vs {rates[16.0][1]:.2f}: {rates[1.0][1] / rates[16.0][1]:.0f}x "
        f"the cost; off by default)",
        flush=True,
    )

    poses512 = _poses(town, rig, 16)
    rays = bench_open3d(scene, rig, poses512, args.seconds)
    rays_cpu = LAST_CPU_RATE[0]
    o3d_pairs = rays / (2 * rig.width * rig.height)
    gl_pairs = results["pairs512_CloudyNoon_1"]
    print(
        f"Open3D RaycastingScene on the same triangles: {rays / 1e6:.2f} M rays/s "
        f"= {o3d_pairs:.1f} stereo pairs/s at 512x512 before any shading; "
        f"GL (shaded, CloudyNoon, 1 pair/call) / Open3D = {gl_pairs / o3d_pairs:.1f}x "
        f"(per CPU-second: {rays_cpu / 1e6:.2f} M rays = "
        f"{rays_cpu / (2 * rig.width * rig.height):.1f} pairs, GL/Open3D "
        f"{results['pairs512cpu_CloudyNoon_1'] / (rays_cpu / (2 * rig.width * rig.height)):.1f}x)",
        flush=True,
    )

    if not args.no_threads:
        for threads in (1, 2, 4):
            env = dict(os.environ, LP_NUM_THREADS=str(threads))
            out = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "eval.bench_render",
                    "--child-threads",
                    "--town",
                    args.town,
                    "--seconds",
                    str(args.seconds),
                ],
                env=env,
                cwd=REPO,
                capture_output=True,
                text=True,
                check=True,
            )
            res = json.loads(out.stdout.strip().splitlines()[-1])
            print(
                f"LP_NUM_THREADS={threads}: 128x128 CloudyNoon B=8 {res['fps128_b8']:.1f} "
                f"frames/s, 512x512 CloudyNoon stereo {res['pairs512']:.1f} pairs/s",
                flush=True,
            )

    print(
        f"peak RSS: {_rss_mb():.0f} MB (after loading the town {rss_scene:.0f} MB, "
        f"after GL rendering {rss_render:.0f} MB, Open3D included in the total)"
    )
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
