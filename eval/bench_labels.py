"""Benchmark and dx study of ``slamsteer labels``.

Without ``--map`` it writes a synthetic multi-run map (files only, like build-map would): a
town-like route of straights and 90-degree corners (radius 6-12 m), drivers with their own lateral
preference (+-0.5 m) and sway, slowing for corners (5 m/s cruise, 30 fps), ground truth in a z-up
world, map poses in the first camera's frame (y down) with simulated pose noise (white + a slow
random walk, both printed: this is NOT measured VO noise). The true steering is the bicycle
steering of the rear-axle path, atan(L * curvature).

It then times (1) the label math alone and (2) the whole runner with 512x512 -> 128x128 images,
and prints the dx sweep of the report (label quality vs ground truth for several dx).

    python -m eval.bench_labels [--runs 4] [--noise-mm 2] [--map MAP]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from slamsteer.geometry import invert, make_pose, rot_z, vehicle_from_cam
from slamsteer.io.poses import write_kitti_poses
from slamsteer.labels.config import LabelConfig

WHEELBASE = 2.7
MOUNT = vehicle_from_cam(1.6, 0.0, 1.5, pitch=np.radians(3.0))


def centreline(step: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xy (N,2), heading (N,), curvature (N,)) of a route: straights and corners (left/right)."""
    pieces = [
        (40, 0),
        (10, +1 / 10),
        (30, 0),
        (9.4, -1 / 6),
        (25, 0),
        (14, +1 / 9),
        (35, 0),
        (18.8, -1 / 12),
        (40, 0),
    ]
    kappa = np.concatenate([np.full(int(length / step), k) for length, k in pieces])
    heading = np.concatenate([[0.0], np.cumsum(kappa[:-1] * step)])
    xy = np.concatenate(
        [[[0.0, 0.0]], np.cumsum(step * np.stack([np.cos(heading), np.sin(heading)], 1)[:-1], 0)]
    )
    return xy, heading, kappa


def driver_path(xy, heading, preference, sway, phase):
    """Rear-axle path offset LEFT of the centreline, smoothed; returns (xy, yaw, curvature, arc)."""
    from scipy.ndimage import gaussian_filter1d

    s = np.arange(len(xy)) * 0.05
    off = preference + sway * np.sin(2 * np.pi * s / 70.0 + phase)
    normal = np.stack([-np.sin(heading), np.cos(heading)], 1)
    p = gaussian_filter1d(
        xy + off[:, None] * normal, sigma=20, axis=0, mode="nearest"
    )  # 1 m smoothing
    d = np.gradient(p, axis=0)
    dd = np.gradient(d, axis=0)
    yaw = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    curv = (d[:, 0] * dd[:, 1] - d[:, 1] * dd[:, 0]) / np.linalg.norm(d, axis=1) ** 3
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    return p, yaw, curv, arc


def sample_run(p, yaw, curv, arc, fps=30.0, cruise=5.0, max_lat_acc=2.5):
    """Frames at ``fps`` with the speed lowered in corners; returns GT poses and steering."""
    speed_of_s = np.minimum(cruise, np.sqrt(max_lat_acc / np.maximum(np.abs(curv), 1e-6)))
    t_of_s = np.concatenate([[0.0], np.cumsum(np.diff(arc) / speed_of_s[1:])])
    t = np.arange(0.0, t_of_s[-1], 1.0 / fps)
    s = np.interp(t, t_of_s, arc)
    x, y = np.interp(s, arc, p[:, 0]), np.interp(s, arc, p[:, 1])
    h, k = np.interp(s, arc, yaw), np.interp(s, arc, curv)
    poses = np.stack([make_pose(rot_z(a), (b, c, 0.0)) @ MOUNT for a, b, c in zip(h, x, y)])
    return poses, np.arctan(WHEELBASE * k), t


def write_synthetic(
    root: Path, runs: int, noise_mm: float, drift_deg: float, seed: int = 0
) -> Path:
    import cv2

    rng = np.random.default_rng(seed)
    xy, heading, _ = centreline()
    prefs = np.linspace(-0.5, 0.5, runs)
    rng.shuffle(prefs)
    entries, origin = [], None
    # one smooth, textured 512x512 frame (PNG of about the size of a rendered one), hard-linked
    yy, xx = np.mgrid[0:512, 0:512]
    base = np.stack([(xx / 2) % 256, (yy / 2) % 256, (xx + yy) / 4 % 256], -1).astype(np.float32)
    base += cv2.GaussianBlur(rng.normal(0, 40, (512, 512, 3)).astype(np.float32), (0, 0), 1.5)
    _, frame_png = cv2.imencode(
        ".png", np.clip(base, 0, 255).astype(np.uint8), [cv2.IMWRITE_PNG_COMPRESSION, 3]
    )
    (root / "frame.png").write_bytes(frame_png.tobytes())
    for r, pref in enumerate(prefs):
        name = f"run_{r:03d}"
        gt, steering, times = sample_run(
            *driver_path(xy, heading, pref, 0.15, rng.uniform(0, 6.28))
        )
        origin = gt[0] if origin is None else origin
        run = root / "rec" / name
        for side in ("image_2", "image_3"):
            (run / side).mkdir(parents=True)
        for i in range(len(gt)):
            for side in ("image_2", "image_3"):
                os.link(root / "frame.png", run / side / f"{i:06d}.png")
        (run / "calib.txt").write_text(
            "P2: 256 0 256 0 0 256 256 0 0 0 1 0\nP3: 256 0 256 -128 0 256 256 0 0 0 1 0\n"
        )
        (run / "times.txt").write_text("".join(f"{v:.6f}\n" for v in times))
        (run / "meta.json").write_text(
            json.dumps(
                {
                    "weather": "CloudyNoon",
                    "fps": 30.0,
                    "preference": pref,
                    "camera_rig": {"vehicle_from_cam": MOUNT.tolist()},
                }
            )
        )
        (run / "gt").mkdir()
        write_kitti_poses(run / "gt" / "poses.txt", gt)
        with open(run / "gt" / "vehicle.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(
                ["frame", "time", "x", "y", "yaw", "speed", "steering_rad", "lateral_offset_m"]
            )
            w.writerows([i, times[i], 0, 0, 0, 0, steering[i], pref] for i in range(len(gt)))
        # map poses: GT in the reference's first-camera frame, with pose noise
        mp = invert(origin) @ gt
        walk = np.cumsum(rng.normal(0, np.radians(drift_deg) / np.sqrt(len(gt)), len(gt)))
        for i in range(len(mp)):
            c, s = np.cos(walk[i]), np.sin(walk[i])
            yaw_noise = np.array(
                [[c, 0, s], [0, 1, 0], [-s, 0, c]]
            )  # about the camera y (vertical) axis
            mp[i, :3, :3] = yaw_noise @ mp[i, :3, :3]
        mp[:, :3, 3] += rng.normal(0, noise_mm / 1000.0, (len(mp), 3))
        d = root / "map" / "runs" / name
        d.mkdir(parents=True)
        write_kitti_poses(d / "poses_kitti.txt", mp)
        (d / "status.csv").write_text(
            "frame,status,inliers\n"
            + "".join(f"{i},{'tracked' if r == 0 else 'relocalized'},200\n" for i in range(len(mp)))
        )
        entries.append({"name": name, "path": str(run), "frames": len(mp)})
    (root / "map" / "map.json").write_text(
        json.dumps({"version": 1, "runs": entries, "reference_run": None, "calibration": {}})
    )
    return root / "map"


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--map", type=Path, help="a real map folder (default: a synthetic one)")
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument(
        "--noise-mm", type=float, default=2.0, help="white position noise of map poses (synthetic)"
    )
    ap.add_argument(
        "--drift-deg", type=float, default=0.5, help="random-walk yaw drift over a run (synthetic)"
    )
    ap.add_argument("--dx", type=float, default=None)
    ap.add_argument("--label-point", choices=["rear_axle", "camera"], default="rear_axle")
    ap.add_argument("--smooth", type=float, default=None, help="smooth_m of the config")
    ap.add_argument("--smoother", choices=["nonholonomic", "gaussian", "none"], default=None)
    ap.add_argument("--no-images", action="store_true", help="skip the timed run with images")
    ap.add_argument("--sweep", type=float, nargs="+", default=[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0])
    args = ap.parse_args()

    from slamsteer.labels import smooth
    from slamsteer.labels.dataset import _keep, _run_meta, build_dataset, label_points
    from slamsteer.labels.label import label_runs, smoother_used
    from slamsteer.labels.local import move_to_point
    from slamsteer.labels.mapfolder import read_map
    from slamsteer.mapping.reference import choose_reference

    extra = {"dx_m": args.dx} if args.dx else {}
    if args.smooth is not None:
        extra["smooth_m"] = args.smooth
    if args.smoother is not None:
        extra["smoother"] = args.smoother
    cfg = LabelConfig(report_dx_m=args.sweep, label_point=args.label_point, **extra)
    with tempfile.TemporaryDirectory(prefix="bench_labels_") as tmp:
        tmp = Path(tmp)
        if args.map is None:
            t0 = time.perf_counter()
            map_dir = write_synthetic(tmp, args.runs, args.noise_mm, args.drift_deg)
            print(
                f"frame.png {(tmp / 'frame.png').stat().st_size / 1024:.0f} KiB; synthetic map: "
                f"{args.runs} runs, pose noise {args.noise_mm} mm white + {args.drift_deg} deg yaw "
                f"random walk per run (written in {time.perf_counter() - t0:.1f} s)"
            )
        else:
            map_dir = args.map
        folder = read_map(map_dir)
        keep = _keep(folder, cfg)
        points, forward = label_points(
            {n: _run_meta(r.path, len(r.world_from_cam)) for n, r in folder.runs.items()}, cfg
        )
        trajectories = {
            n: r.world_from_cam if points[n] is None else move_to_point(r.world_from_cam, points[n])
            for n, r in folder.runs.items()
        }
        n_frames = sum(len(t) for t in trajectories.values())
        t0 = time.perf_counter()
        ref, _ = choose_reference({n: t[keep[n]] for n, t in trajectories.items()})
        t_ref = time.perf_counter() - t0
        reps = 5
        t0 = time.perf_counter()
        for _ in range(reps):
            smooth.clear_cache()  # time the path smoothing every time, as one labels run does
            labels, _ = label_runs(trajectories, ref, cfg, keep, forward=forward)
        t_lab = (time.perf_counter() - t0) / reps
        n_lab = sum(len(v) for v in labels.values())
        print(
            f"label point: {args.label_point}, smoother {cfg.smoother} (used: "
            f"{', '.join(sorted({smoother_used(cfg, forward.get(n)) for n in trajectories}))}), "
            f"smooth_m {cfg.smooth_m}"
        )
        print(
            f"{n_frames} frames, {n_lab} labelled at dx {cfg.dx_m} m; reference {ref} (chosen in "
            f"{t_ref * 1e3:.0f} ms)"
        )
        print(
            f"label math: {t_lab * 1e3:.1f} ms = {n_lab / t_lab:,.0f} labelled frames/s (mean of "
            f"{reps})"
        )
        t0 = time.perf_counter()
        report = build_dataset(map_dir, tmp / "ds_noimg", cfg, images=False, progress=False)
        t_noimg = time.perf_counter() - t0
        print(
            f"runner without images (incl. GT labels, dx sweep of {len(cfg.report_dx_m)}, parquet, "
            f"plot): {t_noimg:.2f} s = {report['frames_labelled'] / t_noimg:,.0f} labelled "
            "frames/s"
        )
        if not args.no_images:
            t0 = time.perf_counter()
            report = build_dataset(map_dir, tmp / "ds", cfg, images=True, progress=False)
            t_all = time.perf_counter() - t0
            print(
                f"runner with images ({cfg.workers} threads): {t_all:.2f} s = "
                f"{report['frames_labelled'] / t_all:,.0f} labelled frames/s (images "
                f"{report['timing_s']['images']:.2f} s)"
            )
        o, ref_m = report["overall"], report["reference_run_metrics"]
        print(
            f"at dx {cfg.dx_m}: dy MAE vs GT {100 * o['dy_mae_m']:.2f} cm, corr "
            f"{o['dy_correlation']:.4f}, sign agreement {100 * o['sign_agreement_turning']:.1f} % "
            f"of {o['frames_turning']} turning frames (reference run "
            f"{100 * ref_m['sign_agreement_turning']:.1f} %), commands {report['commands']}"
        )
        print("\ndx sweep (all runs; steering MAE on the reference run vs the true steering):")
        print(
            f"{'dx m':>6} {'frames':>7} {'dy MAE cm':>10} {'corr':>7} {'sign %':>7} "
            f"{'ref sign %':>10} {'own sign %':>10} {'ref MAE deg':>11}"
        )
        for r in report["dx_sweep"]:
            if "error" in r:
                print(f"{r['dx_m']:>6g}  {r['error']}")
                continue
            print(
                f"{r['dx_m']:>6g} {r['frames']:>7d} {100 * r['dy_mae_m']:>10.3f} "
                f"{r['dy_correlation']:>7.4f} {100 * (r['sign_agreement_turning'] or 0):>7.1f} "
                f"{100 * (r['reference_sign_agreement_turning'] or 0):>10.1f} "
                f"{100 * (r['own_path_sign_agreement_turning'] or 0):>10.1f} "
                f"{r['reference_steering_mae_deg']:>11.3f}"
            )
        print(f"\nchoice: {report['dx_choice']['reason']}")
        if os.environ.get("BENCH_LABELS_KEEP"):
            import shutil

            shutil.copytree(tmp / "ds", os.environ["BENCH_LABELS_KEEP"], dirs_exist_ok=True)


if __name__ == "__main__":
    main()
