"""Benchmark of the mapping stage (``slamsteer build-map``), measured on this machine.

1. build-map on the real KITTI excerpt (51 frames, no loop): stage timings, fps, ATE.
2. build-map on a KITTI "revisit" (frames 0..50 then 0..15 again: VO loses track at the jump
   back, loop closures must bring the revisit onto the first pass): loops, ATE VO vs closed.
3. The pose graph alone: a synthetic drive of N keyframes around a loop with M loop closures,
   graph building + graduated LM time.
4. The bag of words alone: vocabulary training and queries.

With ``--map MAP --gt POSES`` only this instead: the saved pose graph of a map's base run (VO
keyframe poses, VO edges, the map's loops) re-optimised without and with road-plane factors,
ATE / t_rel / r_rel of every frame against the ground truth (seconds, not a full build).

Usage: ``python -m eval.bench_map [--kitti PATH] [--json OUT.json] [--quick]``,
``python -m eval.bench_map --map MAP --gt gt/poses.txt``.
Timings are wall-clock seconds on a shared machine (other jobs may run): treat them as noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from eval import KITTI_SEQ1
from slamsteer.analysis import evaluate_map
from slamsteer.geometry import invert, make_pose, rot_z
from slamsteer.mapping.build import build_map
from slamsteer.mapping.config import GroundPlaneConfig, MapConfig, PoseGraphConfig
from slamsteer.mapping.loops import BowDatabase, Vocabulary
from slamsteer.mapping.posegraph import (
    NoiseModels,
    build_graph,
    ground_factors,
    initial_values,
    keyframe_poses,
    optimize,
)
from slamsteer.vo.types import Keyframe, OdometryEdge

DEFAULT_KITTI = KITTI_SEQ1


def make_revisit(kitti: Path, folder: Path, order: list[int]) -> Path:
    """An ``lr`` folder of symlinks to the KITTI frames in ``order`` (GT and times included)."""
    for side in ("image_l", "image_r"):
        (folder / side).mkdir(parents=True)
        for j, i in enumerate(order):
            (folder / side / f"{j:06d}.png").symlink_to(kitti / side / f"{i:06d}.png")
    (folder / "calib.txt").write_text((kitti / "calib.txt").read_text())
    np.savetxt(folder / "poses.txt", np.loadtxt(kitti / "poses.txt")[order])
    np.savetxt(folder / "times.txt", 0.1 * np.arange(len(order)))
    return folder


def bench_build(run: Path, out: Path) -> dict:
    t0 = time.perf_counter()
    report = build_map([run], out, MapConfig(), progress=False)
    wall = time.perf_counter() - t0
    metrics = evaluate_map(out).metrics
    row = {"run": run.name, "wall_s": wall, **report.as_dict()}
    for key in ("vo", "loop_closed"):
        if key in metrics:
            mt = metrics[key]
            row[f"ate_{key}_m"] = mt["ate"]["rmse_m"]
            row[f"t_rel_{key}_pct"] = mt["kitti"]["t_rel_pct"]
            row[f"drift_{key}_m"] = mt["drift"]["trans_m"]
    return row


def synthetic_loop_drive(
    n: int, loops: int, seed: int = 0
) -> tuple[list[Keyframe], list[OdometryEdge]]:
    """N keyframes 1 m apart around a circle, odometry with noise and a yaw bias, and ``loops``
    loop edges between the first and the last lap (two laps)."""
    rng = np.random.default_rng(seed)
    lap = n // 2
    truth = [
        make_pose(
            rot_z(2 * np.pi * i / lap),
            (
                lap / (2 * np.pi) * np.sin(2 * np.pi * i / lap),
                lap / (2 * np.pi) * (1 - np.cos(2 * np.pi * i / lap)),
                0.0,
            ),
        )
        for i in range(n)
    ]
    cov = np.diag([1e-4] * 3 + [1e-3] * 3)
    poses, edges = [truth[0]], []
    for i in range(n - 1):
        rel = invert(truth[i]) @ truth[i + 1]
        noisy = rel @ make_pose(rot_z(rng.normal(0.002, 0.005)), rng.normal(0, 0.02, 3))
        edges.append(OdometryEdge(i, i + 1, noisy, cov))
        poses.append(poses[-1] @ noisy)
    for j in np.linspace(0, lap - 1, loops).astype(int):
        edges.append(
            OdometryEdge(
                int(j), int(j + lap), invert(truth[j]) @ truth[j + lap], np.eye(6), kind="loop"
            )
        )
    kfs = [Keyframe.pose_only(i, p) for i, p in enumerate(poses)]
    return kfs, edges


def bench_graph(n: int, loops: int) -> dict:
    kfs, edges = synthetic_loop_drive(n, loops)
    config = PoseGraphConfig()
    t0 = time.perf_counter()
    graph = build_graph(edges, NoiseModels.from_config(config), prior_keyframe=kfs[0])
    values = initial_values(kfs)
    t_build = time.perf_counter() - t0
    t0 = time.perf_counter()
    _, report = optimize(graph, values, config)
    t_opt = time.perf_counter() - t0
    return {
        "keyframes": n,
        "loops": loops,
        "build_s": t_build,
        "optimize_s": t_opt,
        "iterations": report.iterations,
        "error_before": report.error_before,
        "error_after": report.error_after,
        "loops_kept": int(sum(r < 3.0 for r in report.loop_whitened_residuals)),
    }


def reoptimize_saved_map(map_dir: Path, gt_path: Path, config: PoseGraphConfig) -> dict:
    """The base run of a saved map re-optimised from its VO poses (keyframes at their VO pose,
    its VO edges, the map's loops, road planes as ``config.ground`` says); every frame attached
    to its keyframe; metrics against ``gt_path`` (KITTI poses, one per frame)."""
    import dataclasses

    from slamsteer.io.poses import read_kitti_poses
    from slamsteer.mapping.store import load_map
    from slamsteer.metrics import ate, kitti_errors

    m = load_map(map_dir)
    run = m.base
    gt = read_kitti_poses(gt_path)
    kfs = [
        dataclasses.replace(k, world_from_cam=run.vo_world_from_cam[k.frame_index])
        for k in run.keyframes
    ]
    loops = [lp.edge() for lp in m.loops if lp.run_a == run.name and lp.run_b == run.name]
    c0, t0 = time.process_time(), time.perf_counter()
    graph = build_graph(list(run.edges) + loops, NoiseModels.from_config(config), kfs[0])
    first = 1 + len(run.edges)
    ground = ground_factors(kfs, config.ground)
    graph.push_back(ground.graph)
    values = initial_values(kfs)
    values.insert(ground.values)
    result, report = optimize(graph, values, config, range(first, first + len(loops)))
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    world_from_kf = keyframe_poses(result, [k.id for k in kfs])
    poses = np.array(
        [world_from_kf[int(k)] @ T for k, T in zip(run.frame_keyframe, run.kf_from_cam)]
    )
    kitti = kitti_errors(gt, poses)
    return {
        "keyframes": len(kfs),
        "loops": len(loops),
        "ground_observations": len(ground.observations),
        "ground_nodes": ground.nodes,
        "ate_m": ate(gt, poses).rmse_m,
        "ate_sim3_m": ate(gt, poses, "sim3").rmse_m,
        "t_rel_pct": kitti.t_rel_pct,
        "r_rel_deg_per_100m": kitti.r_rel_deg_per_100m,
        "loop_whitened_residuals": report.loop_whitened_residuals,
        "cpu_s": cpu,
        "wall_s": wall,
    }


def bench_saved_map(map_dir: Path, gt_path: Path) -> dict:
    variants = {
        "no road planes": GroundPlaneConfig(enabled=False),
        "road planes (default)": GroundPlaneConfig(),
        "one road plane (level site)": GroundPlaneConfig(segment_m=None),
    }
    out = {}
    print(f"# {map_dir} re-optimised (load average {os.getloadavg()[0]:.1f})")
    for name, ground in variants.items():
        out[name] = row = reoptimize_saved_map(map_dir, gt_path, PoseGraphConfig(ground=ground))
        print(
            f"  {name:28s} ATE {row['ate_m']:.3f} m (sim3 {row['ate_sim3_m']:.3f}), t_rel "
            f"{row['t_rel_pct']:.3f} %, r_rel {row['r_rel_deg_per_100m']:.3f} deg/100m; "
            f"{row['ground_observations']} planes, {row['ground_nodes']} nodes; "
            f"CPU {row['cpu_s']:.1f} s"
        )
    return out


def bench_bow(n_desc: int, words: int, n_kf: int, per_kf: int) -> dict:
    rng = np.random.default_rng(0)
    desc = rng.integers(0, 256, (n_desc, 32), dtype=np.uint8)
    t0 = time.perf_counter()
    vocab = Vocabulary.train(desc, words, iterations=6, max_descriptors=n_desc)
    t_train = time.perf_counter() - t0
    db = BowDatabase(vocab)
    kf_desc = [rng.integers(0, 256, (per_kf, 32), dtype=np.uint8) for _ in range(n_kf)]
    t0 = time.perf_counter()
    for i, d in enumerate(kf_desc):
        db.add(i, d)
    t_add = time.perf_counter() - t0
    t0 = time.perf_counter()
    for d in kf_desc[:50]:
        db.query(d, 5)
    t_query = (time.perf_counter() - t0) / 50
    return {
        "descriptors": n_desc,
        "words": words,
        "train_s": t_train,
        "keyframes": n_kf,
        "add_ms_per_kf": 1e3 * t_add / n_kf,
        "query_ms": 1e3 * t_query,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kitti", type=Path, default=DEFAULT_KITTI)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--quick", action="store_true", help="skip the larger synthetic graphs")
    parser.add_argument("--map", type=Path, default=None, help="only re-optimise this map's graph")
    parser.add_argument("--gt", type=Path, default=None, help="ground truth of its base run")
    args = parser.parse_args()
    results: dict = {"cpu_count": os.cpu_count()}
    if args.map is not None:
        if args.gt is None:
            parser.error("--map needs --gt (KITTI poses of the map's base run)")
        results["saved_map"] = bench_saved_map(args.map, args.gt)
        if args.json:
            args.json.write_text(json.dumps(results, indent=2, default=float) + "\n")
        return
    tmp = Path(tempfile.mkdtemp(prefix="bench_map_"))
    try:
        print(f"# build-map on {args.kitti}")
        results["kitti"] = row = bench_build(args.kitti, tmp / "map_kitti")
        print(
            json.dumps(
                {
                    k: row[k]
                    for k in (
                        "frames",
                        "keyframes",
                        "loops_accepted",
                        "fps",
                        "wall_s",
                        "timings_s",
                        "ate_vo_m",
                        "ate_loop_closed_m",
                    )
                },
                indent=1,
            )
        )
        order = list(range(51)) + list(range(16))
        revisit = make_revisit(args.kitti, tmp / "kitti_revisit", order)
        print("# build-map on the KITTI revisit (0..50, then 0..15)")
        results["revisit"] = row = bench_build(revisit, tmp / "map_revisit")
        print(
            json.dumps(
                {
                    k: row[k]
                    for k in (
                        "frames",
                        "keyframes",
                        "loop_candidates",
                        "loops_accepted",
                        "loops_kept",
                        "lost_frames",
                        "fps",
                        "wall_s",
                        "timings_s",
                        "ate_vo_m",
                        "ate_loop_closed_m",
                        "drift_vo_m",
                        "drift_loop_closed_m",
                    )
                },
                indent=1,
            )
        )
        sizes = [(200, 10), (1000, 50)] if args.quick else [(200, 10), (1000, 50), (5000, 200)]
        results["graph"] = []
        print("# pose graph alone (two laps, loops between them)")
        for n, loops in sizes:
            row = bench_graph(n, loops)
            results["graph"].append(row)
            print(
                f"  {n:5d} keyframes {loops:4d} loops: build {row['build_s']:.3f} s, graduated LM "
                f"{row['optimize_s']:.3f} s ({row['iterations']} it), loops kept "
                f"{row['loops_kept']}/{loops}"
            )
        print("# bag of words alone")
        results["bow"] = row = bench_bow(6000, 1000, 500, 500)
        print(
            f"  train {row['descriptors']} desc -> {row['words']} words: {row['train_s']:.2f} s; "
            f"add {row['add_ms_per_kf']:.1f} ms/kf; query over {row['keyframes']} kf: "
            f"{row['query_ms']:.1f} ms"
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=float) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
