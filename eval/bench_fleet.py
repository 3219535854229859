"""Benchmark of the fleet path (:mod:`slamsteer.fleet`): relocalization runs per hour into a
fixed base map with 1 and 2 Ray workers, peak memory per worker and of the driver, the driver's
memory at 10 and 50 runs, and the extrapolation to 1,000 runs of 1 km.

    python -m eval.bench_fleet --map /tmp/lap3/map \\
        --src /tmp/lap3/runs/run_001 /tmp/lap3/runs/run_002 --out /tmp/fleet/bench \\
        [--frames 40] [--runs 4] [--repeats 2] [--workers 1 2] \\
        [--driver-runs 10 50] [--driver-frames 15] [--driver-map MAP] [--driver-src RUN ...]
        [--driver-code CHECKOUT] [--merge-laps 1 4] [--reference-runs 10 50] [--json out.json]

`--pin on` binds every thread of each worker to cores 0 .. W-1 after the warm-up (a free worker
also runs Ray's threads on a second core: 1.2 cores for "one" worker on an idle machine).

Runs: excerpts of the source runs (``--frames`` consecutive frames from spread-out offsets),
written as new run folders under ``OUT/runs`` whose images are symlinks to the source PNGs (the
map refuses a folder it already holds, so the copies have new names). Each measurement starts a
local Ray cluster of W CPUs (``local:W``); one warm-up task per worker loads the base map's index
(once per worker, timed apart); then ``--runs`` relocalization tasks are timed from submission
to the last result (the driver's merge and map write are timed in the driver phase). A task is
one thread here (``feature_workers`` 1, ``cv2.setNumThreads(1)``) so that a worker is a core.

Driver phase: ``relocalize_fleet`` of N runs into a copy of the map (``--driver-map``, default
``--map``; runs cut from ``--driver-src``) in a subprocess, 2 workers; its peak RSS
(``ru_maxrss`` of the driver process alone: the workers are other processes) and its merge +
write time. These short runs use ``min_relocalized`` 5 so that each is merged.
``--driver-code``: the checkout whose ``slamsteer`` that subprocess imports (before/after).
Merge phase (``--merge-laps``): the driver's merge alone with N whole 1-km laps added (copies
of a lap of ``--map`` as relocalized parts, :func:`merge_laps`), peak RSS and CPU seconds; the
merged map hard-links ``--map``'s run files, so give it a copy of a map that must stay untouched.
Reference phase (``--reference-runs``): the reference choice, the one driver step that needs
every run, on N lap-long trajectories (the map's runs' poses shifted sideways): its memory and
time, and in the same process the rule as written (every pair) on the same trajectories: its
time, the ratio, and whether both chose the same run (``--reference-exhaustive-max N`` skips the
every-pair rule above N runs). Extrapolated to 1,000 runs: memory linearly, time by the power
law through the last two measured points (exponent stated) and quadratically from the largest.

Wall clock on a shared machine: every figure comes with the load average before and after it.
Each task also reports its CPU seconds, so that ``cores_obtained`` (CPU seconds of the measured
tasks / wall) says how much of the machine the workers got, and
``runs_per_hour_if_each_worker_had_a_core`` (3600 W / CPU seconds per run) is the throughput of
W workers that each own a core: a projection from CPU time, not a measurement of wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, MB (Linux ru_maxrss is in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def one_thread_task(map_dir: str, run: str, part: str, config) -> dict:
    """:func:`slamsteer.fleet.tasks.relocalize_task` on one OpenCV thread, plus the CPU seconds
    it took (user + system, all threads of the worker) and the worker's peak RSS."""
    import cv2

    from slamsteer.fleet.tasks import relocalize_task

    cv2.setNumThreads(1)
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    out = relocalize_task(map_dir, run, part, config)
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return {**out, "cpu_s": cpu, "peak_rss_mb": peak_rss_mb()}


def make_excerpt(src: Path, dst: Path, start: int, frames: int) -> Path:
    """Run folder ``dst``: frames ``start`` .. ``start + frames - 1`` of run ``src`` renumbered
    from 0 (images as symlinks; calib, times, meta and gt sliced)."""
    if (dst / "meta.json").is_file():
        return dst
    tmp = dst.with_name(dst.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    for side in ("image_2", "image_3"):
        (tmp / side).mkdir(parents=True)
        for k in range(frames):
            (tmp / side / f"{k:06d}.png").symlink_to(src / side / f"{start + k:06d}.png")
    shutil.copy(src / "calib.txt", tmp / "calib.txt")
    times = (src / "times.txt").read_text().splitlines()[start : start + frames]
    (tmp / "times.txt").write_text("\n".join(times) + "\n")
    (tmp / "gt").mkdir()
    poses = (src / "gt" / "poses.txt").read_text().splitlines()[start : start + frames]
    (tmp / "gt" / "poses.txt").write_text("\n".join(poses) + "\n")
    meta = json.loads((src / "meta.json").read_text())
    meta.update(frames=frames, excerpt_of=str(src), excerpt_start=start)
    (tmp / "meta.json").write_text(json.dumps(meta))
    os.replace(tmp, dst)
    return dst


def excerpts(srcs: list[Path], out: Path, count: int, frames: int, tag: str) -> list[Path]:
    """``count`` excerpts of ``frames`` frames, alternating the sources, offsets spread along
    each run (a different stretch of the lap each)."""
    n = min(len(list((s / "image_2").glob("*.png"))) for s in srcs)
    starts = np.linspace(0, n - frames - 1, count).astype(int)
    return [
        make_excerpt(srcs[k % len(srcs)], out / f"{tag}_{k:03d}", int(s), frames)
        for k, s in enumerate(starts)
    ]


def bench_config(map_dir: Path, min_relocalized: int | None = None):
    from slamsteer.mapping.config import MapConfig

    cfg = MapConfig.load(map_dir / "config.yaml")
    data = cfg.model_dump()
    data["relocalize"]["feature_workers"] = 1
    if min_relocalized is not None:
        data["multisession"]["min_relocalized"] = min_relocalized
    return MapConfig.from_dict(data, source="bench_fleet")


def pin_workers(pids: list[int], cores: set[int]) -> int:
    """Bind every thread of each worker process ``pids`` to the CPU set ``cores`` (Linux
    ``sched_setaffinity`` per thread id under ``/proc/PID/task``); the number of threads bound.
    A task's CPU seconds count all of its worker's threads (Ray's own among them), so without
    this one worker on an idle 2-core machine obtains about 1.2 cores, not one."""
    bound = 0
    for pid in pids:
        for task in Path(f"/proc/{pid}/task").iterdir():
            try:
                os.sched_setaffinity(int(task.name), cores)
                bound += 1
            except (ProcessLookupError, PermissionError):
                pass  # a thread that ended meanwhile
    return bound


def throughput(
    map_dir: Path,
    runs: list[Path],
    warm: list[Path],
    workers: int,
    staging: Path,
    pin: bool = False,
):
    """One measurement: warm-up (one task per worker), then ``runs`` timed; dict of figures.
    ``pin``: after the warm-up, bind the workers' threads to cores ``0 .. workers-1`` so that W
    workers get W cores at most (:func:`pin_workers`)."""
    from slamsteer.fleet import RayExecutor

    cfg = bench_config(map_dir)
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    before = load()
    t0 = time.perf_counter()
    ex = RayExecutor(f"local:{workers}")
    t_start = time.perf_counter() - t0
    try:

        def calls(rs, tag):
            return [
                (str(map_dir), str(r), str(staging / f"{tag}{i}"), cfg) for i, r in enumerate(rs)
            ]

        t0 = time.perf_counter()
        w = ex.map(one_thread_task, calls(warm[:workers], "w"), [str(r) for r in warm])
        t_warm = time.perf_counter() - t0
        pinned = 0
        if pin:
            pids = sorted({o.value["pid"] for o in w if o.ok})
            pinned = pin_workers(pids, set(range(workers)))
        t0 = time.perf_counter()
        out = ex.map(one_thread_task, calls(runs, "m"), [str(r) for r in runs])
        wall = time.perf_counter() - t0
    finally:
        ex.close()
    after = load()
    bad = [o.error for o in w + out if not o.ok]
    if bad:
        raise RuntimeError(f"tasks failed: {bad}")
    frames = sum(o.value["frames"] for o in out)
    return {
        "workers": workers,
        "runs": len(runs),
        "frames": frames,
        "relocalized": sum(o.value["relocalized"] for o in out),
        "ray_start_s": round(t_start, 2),
        "warmup_s": round(t_warm, 2),
        "warmup_index_loads": sum(o.value["index_loaded"] for o in w),
        "index_loads_in_measured_tasks": sum(o.value["index_loaded"] for o in out),
        "wall_s": round(wall, 2),
        "runs_per_hour": round(len(runs) / wall * 3600, 1),
        "frames_per_s": round(frames / wall, 3),
        "task_s": [round(o.value["seconds"], 2) for o in out],
        "task_cpu_s": [round(o.value["cpu_s"], 2) for o in out],
        "cores_obtained": round(sum(o.value["cpu_s"] for o in out) / wall, 2),
        "runs_per_hour_if_each_worker_had_a_core": round(
            3600 * workers / np.mean([o.value["cpu_s"] for o in out]), 1
        ),
        "worker_pids": sorted({o.value["pid"] for o in w + out}),
        "worker_cpu_s": per_worker_cpu(out),
        "worker_cpu_share": {pid: round(cpu / wall, 3) for pid, cpu in per_worker_cpu(out).items()},
        "worker_peak_rss_mb": round(max(o.value["peak_rss_mb"] for o in w + out), 1),
        "pinned_threads": pinned,
        "load_before": before,
        "load_after": after,
    }


def per_worker_cpu(outcomes) -> dict[str, float]:
    """CPU seconds of the measured tasks by worker process (pid as a string)."""
    cpu: dict[str, float] = {}
    for o in outcomes:
        pid = str(o.value["pid"])
        cpu[pid] = round(cpu.get(pid, 0.0) + o.value["cpu_s"], 2)
    return cpu


def driver(map_dir: Path, runs: list[str], out: Path) -> dict:
    """The driver phase in this process (run as a subprocess by :func:`main`)."""
    from slamsteer.fleet import RayExecutor, relocalize_fleet

    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(map_dir, out)
    cfg = bench_config(out, min_relocalized=5)
    rss_start = peak_rss_mb()
    before = load()
    with RayExecutor("local:2") as ex:
        t0 = time.perf_counter()
        additions = relocalize_fleet(out, runs, cfg, ex)
        wall = time.perf_counter() - t0
    tasks_s = sum(a.seconds for a in additions)
    size = sum(p.stat().st_size for p in (out / "runs").rglob("*") if p.is_file())
    return {
        "runs": len(runs),
        "merged": sum(a.relocalized for a in additions),
        "driver_peak_rss_mb": round(peak_rss_mb(), 1),
        "driver_rss_before_merge_mb": round(rss_start, 1),
        "code": str(Path(__import__("slamsteer").__file__).parent.parent),
        "map": str(map_dir),
        "wall_s": round(wall, 2),
        "sum_task_s": round(tasks_s, 2),
        "map_runs_bytes": size,
        "load_before": before,
        "load_after": load(),
    }


def phase(argv: list[str], env: dict | None = None) -> dict:
    """Run this script by path in a subprocess (its ``slamsteer`` is ``env``'s PYTHONPATH's,
    its peak RSS its own) and return the JSON of its last stdout line."""
    done = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), *argv],
        capture_output=True,
        text=True,
        env=env,
    )
    if done.returncode != 0:
        raise RuntimeError(done.stderr[-2000:])
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", type=Path, default=Path("/tmp/lap3/map"))
    ap.add_argument("--src", type=Path, nargs="+", default=None)
    ap.add_argument("--out", type=Path, default=Path("/tmp/fleet/bench"))
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument(
        "--pin",
        nargs="+",
        choices=["off", "on"],
        default=["off", "on"],
        help="measure with the workers free (off) and/or bound to W cores (on)",
    )
    ap.add_argument("--driver-runs", type=int, nargs="*", default=[10, 50])
    ap.add_argument("--driver-frames", type=int, default=15)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument(
        "--extrapolate-from",
        type=Path,
        nargs="+",
        default=None,
        help="only the extrapolation, from the throughput and driver figures of these --json files",
    )
    ap.add_argument("--driver-map", type=Path, default=None, help="base map of the driver phase")
    ap.add_argument("--driver-src", type=Path, nargs="+", default=None, help="its run sources")
    ap.add_argument(
        "--driver-code",
        type=Path,
        default=None,
        help="a checkout whose slamsteer the driver phase imports (before/after comparisons)",
    )
    ap.add_argument(
        "--reference-runs",
        type=int,
        nargs="*",
        default=[],
        help="also measure the reference choice (the one step that needs every run) on this "
        "many lap-long trajectories",
    )
    ap.add_argument(
        "--merge-laps",
        type=int,
        nargs="*",
        default=[],
        help="also measure the driver's merge alone with this many whole laps added (copies of "
        "a lap of --map under new names; --driver-code picks the code)",
    )
    ap.add_argument("--driver-only", nargs="+", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--merge-only", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument(
        "--reference-exhaustive-max",
        type=int,
        default=10**6,
        help="compare with every pair (the rule as written, same process) up to this many runs",
    )
    ap.add_argument("--reference-only", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.extrapolate_from:
        merged: dict = {"throughput": [], "driver": [], "merge": [], "reference": []}
        for f in args.extrapolate_from:
            data = json.loads(f.read_text())
            for key in merged:
                merged[key] += data.get(key, [])
        src = (args.src or [Path("/tmp/lap3/runs/run_001")])[0]
        print(json.dumps(extrapolate(merged, src, args), indent=1))
        return
    if args.merge_only:  # subprocess of the merge phase
        print(json.dumps(merge_laps(args.map, args.merge_only, args.out / "merge")))
        return
    if args.reference_only:  # subprocess of the reference phase
        exhaustive = args.reference_only <= args.reference_exhaustive_max
        print(json.dumps(reference_cost(args.map, args.reference_only, exhaustive)))
        return
    if args.driver_only:  # subprocess of the driver phase
        print(json.dumps(driver(args.map, args.driver_only[1:], Path(args.driver_only[0]))))
        return
    srcs = args.src or [Path("/tmp/lap3/runs/run_001"), Path("/tmp/lap3/runs/run_002")]
    results: dict = {"args": {k: str(v) for k, v in vars(args).items()}, "throughput": []}
    runs = excerpts(srcs, args.out / "runs", args.runs, args.frames, f"x{args.frames}")
    warm = excerpts(srcs[::-1], args.out / "runs", 2, args.frames, f"w{args.frames}")
    for rep in range(args.repeats):
        for pin in args.pin:
            for w in args.workers:
                r = throughput(args.map, runs, warm, w, args.out / "staging", pin == "on")
                r.update(repeat=rep, pin=pin)
                results["throughput"].append(r)
                print(json.dumps(r), flush=True)
    for pin in args.pin:
        by_w = {
            w: [
                r["runs_per_hour"]
                for r in results["throughput"]
                if r["workers"] == w and r["pin"] == pin
            ]
            for w in args.workers
        }
        if 1 in by_w and 2 in by_w:
            ratios = [round(b / a, 3) for a, b in zip(by_w[1], by_w[2])]
            results[f"ratio_2_over_1_pin_{pin}"] = ratios
            print(f"2 workers / 1 worker, pin {pin}: {ratios} (each pair measured back to back)")
    results["driver"] = []
    n_max = max(args.driver_runs, default=0)
    dsrcs = args.driver_src or srcs
    dmap = args.driver_map or args.map
    tag = f"d{args.driver_frames}" + ("" if dsrcs == srcs else f"_{dsrcs[0].name}")
    druns = excerpts(dsrcs, args.out / "runs", n_max, args.driver_frames, tag)
    env = dict(os.environ)
    if args.driver_code:
        env["PYTHONPATH"] = str(args.driver_code)
    for n in args.driver_runs:
        d = phase(
            ["--map", str(dmap), "--driver-only", str(args.out / f"driver_map_{n}")]
            + [str(r) for r in druns[:n]],
            env,
        )
        shutil.rmtree(args.out / f"driver_map_{n}", ignore_errors=True)
        results["driver"].append(d)
        print(json.dumps(d), flush=True)
    results["merge"] = []
    for n in args.merge_laps:
        r = phase(["--map", str(args.map), "--out", str(args.out), "--merge-only", str(n)], env)
        shutil.rmtree(args.out / "merge" / f"merged_{n}", ignore_errors=True)
        results["merge"].append(r)
        print(json.dumps(r), flush=True)
    results["reference"] = []
    for n in args.reference_runs:
        r = phase(
            ["--map", str(args.map), "--reference-only", str(n)]
            + ["--reference-exhaustive-max", str(args.reference_exhaustive_max)]
        )
        results["reference"].append(r)
        print(json.dumps(r), flush=True)
        sc = r.get("screen")
        if sc:
            print(
                f"reference, {n} runs: closest-point queries {sc['query_rows']:,} "
                f"({sc['query_rows'] / sc['query_rows_every_pair']:.3f} of every pair's "
                f"{sc['query_rows_every_pair']:,}); {sc['exact_runs']} runs compared exactly, "
                f"{sc['fine_runs']} screened finely",
                flush=True,
            )
        if "exhaustive" in r:
            e = r["exhaustive"]
            print(
                f"reference, {n} runs: {r['wall_s']} s screened (load {r['load_before']}), "
                f"{e['wall_s']} s every pair (load {e['load_before']}): {e['speedup']}x; "
                f"same reference: {e['same_reference']} ({r['reference']}); exact rows bitwise "
                f"equal: {e['exact_rows_bitwise_equal']}",
                flush=True,
            )
    results["extrapolation"] = extrapolate(results, srcs[0], args)
    print(json.dumps(results["extrapolation"], indent=1))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


def lap_part_source(map_dir: Path, folder: Path) -> Path:
    """``folder``: a relocalization part (``run/``, ``graph.txt``) of a whole lap: the files of
    the map's second run (a 1-km lap in /tmp/lap3) and a multi-session graph of its size (a
    chain of its frames, a prior every 10 frames), for :func:`merge_laps`."""
    import gtsam

    from slamsteer.io.poses import read_kitti_poses
    from slamsteer.mapping.config import MapConfig

    if (folder / "graph.txt").is_file():
        return folder
    entries = json.loads((map_dir / "map.json").read_text())["runs"]
    tmp = folder.with_name(folder.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(map_dir / "runs" / entries[min(1, len(entries) - 1)]["name"], tmp / "run")
    poses = read_kitti_poses(tmp / "run" / "poses_kitti.txt")
    key = MapConfig.load(map_dir / "config.yaml").multisession.key_char
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.full(6, 0.05))
    graph = gtsam.NonlinearFactorGraph()
    for i in range(len(poses) - 1):
        rel = gtsam.Pose3(np.linalg.inv(poses[i]) @ poses[i + 1])
        graph.add(
            gtsam.BetweenFactorPose3(gtsam.symbol(key, i), gtsam.symbol(key, i + 1), rel, noise)
        )
    for i in range(0, len(poses), 10):
        graph.add(gtsam.PriorFactorPose3(gtsam.symbol(key, i), gtsam.Pose3(poses[i]), noise))
    (tmp / "graph.txt").write_text(graph.serialize())
    os.replace(tmp, folder)
    return folder


def merge_laps(map_dir: Path, n: int, work: Path) -> dict:
    """The driver's merge alone, at 1-km scale: ``n`` copies of a whole lap (hard links to
    :func:`lap_part_source`) as relocalized parts merged into ``map_dir`` (written to
    ``work/merged_<n>``) by the fleet driver of this process's slamsteer: the streamed
    merge when it has one (:mod:`slamsteer.fleet.merge`), the in-memory one (``merge_parts`` +
    ``finish_map_update``) otherwise. Peak RSS, CPU seconds and wall of the merge."""
    from slamsteer.fleet import pipeline
    from slamsteer.fleet.executor import Outcome
    from slamsteer.mapping.config import MapConfig

    src = lap_part_source(map_dir, work / "lap_part")
    staging = work / f"staging_{n}"
    shutil.rmtree(staging, ignore_errors=True)
    runs, parts = [], []
    for k in range(n):
        run, part = work / "runs" / f"lap_{k:03d}", staging / f"{k:05d}"
        run.mkdir(parents=True, exist_ok=True)
        (part / "run").mkdir(parents=True)
        for f in (src / "run").iterdir():
            os.link(f, part / "run" / f.name)
        os.link(src / "graph.txt", part / "graph.txt")
        frames = len(np.load(part / "run" / "frames.npz")["timestamps"])
        info = {"path": str(run.resolve()), "layout": "", "frames": frames, "seconds": 1.0}
        info.update(relocalized=True, report={"relocalized_frames": frames})
        (part / "part.json").write_text(json.dumps(info))
        runs.append(run)
        parts.append(part)
    outcomes = [Outcome(str(r), True, {}) for r in runs]
    out = work / f"merged_{n}"
    shutil.rmtree(out, ignore_errors=True)
    config = MapConfig.load(map_dir / "config.yaml")
    streamed = hasattr(pipeline, "plan_parts")
    before, load0 = peak_rss_mb(), load()
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    if streamed:
        from slamsteer.fleet.merge import write_merged_map

        m, entries, _ = pipeline._open_manifest(map_dir, config)
        taken = [e["name"] for e in entries]
        additions, added = pipeline.plan_parts(taken, runs, outcomes, parts)
        write_merged_map(m, out, map_dir, entries, added, additions, config, reread_graph=True)
    else:
        from slamsteer.mapping.build import finish_map_update, open_map_for_update

        m, _ = open_map_for_update(map_dir, config)
        key = config.multisession.key_char
        finish_map_update(m, out, config, pipeline.merge_parts(m, runs, outcomes, parts, key))
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    shutil.rmtree(staging, ignore_errors=True)
    return {
        "laps_added": n,
        "map_runs": len(json.loads((out / "map.json").read_text())["runs"]),
        "streamed": streamed,
        "code": str(Path(__import__("slamsteer").__file__).parent.parent),
        "rss_before_mb": round(before, 1),
        "peak_rss_mb": round(peak_rss_mb(), 1),
        "cpu_s": round(r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime, 1),
        "wall_s": round(wall, 1),
        "map_bytes": sum(p.stat().st_size for p in out.rglob("*") if p.is_file()),
        "load_before": load0,
        "load_after": load(),
    }


def reference_cost(map_dir: Path, n: int, exhaustive: bool = True) -> dict:
    """Peak memory and time of the reference choice (:func:`slamsteer.mapping.build.
    reference_choice`, screened here above 8 runs) over ``n`` lap-long trajectories: the map's runs'
    poses, shifted 5 cm sideways per copy (map x axis), so every run lies alongside the others;
    then, in the same process on the same trajectories, the rule as written (every pair:
    :func:`slamsteer.mapping.reference.choose_reference_exhaustive`), its time, its choice and
    whether the rows the screen computed exactly equal its rows to the last bit. The peak RSS
    is taken before the exhaustive rule runs (``ru_maxrss`` only grows)."""
    from slamsteer.io.poses import read_kitti_poses
    from slamsteer.mapping.build import reference_choice
    from slamsteer.mapping.reference import choose_reference_exhaustive

    names = [e["name"] for e in json.loads((map_dir / "map.json").read_text())["runs"]]
    laps = [read_kitti_poses(map_dir / "runs" / name / "poses_kitti.txt") for name in names]
    usable = {}
    for k in range(n):
        poses = laps[k % len(laps)].copy()
        poses[:, 0, 3] += 0.05 * (k - n / 2)
        usable[f"run_{k:04d}"] = poses
    frames = sum(len(p) for p in usable.values())
    before = peak_rss_mb()
    load0 = load()
    t0 = time.perf_counter()
    # the screen from 9 runs up (the library screens only above EXHAUSTIVE_MAX_RUNS, 64)
    name, choice = reference_choice(usable, "run_0000", exhaustive_max_runs=8)
    wall = time.perf_counter() - t0
    out = {
        "runs": n,
        "frames": frames,
        "poses_mb": round(frames * 128 / 2**20, 1),
        "rss_before_mb": round(before, 1),
        "peak_rss_mb": round(peak_rss_mb(), 1),
        "wall_s": round(wall, 2),
        "reference": name,
        "load_before": load0,
        "load_after": load(),
    }
    table = choice["table"]
    if "screen" in table:
        sc = table["screen"]
        out["screen"] = {
            "exact_runs": len(sc["exact_runs"]),
            "exact_pairs": sc["exact_pairs"],
            "pairs": n * (n - 1),
            "sample_frames": sc["sample_frames"],
            "fine_runs": len(sc["fine_runs"]),
            "query_rows": sc["query_rows"],
            "query_rows_every_pair": sc["query_rows_every_pair"],
            "pair_error_bound_m": sc["pair_error_bound_m"],
            "largest_pair_error_seen_m": sc["largest_pair_error_seen_m"],
            "largest_pair_error_beyond_indicator_m": sc["largest_pair_error_beyond_indicator_m"],
            "fallback_to_every_pair": sc["fallback_to_every_pair"],
        }
    if exhaustive:
        load1 = load()
        t0 = time.perf_counter()
        old, old_table = choose_reference_exhaustive(usable)
        old_wall = time.perf_counter() - t0
        rows = table["mean_lateral_m"]
        out["exhaustive"] = {
            "wall_s": round(old_wall, 2),
            "reference": old,
            "same_reference": old == name,
            "exact_rows_bitwise_equal": all(
                rows[a] == old_table["mean_lateral_m"][a]
                and table["sum_m"][a] == old_table["sum_m"][a]
                for a in rows
            ),
            "speedup": round(old_wall / wall, 2),
            "load_before": load1,
            "load_after": load(),
        }
    return out


def power_fit(points: list[tuple[int, float]], at: int) -> dict:
    """``wall = c * runs ** k`` through the last two measured (runs, seconds) points, and its
    value at ``at`` runs; the exponent is stated, not assumed."""
    (n0, t0), (n1, t1) = points[-2], points[-1]
    k = float(np.log(t1 / t0) / np.log(n1 / n0))
    return {
        "fitted_from": {n0: t0, n1: t1},
        "exponent": round(k, 3),
        f"seconds_at_{at}": round(t1 * (at / n1) ** k, 1),
        f"seconds_at_{at}_if_quadratic_from_{n1}": round(t1 * (at / n1) ** 2, 1),
    }


def extrapolate(results: dict, src: Path, args) -> dict:
    """1,000 runs of 1 km from the measured figures; the assumptions are in the returned dict."""
    vehicle = (src / "gt" / "vehicle.csv").read_text().splitlines()
    last = vehicle[-1].split(",")
    metres = float(last[-1]) - float(vehicle[1].split(",")[-1])
    frames_per_km = (len(vehicle) - 1) / metres * 1000
    one = [r for r in results["throughput"] if r["workers"] == 1]
    fps_worker = max(r["frames_per_s"] for r in one) if one else None
    out: dict = {
        "frames_per_km": round(frames_per_km),
        "assumptions": [
            f"runs of 1 km at the source run's {len(vehicle) - 1} frames / {metres:.0f} m "
            f"({frames_per_km:.0f} frames per km, 15 fps)",
            "relocalization cost per frame of the measured excerpts holds for whole laps",
            "throughput scales linearly with workers (measured here only at 1 and 2)",
            "the base map's index load is paid once per worker, not per run",
            "the driver streams the merge (slamsteer.fleet.merge): its peak is one run's merge "
            "(the base map's 1-km laps are the largest runs it merges) plus what it keeps of "
            "every run: the usable poses (128 B a frame) and a manifest line, until the "
            "reference choice, whose working memory grows linearly with the runs (measured on "
            "lap-long trajectories at --reference-runs)",
            "the reference choice's time at 1,000 runs: the power law through its last two "
            "measured points (reference_time_fit, exponent stated); the screen costs runs^2 x "
            "sample frames and the exact rows runs x frames each, so the quadratic figure from "
            "the largest measurement is a ceiling while the runs compared exactly stay few",
        ],
    }
    cpu = [r for r in results["throughput"] if "task_cpu_s" in r]
    if cpu:  # CPU seconds per frame: what a worker that owns a core would take
        per_frame = sum(sum(r["task_cpu_s"]) for r in cpu) / sum(r["frames"] for r in cpu)
        out["cpu_s_per_frame"] = round(per_frame, 4)
        out["core_s_per_1km_run"] = round(per_frame * frames_per_km, 1)
        out["core_hours_for_1000_runs"] = round(per_frame * frames_per_km * 1000 / 3600, 1)
        out["hours_on_100_cores"] = round(per_frame * frames_per_km * 1000 / 3600 / 100, 2)
    if fps_worker:
        s_run = frames_per_km / fps_worker
        out["worker_s_per_1km_run"] = round(s_run, 1)
        out["worker_hours_for_1000_runs"] = round(1000 * s_run / 3600, 1)
        out["hours_on_100_workers"] = round(1000 * s_run / 3600 / 100, 2)
    merges = results.get("merge", [])
    if len(merges) >= 2:
        a, b = merges[0], merges[-1]
        per_lap = (b["peak_rss_mb"] - a["peak_rss_mb"]) / (b["laps_added"] - a["laps_added"])
        out["merge_mb_per_added_1km_run"] = round(per_lap, 1)
        out["merge_gb_for_1000_1km_runs"] = round(
            (a["peak_rss_mb"] + per_lap * (1000 - a["laps_added"])) / 1024, 2
        )
    ref = results.get("reference", [])
    ref_mb = None
    if len(ref) >= 2:
        r0, r1 = ref[0], ref[-1]
        grow = [r["peak_rss_mb"] - r["rss_before_mb"] for r in (r0, r1)]
        per_run = (grow[1] - grow[0]) / (r1["runs"] - r0["runs"])
        ref_mb = grow[1] + per_run * (1000 - r1["runs"])
        out["reference_mb_per_1km_run"] = round(per_run, 2)
        out["reference_mb_for_1000_1km_runs"] = round(ref_mb, 1)
        timed = [(r["runs"], r["wall_s"]) for r in ref if r["wall_s"] > 0]
        if len(timed) >= 2:
            out["reference_time_fit"] = power_fit(timed, 1000)
        old = [(r["runs"], r["exhaustive"]["wall_s"]) for r in ref if "exhaustive" in r]
        if len(old) >= 2:
            out["exhaustive_reference_time_fit"] = power_fit(old, 1000)
    d = results.get("driver", [])
    if len(d) >= 2:
        a, b = d[0], d[-1]
        per_run_mb = (b["driver_peak_rss_mb"] - a["driver_peak_rss_mb"]) / (b["runs"] - a["runs"])
        per_frame_mb = per_run_mb / args.driver_frames
        per_frame_bytes = (b["map_runs_bytes"] - a["map_runs_bytes"]) / (
            (b["runs"] - a["runs"]) * args.driver_frames
        )
        out["driver_mb_per_added_frame"] = round(per_frame_mb, 4)
        out["driver_peak_mb_measured"] = {x["runs"]: x["driver_peak_rss_mb"] for x in d}
        out["map_gb_on_disk_for_1000_1km_runs"] = round(
            per_frame_bytes * frames_per_km * 1000 / 1e9, 1
        )
        retained_mb = 1000 * frames_per_km * 128 / 2**20
        out["driver_retained_poses_mb_for_1000_1km_runs"] = round(retained_mb, 1)
        if ref_mb is not None:
            # at the reference choice the driver holds its start, every run's poses and the
            # choice's working memory; before it, one run's merge at a time
            at_reference = b["driver_rss_before_merge_mb"] + retained_mb + ref_mb
            out["driver_gb_for_1000_1km_runs"] = round(
                max(b["driver_peak_rss_mb"], at_reference) / 1024, 2
            )
    return out


if __name__ == "__main__":
    main()
