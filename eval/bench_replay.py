"""Benchmark and validation of the replay world (issue 15) on a densified town1 map.

The town renderer is the truth: the map's ground frame is brought into the town's locally
(:class:`LocalWarp`: the rigid motion of the reference run's nearest frame from its map pose to
its gt/vehicle.csv pose; a global rigid fit is printed for scale), analysis only; the replay
itself never reads ground truth. Parts (``--parts``, comma-separated; the machine is shared,
so the load average is printed beside every timing):

- ``renderers``: the two mesh renderers of :mod:`slamsteer.replay.render` on the same poses
  (B = 32 cameras a call, 256x256): cameras/s and the mesh's size;
- ``speed``: control steps/s of the drive loop on the replay (``--checkpoint`` network,
  ``--batch`` episodes side by side, ``render256`` observations);
- ``corridor``: the corridor's band (centre, left and right edges) against the true lane
  (town1's lane centre and edges, ``Town.lateral_of``) along the reference: mean / max
  difference;
- ``fidelity``: replay against town render at the same pose, at ``--stations`` stations of
  each of the closed part's first ``--episodes`` episodes (where the town episodes drive),
  shifted -2..2 m and turned -15..15 deg: PSNR, SSIM and, with ``--checkpoint``, the
  controller's dy on both (bias dy_replay - dy_town on corners and straights, scatter, median
  |difference|, correlation, the recovery gain: dy's slope against offset and yaw on each) and
  which image regions make the difference (swaps: the town image with the replay's pixels of
  one region, the replay's with the town's: holes, markings, asphalt, sidewalk, grass, sky,
  buildings, trees and poles by the town's material ids); ``--figure`` the images and a dy
  plot, on the drive loop's observations (128x128 from 256 renders);
- ``closed``: in-lane ratios of pure-pursuit, zero and the ``--controllers`` checkpoints on
  the replay's corridor episodes and on the same stretches in the town (the route brought into
  the town frame; the town's true lanes judge), side by side, and their Spearman rank
  correlation;
- ``real``: a map of real data (no truth renderer; ``--real-run RUN`` builds it first with
  ``build-map --dense`` and the real-street settings): the replay through the drive loop's
  camera (the map's intrinsics and mount) at the reference's recorded planar poses, shifted
  0..2 m and turned 0..15 deg, against the recorded frame of the unshifted pose; with
  ``--checkpoint`` the controller's mean dy on both;
- ``leak``: a controller that sees only the replay's hole mask (ridge regression of the
  label's dy from the 16x16-pooled mask, fitted on renders at random offsets and yaws along
  the corridor) driven on the replay: if it keeps its lane, the holes hand it the pose.

    python -m eval.bench_replay --map /tmp/replay/map --parts renderers,corridor,fidelity \\
        --checkpoint /tmp/lap3/t_vo_multi/best.pt

Why gt_labels drove worse on the replay, and the fix (/tmp/replay4/map: /tmp/replay/map with
``slamsteer densify MAP --ground-only``: the ground texture, 2.61 M texels of 8 cm, its ground
decimated 870,724 -> 130,607 triangles, and 863 far views; 210 + 170 + 53 s, load 10-14;
far cells from 15 m in the fidelity and the first closed runs, from 8 m in the last ones):

- fidelity (``--parts fidelity --episodes 40 --stations 3 --checkpoint t_gt_labels``, 120
  stations, 57 on corners, load 13-18), before (``--no-ground-texture --no-far-views
  --no-ground-decimation``) / after: PSNR at the station 19.29 / 26.64 dB (SSIM 0.699 /
  0.895), at 1 m 19.21 / 22.67, at 2 m 18.64 / 20.23, at 15 deg 18.60 / 21.30; dy bias
  (replay - town) at the station +7.0 / +0.4 cm, at +0.5 m +18.8 / +2.3, at -0.5 m -6.9 /
  -2.1, at +5 deg +18.8 / +1.7, at -10 deg -11.3 / -1.3; median |difference| 7-23 / 1.5-4.1
  cm; the recovery gain (dy's slope, |d| <= 1 m) town -0.326 m/m, replay -0.213 before
  (65 %) / -0.302 after (93 %), against the yaw (|psi| <= 10 deg) -4.11 cm/deg, replay -2.70
  (66 %) / -3.97 (97 %). So the cause was a replay that answered an offset with two thirds of
  the town's dy (and a bias of up to 19 cm toward the left at small offsets): the car
  recovered too little. The swaps say where (before): the lane markings (the town image with
  the replay's markings moves dy by |12-16| cm at +-0.5 m, +-5 and -10 deg, the replay's image
  with the town's markings removes 10-14 cm of it; the fused vertex colours have them 35-49
  grey levels too dark and smeared), the holes (43 % of the pixels: the sky and everything
  beyond the fused 15 m as a row-mean grey band; |5-14| cm, the most at +15 deg) and the
  sidewalk (|3-8| cm at -1, -0.5 m and -15 deg); asphalt, grass, sky, buildings, trees
  under 3 cm. The ground texture alone (markings fixed, holes not) took gt_labels'
  closed-loop gap from -0.089 to -0.073 [-0.115, -0.034]; with the far views it is within
  the target (the closed bullet below); after both every swap is under 3.8 cm;
- closed (``--parts closed --episodes 40 --controllers
  pure-pursuit,zero,/tmp/lap3/t_gt_labels/best.pt``, after, load 11-14): gt_labels replay
  0.716 [0.619, 0.822] / town 0.725 [0.631, 0.833], replay - town -0.009 [-0.031, +0.016]
  (before -0.089 [-0.133, -0.048]; its paths in the town's lanes 0.740); zero 0.397 / 0.355
  (+0.041 [-0.012, +0.105], the same as before: it sees no image); pure-pursuit 1.000 /
  1.000; Spearman 1.0; vo_multi (``--controllers /tmp/lap3/t_vo_multi/best.pt``, load
  12-18) 0.774 [0.689, 0.849] / 0.760 [0.676, 0.849], +0.014 [-0.024, +0.057]: every
  controller within 0.05, the same ranking over the four. Without the ground decimation the
  same run gave gt_labels 0.717, -0.008 [-0.031, +0.017];
- speed (``--parts speed --episodes 15 --checkpoint t_vo_multi``, before / after run
  alternately, two rounds, load 9-11): CPU per step 13.40 / 12.80 and 12.91 / 14.00 ms
  (27.0 / 34.2 and 30.6 / 27.0 steps/s): the same within the load's noise. The texture and
  the views cost about what the ground's decimation saves: the fused ground textured
  (``--no-ground-decimation``) 18.59 ms against 14.93 / 15.82 before / after in that round;
  the holes' row colours only where no view paints them saves a little more, the pixels
  bit-identical (64 shifted and turned renders). Then far cells from 8 m instead of 15
  (``--lod-m``, the world's default since): the same command, alternately, ``--lod-m 15`` /
  ``8``: 13.00 / 10.43 ms (17.4 / 27.3 steps/s, load 13-23) and 12.76 / 12.70 ms (30.1 /
  59.8 steps/s, load 7.5-12, the 15 m run beside a closed-loop run of mine): in the loop the
  CPU gain shows in one round of two; per 256 camera, 64 stations, best of two: 14.32 / 10.35
  ms. The closed loop with it (the closed command above, load 8-24): gt_labels 0.715 [0.617,
  0.819] / 0.725, -0.011 [-0.031, +0.012]; vo_multi 0.772 [0.686, 0.850] / 0.760, +0.012
  [-0.025, +0.054]; zero and pure-pursuit as above; Spearman 1.0. 200 steps/s stays out of
  reach on these shared cores (llvmpipe's geometry work).

Speed, session 9 (/tmp/replay4/map; loads 16-23 on the 2 shared cores, so CPU per unit):

- per camera (the world's renderer, 90 cameras shifted -2..2 m and turned -15..15 deg, batches
  of 15, main's renderer and this one alternately in one process, 3 rounds, load 16-18): 8.75
  ms of CPU per 256 camera on main (far cells from 8 m) against 6.04 now (far cells from 4 m,
  the world's default since; its images 47.9 dB from 8 m's), 6.92 with far cells still from 8
  m (13 of 5.9 M pixels apart: the backdrop's rounding ties). What went: the backdrop's view
  pixels by one nearest-neighbour homography warp per camera (1.59 -> 0.65 ms), the readback
  split by OpenCV (0.38 -> 0.05 ms), far cells from 4 m (about 1 ms). Where the rest goes
  (``perf``): 46 % on the calling thread (llvmpipe's vertex work, setup and binning, 14 points
  of it Python and numpy), 54 % on llvmpipe's two rasteriser threads; a camera that draws
  nothing costs about 1 ms (clear, readback), a 64x64 render of the same cameras 60 % of a
  256 one; drawing the cells front to back saved nothing. Measured and left off: a second,
  coarser copy (``MeshRenderer(lod_far=(m, voxel))``) from 20 m at 1.2 m, 4.99 ms against 6.11
  but 33.8 dB from 8 m's images (from 12 m: 4.47 ms, 32.0 dB); culling back or front faces
  (38 dB or a broken image); the ground texture's nearest mip level (38 dB); 0.4 m clusters
  for the copy (more triangles, slower);
- the loop (``--parts speed --episodes 15 --checkpoint t_vo_multi``, main then this code back
  to back, load 18-20): 9.88 / 8.26 ms of CPU per step (render 8.95 / 7.15, controller 0.73 /
  0.88, lane 0.16 / 0.18), 101 / 121 steps per CPU second, 18.9 / 32.7 steps/s wall, 1518
  steps each. **200 steps/s is not met**: it needs about 5 ms of CPU a step with both
  cores free; llvmpipe's per-triangle work is the bound (fewer triangles per camera or a GPU);
- the images with far cells from 4 m (``--parts fidelity --episodes 40 --stations 3
  --checkpoint t_gt_labels``, load 15-18) / from 8 m (the same with ``--lod-m 8``, load
  17-23; session 8's figures were from 15 m: 26.64 dB, SSIM 0.895): PSNR at the station 26.35
  / 26.46 dB (SSIM 0.885 / 0.889), at +1 m 22.42 / 22.56, at +2 m 20.06 / 20.16, at +15 deg
  21.17 / 21.27; dy bias at the station +0.4 / +0.4 cm; the recovery gain against the offset
  -0.294 / -0.300 m/m (town -0.326: 90 / 92 %), against the yaw -3.94 / -3.95 cm/deg (town
  -4.11: 96 / 96 %). Closed loop from 4 m (``--parts closed --episodes 40 --controllers
  pure-pursuit,zero,t_gt_labels``, load 17-22): gt_labels 0.715 [0.618, 0.820] / town 0.725
  [0.631, 0.833], replay - town -0.010 [-0.031, +0.012] (from 8 m last session: -0.011
  [-0.031, +0.012]); zero +0.041 [-0.012, +0.105]; pure pursuit 0; Spearman 1.0 over 3.
  The leak check from 8 m (``--parts fidelity,leak --lod-m 8 --episodes 40 --leak-samples
  640``, load 18-21): the hole-mask regression's held-out R^2 0.466, in lane 0.522 against
  zero's 0.397 and pure pursuit's 1.000 over 40 episodes: it does not keep its lane; it beats
  zero by 0.125, as before (0.503 against 0.378 on 15 episodes, R^2 0.29, before the
  corridor's fixes and the far views), the regression's R^2 higher: the holes' outline tells
  the pose a little.

Speed on quiet cores, session 11 (the study jobs stopped for the run, load average 2.5 falling
to 1.8, the minute's average still holding the jobs' load): ``--parts speed --episodes 15
--rounds 3 --checkpoint t_vo_multi`` on /tmp/replay4/map, the replay and the town's own
renderer alternating on the same stretches: replay 233.6 / 208.8 / 196.1 steps/s (6.61 /
7.23 / 7.81 ms of CPU a step, render 5.69-6.73), median **208.8**; town 198.2 / 193.4 / 192.3,
median 193.4; replay / town 1.08. So the 200 steps/s of the issue holds on the median round
with the two cores free, without margin (the third round 196), and the replay is as fast as the
town renderer of issue 8; the session-9 figures above were the load's, not the code's.
``slamsteer densify`` of the 988 m one-run map (/tmp/replay5/map1b's copy without ``dense/``,
863 keyframes, the same quiet cores, ``/usr/bin/time``): 87.8 s wall, 68.4 s user + 29.7 s
system, peak RSS 2.2 GB (fusion 27 s, extraction 5, ground decimation 14, ground texture 47,
far views 6); mesh 902,786 vertices, 1,575,690 triangles, 67 MiB; the grid 234 MiB.

Figures on /tmp/replay/map (the 3-lap town1 map of /tmp/lap3 densified with the defaults: 2.23 M
triangles), load average 19-27 on the 2 shared cores, so per CPU second where it says so:

- speed (``--parts speed --checkpoint vo_multi --episodes 15``, batch 32, far cells
  simplified): 13.5 control steps/s over 1457 steps (render 78.5 s, network 27.2 s), load
  12.7: the 200 steps/s target is not met on these shared cores. Two changes that keep every
  pixel (64 renders bit-exact, an 8-episode drive's episodes.parquet identical to the code
  before): the backdrop computes its rows for the hole pixels only, and the mesh's vertices
  are numbered in the order the sorted triangles first use them. The same command run
  alternately on the code before and after (two rounds each): backdrop only, load 11.8-12.7,
  before 28.6 / 29.0 steps/s, 15.7 / 16.1 ms of CPU per step, after 32.5 / 35.7 steps/s,
  14.2 / 12.7 ms; both, load 8.8-12.7, before 36.9 / 40.0 steps/s, 15.7 / 15.0 ms, after
  42.6 / 41.4 steps/s, 11.8 / 13.0 ms (render 10.9 / 11.9, network 0.77 / 0.86, lane queries
  0.16 / 0.19): 84.5 / 77.1 steps per CPU second against 63.7 / 66.8. The bound is llvmpipe's
  geometry work on the calling thread: about 10 ms of CPU per 256x256 camera for the ~54 k
  triangles it draws (a camera that draws nothing costs 1.9 ms; the backdrop 1.9 ms, before
  3.3). Measured and left out (64 poses, images against
  the default's): far cells from 10 m instead of 15 m, 1.2x less CPU per camera, observations
  38.2 dB from the default's, the network's dy 0.28 cm median (max 2.2) apart; 8 m 1.3x, 35.1
  dB, 0.61 cm; culling front faces 1.07x, 45.9 dB; culling each run of 256 triangles against
  the frustum (exact) drew 13 % fewer triangles and saved nothing; LP_NUM_THREADS 0, 1 or 2
  the same. So 200 steps/s on 2 cores needs about 3x fewer triangles per camera (or a GPU);
- renderers (``--poses 32``, load 9-10 this time): GL 39.3 cameras per CPU second (17.3/s
  wall), with the far cells (beyond 15 m) from the 0.6 m copy (216 k triangles) 95.3 (45.7/s
  wall), its images 33.3 dB from the full mesh's; ray casting 23.9, the town's GL 137.6.
  Earlier, load 19-27: GL 47.4 cameras per CPU second at 256x256 (4.2/s wall), ray
  casting 24.9 (2.0/s wall), the town's own GL renderer 129 (19.6/s wall): GL it is. The GL
  path is vertex bound (116 k triangles per camera at ``range_m`` 40: 45 per CPU s at 256 and
  49 at 128; 75 k at 25 m: 69 per CPU s);
- corridor: band median width 3.61 m (true lane 3.5 m); |band centre - true centre| mean
  0.14 m, p95 0.40, max 0.91; left edge 0.18 / 0.34 / 1.22 m, right edge 0.14 / 0.58 / 1.56
  m; the true centre inside the band at 100 % of the reference's 2977 frames (before the road
  raster took its height from the mesh, the far side's colour, and the lane width from roads of
  at most 8 m: width 3.75, centre 0.23 / 0.55 / 1.34, left 0.25 / 0.35 / 2.18, right 0.32 /
  0.60 / 1.70);
- fidelity (``--poses 32``, vo_multi; evenly spaced stations then): PSNR 19.2 dB at the
  reference pose, 18.7 at 2 m, 19.0 at 15 deg; SSIM 0.68 / 0.65 / 0.67; median |dy replay -
  dy town| 7-12 cm at every offset (p90 18-28 cm), correlation 0.92-0.97 (measured level;
  the reference's roll and pitch, now applied, are 0.26 deg median here: 19.54 against 19.50
  dB level at 16 poses);
- closed (``--episodes 15``, load 12-15, far cells simplified), in lane replay / town [95 %
  intervals], and the paired difference replay - town [its interval, resampling the same
  episodes for both]: pure-pursuit 1.000 / 1.000 (+0.000); zero 0.416 [0.28, 0.58] / 0.443
  [0.26, 0.68] (-0.026 [-0.121, +0.042]); vo_multi 0.713 [0.58, 0.88] / 0.743 [0.63, 0.88]
  (-0.030 [-0.069, +0.012]); gt_labels 0.660 [0.50, 0.85] / 0.713 [0.57, 0.87] (-0.053
  [-0.106, -0.006]); the full mesh everywhere gave -0.027 and -0.052 for the two networks.
  Spearman 1.0. With 40 episodes (``--parts closed --episodes 40 --controllers
  pure-pursuit,zero,/tmp/lap3/t_gt_labels/best.pt``, load 12-21): gt_labels 0.636 [0.515,
  0.762] / 0.725 [0.631, 0.833], replay - town -0.089 [-0.133, -0.048] (its paths judged by the
  town's lanes 0.645: the driving, not the in-lane test); zero 0.397 / 0.355 (+0.041 [-0.012,
  +0.105]); pure-pursuit 1.000 / 1.000; Spearman 1.0 over 3: the 0.05 target is missed for
  gt_labels. Before the corridor's fixes: 0.972 / 1.000, 0.378 / 0.443, 0.717 / 0.743,
  0.649 / 0.713. Where the differences came from (the replay's trajectories judged by the
  town's lanes, warped by :class:`LocalWarp`): for zero 0.455 against the replay's own 0.378
  (the town 0.443): the in-lane test, not the driving: the band was 0.3-0.5 m too narrow on the
  right wherever the road raster had lost the road (its height 5-10 cm off), and the road ran
  on over the far sidewalk, so cars that left the road in the town drove on in the replay;
  for vo_multi after the height fix the replay's own and the town-judged figures agree (0.669
  both) and the rest is driving: corners only (every straight 1.000 on both), where the
  replayed images turn the car differently; so for gt_labels after all fixes (its paths in the
  town's lanes 0.672, its own 0.662, the town 0.713): its corners' driving, not the test;
- leak (``--episodes 15 --leak-samples 480``, on the corridor before its fixes): the hole-mask
  regression predicts the label's dy with held-out R^2 0.29 and drives 0.503 in lane against
  zero's 0.378 and pure-pursuit's 0.972: it does not keep its lane, but it beats zero, so the
  holes carry some of the pose (the sky line and the edge of the road fill are scene too, not
  only artefacts); with the narrower runs-only band of an earlier corridor it was 0.279 against
  zero's 0.232.

Real data, the shared KITTI excerpt (51 frames, 60 m nearly straight, one pass), load 15-18:

    python -m eval.bench_replay --map /tmp/replay2/kitti_real --parts real --poses 51 \
        --real-run /work/shared/data/kitti_seq1 --checkpoint /tmp/replay2/kitti_train/best.pt

- the map: 184 k triangles (6 MiB), densified in 6 s; the replay at the 51 recorded poses
  (far cells simplified, the default): PSNR 16.1 dB, SSIM 0.38, 38 % holes (the full mesh
  everywhere: 16.3 dB; the defaults' 15 m of depth: 14.4 dB, 64 % holes; the town's camera
  instead of the map's: 13.0 dB; before the reference's roll and pitch were applied and the
  backdrop's empty rows filled: 14.9); shifted 0.5 / 1 / 2 m: 14.9 / 14.2 / 13.6 dB, turned
  5 / 10 / 15 deg: 13.8 / 13.1 / 12.8;
- a model trained on the excerpt (``slamsteer labels MAP --config`` with ``max_gap_m: 1.5``,
  the frames being 1.2 m apart, 45 labels, |dy| under 2.5 cm; ``slamsteer train
  training/vo_single.yaml --set weathers=null``, 38 training samples): dy +0.1 cm on the recorded
  frames, +1.9 to +2.2 cm on the replay at every shift and turn: a bias from the replay's
  image and no answer to the shift. In closed loop (``slamsteer drive CKPT --world MAP``, 5
  start variants of one straight stretch): in lane 27.8 % [7.1, 50.6], zero 44.5 [7.1, 83.5],
  pure-pursuit 99.8 [99.4, 100]. It shows the chain running on a real recording (map, labels,
  training, replayed closed loop, the map's camera); it cannot rank steering: one straight pass
  gives no lateral labels to learn recovery from, five episodes give intervals of 45 points,
  and the corridor of one run is its path widened by the car, not a surveyed lane.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np


def _load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f}"


# ------------------------------------------------------------------------------- alignment


def town_from_ground(world) -> np.ndarray:
    """4x4 rigid transform from the replay's ground frame to the town's world frame: a Kabsch
    fit of every run's camera positions (map poses in the ground frame) to its gt/poses.txt."""
    from slamsteer.io.recording import read_gt_poses

    src, dst = [], []
    for run in world.map.runs.values():
        gt = read_gt_poses(run.path / "gt" / "poses.txt", run.frames)
        if gt is None:
            continue
        ok = np.asarray(run.status) != "lost"
        src.append((world.frame.ground_from_map @ run.world_from_cam)[ok, :3, 3])
        dst.append(gt[ok, :3, 3])
    src, dst = np.concatenate(src), np.concatenate(dst)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((dst - mu_d).T @ (src - mu_s))
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = mu_d - R @ mu_s
    rms = float(np.sqrt(np.mean(np.sum((src @ R.T + out[:3, 3] - dst) ** 2, axis=1))))
    print(f"alignment ground -> town: rms {rms:.3f} m over {len(src)} camera positions")
    return out


def to_town_2d(T: np.ndarray, x, y, yaw):
    """Planar poses (x, y, yaw) of the ground frame in the town frame."""
    x, y, yaw = (np.asarray(v, np.float64) for v in (x, y, yaw))
    p = np.stack([x, y, np.zeros_like(x)], -1) @ T[:3, :3].T + T[:3, 3]
    return p[..., 0], p[..., 1], yaw + math.atan2(T[1, 0], T[0, 0])


class LocalWarp:
    """Ground-frame planar poses -> town frame, locally: each point takes the rigid 2-D motion
    that maps the reference run's nearest frame (its map pose in the ground frame) onto the
    same frame's true pose (gt/vehicle.csv, rear axle), so the map's drift along the lap does
    not enter the comparison as a pose offset."""

    def __init__(self, world):
        from scipy.spatial import cKDTree

        run = world.map.reference
        veh = np.genfromtxt(run.path / "gt" / "vehicle.csv", delimiter=",", names=True)
        ok = np.asarray(run.status) != "lost"
        g = world.vehicles[run.name][ok]
        self.g_xy = g[:, :2, 3]
        self.g_yaw = np.arctan2(g[:, 1, 0], g[:, 0, 0])
        self.t_xy = np.stack([veh["x"], veh["y"]], 1)[ok]
        self.t_yaw = veh["yaw"][ok]
        self.tree = cKDTree(self.g_xy)

    def __call__(self, x, y, yaw):
        x, y, yaw = (np.asarray(v, np.float64) for v in np.broadcast_arrays(x, y, yaw))
        _, k = self.tree.query(np.stack([x.ravel(), y.ravel()], 1))
        dyaw = self.t_yaw[k] - self.g_yaw[k]
        rx, ry = x.ravel() - self.g_xy[k, 0], y.ravel() - self.g_xy[k, 1]
        c, s = np.cos(dyaw), np.sin(dyaw)
        tx = self.t_xy[k, 0] + c * rx - s * ry
        ty = self.t_xy[k, 1] + s * rx + c * ry
        return tx.reshape(x.shape), ty.reshape(x.shape), (yaw.ravel() + dyaw).reshape(x.shape)


def _wfv(x, y, yaw) -> np.ndarray:
    from slamsteer.geometry import world_from_vehicle

    return np.stack([world_from_vehicle(a, b, c) for a, b, c in zip(x, y, yaw)])


# ------------------------------------------------------------------------------- image error


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return 10 * math.log10(255.0**2 / max(mse, 1e-12))


def ssim(a: np.ndarray, b: np.ndarray) -> float:
    """Mean SSIM of two RGB uint8 images (grey, 7x7 Gaussian window sigma 1.5)."""
    import cv2

    x = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY).astype(np.float64)
    y = cv2.cvtColor(b, cv2.COLOR_RGB2GRAY).astype(np.float64)
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2

    def blur(z):
        return cv2.GaussianBlur(z, (7, 7), 1.5)

    mx, my = blur(x), blur(y)
    sxx, syy, sxy = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx**2 + my**2 + c1) * (sxx + syy + c2))
    return float(s.mean())


def reference_poses(world, count: int):
    """(x, y, yaw) arrays of ``count`` corridor stations evenly spaced (ground frame), and their
    arc lengths."""
    s = np.linspace(5.0, world.route.length - 5.0, count)
    x, y, yaw = world.route.pose_at(s)
    return np.asarray(x), np.asarray(y), np.asarray(yaw), s


def shifted(x, y, yaw, d: float, psi_deg: float):
    psi = math.radians(psi_deg)
    return x - d * np.sin(yaw), y + d * np.cos(yaw), yaw + psi


#: The pose (index among the stations) of the fidelity figure's images.
FIGURE_POSE = 3

#: The fidelity part's cases: (lateral offset m, positive left; yaw deg, positive left).
FIDELITY_CASES = [(d, 0.0) for d in (-2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0)] + [
    (0.0, p) for p in (-15.0, -10.0, -5.0, 5.0, 10.0, 15.0)
]

#: Regions of an observation for the fidelity part's swaps, in the order they claim a pixel
#: (128x128: a pixel is a region's when any of its 2x2 render pixels is): the replay's holes
#: (the backdrop), then the town render's materials.
REGIONS = (
    ("holes", None),
    ("markings", ("MARKING",)),
    ("asphalt", ("ASPHALT",)),
    ("sidewalk+curb", ("SIDEWALK", "CURB")),
    ("grass", ("GRASS",)),
    ("sky", ("SKY",)),
    ("buildings", ("FACADE", "ROOF")),
    ("trees+poles", ("TRUNK", "FOLIAGE", "POLE", "SIGN")),
)


def episode_stations(world, episodes: int, per_episode: int):
    """Stations on the corridor where the closed part's episodes drive (``per_episode`` evenly
    spaced over each of the first ``episodes`` episodes, 3 m clear of its ends): (x, y, yaw,
    arc length, command, kind) arrays."""
    from slamsteer.drive.config import DriveConfig

    s, cmd, kind = [], [], []
    for e in world.episodes(DriveConfig(episodes=episodes))[:episodes]:
        for v in np.linspace(e.start_s + 3.0, e.end_s - 3.0, per_episode):
            s.append(v)
            cmd.append(e.commands[np.searchsorted(e.route.s, v).clip(0, len(e.commands) - 1)])
            kind.append(e.kind)
    s = np.asarray(s)
    x, y, yaw = (np.asarray(v) for v in world.route.pose_at(s))
    return x, y, yaw, s, np.asarray(cmd), np.asarray(kind)


def region_masks(hole: np.ndarray, material: np.ndarray) -> dict[str, np.ndarray]:
    """(B, 128, 128) bool masks of :data:`REGIONS` (disjoint) from the replay's hole mask and
    the town's material ids (B, 256, 256), and ``far`` (the town's depth beyond 15 m, not a
    hole; overlaps the others) when given."""
    from slamsteer.sim.scene import Material

    b, h, w = hole.shape

    def pool(m):
        return m.reshape(b, h // 2, 2, w // 2, 2).any(axis=(2, 4))

    taken = np.zeros((b, h // 2, w // 2), bool)
    out = {}
    for name, mats in REGIONS:
        m = pool(hole) if mats is None else pool(np.isin(material, [Material[k] for k in mats]))
        m &= ~taken
        taken |= m
        out[name] = m
    return out


def slope(x: np.ndarray, y: np.ndarray) -> float:
    """Least-squares slope of y on x (pooled over every station)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    xc = x - x.mean()
    return float(np.sum(xc * (y - y.mean())) / max(np.sum(xc * xc), 1e-12))


def part_fidelity(
    world,
    town,
    T,
    controller,
    episodes: int,
    per_episode: int,
    weather: str,
    figure_path: str | None = None,
) -> dict:
    """Replay against town render at the stations of the closed part's episodes
    (:func:`episode_stations`), shifted and turned by :data:`FIDELITY_CASES`: PSNR, SSIM and,
    with a ``controller``, its dy on both images (the bias dy_replay - dy_town, its scatter,
    median |difference|, correlation; the slope of dy against the offset (|d| <= 1 m) and the
    yaw (|psi| <= 10 deg) on each: the controller's recovery gain) and the swaps: for each
    region (:func:`region_masks`) the change of dy when the town image takes the replay's pixels
    there (``in``) and when the replay's image takes the town's (``fix``), mean and mean |.|.
    ``figure_path``: the images of station :data:`FIGURE_POSE` (top replay, bottom town) and,
    beside it (``*-dy.png``), dy against offset and yaw on both."""
    from slamsteer.drive.config import DriveConfig
    from slamsteer.drive.observe import Camera
    from slamsteer.drive.world import make_renderer
    from slamsteer.labels.observe import observation

    camera = Camera(DriveConfig().observation)
    warp = LocalWarp(world)
    replay_r = make_renderer(world, camera)
    town_r = camera.renderer(town)
    x, y, yaw, s, commands, kinds = episode_stations(world, episodes, per_episode)
    n = len(s)
    print(
        f"  {n} stations over {episodes} episodes ({np.count_nonzero(kinds == 'corner')} on "
        f"corners), observation {camera.path}; {_load()}"
    )
    size = camera.size
    rows, figure, per_case = [], [], {}
    try:
        for d, psi in FIDELITY_CASES:
            gx, gy, gyaw = shifted(x, y, yaw, d, psi)
            tx, ty, tyaw = warp(gx, gy, gyaw)
            rep, tru, hole, mat = [], [], [], []
            for i in range(0, n, 32):
                sl = slice(i, i + 32)
                pr = camera.world_from_cam(_wfv(gx[sl], gy[sl], gyaw[sl]))
                o = replay_r.render(pr, None, K=camera.K, width=size, height=size)
                rep.append(observation(o.rgb))
                hole.append(o.hole)
                pt = camera.world_from_cam(_wfv(tx[sl], ty[sl], tyaw[sl]))
                ot = town_r.render(
                    pt,
                    camera.weather(weather),
                    seed=0,
                    frame=np.arange(i, i + len(pt)),
                    material=True,
                    K=camera.K,
                    width=size,
                    height=size,
                    eye=0,
                )
                tru.append(observation(ot.rgb))
                mat.append(ot.material)
            rep, tru, hole, mat = (np.concatenate(v) for v in (rep, tru, hole, mat))
            figure.append(np.concatenate([rep[FIGURE_POSE], tru[FIGURE_POSE]], axis=0))
            row = {
                "offset_m": d,
                "yaw_deg": psi,
                "psnr_db": float(np.mean([psnr(a, b) for a, b in zip(rep, tru)])),
                "ssim": float(np.mean([ssim(a, b) for a, b in zip(rep, tru)])),
                "hole_share": float(hole.mean()),
            }
            if controller is not None:
                dy_t = controller.predict(tru, commands)
                dy_r = controller.predict(rep, commands)
                e = dy_r - dy_t
                per_case[(d, psi)] = (dy_t, dy_r)
                row.update(
                    dy_town_mean_m=float(dy_t.mean()),
                    dy_replay_mean_m=float(dy_r.mean()),
                    dy_bias_m=float(e.mean()),
                    dy_scatter_m=float(e.std()),
                    dy_diff_median_m=float(np.median(np.abs(e))),
                    dy_corr=float(np.corrcoef(dy_t, dy_r)[0, 1]),
                    dy_bias_corner_m=float(e[kinds == "corner"].mean()),
                    dy_bias_straight_m=float(e[kinds == "straight"].mean()),
                )
                masks = region_masks(hole, mat)
                diff = rep.astype(np.float64) - tru.astype(np.float64)
                regions = {}
                for name, m in masks.items():
                    mm = m[..., None]
                    d_in = controller.predict(np.where(mm, rep, tru), commands) - dy_t
                    d_fix = controller.predict(np.where(mm, tru, rep), commands) - dy_r
                    regions[name] = {
                        "share": float(m.mean()),
                        "abs_pixel_diff": float(np.abs(diff[m]).mean()) if m.any() else 0.0,
                        "rgb_bias": [float(v) for v in diff[m].mean(axis=0)] if m.any() else [],
                        "in_mean_m": float(d_in.mean()),
                        "in_abs_m": float(np.abs(d_in).mean()),
                        "fix_mean_m": float(d_fix.mean()),
                        "fix_abs_m": float(np.abs(d_fix).mean()),
                    }
                row["regions"] = regions
            rows.append(row)
            line = (
                f"  offset {d:+.1f} m yaw {psi:+5.1f} deg: PSNR {row['psnr_db']:.2f} dB, SSIM "
                f"{row['ssim']:.3f}, holes {100 * row['hole_share']:.0f} %"
            )
            if controller is not None:
                line += (
                    f"; dy town {100 * row['dy_town_mean_m']:+.1f} replay "
                    f"{100 * row['dy_replay_mean_m']:+.1f} cm, bias {100 * row['dy_bias_m']:+.1f}"
                    f" (corners {100 * row['dy_bias_corner_m']:+.1f}, straights "
                    f"{100 * row['dy_bias_straight_m']:+.1f}) sd {100 * row['dy_scatter_m']:.1f}"
                    f", |diff| median {100 * row['dy_diff_median_m']:.1f} cm, corr "
                    f"{row['dy_corr']:.2f}\n    swaps (cm, in: town + replay's region, fix: "
                    "replay + town's region): "
                    + "; ".join(
                        f"{k} {100 * v['share']:.0f} % in {100 * v['in_mean_m']:+.1f} "
                        f"|{100 * v['in_abs_m']:.1f}| fix {100 * v['fix_mean_m']:+.1f}"
                        for k, v in row["regions"].items()
                    )
                )
            print(line + f"; {_load()}", flush=True)
    finally:
        replay_r.close()
        town_r.close()
    out = {"stations": n, "episodes": episodes, "rows": rows}
    if controller is not None:
        gains = {}
        for label, idx in (("town", 0), ("replay", 1)):
            off = [(d, v[idx]) for (d, p), v in per_case.items() if p == 0 and abs(d) <= 1]
            turn = [(p, v[idx]) for (d, p), v in per_case.items() if d == 0 and abs(p) <= 10]
            gains[label] = {
                "dy_per_m_offset": slope(
                    np.concatenate([np.full(len(v), k) for k, v in off]),
                    np.concatenate([v for _, v in off]),
                ),
                "dy_per_deg_yaw": slope(
                    np.concatenate([np.full(len(v), k) for k, v in turn]),
                    np.concatenate([v for _, v in turn]),
                ),
            }
        out["gains"] = gains
        g_t, g_r = gains["town"], gains["replay"]
        print(
            "  recovery gain (dy slope): against the offset (|d| <= 1 m) town "
            f"{g_t['dy_per_m_offset']:+.3f} replay {g_r['dy_per_m_offset']:+.3f} m/m; against "
            f"the yaw (|psi| <= 10 deg) town {100 * g_t['dy_per_deg_yaw']:+.2f} replay "
            f"{100 * g_r['dy_per_deg_yaw']:+.2f} cm/deg"
        )
    if figure_path:
        import cv2

        from slamsteer.io.atomic import write_bytes

        grid = cv2.cvtColor(np.concatenate(figure, axis=1), cv2.COLOR_RGB2BGR)
        write_bytes(figure_path, cv2.imencode(".png", grid)[1].tobytes())
        print(f"  figure (top: replay, bottom: town; left to right the cases above): {figure_path}")
        if controller is not None:
            plot = figure_path.rsplit(".", 1)[0] + "-dy.png"
            fidelity_plot(rows, plot)
            print(f"  figure (dy, PSNR against offset and yaw): {plot}")
    return out


def fidelity_plot(rows: list[dict], path: str) -> None:
    """Mean dy on town and replay, and PSNR, against the offset and the yaw (two panels each)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from slamsteer.io.atomic import write_bytes

    fig, ax = plt.subplots(2, 2, figsize=(9, 6), sharey="row")
    for col, (key, unit, other) in enumerate(
        (("offset_m", "m", "yaw_deg"), ("yaw_deg", "deg", "offset_m"))
    ):
        sel = sorted((r for r in rows if r[other] == 0), key=lambda r: r[key])
        xs = [r[key] for r in sel]
        for label, k, st in (
            ("town", "dy_town_mean_m", "o-"),
            ("replay", "dy_replay_mean_m", "s--"),
        ):
            ax[0, col].plot(xs, [100 * r[k] for r in sel], st, label=label)
        ax[0, col].axhline(0, color="0.7", lw=0.5)
        ax[1, col].plot(xs, [r["psnr_db"] for r in sel], "o-", label="PSNR (dB)")
        ax[1, col].set_xlabel(f"{'lateral offset' if col == 0 else 'yaw'} ({unit}, + left)")
    ax[0, 0].set_ylabel("controller dy, mean (cm)")
    ax[1, 0].set_ylabel("PSNR replay vs town (dB)")
    ax[0, 0].legend()
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    write_bytes(path, buf.getvalue())


# ------------------------------------------------------------------------------- real data


def build_real_map(run: str, path: str) -> None:
    """``slamsteer build-map RUN --out PATH --dense`` with the real-street densify settings
    (:data:`slamsteer.mapping.dense.REAL_STREET`), unless PATH already holds a densified map."""
    from pathlib import Path

    from slamsteer.mapping.dense import MESH_FILE, REAL_STREET, DenseConfig

    if (Path(path) / "dense" / MESH_FILE).is_file():
        return
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        cfg = DenseConfig(**REAL_STREET).save(Path(tmp) / "dense.yaml")
        cmd = ["build-map", run, "--out", path, "--dense", "--dense-config", str(cfg), "-q"]
        print("  slamsteer " + " ".join(cmd))
        subprocess.run([sys.executable, "-m", "slamsteer.cli", *cmd], check=True)


def recorded_observations(world, frames: np.ndarray) -> np.ndarray:
    """(F, 128, 128, 3) training observations of the reference run's left images ``frames``
    (:func:`slamsteer.labels.observe.observation` of the recorded image, grey made RGB)."""
    from slamsteer.io.sequence import open_sequence, read_image
    from slamsteer.labels.observe import observation

    run = world.map.reference
    seq = open_sequence(run.path, run.layout or None)
    return np.stack([observation(read_image(seq.left_paths[int(f)], color=True)) for f in frames])


def part_real(world, count: int, figure_path: str | None = None, controller=None) -> dict:
    """A real map (no renderer of truth): the replay through the drive loop's camera
    (:func:`slamsteer.drive.world.world_camera`: the map's intrinsics and mount) at the
    reference run's recorded planar poses (x, y, yaw of the rear axle, as the drive loop poses
    the car), shifted 0..2 m left and turned 0..15 deg, against the recorded frame of the
    unshifted pose: PSNR, SSIM, hole share. At offset 0 it is the replay's fidelity; beyond, the
    error a shift adds (the scene moved in the image) bounds what a policy can read from it. Also
    offset 0 through the town's camera (the drive loop's camera before it took the map's own).
    With a ``controller``: its mean dy on the recorded frames and on the replay at each case
    (does it answer a shift, is the replay's image biased for it)."""
    from slamsteer.drive.config import DriveConfig
    from slamsteer.drive.observe import Camera, observe
    from slamsteer.drive.world import make_renderer, world_camera
    from slamsteer.labels.observe import observation

    run = world.map.reference
    ok = np.flatnonzero(np.asarray(run.status) != "lost")
    frames = ok[np.linspace(0, len(ok) - 1, min(count, len(ok))).round().astype(int)]
    veh = world.vehicles[run.name][frames]
    x, y = veh[:, 0, 3], veh[:, 1, 3]
    yaw = np.arctan2(veh[:, 1, 0], veh[:, 0, 0])
    real = recorded_observations(world, frames)
    commands = None
    if controller is not None:
        from slamsteer.drive.episodes import route_commands

        arc, _ = world.route.project(np.stack([x, y], 1))
        commands = route_commands(world.route)[np.searchsorted(world.route.s, arc).clip(0, None)]
        dy = controller.predict(real, commands)
        print(f"  controller dy on the recorded frames: mean {dy.mean():+.4f} m, sd {dy.std():.4f}")
    cfg = DriveConfig(observation="render256")
    camera = world_camera(world, cfg)
    renderer = make_renderer(world, camera)
    cases = [(d, 0.0) for d in (0.0, 0.5, 1.0, 1.5, 2.0)] + [(0.0, p) for p in (5.0, 10.0, 15.0)]
    rows, figure = [], [real[len(frames) // 2]]
    try:
        for d, psi in cases:
            gx, gy, gyaw = shifted(x, y, yaw, d, psi)
            out = renderer.render(
                camera.world_from_cam(_wfv(gx, gy, gyaw)), K=camera.K, width=256, height=256
            )
            rep = observation(out.rgb)
            figure.append(rep[len(frames) // 2])
            row = {
                "offset_m": d,
                "yaw_deg": psi,
                "psnr_db": float(np.mean([psnr(a, b) for a, b in zip(rep, real)])),
                "ssim": float(np.mean([ssim(a, b) for a, b in zip(rep, real)])),
                "hole_share": float(out.hole.mean()),
            }
            if controller is not None:
                dy = controller.predict(rep, commands)
                row["dy_mean_m"], row["dy_sd_m"] = float(dy.mean()), float(dy.std())
            rows.append(row)
            print(
                f"  offset {d:.1f} m yaw {psi:4.1f} deg: PSNR {row['psnr_db']:.2f} dB, SSIM "
                f"{row['ssim']:.3f}, holes {100 * row['hole_share']:.0f} % (vs the recorded frame "
                "at the unshifted pose)"
                + (f"; dy mean {row['dy_mean_m']:+.4f} m" if controller is not None else "")
            )
        town_cam = Camera("render256", camera.vehicle_from_cam)
        town_view = observe(renderer, town_cam, _wfv(x, y, yaw), "CloudyNoon", 0, 0)
        town_psnr = float(np.mean([psnr(a, b) for a, b in zip(town_view, real)]))
        print(f"  offset 0 through the town's camera instead of the map's: PSNR {town_psnr:.2f} dB")
    finally:
        renderer.close()
    if figure_path:
        import cv2

        from slamsteer.io.atomic import write_bytes

        grid = cv2.cvtColor(np.concatenate(figure, axis=1), cv2.COLOR_RGB2BGR)
        write_bytes(figure_path, cv2.imencode(".png", grid)[1].tobytes())
        print(
            f"  figure (frame {frames[len(frames) // 2]}: the recorded image, then the replay at "
            f"the cases above): {figure_path}"
        )
    return {
        "frames": [int(f) for f in frames],
        "camera_K": camera.K.tolist(),
        "rows": rows,
        "town_camera_psnr_db": town_psnr,
    }


# ------------------------------------------------------------------------------- corridor


def part_corridor(world) -> dict:
    """Band vs true lane at every frame of the reference run: the run's gt/vehicle.csv
    ``lateral_offset_m`` is its rear axle's offset from the true lane centre (positive left),
    so the true lane's edges lie ``lane_width / 2 -+ offset`` left / right of the reference
    (the corridor's centre); the frame's corridor station is the nearest to its pose. No
    alignment enters (frames without an offset, in intersections, are left out)."""
    from slamsteer.io.recording import read_vehicle_column
    from slamsteer.sim.town import load_town

    run = world.map.reference
    lat = np.asarray(read_vehicle_column(run.path, "lateral_offset_m", run.frames), np.float64)
    meta = json.loads((run.path / "meta.json").read_text())
    half = load_town(meta["town"]).lane_width / 2
    xy = world.vehicles[run.name][:, :2, 3]
    i, _, _ = world.route._nearest(xy)
    ok = np.isfinite(lat) & (np.asarray(run.status) != "lost")
    band_left, band_right = world.corridor.left_m[i], world.corridor.right_m[i]
    centre_diff = (band_left - band_right) / 2 - (-lat)

    def stat(v):
        v = np.abs(v[ok])
        return {
            "mean_m": float(v.mean()),
            "p95_m": float(np.percentile(v, 95)),
            "max_m": float(v.max()),
        }

    out = {
        "frames": int(ok.sum()),
        "lane_width_true_m": 2 * half,
        "band_width_median_m": float(np.median(band_left + band_right)),
        "reference_offset_from_true_centre": stat(lat),
        "band_centre_vs_true_centre": stat(centre_diff),
        "left_edge_vs_true": stat(band_left - (half - lat)),
        "right_edge_vs_true": stat(band_right - (half + lat)),
        "true_centre_inside_band": float(
            np.mean((lat[ok] <= band_right[ok]) & (-lat[ok] <= band_left[ok]))
        ),
    }
    print("  " + json.dumps(out))
    return out


# ------------------------------------------------------------------------------- closed loop


def town_episodes(world_eps, warp, town, params) -> tuple[list, list]:
    """The replay's episodes on the same stretches of the town (route points mapped into the
    town frame by ``warp``, a :class:`LocalWarp`); those whose start the town refuses are left
    out of both: (the replay's episodes kept, the town's), paired by position."""
    import dataclasses

    from slamsteer.drive.episodes import check_start
    from slamsteer.errors import UserError
    from slamsteer.sim.town import Route

    routes: dict[int, Route] = {}
    kept, out = [], []
    for ep in world_eps:
        r = ep.route
        if id(r) not in routes:
            tx, ty, _ = warp(r.points[:, 0], r.points[:, 1], 0.0)
            routes[id(r)] = Route(np.stack([tx, ty], 1), r.closed, r.in_intersection, nodes=[])
        tep = dataclasses.replace(ep, route=routes[id(r)])
        try:
            check_start(town, tep, params)
        except UserError:
            continue
        kept.append(ep)
        out.append(tep)
    return kept, out


def paired_difference(
    a: np.ndarray, b: np.ndarray, draws: int = 2000, seed: int = 0
) -> tuple[float, float, float]:
    """Difference of two pooled ratios over the same episodes, ``a`` and ``b`` (E, 2) rows of
    (in-lane steps, counted steps) per episode, with its 95 % percentile interval from
    resampling whole episodes (the same draw for both: the episodes are paired)."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(a), (draws, len(a)))
    sa, sb = a[idx].sum(axis=1), b[idx].sum(axis=1)
    d = sa[:, 0] / sa[:, 1] - sb[:, 0] / sb[:, 1]
    value = a[:, 0].sum() / a[:, 1].sum() - b[:, 0].sum() / b[:, 1].sum()
    return float(value), float(np.percentile(d, 2.5)), float(np.percentile(d, 97.5))


def part_closed(
    world,
    town,
    T,
    specs: list[str],
    episodes: int,
    batch: int,
    before: dict | None = None,
    save: Callable[[dict], None] | None = None,
) -> dict:
    """In-lane ratios of every controller in ``specs`` on the replay and the town, paired.
    ``before``: an earlier result of this part (its JSON); its rows are taken, not driven again,
    when it had the same episodes. ``save`` is called with the part's result so far after each
    controller (a crash or a kill loses one row)."""
    from scipy.stats import spearmanr

    from slamsteer.drive.api import run_episodes
    from slamsteer.drive.config import DriveConfig
    from slamsteer.drive.controllers import load_controller
    from slamsteer.drive.metrics import episode_metrics

    cfg = DriveConfig(episodes=episodes, batch=batch, bootstrap=200)
    warp = LocalWarp(world)
    eps, teps = town_episodes(world.episodes(cfg), warp, town, world.params)
    done: dict[str, dict] = {}
    if before and before.get("episodes") == len(eps):
        done = {r["controller"]: r for r in before.get("rows", [])}
    rows = []
    for spec in specs:
        if spec in done:
            rows.append(done[spec])
            print(f"  {spec}: measured before")
            continue
        row = {"controller": spec}
        pooled = {}
        for label, w, el in (("replay", world, eps), ("town", town, teps)):
            t0 = time.perf_counter()
            ctrl = load_controller(spec, w.lane_width)
            res = run_episodes(ctrl, el, cfg, w)
            per = [episode_metrics(r) for r in res.results]
            pooled[label] = np.array([[p["in_lane_steps"], p["counted_steps"]] for p in per], float)
            if label == "replay":  # the replay's trajectories judged by the town's true lanes
                judged = []
                for r, p, te in zip(res.results, per, teps):
                    tx, ty, tyaw = warp(*(np.asarray(r.log[k]) for k in ("x", "y", "yaw")))
                    own = town.footprints(tx, ty, tyaw, te.route)[0]
                    judged.append([np.count_nonzero(own), p["counted_steps"]])
                row["replay_judged_by_town_lanes"] = float(
                    np.sum(judged, axis=0)[0] / np.sum(judged, axis=0)[1]
                )
            agg = res.metrics["aggregate"]
            row[label] = {
                "in_lane": agg["in_lane"]["value"],
                "low": agg["in_lane"]["low"],
                "high": agg["in_lane"]["high"],
                "left_road": agg["left_road"]["value"],
                "steps_per_s": res.stats.steps_per_s,
                "seconds": time.perf_counter() - t0,
            }
        diff, lo, hi = paired_difference(pooled["replay"], pooled["town"])
        row["difference"] = {"value": diff, "low": lo, "high": hi}
        rows.append(row)
        if save is not None:
            save({"episodes": len(eps), "rows": rows})
        print(
            f"  {spec}: in lane replay {row['replay']['in_lane']:.3f} "
            f"[{row['replay']['low']:.3f}, {row['replay']['high']:.3f}] town "
            f"{row['town']['in_lane']:.3f} [{row['town']['low']:.3f}, {row['town']['high']:.3f}]"
            f"; replay - town {diff:+.3f} [{lo:+.3f}, {hi:+.3f}] (paired episodes); the replay's "
            f"paths in the town's lanes {row['replay_judged_by_town_lanes']:.3f}; "
            f"{row['replay']['steps_per_s']:.0f} / {row['town']['steps_per_s']:.0f} steps/s; "
            f"{_load()}"
        )
    a = [r["replay"]["in_lane"] for r in rows]
    b = [r["town"]["in_lane"] for r in rows]
    rho = float(spearmanr(a, b).statistic) if len(rows) > 2 else math.nan
    print(f"  Spearman rank correlation replay vs town: {rho:.3f} over {len(rows)} controllers")
    return {"episodes": len(eps), "rows": rows, "spearman": rho}


# ------------------------------------------------------------------------------- leak


class HoleImages:
    """A renderer wrapper whose images are the replay's hole mask (white = hole)."""

    def __init__(self, inner):
        self.inner = inner

    def render(self, *args, **kwargs):
        from slamsteer.replay.render import ReplayImages

        out = self.inner.render(*args, **kwargs)
        rgb = np.repeat((out.hole * 255).astype(np.uint8)[..., None], 3, axis=3)
        return ReplayImages(rgb, out.hole)

    def close(self):
        self.inner.close()


class MaskController:
    """dy from the 16x16-pooled hole mask of the observation (ridge regression)."""

    needs_images = True

    def __init__(self, weights: np.ndarray, alpha: float):
        self.w = weights
        self.alpha = alpha

    @staticmethod
    def features(images: np.ndarray) -> np.ndarray:
        m = (images[..., 0] > 127).astype(np.float64)
        b = len(m)
        pooled = m.reshape(b, 16, 8, 16, 8).mean(axis=(2, 4)).reshape(b, -1)
        return np.concatenate([pooled, np.ones((b, 1))], axis=1)

    def predict(self, images, commands):
        return self.features(np.asarray(images)) @ self.w


def label_dy(world, x, y, yaw, dx: float) -> np.ndarray:
    """The label's dy of planar poses: the corridor centre ``dx`` ahead of the nearest station,
    in the car's frame (m, positive left)."""
    s, _ = world.route.project(np.stack([x, y], 1))
    px, py, _ = world.route.pose_at(s + dx)
    return -(px - x) * np.sin(yaw) + (py - y) * np.cos(yaw)


def part_leak(world, samples: int, episodes: int, batch: int, seed: int = 0) -> dict:
    from slamsteer.drive.api import run_episodes
    from slamsteer.drive.config import DriveConfig
    from slamsteer.drive.controllers import DEFAULT_ALPHA, load_controller
    from slamsteer.drive.observe import Camera, observe
    from slamsteer.drive.world import make_renderer
    from slamsteer.labels.config import LabelConfig

    rng = np.random.default_rng(seed)
    camera = Camera("render256")
    renderer = HoleImages(make_renderer(world, camera))
    s = rng.uniform(5.0, world.route.length - 5.0, samples)
    x, y, yaw = (np.asarray(v) for v in world.route.pose_at(s))
    x, y, yaw = shifted(x, y, yaw, 0.0, 0.0)
    d = rng.uniform(-1.5, 1.5, samples)
    psi = np.radians(rng.uniform(-15, 15, samples))
    x, y, yaw = x - d * np.sin(yaw), y + d * np.cos(yaw), yaw + psi
    target = label_dy(world, x, y, yaw, LabelConfig().dx_m)
    feats = []
    for i in range(0, samples, 32):
        sl = slice(i, i + 32)
        img = observe(renderer, camera, _wfv(x[sl], y[sl], yaw[sl]), "CloudyNoon", 0, 0)
        feats.append(MaskController.features(img))
    F = np.concatenate(feats)
    n_fit = int(0.8 * samples)
    lam = 1e-2 * n_fit
    A = F[:n_fit].T @ F[:n_fit] + lam * np.eye(F.shape[1])
    w = np.linalg.solve(A, F[:n_fit].T @ target[:n_fit])
    pred = F[n_fit:] @ w
    r2 = 1 - np.mean((pred - target[n_fit:]) ** 2) / np.var(target[n_fit:])
    cfg = DriveConfig(episodes=episodes, batch=batch, bootstrap=200)
    eps = world.episodes(cfg)
    out = {"samples": samples, "held_out_r2": float(r2)}
    for name, ctrl, rend in (
        ("hole-mask", MaskController(w, DEFAULT_ALPHA), renderer),
        ("zero", load_controller("zero"), None),
        ("pure-pursuit", load_controller("pure-pursuit"), None),
    ):
        res = run_episodes(ctrl, eps, cfg, world, renderer=rend)
        out[name] = res.metrics["aggregate"]["in_lane"]["value"]
    renderer.close()
    print(
        f"  hole-mask regression held-out R^2 {r2:.3f}; in lane: hole-mask {out['hole-mask']:.3f}, "
        f"zero {out['zero']:.3f}, pure-pursuit {out['pure-pursuit']:.3f} over {len(eps)} episodes"
    )
    return out


# ------------------------------------------------------------------------------- speed


def part_renderers(world, town, T, count: int, lod_m: float = 15.0) -> dict:
    from slamsteer.replay.render import MeshRenderer, RaycastRenderer

    x, y, yaw, _ = reference_poses(world, count)
    from slamsteer.drive.observe import Camera

    camera = Camera("render256")
    poses = camera.world_from_cam(_wfv(x, y, yaw))
    poses[:, 2, 3] += world.height_at(poses[:, :2, 3])
    K = camera.rig.K
    out = {"triangles": int(len(world.triangles)), "cameras": count}
    tx, ty, tyaw = to_town_2d(T, x, y, yaw)
    town_poses = camera.world_from_cam(_wfv(tx, ty, tyaw))
    mesh = (world.positions, world.colors, world.triangles)
    makers = (
        ("gl", lambda: MeshRenderer(*mesh), poses),
        (f"gl-lod{lod_m:g}", lambda: MeshRenderer(*mesh, lod_m=lod_m), poses),
        ("raycast", lambda: RaycastRenderer(world.positions, world.colors, world.triangles), poses),
        ("town-gl (yardstick)", lambda: camera.renderer(town), town_poses),
    )
    for name, make, p in makers:
        t0 = time.perf_counter()
        r = make()
        setup = time.perf_counter() - t0
        kw = {"K": K, "width": 256, "height": 256}
        if name.startswith("town"):
            kw.update(weather=camera.weather("CloudyNoon"), seed=0, frame=0, eye=0)
        r.render(p[:4], **kw)
        t0, c0 = time.perf_counter(), time.process_time()
        images = [r.render(p[i : i + 32], **kw).rgb for i in range(0, count, 32)]
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        r.close()
        out[name] = {"setup_s": setup, "cameras_per_s": count / dt, "cameras_per_cpu_s": count / dc}
        if name == "gl":
            full = np.concatenate(images)
        elif name.startswith("gl-lod"):
            lod = np.concatenate(images)
            out[name]["psnr_vs_gl_db"] = float(np.mean([psnr(a, b) for a, b in zip(lod, full)]))
            out[name]["triangles_lod"] = int(getattr(r, "lod_triangles", 0))
            print(
                f"  {name}: far cells (beyond {lod_m:g} m) from a {out[name]['triangles_lod']} "
                f"triangle copy; PSNR {out[name]['psnr_vs_gl_db']:.2f} dB against gl's images"
            )
        print(
            f"  {name}: {count / dt:.1f} cameras/s at 256x256, {count / dc:.1f} per CPU second "
            f"(setup {setup:.1f} s); {_load()}"
        )
    return out


def part_speed(world, town, checkpoint: str | None, episodes: int, batch: int, rounds: int) -> dict:
    """Control steps/s of the drive loop on the replay and, as the baseline, on the town's own
    renderer over the same stretches (:func:`town_episodes`), ``rounds`` rounds alternating the
    two in this process so that both see the same load; the median round and every round.
    ``town`` None (a map of real data): the replay alone."""
    from slamsteer.drive.api import run_episodes
    from slamsteer.drive.config import DriveConfig
    from slamsteer.drive.controllers import load_controller

    cfg = DriveConfig(episodes=episodes, batch=batch, bootstrap=200)
    eps = world.episodes(cfg)
    teps: list = []
    if town is not None:
        eps, teps = town_episodes(eps, LocalWarp(world), town, world.params)
    ctrl = load_controller(checkpoint or "zero")
    if checkpoint is None:
        ctrl.needs_images = True  # time the renderer with a controller that ignores images

        def predict(images, commands):
            return np.zeros(len(images))

        ctrl.predict = predict
    worlds = [("replay", world, eps)] + ([("town", town, teps)] if town is not None else [])
    out: dict = {"episodes": len(eps), "rounds": {label: [] for label, _, _ in worlds}}
    for r in range(rounds):
        for label, w, el in worlds:
            st = run_episodes(ctrl, el, cfg, w).stats.as_dict()
            st["steps_per_cpu_s"] = st["steps"] / max(st["cpu_s"], 1e-9)
            st["load"] = _load()
            out["rounds"][label].append(st)
            per = {k: 1000.0 * st[k] / max(st["steps"], 1) for k in st if k.endswith("cpu_s")}
            print(
                f"  round {r + 1} {label}: {st['steps_per_s']:.1f} steps/s over {st['steps']} "
                f"steps; CPU per step {per['cpu_s']:.2f} ms (render {per['render_cpu_s']:.2f}, "
                f"controller {per['controller_cpu_s']:.2f}, lane {per['lane_cpu_s']:.2f}): "
                f"{st['steps_per_cpu_s']:.1f} steps per CPU second; {st['load']}"
            )
    for label, _, _ in worlds:
        rs = out["rounds"][label]
        out[label] = {
            k: float(np.median([x[k] for x in rs])) for k in ("steps_per_s", "steps_per_cpu_s")
        }
    line = (
        f"  median of {rounds}: replay {out['replay']['steps_per_s']:.1f} steps/s "
        f"({out['replay']['steps_per_cpu_s']:.1f} per CPU s)"
    )
    if town is not None:
        out["replay_over_town"] = out["replay"]["steps_per_s"] / out["town"]["steps_per_s"]
        line += (
            f", town {out['town']['steps_per_s']:.1f} ({out['town']['steps_per_cpu_s']:.1f}); "
            f"replay / town {out['replay_over_town']:.2f}"
        )
    else:
        line += " (no town: a map of real data)"
    print(line)
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--map", default="/tmp/replay/map")
    ap.add_argument("--parts", default="renderers,corridor,fidelity")
    ap.add_argument("--checkpoint", default=None, help="controller for fidelity / speed")
    ap.add_argument(
        "--controllers",
        default="pure-pursuit,zero,/tmp/lap3/t_vo_multi/best.pt,/tmp/lap3/t_gt_labels/best.pt",
    )
    ap.add_argument("--poses", type=int, default=64)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument(
        "--stations", type=int, default=3, help="fidelity: stations per episode (--episodes)"
    )
    ap.add_argument(
        "--no-ground-texture",
        action="store_true",
        help="the replay without the map's ground texture (the mesh's vertex colours)",
    )
    ap.add_argument(
        "--no-far-views",
        action="store_true",
        help="the replay's holes in the row colours, not from the map's nearest recorded view",
    )
    ap.add_argument(
        "--lod-m",
        type=float,
        default=4.0,
        help="the replay world's far cells from the simplified copy beyond this (m; 0: never)",
    )
    ap.add_argument(
        "--no-ground-decimation",
        action="store_true",
        help="the textured ground from the fused triangles, not the map's decimated copy",
    )
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument(
        "--rounds", type=int, default=3, help="speed: rounds, replay and town alternating"
    )
    ap.add_argument("--leak-samples", type=int, default=640)
    ap.add_argument("--weather", default="CloudyNoon")
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--figure", default=None, help="fidelity / real: the replay's images (PNG)")
    ap.add_argument(
        "--real-run",
        default=None,
        help="real: a run folder (e.g. the shared KITTI excerpt) to map into --map with "
        "build-map --dense first, when --map holds no densified map",
    )
    args = ap.parse_args(argv)

    from slamsteer.replay.world import ReplayWorld
    from slamsteer.sim.town import load_town

    if args.real_run:
        build_real_map(args.real_run, args.map)
    t0 = time.perf_counter()
    world = ReplayWorld(
        args.map,
        ground_texture=not args.no_ground_texture,
        far_views=not args.no_far_views,
        ground_decimated=not args.no_ground_decimation,
        lod_m=None if args.lod_m <= 0 else args.lod_m,
    )
    print(
        f"replay world {args.map}: {len(world.triangles)} triangles, route "
        f"{world.route.length:.0f} m, loaded in {time.perf_counter() - t0:.1f} s; {_load()}"
    )
    from slamsteer.io.atomic import write_json

    parts = args.parts.split(",")
    results: dict = {"map": args.map, "load": _load()}
    previous = (
        json.loads(Path(args.json).read_text()) if args.json and Path(args.json).is_file() else {}
    )
    town = T = None
    meta = world.map.base.path / "meta.json"
    town_name = json.loads(meta.read_text()).get("town") if meta.is_file() else None
    if set(parts) & {"fidelity", "closed", "renderers"} or ("speed" in parts and town_name):
        # a map of real data has no town: its speed part times the replay alone
        town = load_town(town_name)
        T = town_from_ground(world)
    controller = None
    if args.checkpoint and {"fidelity", "real"} & set(parts):
        from slamsteer.drive.controllers import load_controller

        controller = load_controller(args.checkpoint)
    for part in parts:
        print(f"[{part}] {_load()}")
        t0 = time.perf_counter()
        if part == "renderers":
            results[part] = part_renderers(world, town, T, args.poses)
        elif part == "speed":
            results[part] = part_speed(
                world, town, args.checkpoint, args.episodes, args.batch, args.rounds
            )
        elif part == "corridor":
            results[part] = part_corridor(world)
        elif part == "real":
            results[part] = part_real(world, args.poses, args.figure, controller)
        elif part == "fidelity":
            results[part] = part_fidelity(
                world,
                town,
                T,
                controller,
                args.episodes,
                args.stations,
                args.weather,
                args.figure,
            )
        elif part == "closed":
            specs = args.controllers.split(",")

            def save(partial: dict) -> None:  # the run's parts so far, this one's rows so far
                write_json(args.json, {**results, "closed": partial})

            results[part] = part_closed(
                world,
                town,
                T,
                specs,
                args.episodes,
                args.batch,
                before=previous.get("closed"),
                save=save if args.json else None,
            )
        elif part == "leak":
            results[part] = part_leak(world, args.leak_samples, args.episodes, args.batch)
        else:
            raise SystemExit(f"unknown part {part!r}")
        print(f"[{part}] {time.perf_counter() - t0:.1f} s; {_load()}")
    if args.json:
        write_json(args.json, results)


if __name__ == "__main__":
    main()
