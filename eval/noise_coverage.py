"""How far the recorder's noise injection takes the car off its path (no rendering).

For each setting (``--settings``: ``mode:share:dmin:dmax:amin:amax``, several separated by
spaces), simulates ``--runs`` drives of ``--seconds`` s at ``--fps`` exactly as ``slamsteer
record`` plans them (:func:`slamsteer.sim.record.plan_run`, seeds ``--seed``) and measures, from
the ground truth of every frame:

- the lateral error (m): the rear axle's offset from the driver's own path (the path the
  autopilot steers to, :class:`slamsteer.sim.autopilot.DriverPath`) at its route arc length;
- the heading error (deg): its yaw minus the path's heading there;
- per stretch (a perturbation plus the ``--recovery`` s after it), the largest |error| of each;
- the rear axle's offset from the lane centre (what the probe moves: ``frame_lane_lateral_m``);
- the lane: frames whose car box is not wholly in its own lane (``Town.footprints``, CARLA's
  two shares), frames with any of the box off the road, and runs with any such frame.

Prints one JSON object per setting (percentiles of the per-stretch maxima, the share of
stretches reaching the probe's 1 m / 5 deg, the frame-level |error| over perturbed-or-recovering
frames) and the load average. The probe (:mod:`eval.probe_recovery`) moves the car up to 1 m and
5 deg.

    python -m eval.noise_coverage [--runs 8] [--seconds 120] [--studies]
        [--settings "clean drift:0.2:1.5:3:0.03:0.08"]

``--studies``: the studies' oracle drives instead (``eval/studies/data.py``: one whole lap each,
run ``i`` recorded with seed ``--seed + i`` as run 0; ``--seconds`` is ignored).
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np


def parse_setting(text: str) -> dict:
    """``mode:share:dmin:dmax:amin:amax`` -> RecordConfig noise fields."""
    mode, share, dmin, dmax, amin, amax = text.split(":")
    return {
        "noise_mode": mode,
        "noise_share": float(share),
        "noise_duration_s": (float(dmin), float(dmax)),
        "noise_amplitude_rad": (float(amin), float(amax)),
    }


def path_errors(plan, town, route, params) -> tuple[np.ndarray, np.ndarray]:
    """(N,) lateral error m (positive left) and (N,) heading error rad of a planned drive's rear
    axle against its driver's path, at each frame's route arc length."""
    from slamsteer.sim.autopilot import AutopilotConfig, DriverPath

    path = DriverPath.build(route, plan.driver, town.lane_width, params, AutopilotConfig())
    log = plan.log
    s = log.route_s
    want = path.interp(path.axle_offset, s)
    lateral = log.lateral - want
    cs = path.interp_unit(path.heading, s)
    heading = np.angle(np.exp(1j * (log.yaw - np.arctan2(cs[:, 1], cs[:, 0]))))
    return lateral, heading


def measure(
    setting: str,
    runs: int,
    seconds: float,
    fps: float,
    seed: int,
    recovery: float,
    studies: bool = False,
):
    from slamsteer.sim.record import RecordConfig, make_rig, plan_run
    from slamsteer.sim.town import load_town
    from slamsteer.sim.vehicle import VehicleParams

    noise = parse_setting(setting) if setting != "clean" else {}
    config = RecordConfig(
        seconds=None if studies else seconds, fps=fps, seed=seed, runs=runs, size=64, **noise
    )
    town = load_town(config.town)
    route = town.route()
    rig = make_rig(config)
    params = VehicleParams()
    f = params.length / 2.0 - params.rear_overhang
    peak_lat, peak_head, frame_lat, frame_head, lane_lat = [], [], [], [], []
    out_lane = off_road = runs_out = runs_off = frames = perturbed = 0
    for i in range(runs):
        if studies:
            plan = plan_run(config.model_copy(update={"seed": seed + i}), 0, town, route, rig)
        else:
            plan = plan_run(config, i, town, route, rig, params)
        log = plan.log
        lat, head = path_errors(plan, town, route, params)
        cx, cy = log.x + f * np.cos(log.yaw), log.y + f * np.sin(log.yaw)
        own, _, off = town.footprints(cx, cy, log.yaw, route)
        out_lane += int((~own).sum())
        off_road += int((off > 0).sum())
        runs_out += int((~own).any())
        runs_off += int((off > 0).any())
        frames += len(log)
        lane_lat.append(log.lateral)
        window = np.zeros(len(log), bool)
        if plan.noise is not None:
            perturbed += plan.noise["perturbed_frames"]
            for start, dur, _ in plan.noise["stretches"]:
                w = (log.time >= start) & (log.time <= start + dur + recovery)
                if w.any():
                    window |= w
                    peak_lat.append(np.abs(lat[w]).max())
                    peak_head.append(np.abs(head[w]).max())
        else:
            window[:] = True
        frame_lat.append(np.abs(lat[window]))
        frame_head.append(np.abs(head[window]))
    pl, ph = np.asarray(peak_lat), np.degrees(np.asarray(peak_head))
    fl, fh = np.concatenate(frame_lat), np.degrees(np.concatenate(frame_head))
    q = (10, 25, 50, 75, 90, 100)

    def pct(a):
        return {f"p{k}": round(float(np.percentile(a, k)), 3) for k in q} if len(a) else {}

    return {
        "setting": setting,
        "runs": runs,
        "seconds": "one lap (studies)" if studies else seconds,
        "fps": fps,
        "frames": frames,
        "perturbed_frames": perturbed,
        "stretches": len(pl),
        "stretch_max_lateral_m": pct(pl),
        "stretch_max_heading_deg": pct(ph),
        "stretches_reaching_1m": round(float(np.mean(pl >= 1.0)), 3) if len(pl) else 0.0,
        "stretches_reaching_0.5m": round(float(np.mean(pl >= 0.5)), 3) if len(pl) else 0.0,
        "stretches_reaching_5deg": round(float(np.mean(ph >= 5.0)), 3) if len(ph) else 0.0,
        "frame_abs_lateral_m": pct(fl),
        "frame_abs_heading_deg": pct(fh),
        "frame_lane_lateral_m": {
            f"p{k}": round(float(np.percentile(np.concatenate(lane_lat), k)), 3)
            for k in (1, 5, 50, 95, 99)
        },
        "frames_beyond_0.75m_of_lane_centre": int((np.abs(np.concatenate(lane_lat)) > 0.75).sum()),
        "frames_out_of_own_lane": out_lane,
        "frames_off_road": off_road,
        "runs_out_of_own_lane": runs_out,
        "runs_off_road": runs_off,
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--fps", type=float, default=7.5)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--studies", action="store_true", help="the studies' oracle drives")
    ap.add_argument("--recovery", type=float, default=3.0, help="s after a stretch counted in it")
    ap.add_argument(
        "--settings",
        default="clean add:0.2:0.5:2.0:0.1:0.4 drift:0.2:0.5:1.5:0.05:0.15",
        help="space-separated 'clean' or mode:share:dmin:dmax:amin:amax",
    )
    args = ap.parse_args(argv)
    for setting in args.settings.split():
        r = measure(
            setting, args.runs, args.seconds, args.fps, args.seed, args.recovery, args.studies
        )
        r["load_average"] = [round(x, 2) for x in os.getloadavg()]
        print(json.dumps(r))


if __name__ == "__main__":
    main()
