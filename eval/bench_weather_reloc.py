"""Benchmark: runs recorded in other weathers relocalized into one map (issue 17, "maps across
weathers"), and each run's own VO drift in its weather ("VO in rain").

Record one query drive per weather (same seed, so the same driver and start in every weather),
then relocalize each into a map built in CloudyNoon::

    for w in $(python -c "from slamsteer.sim.weather import WEATHER_NAMES; print(*WEATHER_NAMES)")
    do slamsteer record --out /tmp/weather/runs/$w --town town1 --runs 1 --weather $w \\
         --seconds 40 --fps 15 --seed 11 --start-m 30; done
    python -m eval.bench_weather_reloc --map /tmp/lap3/map --runs-root /tmp/weather/runs \\
        --cache /tmp/weather/cache --json /tmp/weather/reloc.json

``--runs-root`` holds one folder per weather (``<root>/<Weather>/run_000``); ``--weather`` picks
some. The map is only read (its base run's keyframes are the index, as ``slamsteer relocalize``
uses them). Resumable: a weather whose report for the same settings is already in ``--json``
is not run again (``--force`` reruns it); the JSON is rewritten atomically after each weather.
The VO of each run is cached in ``--cache`` (it depends on the run only).

Per weather: the run's VO against its ground truth (t_rel, r_rel over the KITTI-style segment
lengths that fit the drive, drift over the drive, lost frames), the share of frames
relocalized (accepted PnP placements, and RELOCALIZED after the multi-session graph), whether
the run was merged, errors relative to the map's base run beside each frame (the label's view,
:func:`slamsteer.metrics.relative_map_errors`; GT put in the map frame by the base run's first
GT pose, no fitting), false merges (accepted placements and graph poses more than 1 m off,
relative to the map), and relocalization speed (frames per wall second of ``relocalize_run``,
features included; the machine's load average beside it; and per CPU second of the process, all
its threads, which a loaded machine distorts less).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import pickle
import sys
import time
from pathlib import Path

import numpy as np

from eval.bench_reloc import split_overrides
from slamsteer.geometry import invert
from slamsteer.io.sequence import open_sequence
from slamsteer.mapping.config import MultiSessionConfig, RelocalizeConfig
from slamsteer.mapping.map_index import map_index_from_map
from slamsteer.mapping.multisession import optimize_multisession
from slamsteer.mapping.relocalize import relocalize_run, sequence_features
from slamsteer.mapping.store import load_map
from slamsteer.metrics import relative_map_errors, trajectory_metrics
from slamsteer.vo.types import TrackStatus, VOResult

FALSE_MERGE_M = 1.0


def run_vo(path: Path, cache: Path | None) -> VOResult:
    """The run's VO with default settings, cached by the run folder and its times.txt."""
    from slamsteer.vo.odometry import run_odometry

    seq = open_sequence(path)
    key = None
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        stamp = (path / "times.txt").stat().st_mtime_ns
        digest = hashlib.sha1(f"{path.resolve()}|{stamp}|{len(seq)}".encode()).hexdigest()[:16]
        key = cache / f"vo_{digest}.pkl"
        if key.is_file():
            return pickle.loads(key.read_bytes())
    vo = run_odometry(seq, progress=sys.stderr.isatty())
    if key is not None:
        tmp = key.with_suffix(".tmp")
        tmp.write_bytes(pickle.dumps(vo))
        tmp.replace(key)
    return vo


def vo_report(vo: VOResult, gt: np.ndarray) -> dict:
    """The VO's drift against ground truth (N, 4, 4) world_from_cam, no frame dropped."""
    est = np.stack([f.world_from_cam for f in vo.frames])
    met = trajectory_metrics(gt, est, valid=np.ones(len(gt), bool))
    lost = int(sum(f.status == TrackStatus.LOST for f in vo.frames))
    return {
        "t_rel_pct": met["kitti"]["t_rel_pct"],
        "r_rel_deg_per_100m": met["kitti"]["r_rel_deg_per_100m"],
        "segment_lengths_m": met["kitti"]["lengths_m"],
        "drift_pct": met["drift"]["trans_pct"],
        "path_m": met["path_length_m"],
        "ate_rmse_m": met["ate"]["rmse_m"],
        "lost_frames": lost,
        "mean_inliers": float(vo.stats.get("mean_inliers", float("nan"))),
        "track_ms_per_frame": float(vo.stats.get("track_ms_per_frame", float("nan"))),
    }


def weather_report(
    run: Path,
    index,
    base_gt: np.ndarray,
    base_est: np.ndarray,
    map_from_world: np.ndarray,
    rconf: RelocalizeConfig,
    mconf: MultiSessionConfig,
    cache: Path | None,
    poses_out: Path | None = None,
) -> dict:
    """One run's relocalization into the map and its VO (module docstring). ``base_gt`` and
    ``base_est`` (M, 4, 4): the base run's GT in the map frame and its map poses. ``poses_out``:
    also write ``<weather>.npz`` there (``accepted`` (N,) bool, ``pnp`` (N, 4, 4) map_from_cam
    of the accepted placements, NaN elsewhere, ``graph`` (N, 4, 4) the merged poses or NaN)."""
    seq = open_sequence(run)
    gt_world = seq.gt_world_from_cam
    if gt_world is None:
        raise SystemExit(f"{run}: no gt/poses.txt to measure against")
    t0 = time.perf_counter()
    vo = run_vo(run, cache)
    t_vo = time.perf_counter() - t0
    gt = map_from_world @ gt_world
    up = map_from_world[:3, :3] @ np.array([0.0, 0.0, 1.0])
    feats = sequence_features(seq, rconf)
    load0 = os.getloadavg()[0]
    t0, c0 = time.perf_counter(), time.process_time()
    out = relocalize_run(index, vo, seq.calib, rconf, features=feats, progress=sys.stderr.isatty())
    t_reloc, c_reloc = time.perf_counter() - t0, time.process_time() - c0
    load = (load0 + os.getloadavg()[0]) / 2
    res = optimize_multisession(vo, out.relocs, mconf)
    n = len(vo.frames)
    acc = out.accepted
    if poses_out is not None:
        from slamsteer.io.atomic import atomic_open

        nan = np.full((4, 4), np.nan)
        pnp = np.stack([nan if r is None else r.world_from_cam for r in out.relocs])
        graph = res.world_from_cam if res.relocalized else np.full((n, 4, 4), np.nan)
        poses_out.mkdir(parents=True, exist_ok=True)
        with atomic_open(poses_out / f"{seq.meta.get('weather')}.npz", "wb") as handle:
            np.savez(handle, accepted=acc, pnp=pnp, graph=np.asarray(graph))
    rep: dict = {
        "run": str(run),
        "weather": seq.meta.get("weather"),
        "frames": n,
        "vo": vo_report(vo, gt_world),
        "vo_s_or_cached": t_vo,
        "reloc_stats": out.stats.as_dict(),
        "accepted_pct": 100.0 * acc.mean(),
        "merged": bool(res.relocalized),
        "merge_reason": str(res.report.get("reason", "")),
        "reloc_frames_per_s": n / t_reloc,
        "reloc_frames_per_cpu_s": n / c_reloc,
        "load_average": load,
    }
    if acc.any():
        raw = np.stack([r.world_from_cam for r in out.relocs if r is not None])
        rel = relative_map_errors(base_gt, base_est, gt[acc], raw, up)
        rep["pnp_relative_to_map"] = rel
        _, pos = per_frame_relative(base_gt, base_est, gt[acc], raw)
        rep["pnp_false_over_1m"] = int((pos > FALSE_MERGE_M).sum())
        rep["inliers_median"] = float(np.median([r.inliers for r in out.relocs if r is not None]))
    if res.relocalized:
        st = np.array([s.value for s in res.statuses])
        keep = st != TrackStatus.LOST.value
        rep["relocalized_pct"] = 100.0 * float(np.mean(st == TrackStatus.RELOCALIZED.value))
        rep["graph_relative_to_map"] = relative_map_errors(
            base_gt, base_est, gt[keep], res.world_from_cam[keep], up
        )
        _, pos = per_frame_relative(base_gt, base_est, gt[keep], res.world_from_cam[keep])
        rep["graph_false_over_1m"] = int((pos > FALSE_MERGE_M).sum())
    else:
        rep["relocalized_pct"] = 0.0
    return rep


def run_gt(path: Path, frames: int) -> np.ndarray:
    """A run's ground truth (frames, 4, 4) world_from_cam: its ``gt/poses.txt``, read alone (the
    map's base run may have lost its images: the KLT fallback then reads the map's stored ones)."""
    from slamsteer.io.recording import read_gt_poses

    gt = path / "gt" / "poses.txt"
    if not gt.is_file():
        raise SystemExit(f"{path}: no gt/poses.txt to measure against")
    return read_gt_poses(gt, frames)


def per_frame_relative(
    gt_ref: np.ndarray, est_ref: np.ndarray, gt: np.ndarray, est: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(nearest base frame (N,), position error (N,) m) of each pose relative to the base run
    frame nearest in GT, as :func:`slamsteer.metrics.relative_map_errors` measures it."""
    from scipy.spatial import cKDTree

    _, j = cKDTree(gt_ref[:, :3, 3]).query(gt[:, :3, 3])
    rel_gt = invert(gt_ref[j]) @ gt
    rel_est = invert(est_ref[j]) @ est
    return j, np.linalg.norm(rel_gt[:, :3, 3] - rel_est[:, :3, 3], axis=1)


def print_row(rep: dict) -> None:
    v = rep["vo"]
    lat = rep.get("graph_relative_to_map", {}).get("lateral_m", {}).get("median", float("nan"))
    plat = rep.get("pnp_relative_to_map", {}).get("lateral_m", {}).get("median", float("nan"))
    print(
        f"{rep['weather']:16s} {rep['frames']:5d} frames  accepted {rep['accepted_pct']:5.1f} %  "
        f"relocalized {rep['relocalized_pct']:5.1f} %  merged {'yes' if rep['merged'] else 'NO '} "
        f"lateral med graph {1e3 * lat:6.2f} mm pnp {1e3 * plat:6.2f} mm  false>1m pnp "
        f"{rep.get('pnp_false_over_1m', 0)} graph {rep.get('graph_false_over_1m', 0)}  "
        f"{rep['reloc_frames_per_s']:5.1f} fr/s (load {rep['load_average']:.1f})  VO t_rel "
        f"{v['t_rel_pct']:.2f} % r_rel {v['r_rel_deg_per_100m']:.3f} lost {v['lost_frames']}",
        flush=True,
    )


def markdown_table(reports: dict) -> str:
    """One Markdown row per weather (in the order of ``WEATHER_NAMES``) of the reports."""
    from slamsteer.sim.weather import WEATHER_NAMES

    rows = [
        "| weather | frames | VO t_rel % | VO r_rel deg/100 m | VO drift % | VO lost | "
        "accepted % | relocalized % | merged | lateral med mm (graph / PnP) | > 1 m | "
        "frames/s CPU / wall |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for w in [w for w in WEATHER_NAMES if w in reports]:
        r, v = reports[w], reports[w]["vo"]
        lat = [
            r.get(k, {}).get("lateral_m", {}).get("median")
            for k in ("graph_relative_to_map", "pnp_relative_to_map")
        ]
        lat_s = " / ".join("-" if x is None else f"{1e3 * x:.1f}" for x in lat)
        false = r.get("pnp_false_over_1m", 0) + r.get("graph_false_over_1m", 0)
        rows.append(
            f"| {w} | {r['frames']} | {v['t_rel_pct']:.2f} | {v['r_rel_deg_per_100m']:.3f} | "
            f"{v['drift_pct']:.2f} | {v['lost_frames']} | {r['accepted_pct']:.1f} | "
            f"{r['relocalized_pct']:.1f} | {'yes' if r['merged'] else 'no'} | {lat_s} | {false} | "
            f"{r['reloc_frames_per_cpu_s']:.1f} / {r['reloc_frames_per_s']:.1f} "
            f"(load {r['load_average']:.0f}) |"
        )
    return "\n".join(rows)


def main() -> None:
    from slamsteer.io.atomic import write_text
    from slamsteer.sim.weather import WEATHER_NAMES

    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--map", type=Path, help="map folder (read only; required but for --table)")
    ap.add_argument("--runs-root", type=Path, help="<root>/<Weather>/run_000 (the same)")
    ap.add_argument("--weather", action="append", default=[], help="only these (repeatable)")
    ap.add_argument("--cache", type=Path, help="folder to cache each run's VO in")
    ap.add_argument("--json", type=Path, help="reports, one per weather (resumable)")
    ap.add_argument("--force", action="store_true", help="rerun weathers already in --json")
    ap.add_argument("--poses", type=Path, help="folder: each weather's poses as <weather>.npz")
    ap.add_argument(
        "--table", action="store_true", help="print the Markdown table of --json and exit"
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a RelocalizeConfig or MultiSessionConfig field",
    )
    args = ap.parse_args()
    if args.table:
        if not (args.json and args.json.is_file()):
            ap.error("--table reads --json FILE")
        print(markdown_table(json.loads(args.json.read_text())["weathers"]))
        return
    if args.map is None or args.runs_root is None:
        ap.error("--map and --runs-root are required (but for --table)")
    rset, mset = split_overrides(args.set, ap)
    rconf, mconf = RelocalizeConfig(**rset), MultiSessionConfig(**mset)
    settings = {
        "map": str(args.map.resolve()),
        "relocalize": rconf.model_dump(),
        "multisession": mconf.model_dump(),
    }
    digest = hashlib.sha1(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()
    done: dict = {}
    if args.json and args.json.is_file():
        old = json.loads(args.json.read_text())
        if old.get("settings_sha1") == digest:
            done = old.get("weathers", {})
    weathers = args.weather or [w for w in WEATHER_NAMES if (args.runs_root / w).is_dir()]
    m = load_map(args.map)
    base = m.base_run
    base_gt_world = run_gt(Path(m.runs[base].path), m.runs[base].frames)
    map_from_world = m.runs[base].world_from_cam[0] @ invert(base_gt_world[0])
    base_gt = map_from_world @ base_gt_world
    base_est = m.runs[base].world_from_cam
    index = map_index_from_map(m, rconf, runs=[base])
    print(
        f"map {args.map}: base {base}, {len(index.descriptors)} landmarks; overrides {rset | mset}"
    )
    for w in weathers:
        if w in done and not args.force:
            print_row(done[w])
            continue
        runs = sorted((args.runs_root / w).glob("run_*"))
        if not runs or not json.loads((runs[0] / "meta.json").read_text()).get("complete"):
            print(f"{w}: no complete run under {args.runs_root / w}; skipped", flush=True)
            continue
        done[w] = weather_report(
            runs[0], index, base_gt, base_est, map_from_world, rconf, mconf, args.cache, args.poses
        )
        print_row(done[w])
        if args.json:
            payload = {"settings_sha1": digest, "settings": settings, "weathers": done}
            write_text(args.json, json.dumps(payload, indent=1, default=str))


if __name__ == "__main__":
    main()
