"""Probe what a steering model learned about recovering: its dy at poses moved off the lane.

Along a town's recording route (every ``--step`` metres of the lane centre), the car is placed
``e`` metres to the left of the lane centre (``--offsets``) and turned ``psi`` degrees to the left
(``--yaws``); the drive loop's observation (:mod:`slamsteer.drive.observe`, the configured path)
is rendered there and the model predicts dy. The label of that pose is the labels' definition
(:mod:`slamsteer.labels.label`, ``frame="motion"``) for a car that came along the lane shifted
by ``e`` and then turned by ``psi``: x' = the lane's chord from ``dx`` behind, rotated by
``psi``; target = the lane centre ``dx`` ahead of the closest lane point; dy = its lateral
offset in x' (m, positive left). A model that learned the labels' recovery has

- lateral gain d(dy)/d(e) = -1 (the label's own: the target stays on the lane), and
- heading gain d(dy)/d(psi) = -dx per radian (the target seen from a turned frame);

a model that learned only to follow its training paths has gains near 0. Prints, per model, the
median gains over the route (all, and in turns: |label dy| at the centre > 0.3 m), the MAE of
dy against the label at each offset and yaw, and the load average.

``--autopilot``: the same gains of the recorder's autopilot (no rendering; pure pursuit toward
the lane centre from the same poses, its steering as dy = tan(delta) / alpha), the teacher the
oracle imitates: on town1 at ``--step 20`` lateral -1.83, heading -5.99 m/rad (its 3 m
lookahead corrects twice as hard as the label's geometry), so an oracle that learned its
teacher's recovery shows gains near those, not -1 and -dx.

    python -m eval.probe_recovery CHECKPOINT [CHECKPOINT ...] [--town town1] [--step 4]
    python -m eval.probe_recovery --autopilot [--town town1] [--step 20]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import numpy as np


def lane_labels(route, s: np.ndarray, e: float, psi: float, dx: float):
    """(M, 3) vehicle poses (x, y, yaw) at lane arc lengths ``s`` moved ``e`` m left and turned
    ``psi`` rad left, and (M,) their labels' dy (m): see the module docstring."""
    x, y, yaw = route.pose_at(s)
    nx, ny = -np.sin(yaw), np.cos(yaw)
    px, py = x + e * nx, y + e * ny
    # the chord from dx behind of a car that came along the lane shifted by e (parallel)
    bx, by, byaw = route.pose_at(s - dx)
    cx, cy = (x + e * nx) - (bx - e * np.sin(byaw)), (y + e * ny) - (by + e * np.cos(byaw))
    chord = np.arctan2(cy, cx) + psi
    sc, _ = route.project(np.stack([px, py], axis=1))
    tx, ty, _ = route.pose_at(np.asarray(sc) + dx)
    vx, vy = tx - px, ty - py
    dy = -np.sin(chord) * vx + np.cos(chord) * vy
    return np.stack([px, py, yaw + psi], axis=1), dy


def vehicle_poses(xyyaw: np.ndarray) -> np.ndarray:
    """(M, 4, 4) world_from_vehicle of ground poses (x, y, yaw)."""
    from slamsteer.geometry import make_pose, rot_z

    return np.stack([make_pose(rot_z(float(t)), (float(a), float(b), 0.0)) for a, b, t in xyyaw])


def _slope(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Least-squares slope of y (K, M) against x (K,) for each of the M columns."""
    xc = x - x.mean()
    return (xc[:, None] * (y - y.mean(axis=0))).sum(axis=0) / (xc**2).sum()


def probe(checkpoint: str, town_name: str, step_m: float, offsets, yaws_deg, observation: str):
    from slamsteer.drive.episodes import route_commands
    from slamsteer.drive.observe import Camera, observe
    from slamsteer.labels.config import LabelConfig
    from slamsteer.learn.controller import Controller
    from slamsteer.sim.town import load_town

    town = load_town(town_name)
    route = town.route()
    dx = LabelConfig().dx_m
    s = np.arange(dx + 1.0, route.length - dx - 1.0, step_m)
    commands = route_commands(route)[np.clip(np.searchsorted(route.s, s), 0, len(route.s) - 1)]
    ctl = Controller.load(checkpoint)
    camera = Camera(observation)
    renderer = camera.renderer(town)
    pred, label = {}, {}
    for e in offsets:
        for yd in yaws_deg:
            poses, dy = lane_labels(route, s, e, math.radians(yd), dx)
            wfv = vehicle_poses(poses)
            out = []
            for i in range(0, len(s), 32):
                img = observe(renderer, camera, wfv[i : i + 32], "CloudyNoon", 7, i)
                out.append(ctl.predict(img, commands[i : i + 32]))
            pred[(e, yd)] = np.concatenate(out)
            label[(e, yd)] = dy
    e_arr = np.asarray(offsets, float)
    y_arr = np.radians(np.asarray(yaws_deg, float))
    lat = _slope(e_arr, np.stack([pred[(e, 0.0)] for e in offsets]))
    lat_label = _slope(e_arr, np.stack([label[(e, 0.0)] for e in offsets]))
    head = _slope(y_arr, np.stack([pred[(0.0, yd)] for yd in yaws_deg]))
    head_label = _slope(y_arr, np.stack([label[(0.0, yd)] for yd in yaws_deg]))
    turns = np.abs(label[(0.0, 0.0)]) > 0.3
    out = {
        "checkpoint": checkpoint,
        "observation": observation,
        "positions": int(len(s)),
        "turn_positions": int(turns.sum()),
        "lateral_gain": {
            "model_median": float(np.median(lat)),
            "model_median_turns": float(np.median(lat[turns])),
            "label_median": float(np.median(lat_label)),
        },
        "heading_gain_m_per_rad": {
            "model_median": float(np.median(head)),
            "model_median_turns": float(np.median(head[turns])),
            "label_median": float(np.median(head_label)),
        },
        "mae_m": {
            f"e={e:+.1f} psi={yd:+.0f}": float(np.mean(np.abs(pred[(e, yd)] - label[(e, yd)])))
            for e in offsets
            for yd in yaws_deg
            if e == 0.0 or yd == 0.0
        },
    }
    return out


def autopilot_gains(town_name: str, step_m: float, offsets, yaws_deg) -> dict:
    """The probe's gains of the recorder's autopilot (module docstring), cruising at its cruise
    speed, steering toward the lane centre (a driver with no preference, no sway)."""
    from slamsteer.labels.config import LabelConfig
    from slamsteer.sim.autopilot import Autopilot, AutopilotConfig, Driver, DriverPath
    from slamsteer.sim.town import load_town
    from slamsteer.sim.vehicle import VehicleParams, VehicleState

    town = load_town(town_name)
    route = town.route()
    params, config = VehicleParams(), AutopilotConfig()
    path = DriverPath.build(route, Driver(), town.lane_width, params, config)
    ap = Autopilot(path, params, config)
    dx = LabelConfig().dx_m
    alpha = params.wheelbase / dx**2
    s = np.arange(dx + 1.0, route.length - dx - 1.0, step_m)

    def dy(e: float, yd: float) -> np.ndarray:
        poses, _ = lane_labels(route, s, e, math.radians(yd), dx)
        out = []
        for (x, y, yaw), si in zip(poses, s):
            steer, _ = ap.control(VehicleState(x, y, yaw, config.cruise_speed), float(si))
            out.append(math.tan(steer) / alpha)
        return np.asarray(out)

    lat = _slope(np.asarray(offsets, float), np.stack([dy(e, 0.0) for e in offsets]))
    head = _slope(np.radians(np.asarray(yaws_deg, float)), np.stack([dy(0.0, y) for y in yaws_deg]))
    return {
        "controller": "autopilot (slamsteer.sim.autopilot, lane centre)",
        "positions": int(len(s)),
        "lateral_gain_median": float(np.median(lat)),
        "heading_gain_m_per_rad_median": float(np.median(head)),
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoints", nargs="*")
    ap.add_argument("--autopilot", action="store_true", help="the autopilot's gains (no model)")
    ap.add_argument("--town", default="town1")
    ap.add_argument("--step", type=float, default=4.0, help="metres of lane between positions")
    ap.add_argument("--offsets", default="-1,-0.5,0,0.5,1", help="lateral offsets, m (left +)")
    ap.add_argument("--yaws", default="-5,0,5", help="heading changes, deg (left +)")
    ap.add_argument(
        "--observation", default=None, help="observation path; default: the drive loop's"
    )
    ap.add_argument("--json", help="write the results here too")
    args = ap.parse_args(argv)
    offsets = [float(v) for v in args.offsets.split(",")]
    yaws = [float(v) for v in args.yaws.split(",")]
    if 0.0 not in offsets or 0.0 not in yaws:
        raise SystemExit("--offsets and --yaws must include 0")
    if args.autopilot:
        r = autopilot_gains(args.town, args.step, offsets, yaws)
        r["load_average"] = os.getloadavg()
        print(json.dumps(r, indent=1))
        return
    if not args.checkpoints:
        raise SystemExit("give a checkpoint (or --autopilot)")
    if args.observation is None:
        from slamsteer.drive import DriveConfig

        args.observation = DriveConfig().observation
    results = []
    for ck in args.checkpoints:
        t0 = time.perf_counter()
        r = probe(ck, args.town, args.step, offsets, yaws, args.observation)
        r["wall_s"] = time.perf_counter() - t0
        r["load_average"] = os.getloadavg()
        results.append(r)
        print(json.dumps(r, indent=1))
    if args.json:
        from slamsteer.io.atomic import write_json

        write_json(args.json, results)


if __name__ == "__main__":
    main()
