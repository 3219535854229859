"""Benchmark of the stereo VO (speed and accuracy), printed as a table and optionally saved as JSON.

    python -m eval.bench_vo                       # KITTI excerpt + synthetic 512x512
    python -m eval.bench_vo --run /tmp/vo_runs/cloudy/run_000 --run ...  # recorded runs

KITTI-like 10 fps drives through turns (town1's first left and right turn, town2's 109 deg left):

    slamsteer record --out K1 --town town1 --runs 1 --rig kitti --fps 10 --start-m 128 --seconds 26
    slamsteer record --out K2 --town town2 --runs 1 --rig kitti --fps 10 --start-m 242 --seconds 30
    python -m eval.bench_vo --no-kitti --no-synthetic --run K1/run_000 --run K2/run_000

Cases:
- ``kitti``: the 51 real KITTI frames of ``../shared/data/kitti_seq1`` (1226x370 grey), images
  decoded before timing (``decode_ms`` is reported apart), final drift, ATE, t_rel/r_rel.
- ``synthetic512``: a 512x512 stereo drive (5 m/s at 30 fps, gentle left turn) through the
  textured corridor of :mod:`slamsteer.vo.synthetic`, rendered before timing.
- ``--run PATH``: any recorded run (``slamsteer record``) or stereo folder with ground truth.

Speed is end to end through ``StereoOdometry.track`` and its final ``result()`` (front end +
keyframes + local BA, amortised over every frame): wall time per frame, the process CPU time per
frame (less sensitive to other jobs on a shared machine; ``--threads 1`` keeps OpenCV to one
thread) and both split by stage (``CPU ms/frame by stage``: grey conversion, KLT tracking, PnP,
FAST detection, stereo matching, descriptors and landmark bookkeeping, the BA window with its
build / optimize / marginals parts, BA outlier rejection, refine_frames; "untimed" is the rest).
The machine's load average is printed with the numbers: other jobs running at the same time slow
every number, the CPU times too (by 10-20 % at load 15 on 2 cores): compare versions back to back.
``--poses DIR`` writes each case's estimate, to compare two versions to the last digit.
Accuracy from ``slamsteer.metrics.trajectory_metrics``: final drift = end-point error / GT path
length (both start at the same pose); ATE = RMSE of positions after a rigid (SE3, no scale)
Umeyama alignment; t_rel (%) and r_rel (deg/100 m) as KITTI's devkit computes them (100..800 m
segments when the path is long enough, else the module's short lengths).

Turns apart (``--turn-dps``, default 10 deg/s): a frame step turns when the ground truth's
rotation over it, divided by its time, exceeds the threshold. For the turning steps and the
others ("straights") separately: the step-length ratio (estimated / true length of the
frame-to-frame translation; its mean is the scale bias, its std the "scatter"), and t_rel /
r_rel over the devkit's short segments (5..50 m, a start every frame) of which more than half
the steps turn (or none, for straights), the ATE of the frames that end those steps (the whole
run aligned once) and their wall time per frame.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from eval import KITTI_SEQ1
from slamsteer.errors import UserError
from slamsteer.io.calib import StereoCalib
from slamsteer.io.sequence import StereoFrame, open_sequence
from slamsteer.vo.config import VOConfig
from slamsteer.vo.odometry import StereoOdometry
from slamsteer.vo.synthetic import BoxWorld, forward_trajectory
from slamsteer.vo.types import TrackStatus

KITTI = KITTI_SEQ1
#: A frame step "turns" above this ground-truth yaw rate (deg/s).
TURN_DPS = 10.0


def accuracy(gt: np.ndarray, est: np.ndarray) -> dict:
    """Final drift (%), ATE (m, SE3-aligned), t_rel (%), r_rel (deg/100 m), path length (m),
    from :func:`slamsteer.metrics.trajectory_metrics` (KITTI devkit segments: 100..800 m when the
    path is long enough, else its short lengths)."""
    from slamsteer.metrics import trajectory_metrics

    m = trajectory_metrics(gt, est, align="se3", segments="auto")
    return {
        "path_m": m["path_length_m"],
        "drift_pct": m["drift"]["trans_pct"],
        "drift_rot_deg": m["drift"]["rot_deg"],
        "ate_m": m["ate"]["rmse_m"],
        "t_rel_pct": m["kitti"]["t_rel_pct"],
        "r_rel_deg_per_100m": m["kitti"]["r_rel_deg_per_100m"],
        "segments_m": m["kitti"]["lengths_m"],
    }


def turn_report(
    gt: np.ndarray,
    est: np.ndarray,
    times: np.ndarray,
    turn_dps: float = 10.0,
    frame_ms: np.ndarray | None = None,
) -> dict:
    """Accuracy in turns and on straights (see the module docstring). ``gt``, ``est`` (N, 4, 4)
    world_from_cam, ``times`` (N,) seconds; a step turns when the GT rotates faster than
    ``turn_dps`` deg/s over it; ``frame_ms`` (N,) the wall milliseconds each frame took to track
    (optional). Returns ``{"turn": {...}, "straight": {...}, "turn_dps": ...}`` with per part:
    ``steps``, ``ratio_mean``, ``ratio_std`` (the scatter), ``t_rel_pct``,
    ``r_rel_deg_per_100m`` (None without a segment), ``segments``, ``max_rate_dps``, ``ate_m``
    (RMSE of the position error of the frames that end the part's steps, the whole run SE3-aligned
    once) and ``ms_per_frame`` (mean of those frames' ``frame_ms``; None without it)."""
    from slamsteer.geometry import rotation_angle
    from slamsteer.metrics import SHORT_LENGTHS, ate, kitti_errors

    gt_step = np.linalg.inv(gt[:-1]) @ gt[1:]
    est_step = np.linalg.inv(est[:-1]) @ est[1:]
    dt = np.diff(np.asarray(times, np.float64))
    dt = np.where(dt > 0, dt, np.median(dt[dt > 0]) if (dt > 0).any() else 1.0)
    rate = np.degrees([rotation_angle(s[:3, :3]) for s in gt_step]) / dt
    turning = rate > turn_dps
    true_len = np.linalg.norm(gt_step[:, :3, 3], axis=1)
    ratio = np.linalg.norm(est_step[:, :3, 3], axis=1) / np.maximum(true_len, 1e-9)
    moving = true_len > 0.01
    segs = kitti_errors(gt, est, SHORT_LENGTHS, step_frames=1).segments
    pos_err = ate(gt, est, "se3").errors_m[1:] if len(gt) >= 3 else np.full(len(gt) - 1, np.nan)
    step_ms = None if frame_ms is None else np.asarray(frame_ms, np.float64)[1:]
    out: dict = {"turn_dps": turn_dps}
    for part, sel in (("turn", turning), ("straight", ~turning)):
        r = ratio[sel & moving]
        chosen = []
        for seg in segs:
            share = turning[seg.first_frame : seg.last_frame].mean()
            if (share > 0.5) if part == "turn" else (share == 0.0):
                chosen.append(seg)
        out[part] = {
            "steps": int((sel & moving).sum()),
            "ratio_mean": float(r.mean()) if len(r) else None,
            "ratio_std": float(r.std()) if len(r) > 1 else None,
            "t_rel_pct": float(100 * np.mean([c.t_err_per_m for c in chosen])) if chosen else None,
            "r_rel_deg_per_100m": float(
                np.degrees(np.mean([c.r_err_rad_per_m for c in chosen])) * 100
            )
            if chosen
            else None,
            "segments": len(chosen),
            "max_rate_dps": float(rate[sel].max()) if sel.any() else None,
            "ate_m": float(np.sqrt(np.mean(pos_err[sel] ** 2))) if sel.any() else None,
            "ms_per_frame": float(step_ms[sel].mean())
            if step_ms is not None and sel.any()
            else None,
        }
    return out


def run_case(
    name: str,
    frames: list[StereoFrame],
    calib: StereoCalib,
    gt: np.ndarray | None,
    config: VOConfig,
    repeat: int,
    decode_ms: float | None = None,
    turn_dps: float = TURN_DPS,
    poses_out: Path | None = None,
) -> dict:
    """Time StereoOdometry over preloaded ``frames`` ``repeat`` times (best wall time kept);
    ``poses_out``: write the estimated world_from_cam there (KITTI format)."""
    best = None
    for _ in range(repeat):
        odo = StereoOdometry(calib, config)
        load0 = os.getloadavg()[0]
        frame_ms = np.zeros(len(frames))
        w0, c0 = time.perf_counter(), time.process_time()
        for i, frame in enumerate(frames):
            t0 = time.perf_counter()
            odo.track(frame)
            frame_ms[i] = 1e3 * (time.perf_counter() - t0)
        res = odo.result()  # its refine_frames of the last window is VO work too
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        if best is None or wall < best[0]:
            best = (wall, cpu, res, load0, frame_ms)
    wall, cpu, res, load, frame_ms = best
    n = len(frames)
    if poses_out is not None:  # the estimate, to compare two versions to the last digit
        from slamsteer.io.poses import write_kitti_poses

        write_kitti_poses(poses_out, np.array([f.world_from_cam for f in res.frames]))
    out = {
        "case": name,
        "frames": n,
        "size": f"{calib.width}x{calib.height}",
        "wall_ms_per_frame": 1e3 * wall / n,
        "fps_wall": n / wall,
        "cpu_ms_per_frame": 1e3 * cpu / n,
        "fps_cpu": n / cpu,
        "decode_ms_per_frame": decode_ms,
        "keyframes": len(res.keyframes),
        "landmarks": len(res.landmarks_world),
        "lost_frames": sum(f.status == TrackStatus.LOST for f in res.frames),
        "lost_reasons": res.stats["lost_reasons"],
        "mean_inliers": res.stats["mean_inliers"],
        "ms_per_frame_by_stage": {
            k: 1e3 * v / n
            for k, v in res.stats["stage_s"].items()
            if not k.startswith("total") and not k.endswith("_cpu")
        },
        "cpu_ms_per_frame_by_stage": {
            k[: -len("_cpu")]: 1e3 * v / n
            for k, v in res.stats["stage_s"].items()
            if k.endswith("_cpu") and not k.startswith("total")
        },
        "loadavg_1min": load,
    }
    if gt is not None:
        est = np.array([f.world_from_cam for f in res.frames])
        out.update(accuracy(gt, est))
        times = np.array([f.timestamp for f in frames])
        out["turns"] = turn_report(gt, est, times, turn_dps, frame_ms)
    return out


def fmt_turns(row: dict) -> str:
    """One line: step-length ratio mean / std and t_rel / r_rel, in turns and on straights."""
    rep = row["turns"]

    def num(value, spec: str) -> str:
        return "-" if value is None else format(value, spec)

    parts = []
    for part in ("turn", "straight"):
        p = rep[part]
        parts.append(
            f"{part}s {p['steps']} steps (max {num(p['max_rate_dps'], '.1f')} deg/s): "
            f"step ratio {num(p['ratio_mean'], '.4f')} scatter {num(p['ratio_std'], '.4f')}, "
            f"t_rel {num(p['t_rel_pct'], '.3f')} % r_rel {num(p['r_rel_deg_per_100m'], '.3f')} "
            f"deg/100m ({p['segments']} segments), ATE {num(p.get('ate_m'), '.3f')} m, "
            f"{num(p.get('ms_per_frame'), '.1f')} ms/frame"
        )
    return f"# {row['case']} (turn > {rep['turn_dps']:g} deg/s): " + "; ".join(parts)


def _poses_path(poses_dir: Path | None, name: str) -> Path | None:
    """``poses_dir/NAME.txt`` (the case name with "/" and spaces as "_"), or None."""
    if poses_dir is None:
        return None
    return poses_dir / (name.replace("/", "_").replace(" ", "_") + ".txt")


def kitti_case(config: VOConfig, repeat: int, poses_dir: Path | None = None) -> dict:
    seq = open_sequence(KITTI)
    t0 = time.perf_counter()
    frames = [seq[i] for i in range(len(seq))]
    decode = 1e3 * (time.perf_counter() - t0) / len(frames)
    gt = seq.gt_world_from_cam
    out = _poses_path(poses_dir, "kitti_seq1")
    return run_case("kitti_seq1", frames, seq.calib, gt, config, repeat, decode, poses_out=out)


def synthetic_case(
    config: VOConfig, repeat: int, frames: int, poses_dir: Path | None = None
) -> dict:
    calib = StereoCalib.from_intrinsics(
        fx=256.0, cx=255.5, cy=255.5, baseline=0.5, width=512, height=512
    )
    world = BoxWorld.corridor(seed=7)
    poses = forward_trajectory(frames, 5.0 / 30.0, 0.1)
    t0 = time.perf_counter()
    stereo = [world.frame(i, i / 30.0, p, calib) for i, p in enumerate(poses)]
    print(
        f"  (rendered {frames} synthetic frames in {time.perf_counter() - t0:.1f} s)",
        file=sys.stderr,
    )
    out = _poses_path(poses_dir, "synthetic512")
    return run_case("synthetic512", stereo, calib, poses, config, repeat, poses_out=out)


def folder_case(
    path: Path,
    config: VOConfig,
    repeat: int,
    limit: int | None,
    turn_dps: float = TURN_DPS,
    poses_dir: Path | None = None,
) -> dict:
    seq = open_sequence(path)
    n = len(seq) if limit is None else min(limit, len(seq))
    t0 = time.perf_counter()
    frames = [seq[i] for i in range(n)]
    decode = 1e3 * (time.perf_counter() - t0) / n
    gt = seq.gt_world_from_cam[:n] if seq.gt_world_from_cam is not None else None
    name = f"{path.parent.name}/{path.name}" + (
        f" {seq.meta.get('weather', '')}" if seq.meta else ""
    )
    out = _poses_path(poses_dir, name)
    return run_case(name, frames, seq.calib, gt, config, repeat, decode, turn_dps, out)


#: The stages of ``StereoOdometry`` in the order of a frame's work (``ba_*`` are parts of ``ba``).
STAGES = (
    "convert",
    "klt",
    "pnp",
    "detect",
    "stereo",
    "describe",
    "ba",
    "ba_build",
    "ba_optimize",
    "ba_marginals",
    "outliers",
    "refine",
)


def fmt_stages(row: dict) -> str:
    """CPU ms per frame by stage (the stages of :data:`STAGES`), and the rest of the CPU time
    (bookkeeping between the timed stages, the benchmark's own loop)."""
    cpu = row["cpu_ms_per_frame_by_stage"]
    names = [k for k in STAGES if k in cpu] + [k for k in cpu if k not in STAGES]
    rest = row["cpu_ms_per_frame"] - sum(v for k, v in cpu.items() if not k.startswith("ba_"))
    parts = ", ".join(f"{k} {cpu[k]:.2f}" for k in names)
    return f"CPU ms/frame by stage: {parts}; untimed {rest:.2f} (of {row['cpu_ms_per_frame']:.2f})"


def fmt(row: dict) -> str:
    parts = [
        f"{row['case']:<28} {row['size']:>9} {row['frames']:>5} fr",
        f"wall {row['wall_ms_per_frame']:6.1f} ms ({row['fps_wall']:5.1f} fps)",
        f"cpu {row['cpu_ms_per_frame']:6.1f} ms ({row['fps_cpu']:5.1f} fps)",
        f"kf {row['keyframes']:>4} lost {row['lost_frames']:>4}",
    ]
    if "drift_pct" in row:

        def num(key: str, spec: str = ".3f") -> str:  # None: too short for that metric
            return "-" if row[key] is None else format(row[key], spec)

        parts.append(
            f"drift {num('drift_pct')} % ATE {num('ate_m')} m "
            f"t_rel {num('t_rel_pct')} % r_rel {num('r_rel_deg_per_100m')} deg/100m "
            f"path {num('path_m', '.0f')} m"
        )
    return " | ".join(parts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", type=Path, default=[], help="recorded run folder(s)")
    ap.add_argument("--limit", type=int, default=None, help="first N frames of each --run")
    ap.add_argument("--no-kitti", action="store_true")
    ap.add_argument("--no-synthetic", action="store_true")
    ap.add_argument("--synthetic-frames", type=int, default=90)
    ap.add_argument("--repeat", type=int, default=1, help="best of N timings")
    ap.add_argument(
        "--threads", type=int, default=None, help="cv2.setNumThreads (default: OpenCV's)"
    )
    ap.add_argument("--config", type=Path, default=None, help="a VOConfig YAML")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one VOConfig field (YAML value), e.g. --set ba_iterations=2",
    )
    ap.add_argument("--json", type=Path, default=None, help="write the rows here")
    ap.add_argument(
        "--poses",
        type=Path,
        default=None,
        help="write each case's estimated poses (KITTI format) into this folder",
    )
    ap.add_argument(
        "--turn-dps",
        type=float,
        default=TURN_DPS,
        help="a frame step turns above this ground-truth yaw rate (deg/s)",
    )
    args = ap.parse_args()
    if args.threads is not None:
        cv2.setNumThreads(args.threads)
    config = VOConfig.load(args.config) if args.config else VOConfig()
    try:
        config = config.with_overrides(args.set)
    except UserError as exc:
        ap.error(str(exc))
    print(
        f"# cpu cores {os.cpu_count()}, OpenCV threads {cv2.getNumThreads()}, "
        f"load average {os.getloadavg()[0]:.1f} at start",
        flush=True,
    )
    rows = []
    if not args.no_kitti:
        rows.append(kitti_case(config, args.repeat, args.poses))
        print(fmt(rows[-1]), flush=True)
    if not args.no_synthetic:
        rows.append(synthetic_case(config, args.repeat, args.synthetic_frames, args.poses))
        print(fmt(rows[-1]), flush=True)
    for path in args.run:
        rows.append(folder_case(path, config, args.repeat, args.limit, args.turn_dps, args.poses))
        print(fmt(rows[-1]), flush=True)
    for row in rows:
        if "turns" in row:
            print(fmt_turns(row))
        print(f"# {row['case']}: {fmt_stages(row)}")
        stages = ", ".join(f"{k} {v:.1f}" for k, v in row["ms_per_frame_by_stage"].items())
        print(
            f"# {row['case']}: wall ms/frame by stage (ba_* are parts of ba): {stages}"
            + (
                f"; image decode {row['decode_ms_per_frame']:.1f} ms/frame (not in the timing)"
                if row.get("decode_ms_per_frame")
                else ""
            )
        )
    if args.json:
        from slamsteer.io.atomic import write_json

        write_json(args.json, rows)


if __name__ == "__main__":
    main()
