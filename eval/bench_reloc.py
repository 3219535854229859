"""Benchmark of relocalization into a map and the multi-session graph.

Simulator runs (``slamsteer record`` output, ground truth in ``gt/poses.txt``)::

    python -m eval.bench_reloc --map-run /tmp/reloc_runs/cloudy/run_000 \
        --query-run /tmp/reloc_runs/cloudy/run_001 [--query-run ...] [--cache /tmp/reloc_cache]

The map is the reference run's own VO (keyframes with ORB descriptors and stereo points; map
frame = the reference's first camera). Each query run gets its own VO, then is relocalized frame
by frame (ORB on its left images) and solved in the multi-session graph. Ground truth is used
only here, to measure: the query's GT is put in the map frame with the GT pose of the
reference's FIRST frame (no fitting), so the absolute errors include the map's own VO drift. The
"relative to the map" errors compare each query pose with the nearest map keyframe, estimated vs
GT (what a lateral-offset label sees). Speed: relocalized frames per second of ``relocalize_run``
(feature extraction included), on this machine as loaded at the time (the team shares 2 cores).

Real KITTI frames (no second drive exists there: the non-keyframe frames of the same drive are
relocalized against its keyframes; a measure of PnP precision and speed on real images)::

    python -m eval.bench_reloc --kitti ../shared/data/kitti_seq1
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

from slamsteer.geometry import invert, rotation_angle
from slamsteer.io.sequence import open_sequence
from slamsteer.mapping.config import MultiSessionConfig, RelocalizeConfig
from slamsteer.mapping.map_index import MapIndex
from slamsteer.mapping.multisession import optimize_multisession
from slamsteer.mapping.relocalize import relocalize_run, sequence_features
from slamsteer.vo.types import VOResult


def vo_of(path: Path, cache: Path | None) -> VOResult:
    """The run's VO (cached by path and mtime of its times.txt when ``cache`` is given)."""
    from slamsteer.vo.odometry import run_odometry

    seq = open_sequence(path)
    key = None
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        stamp = max(p.stat().st_mtime_ns for p in path.iterdir())
        digest = hashlib.sha1(f"{path.resolve()}|{stamp}|{len(seq)}".encode()).hexdigest()[:16]
        key = cache / f"vo_{digest}.pkl"
        if key.is_file():
            return pickle.loads(key.read_bytes())
    t0 = time.perf_counter()
    vo = run_odometry(seq, progress=sys.stderr.isatty())
    print(
        f"  VO {path.name}: {len(seq)} frames in {time.perf_counter() - t0:.1f} s, "
        f"{len(vo.keyframes)} keyframes",
        flush=True,
    )
    if key is not None:
        key.write_bytes(pickle.dumps(vo))
    return vo


def gt_errors(
    est_map: np.ndarray,
    gt_world: np.ndarray,
    world_from_map: np.ndarray,
    up: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Per-frame errors of map-frame estimates (N, 4, 4) against GT world poses (N, 4, 4):
    position (m), lateral (m, horizontal perpendicular to the GT optical axis, ``up`` the
    world's up direction, default +z), heading (deg, of the optical axis about ``up``) and
    rotation (deg)."""
    up = np.array([0.0, 0.0, 1.0]) if up is None else up
    est = world_from_map @ est_map
    e = est[:, :3, 3] - gt_world[:, :3, 3]

    def horizontal(v):
        v = v - np.outer(v @ up, up)
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    fwd_gt, fwd_est = horizontal(gt_world[:, :3, 2]), horizontal(est[:, :3, 2])
    left = np.cross(up, fwd_gt)
    heading = np.degrees(
        np.arctan2(
            np.einsum("ij,ij->i", np.cross(fwd_gt, fwd_est), up[None]),
            np.einsum("ij,ij->i", fwd_gt, fwd_est),
        )
    )
    return {
        "position": np.linalg.norm(e, axis=1),
        "lateral": np.abs(np.einsum("ij,ij->i", e, left)),
        "heading": np.abs(heading),
        "rotation": np.degrees(
            rotation_angle(np.einsum("nji,njk->nik", est[:, :3, :3], gt_world[:, :3, :3]))
        ),
    }


def summary(errors: dict[str, np.ndarray], mask: np.ndarray) -> dict:
    out = {}
    for k, v in errors.items():
        v = v[mask & np.isfinite(v)]
        if len(v):
            out[k] = {
                "median": float(np.median(v)),
                "p90": float(np.percentile(v, 90)),
                "max": float(v.max()),
            }
    return out


def bench_runs(
    map_run: Path,
    query_runs: list[Path],
    cache: Path | None,
    rconf: RelocalizeConfig,
    mconf: MultiSessionConfig,
) -> list[dict]:
    ref_seq = open_sequence(map_run)
    if ref_seq.gt_world_from_cam is None:
        raise SystemExit(f"{map_run}: no gt/poses.txt to measure against")
    ref_vo = vo_of(map_run, cache)
    index = MapIndex.from_keyframes(ref_vo.keyframes, rconf)
    world_from_map = ref_seq.gt_world_from_cam[0]
    kf_pos = np.stack([k.world_from_cam[:3, 3] for k in ref_vo.keyframes])
    kf_gt = ref_seq.gt_world_from_cam[[k.frame_index for k in ref_vo.keyframes]]
    kf_est = np.stack([k.world_from_cam for k in ref_vo.keyframes])
    ref_err = gt_errors(kf_est, kf_gt, world_from_map)
    print(
        f"map {map_run.name}: {len(ref_vo.keyframes)} keyframes, {len(index.descriptors)} points; "
        f"map keyframes vs GT: median position {np.median(ref_err['position']):.3f} m, max "
        f"{ref_err['position'].max():.3f} m, median lateral {np.median(ref_err['lateral']):.3f} m"
    )
    reports = []
    for q in query_runs:
        seq = open_sequence(q)
        if not seq.calib.same_camera(ref_seq.calib):
            raise SystemExit(f"{q}: camera differs from the map's")
        vo = vo_of(q, cache)
        feats = sequence_features(seq, rconf)
        load_before = os.getloadavg()[0]
        t0, c0 = time.perf_counter(), time.process_time()
        out = relocalize_run(
            index, vo, seq.calib, rconf, features=feats, progress=sys.stderr.isatty()
        )
        t_reloc, c_reloc = time.perf_counter() - t0, time.process_time() - c0
        load = (load_before + os.getloadavg()[0]) / 2
        t0 = time.perf_counter()
        res = optimize_multisession(vo, out.relocs, mconf)
        t_graph = time.perf_counter() - t0
        gt = seq.gt_world_from_cam
        rep = {
            "run": str(q),
            "weather": seq.meta.get("weather"),
            "frames": len(vo.frames),
            "reloc_stats": out.stats.as_dict(),
            "graph": res.report,
            "reloc_s": t_reloc,
            "graph_s": t_graph,
            "frames_per_s": len(vo.frames) / t_reloc,
            "frames_per_cpu_s": len(vo.frames) / c_reloc,
            "load_average": load,
        }
        if gt is not None:
            acc = out.accepted
            if acc.any():
                raw = np.stack(
                    [
                        r.world_from_cam if r is not None else np.full((4, 4), np.nan)
                        for r in out.relocs
                    ]
                )
                rep["pnp_vs_gt"] = summary(gt_errors(raw, gt, world_from_map), acc)
                near = np.argmin(
                    np.linalg.norm(
                        np.nan_to_num(raw[:, None, :3, 3], nan=1e9) - kf_pos[None], axis=2
                    ),
                    axis=1,
                )
                rel = gt_errors(
                    invert(kf_est[near]) @ raw,
                    invert(kf_gt[near]) @ gt,
                    np.eye(4),
                    up=np.array([0.0, -1.0, 0.0]),
                )
                rep["pnp_vs_gt_relative_to_map"] = summary(rel, acc)
                rep["accepted_over_1m"] = int(
                    (gt_errors(raw, gt, world_from_map)["position"][acc] > 1.0).sum()
                )
                rep["accepted_over_1m_relative_to_map"] = int((rel["position"][acc] > 1.0).sum())
            if res.relocalized:
                err = gt_errors(res.world_from_cam, gt, world_from_map)
                rep["graph_vs_gt"] = summary(err, np.ones(len(gt), bool))
                # relative to the nearest map keyframe: estimated vs GT relative pose
                near = np.argmin(
                    np.linalg.norm(res.world_from_cam[:, None, :3, 3] - kf_pos[None], axis=2),
                    axis=1,
                )
                rel_est = invert(kf_est[near]) @ res.world_from_cam
                rel_gt = invert(kf_gt[near]) @ gt
                rep["graph_vs_gt_relative_to_map"] = summary(
                    gt_errors(rel_est, rel_gt, np.eye(4), up=np.array([0.0, -1.0, 0.0])),
                    np.ones(len(gt), bool),
                )
            vo_abs = np.stack([f.world_from_cam for f in vo.frames])
            rep["vo_only_vs_gt_anchored_at_first_frame"] = summary(
                gt_errors(gt[0] @ vo_abs, gt, np.eye(4)), np.ones(len(gt), bool)
            )
        reports.append(rep)
        print_report(rep)
    return reports


def print_report(rep: dict) -> None:
    s, g = rep["reloc_stats"], rep["graph"]
    print(
        f"query {Path(rep['run']).name} ({rep['weather']}): {rep['frames']} frames, accepted "
        f"{s['accepted']} ({100 * s['accepted_fraction']:.1f} %), PnP ok {s['pnp_ok']}, rejected "
        f"by odometry check {s['rejected_disagree']}, locks {s['locks']}; "
        f"{rep['frames_per_s']:.1f} frames/s relocalization wall ({rep['frames_per_cpu_s']:.1f} "
        f"per CPU-second of this process; load average {rep['load_average']:.1f} on 2 cores), "
        f"graph {rep['graph_s']:.2f} s; merged: {g['relocalized']} {g.get('reason', '')} (outliers "
        f"{g['outliers']})"
    )
    for key in (
        "pnp_vs_gt",
        "pnp_vs_gt_relative_to_map",
        "graph_vs_gt",
        "graph_vs_gt_relative_to_map",
        "vo_only_vs_gt_anchored_at_first_frame",
    ):
        if key in rep:
            m = rep[key]
            print(
                f"  {key:40s} lateral median {m['lateral']['median'] * 100:6.2f} cm (p90 "
                f"{m['lateral']['p90'] * 100:6.2f}), position median "
                f"{m['position']['median'] * 100:6.2f} cm (max {m['position']['max'] * 100:7.2f}), "
                f"heading median {m['heading']['median']:.3f} deg"
            )
    if "accepted_over_1m" in rep:
        print(
            f"  accepted relocalizations more than 1 m off GT: {rep['accepted_over_1m']} "
            f"(absolute), {rep['accepted_over_1m_relative_to_map']} (relative to the nearest map "
            "keyframe)"
        )


def bench_kitti(path: Path, rconf: RelocalizeConfig, cache: Path | None) -> dict:
    seq = open_sequence(path)
    vo = vo_of(path, cache)
    kf_frames = {k.frame_index for k in vo.keyframes}
    index = MapIndex.from_keyframes(vo.keyframes, rconf)
    feats = sequence_features(seq, rconf)
    queries = [i for i in range(len(seq)) if i not in kf_frames]
    # relocalize each non-keyframe frame from its VO pose as the prior (the map is that VO)
    import cv2

    from slamsteer.mapping.colmap_export import colmap_camera
    from slamsteer.mapping.matching import relocalize_frame

    cam, matcher = colmap_camera(seq.calib), cv2.BFMatcher(cv2.NORM_HAMMING)
    pre = {i: feats(i) for i in queries}
    t0 = time.perf_counter()
    got = {}
    for i in queries:
        got[i] = relocalize_frame(
            *pre[i],
            index,
            seq.calib,
            rconf,
            prior_world_from_cam=vo.frames[i].world_from_cam,
            camera=cam,
            matcher=matcher,
        )
    dt = time.perf_counter() - t0
    t0 = time.perf_counter()
    for i in queries:
        relocalize_frame(*pre[i], index, seq.calib, rconf, camera=cam, matcher=matcher)
    dt_app = time.perf_counter() - t0
    ok = [i for i in queries if got[i] is not None]
    gt = seq.gt_world_from_cam
    est = np.stack([got[i].world_from_cam for i in ok])
    # GT world of KITTI: y down (camera frame of frame 0); measure position and rotation only
    pos = np.linalg.norm(est[:, :3, 3] - gt[ok, :3, 3], axis=1)
    rot = np.degrees(rotation_angle(np.einsum("nji,njk->nik", est[:, :3, :3], gt[ok, :3, :3])))
    vo_ok = np.stack([vo.frames[i].world_from_cam for i in ok])
    vo_pos = np.linalg.norm(vo_ok[:, :3, 3] - gt[ok, :3, 3], axis=1)
    to_vo = np.linalg.norm(est[:, :3, 3] - vo_ok[:, :3, 3], axis=1)
    rep = {
        "frames": len(queries),
        "relocalized": len(ok),
        "guided_frames_per_s": len(queries) / dt,
        "appearance_frames_per_s": len(queries) / dt_app,
        "position_vs_gt_median_m": float(np.median(pos)),
        "position_vs_gt_max_m": float(pos.max()),
        "rotation_vs_gt_median_deg": float(np.median(rot)),
        "vo_position_vs_gt_median_m": float(np.median(vo_pos)),
        "position_vs_vo_median_m": float(np.median(to_vo)),
        "position_vs_vo_max_m": float(to_vo.max()),
        "inliers_median": float(np.median([got[i].inliers for i in ok])),
    }
    print(
        f"KITTI {path.name}: {len(ok)}/{len(queries)} non-keyframe frames relocalized against "
        f"{len(vo.keyframes)} VO keyframes; {rep['guided_frames_per_s']:.1f} frames/s guided "
        f"(features precomputed), {rep['appearance_frames_per_s']:.1f} frames/s by appearance; vs "
        f"GT: position median {rep['position_vs_gt_median_m'] * 100:.1f} cm (max "
        f"{rep['position_vs_gt_max_m'] * 100:.1f}), rotation median "
        f"{rep['rotation_vs_gt_median_deg']:.3f} deg (the map's own VO: "
        f"{rep['vo_position_vs_gt_median_m'] * 100:.1f} cm); vs the map's VO pose of the same "
        f"frame: median {rep['position_vs_vo_median_m'] * 100:.1f} cm (max "
        f"{rep['position_vs_vo_max_m'] * 100:.1f}); median inliers {rep['inliers_median']:.0f}"
    )
    return rep


def split_overrides(items: list[str], ap: argparse.ArgumentParser) -> tuple[dict, dict]:
    """``--set KEY=VALUE`` items split into RelocalizeConfig and MultiSessionConfig fields
    (``ap.error`` on a key of neither)."""
    rset, mset = {}, {}
    for item in items:
        key, _, value = item.partition("=")
        if key in RelocalizeConfig.model_fields:
            rset[key] = value
        elif key in MultiSessionConfig.model_fields:
            mset[key] = value
        else:
            ap.error(f"--set {key}: no such config field")
    return rset, mset


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--map-run", type=Path)
    ap.add_argument("--query-run", type=Path, action="append", default=[])
    ap.add_argument("--kitti", type=Path)
    ap.add_argument("--cache", type=Path, help="folder to cache VO results in")
    ap.add_argument("--json", type=Path, help="write the reports here")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a RelocalizeConfig or MultiSessionConfig field",
    )
    args = ap.parse_args()
    rset, mset = split_overrides(args.set, ap)
    rconf, mconf = RelocalizeConfig(**rset), MultiSessionConfig(**mset)
    if rset or mset:
        print(f"config overrides: {rset | mset}")
    reports: dict = {}
    if args.kitti:
        reports["kitti"] = bench_kitti(args.kitti, rconf, args.cache)
    if args.map_run:
        reports["runs"] = bench_runs(args.map_run, args.query_run, args.cache, rconf, mconf)
    if not reports:
        ap.error("give --kitti and/or --map-run with --query-run")
    if args.json:
        from slamsteer.io.atomic import write_text

        write_text(args.json, json.dumps(reports, indent=1, default=str))


if __name__ == "__main__":
    main()
