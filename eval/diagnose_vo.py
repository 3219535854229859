"""Which front-end stage limits the VO? Oracle runs on a recorded simulator run.

    python -m eval.diagnose_vo --run RUN [--limit 1800] [--set KEY=VALUE ...]

The run is tracked four times with the same :class:`~slamsteer.vo.odometry.StereoOdometry`:

- ``as is``;
- ``true disparity``: every stereo match is replaced by ``fx b / z`` of the renderer's depth at
  the keypoint (matches more than 1 px off are dropped, as a consistency check would);
- ``true flow``: every KLT track is moved to where the true motion and depth put it (the point of
  the previous frame back-projected with the rendered depth and re-projected with the
  ground-truth poses; tracks more than 1 px off are dropped);
- ``both``.

What stays is the estimation (PnP, keyframes, BA). The gap between the rows shows how much of the
error each measurement causes. Printed per row: the chord ratio (estimated / true distance between
frames 150 apart, summed: below 1 means the VO is short, i.e. a scale bias), KITTI devkit
t_rel / r_rel, ATE (SE(3)-aligned), final drift and lost frames, then the frame-to-frame
step-length ratio (estimated / true; mean and std, the "scatter") in turns (ground-truth yaw rate
above ``--turn-dps``) and on straights, as ``eval.bench_vo`` reports it.

This is a diagnosis tool: it reads the simulator (town, renderer, ground-truth poses), which the
pipeline itself never does (DESIGN.md section 6). It needs the run's ``meta.json`` (town,
weather, camera rig). Frames are decoded once into memory: 0.5 MB a pair at 512x512.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from eval.bench_vo import TURN_DPS, turn_report
from slamsteer.errors import UserError
from slamsteer.io.sequence import StereoFrame, open_sequence
from slamsteer.metrics import trajectory_metrics
from slamsteer.vo import odometry
from slamsteer.vo.config import VOConfig

MODES = ("as is", "true disparity", "true flow", "both")
CHORD_FRAMES = 150
TRUTH_MAX_PX = 1.0


class Oracle:
    """Ground-truth stand-ins for :func:`stereo_match` and :func:`track_features`, fed by the
    renderer's depth at the ground-truth left-camera poses ``world_from_cam`` (N, 4, 4)."""

    def __init__(self, run: Path, world_from_cam: np.ndarray) -> None:
        from slamsteer.camera import StereoRig
        from slamsteer.sim.render import Renderer
        from slamsteer.sim.town import load_town

        meta = json.loads((run / "meta.json").read_text())
        rig = meta["camera_rig"]
        self.rig = StereoRig(
            width=rig["width"],
            height=rig["height"],
            hfov_deg=rig["hfov_deg"],
            baseline=rig["baseline"],
        )
        self.weather = meta["weather"]
        self.K = self.rig.K
        self.poses = world_from_cam
        self.renderer = Renderer(
            load_town(meta["town"]).scene(), rig["width"], rig["height"], self.K
        )
        self.frame = 0
        self._depth: dict[int, np.ndarray] = {}
        self.stereo_match = odometry.stereo_match
        self.track_features = odometry.track_features

    def depth(self, i: int) -> np.ndarray:
        """(H, W) float32 metres along z of frame ``i``'s left camera (inf on sky)."""
        if i not in self._depth:
            if len(self._depth) > 2:
                self._depth.pop(min(self._depth))
            out = self.renderer.render(self.poses[i], self.weather, depth=True)
            self._depth[i] = out.depth[0]
        return self._depth[i]

    @staticmethod
    def _sample(image: np.ndarray, pts: np.ndarray) -> np.ndarray:
        xy = pts.astype(np.float32).reshape(-1, 1, 2)
        return cv2.remap(image, xy[..., 0], xy[..., 1], cv2.INTER_LINEAR).reshape(-1)

    def true_stereo(self, left, right, pts, guess, config, levels=None):
        disparity, ok = self.stereo_match(left, right, pts, guess, config, levels)
        if len(pts) == 0:
            return disparity, ok
        truth = self.K[0, 0] * self.rig.baseline / self._sample(self.depth(self.frame), pts)
        ok = ok & np.isfinite(truth) & (np.abs(disparity - truth) <= TRUTH_MAX_PX)
        return np.where(ok, truth, disparity), ok

    def true_flow(self, prev, cur, pts, guess, config):
        tracked, ok = self.track_features(prev, cur, pts, guess, config)
        if len(pts) == 0 or self.frame == 0:
            return tracked, ok
        z = self._sample(self.depth(self.frame - 1), pts)
        K = self.K
        cam = np.stack(
            [(pts[:, 0] - K[0, 2]) / K[0, 0] * z, (pts[:, 1] - K[1, 2]) / K[1, 1] * z, z], axis=1
        )
        cur_from_prev = np.linalg.inv(self.poses[self.frame]) @ self.poses[self.frame - 1]
        with np.errstate(invalid="ignore", divide="ignore"):
            p = cam @ cur_from_prev[:3, :3].T + cur_from_prev[:3, 3]
            uv = np.stack(
                [K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]],
                axis=1,
            )
            good = ok & np.isfinite(uv).all(axis=1) & (p[:, 2] > 0)
            good &= np.linalg.norm(uv - tracked, axis=1) <= TRUTH_MAX_PX
        return np.where(good[:, None], uv, tracked).astype(np.float32), good

    def install(self, mode: str) -> None:
        """Put the stand-ins of ``mode`` into :mod:`slamsteer.vo.odometry` (or the real ones)."""
        both = mode == "both"
        odometry.stereo_match = (
            self.true_stereo if both or mode == "true disparity" else self.stereo_match
        )
        odometry.track_features = (
            self.true_flow if both or mode == "true flow" else self.track_features
        )


def chord_ratio(gt: np.ndarray, est: np.ndarray, step: int = CHORD_FRAMES) -> float:
    """Sum of estimated over true distances between frames ``step`` apart (every 10th start)."""
    if len(gt) <= step:
        step = max(1, len(gt) // 2)
    i = np.arange(0, len(gt) - step, 10)
    true = np.linalg.norm(gt[i + step, :3, 3] - gt[i, :3, 3], axis=1).sum()
    found = np.linalg.norm(est[i + step, :3, 3] - est[i, :3, 3], axis=1).sum()
    return float(found / true) if true > 0 else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, type=Path, help="a recorded run (slamsteer record)")
    ap.add_argument("--limit", type=int, default=1800, help="first N frames (0: all)")
    ap.add_argument("--mode", action="append", choices=MODES, help="only these rows")
    ap.add_argument(
        "--turn-dps", type=float, default=TURN_DPS, help="a step turns above this GT yaw rate"
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one VOConfig field (YAML value)",
    )
    args = ap.parse_args()

    seq = open_sequence(args.run)
    if seq.gt_world_from_cam is None or not (args.run / "meta.json").exists():
        sys.exit(f"{args.run}: needs gt/poses.txt and meta.json (a run of slamsteer record)")
    n = len(seq) if args.limit <= 0 else min(args.limit, len(seq))
    try:
        config = VOConfig().with_overrides(args.set)
    except UserError as exc:
        ap.error(str(exc))
    t0 = time.perf_counter()
    frames = [seq[i] for i in range(n)]
    gray = [f.gray() for f in frames]
    print(f"# {args.run}: {n} frames decoded in {time.perf_counter() - t0:.1f} s", flush=True)
    gt = seq.gt_world_from_cam[:n]
    oracle = Oracle(args.run, gt)
    print(
        f"{'front end':16s} {'chord ratio':>11s} {'t_rel %':>8s} {'r_rel deg/100m':>15s} "
        f"{'ATE m':>7s} {'drift %':>8s} {'lost':>5s} | step ratio mean/std: turns, straights"
    )
    times = np.array([f.timestamp for f in frames])
    try:
        for mode in args.mode or MODES:
            oracle.install(mode)
            vo = odometry.StereoOdometry(seq.calib, config)
            for i, (f, (left, right)) in enumerate(zip(frames, gray)):
                oracle.frame = i
                vo.track(StereoFrame(f.index, f.timestamp, left, right, f.calib))
            res = vo.result()
            est = np.stack([f.world_from_cam for f in res.frames])
            m = trajectory_metrics(gt, est, align="se3", segments="auto")
            rep = turn_report(gt, est, times, args.turn_dps)
            print(
                f"{mode:16s} {chord_ratio(gt, est):11.5f} {m['kitti']['t_rel_pct']:8.3f} "
                f"{m['kitti']['r_rel_deg_per_100m']:15.3f} {m['ate']['rmse_m']:7.3f} "
                f"{m['drift']['trans_pct']:8.3f} {res.stats['lost_frames']:5d} | "
                + ", ".join(
                    f"{rep[p]['ratio_mean']:.4f}/{rep[p]['ratio_std']:.4f}"
                    if rep[p]["ratio_std"] is not None
                    else "-"
                    for p in ("turn", "straight")
                ),
                flush=True,
            )
    finally:
        oracle.install("as is")
        oracle.renderer.close()


if __name__ == "__main__":
    main()
