"""Benchmark of the stereo VO (speed and accuracy), printed as a table and optionally saved as JSON.

    .venv/bin/python eval/bench_vo.py                       # KITTI excerpt + synthetic 512x512
    .venv/bin/python eval/bench_vo.py --run /tmp/vo_runs/cloudy/run_000 --run ...  # recorded runs

Cases:
- ``kitti``: the 51 real KITTI frames of ``../shared/data/kitti_seq1`` (1226x370 grey), images
  decoded before timing (``decode_ms`` is reported apart), final drift, ATE, t_rel/r_rel.
- ``synthetic512``: a 512x512 stereo drive (5 m/s at 30 fps, gentle left turn) through the
  textured corridor of :mod:`slamsteer.vo.synthetic`, rendered before timing.
- ``--run PATH``: any recorded run (``slamsteer record``) or stereo folder with ground truth.

Speed is end to end through ``StereoOdometry.track`` (front end + keyframes + local BA,
amortised over every frame): wall time per frame, the process CPU time per frame (less
sensitive to other jobs on a shared machine) and the CPU split by stage. The machine's load
average is printed with the numbers: other jobs running at the same time slow every number.
Accuracy: final drift = |t_est_last - t_gt_last| / GT path length (both start at the identity);
ATE = RMSE of positions after a rigid (SE3, no scale) Umeyama alignment; t_rel (%) and r_rel
(deg/100 m) as KITTI's devkit computes them over 100..800 m segments where the path is long
enough, else over segments of a quarter of the path.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from slamsteer.geometry import invert  # noqa: E402
from slamsteer.io.calib import StereoCalib  # noqa: E402
from slamsteer.io.sequence import StereoFrame, open_sequence  # noqa: E402
from slamsteer.vo.config import VOConfig  # noqa: E402
from slamsteer.vo.odometry import StereoOdometry, rotation_angle_deg  # noqa: E402
from slamsteer.vo.synthetic import BoxWorld, forward_trajectory  # noqa: E402
from slamsteer.vo.types import TrackStatus  # noqa: E402

KITTI = Path(os.environ.get("SLAMSTEER_SHARED", REPO.parent / "shared")) / "data" / "kitti_seq1"


def umeyama_se3(est: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and translation aligning positions ``est`` (N, 3) onto ``gt`` (N, 3)."""
    me, mg = est.mean(0), gt.mean(0)
    u, _, vt = np.linalg.svd((est - me).T @ (gt - mg))
    d = np.eye(3)
    d[2, 2] = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ d @ u.T
    return rot, mg - rot @ me


def relative_errors(gt: np.ndarray, est: np.ndarray) -> tuple[float, float, list[float]]:
    """KITTI-devkit style t_rel (%) and r_rel (deg/100 m): mean over all start frames and
    segment lengths of the relative pose error over that path length."""
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))])
    total = dist[-1]
    lengths = [L for L in (100, 200, 300, 400, 500, 600, 700, 800) if L < total] or [total / 4]
    t_err, r_err = [], []
    for length in lengths:
        for i in range(0, len(gt), 1):
            j = int(np.searchsorted(dist, dist[i] + length))
            if j >= len(gt):
                break
            err = invert(invert(gt[i]) @ gt[j]) @ (invert(est[i]) @ est[j])
            t_err.append(np.linalg.norm(err[:3, 3]) / length)
            r_err.append(rotation_angle_deg(err[:3, :3]) / length)
    if not t_err:
        return float("nan"), float("nan"), lengths
    return 100 * float(np.mean(t_err)), 100 * float(np.mean(r_err)), lengths


def accuracy(gt: np.ndarray, est: np.ndarray) -> dict:
    """Final drift (%), ATE (m, SE3-aligned), t_rel (%), r_rel (deg/100 m), path length (m)."""
    gt = invert(gt[0]) @ gt  # both trajectories start at the identity
    est = invert(est[0]) @ est
    path = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())
    drift = float(np.linalg.norm(est[-1, :3, 3] - gt[-1, :3, 3]) / max(path, 1e-9))
    rot, trans = umeyama_se3(est[:, :3, 3], gt[:, :3, 3])
    aligned = est[:, :3, 3] @ rot.T + trans
    ate = float(np.sqrt(np.mean(np.sum((aligned - gt[:, :3, 3]) ** 2, axis=1))))
    t_rel, r_rel, lengths = relative_errors(gt, est)
    return {"path_m": path, "drift_pct": 100 * drift, "ate_m": ate, "t_rel_pct": t_rel,
            "r_rel_deg_per_100m": r_rel, "segments_m": [float(x) for x in lengths],
            "final_rot_err_deg": rotation_angle_deg(est[-1, :3, :3].T @ gt[-1, :3, :3])}


def run_case(name: str, frames: list[StereoFrame], calib: StereoCalib, gt: np.ndarray | None,
             config: VOConfig, repeat: int, decode_ms: float | None = None) -> dict:
    """Time StereoOdometry over preloaded ``frames`` ``repeat`` times (best wall time kept)."""
    best = None
    for _ in range(repeat):
        odo = StereoOdometry(calib, config)
        load0 = os.getloadavg()[0]
        w0, c0 = time.perf_counter(), time.process_time()
        for frame in frames:
            odo.track(frame)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        if best is None or wall < best[0]:
            best = (wall, cpu, odo.result(), load0)
    wall, cpu, res, load = best
    n = len(frames)
    out = {
        "case": name, "frames": n, "size": f"{calib.width}x{calib.height}",
        "wall_ms_per_frame": 1e3 * wall / n, "fps_wall": n / wall,
        "cpu_ms_per_frame": 1e3 * cpu / n, "fps_cpu": n / cpu,
        "decode_ms_per_frame": decode_ms,
        "keyframes": len(res.keyframes), "landmarks": len(res.landmarks_world),
        "lost_frames": sum(f.status == TrackStatus.LOST for f in res.frames),
        "lost_reasons": res.stats["lost_reasons"],
        "mean_inliers": res.stats["mean_inliers"],
        "cpu_ms_per_frame_by_stage": {k: 1e3 * v / n for k, v in res.stats["cpu_s"].items() if k != "total"},
        "loadavg_1min": load,
    }
    if gt is not None:
        out.update(accuracy(gt, np.array([f.world_from_cam for f in res.frames])))
    return out


def kitti_case(config: VOConfig, repeat: int) -> dict:
    seq = open_sequence(KITTI)
    t0 = time.perf_counter()
    frames = [seq[i] for i in range(len(seq))]
    decode = 1e3 * (time.perf_counter() - t0) / len(frames)
    return run_case("kitti_seq1", frames, seq.calib, seq.gt_world_from_cam, config, repeat, decode)


def synthetic_case(config: VOConfig, repeat: int, frames: int) -> dict:
    calib = StereoCalib.from_intrinsics(fx=256.0, cx=255.5, cy=255.5, baseline=0.5, width=512, height=512)
    world = BoxWorld.corridor(seed=7)
    poses = forward_trajectory(frames, 5.0 / 30.0, 0.1)
    t0 = time.perf_counter()
    stereo = [world.frame(i, i / 30.0, p, calib) for i, p in enumerate(poses)]
    print(f"  (rendered {frames} synthetic frames in {time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    return run_case("synthetic512", stereo, calib, poses, config, repeat)


def folder_case(path: Path, config: VOConfig, repeat: int, limit: int | None) -> dict:
    seq = open_sequence(path)
    n = len(seq) if limit is None else min(limit, len(seq))
    t0 = time.perf_counter()
    frames = [seq[i] for i in range(n)]
    decode = 1e3 * (time.perf_counter() - t0) / n
    gt = seq.gt_world_from_cam[:n] if seq.gt_world_from_cam is not None else None
    name = f"{path.parent.name}/{path.name}" + (f" {seq.meta.get('weather', '')}" if seq.meta else "")
    return run_case(name, frames, seq.calib, gt, config, repeat, decode)


def fmt(row: dict) -> str:
    parts = [f"{row['case']:<28} {row['size']:>9} {row['frames']:>5} fr",
             f"wall {row['wall_ms_per_frame']:6.1f} ms ({row['fps_wall']:5.1f} fps)",
             f"cpu {row['cpu_ms_per_frame']:6.1f} ms ({row['fps_cpu']:5.1f} fps)",
             f"kf {row['keyframes']:>4} lost {row['lost_frames']:>4}"]
    if "drift_pct" in row:
        parts.append(f"drift {row['drift_pct']:.3f} % ATE {row['ate_m']:.3f} m "
                     f"t_rel {row['t_rel_pct']:.3f} % r_rel {row['r_rel_deg_per_100m']:.3f} deg/100m "
                     f"path {row['path_m']:.0f} m")
    return " | ".join(parts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", type=Path, default=[], help="recorded run folder(s)")
    ap.add_argument("--limit", type=int, default=None, help="first N frames of each --run")
    ap.add_argument("--no-kitti", action="store_true")
    ap.add_argument("--no-synthetic", action="store_true")
    ap.add_argument("--synthetic-frames", type=int, default=90)
    ap.add_argument("--repeat", type=int, default=1, help="best of N timings")
    ap.add_argument("--threads", type=int, default=None, help="cv2.setNumThreads (default: OpenCV's)")
    ap.add_argument("--config", type=Path, default=None, help="a VOConfig YAML")
    ap.add_argument("--json", type=Path, default=None, help="write the rows here")
    args = ap.parse_args()
    if args.threads is not None:
        cv2.setNumThreads(args.threads)
    config = VOConfig.load(args.config) if args.config else VOConfig()
    print(f"# cpu cores {os.cpu_count()}, OpenCV threads {cv2.getNumThreads()}, "
          f"load average {os.getloadavg()[0]:.1f} at start", flush=True)
    rows = []
    if not args.no_kitti:
        rows.append(kitti_case(config, args.repeat))
        print(fmt(rows[-1]), flush=True)
    if not args.no_synthetic:
        rows.append(synthetic_case(config, args.repeat, args.synthetic_frames))
        print(fmt(rows[-1]), flush=True)
    for path in args.run:
        rows.append(folder_case(path, config, args.repeat, args.limit))
        print(fmt(rows[-1]), flush=True)
    for row in rows:
        stages = ", ".join(f"{k} {v:.1f}" for k, v in row["cpu_ms_per_frame_by_stage"].items())
        print(f"# {row['case']}: cpu ms/frame by stage: {stages}"
              + (f"; image decode {row['decode_ms_per_frame']:.1f} ms/frame (not in the timing)"
                 if row.get("decode_ms_per_frame") else ""))
    if args.json:
        from slamsteer.io.atomic import write_json

        write_json(args.json, rows)


if __name__ == "__main__":
    main()
