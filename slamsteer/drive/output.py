"""What ``slamsteer drive`` writes (DESIGN.md section 5), atomically:

- ``summary.json``: the controller, the config, the metrics with 95 % intervals (and per
  manoeuvre, per episode), the loop's speed (control steps/s) and timing;
- ``episodes.parquet``: a row per control step: ``episode`` (index in this evaluation),
  ``episode_name``, ``step``, ``time`` s, ``x``, ``y`` m and ``yaw`` rad (rear axle), ``speed``
  m/s, ``steering_rad`` (positive left, applied after the step; NaN on an episode's last row),
  ``dy_m`` (the controller's predicted dy), ``lateral_m`` (box centre from the lane centre,
  positive left), ``heading_error_rad``, ``in_own_lane``, ``other_lane_share``,
  ``off_road_share``, ``lane_state`` ('in_lane', 'other_lane', 'off_road'), ``command``;
- ``topdown.png``: the episodes over the lane geometry (matplotlib);
- ``config.yaml``: the :class:`DriveConfig`;
- with a video episode, ``episode_NNN.mp4``: the camera image the controller saw, with the
  predicted dy, the steering, the command and the lane state drawn on it.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path

import numpy as np

import slamsteer
from slamsteer.drive.config import DriveConfig
from slamsteer.errors import UserError
from slamsteer.io.atomic import atomic_open, write_json
from slamsteer.labels.command import COMMANDS

OUTPUTS = ("summary.json", "episodes.parquet", "topdown.png", "config.yaml")
KIND = "slamsteer-drive"


def identity(controller_spec: str, config: DriveConfig) -> dict:
    """What makes two evaluations the same: the controller and the config."""
    return {"controller": controller_spec, "config": config.model_dump(mode="json")}


def check_out_dir(out: Path, ident: dict, overwrite: bool) -> None:
    """Refuse (one-line :class:`UserError`) an output folder holding another evaluation or
    other files, unless ``overwrite`` (which then clears it). The same evaluation is redone."""
    if not out.exists():
        return
    if not out.is_dir():
        raise UserError(f"{out}: exists and is not a folder")
    if not any(out.iterdir()):
        return
    summary = out / "summary.json"
    reason = None
    if summary.is_file():
        try:
            old = json.loads(summary.read_text())
        except (OSError, json.JSONDecodeError):
            old = {}
        if old.get("identity") != ident:
            what = old.get("identity", {}).get("controller", "?")
            reason = f"holds another evaluation (controller {what}, other settings)"
    else:
        reason = "holds files but no summary.json (not a drive evaluation)"
    if reason is None:
        return
    if not overwrite:
        raise UserError(f"{out}: {reason}; pass --overwrite to replace it")
    shutil.rmtree(out)


def lane_state(own: np.ndarray, other: np.ndarray, off: np.ndarray) -> np.ndarray:
    """'in_lane', 'other_lane' or 'off_road' per step (off road wins over other lane)."""
    return np.where(off > 0, "off_road", np.where(~own.astype(bool), "other_lane", "in_lane"))


def step_table(results) -> dict[str, np.ndarray]:
    """The columns of ``episodes.parquet`` for a list of :class:`EpisodeResult`."""
    cols: dict[str, list] = {"episode": [], "episode_name": []}
    keys = [k for k in results[0].log if k != "building"] if results else []
    for k in keys:
        cols[k] = []
    for i, r in enumerate(results):
        n = r.steps
        cols["episode"].append(np.full(n, i, np.int64))
        cols["episode_name"].append(np.full(n, r.episode.name, object))
        for k in keys:
            cols[k].append(r.log[k])
    out = {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()}
    if results:
        out["lane_state"] = lane_state(
            out["in_own_lane"], out["other_lane_share"], out["off_road_share"]
        )
        out["command"] = np.array([COMMANDS[int(c)] for c in out["command"]], object)
    return out


def write_parquet(path: Path, columns: dict[str, np.ndarray]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays = {}
    for k, v in columns.items():
        if v.dtype == object:
            arrays[k] = pa.array(v.tolist(), type=pa.string())
        elif v.dtype.kind == "U":
            arrays[k] = pa.array(v.astype(object).tolist(), type=pa.string())
        else:
            arrays[k] = pa.array(v)
    with atomic_open(path, "wb") as handle:
        pq.write_table(pa.table(arrays), handle)


def plot_topdown(path: Path, town, results, title: str = "") -> None:
    """The lane geometry of ``town`` (road edges, centre lines, intersections) and every
    episode's rear-axle path, coloured by how it ended; episodes that left their lane marked
    where they first did."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from slamsteer.sim import town_geom as tg

    fig, ax = plt.subplots(figsize=(9, 7), dpi=110)
    w = town.lane_width
    for road in town.net.roads:
        c = road.centreline
        n = tg.left_normals(c)
        for side in (-1, 1):
            e = c + side * w * n
            ax.plot(e[:, 0], e[:, 1], color="0.35", lw=0.8)
        ax.plot(c[:, 0], c[:, 1], color="0.75", lw=0.6, ls="--")
    for ix in town.net.intersections.values():
        p = np.vstack([ix.polygon, ix.polygon[:1]])
        ax.plot(p[:, 0], p[:, 1], color="0.55", lw=0.6)
    colours = {
        "completed": "tab:green",
        "left_road": "tab:red",
        "failed": "k",
        "timeout": "tab:orange",
    }
    seen = set()
    for r in results:
        log = r.log
        label = r.status if r.status not in seen else None
        seen.add(r.status)
        ax.plot(log["x"], log["y"], color=colours.get(r.status, "tab:blue"), lw=1.0, label=label)
        out = np.nonzero(~log["in_own_lane"].astype(bool))[0]
        if len(out):
            ax.plot(log["x"][out[0]], log["y"][out[0]], "x", color="tab:red", ms=5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or f"{town.name}: {len(results)} episodes (x: first step out of lane)")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    with atomic_open(path, "wb") as handle:
        fig.savefig(handle, format="png")
    plt.close(fig)


def write_video(path: Path, town, result, config: DriveConfig, scale: int = 3) -> None:
    """An MP4 (OpenCV's mp4v) of one episode at ``control_hz``: the observation the controller
    saw (re-rendered at the logged poses with the episode's noise stream; for a reference
    controller the image a network would have seen), enlarged ``scale`` times, with the step,
    command, predicted dy, steering and lane state drawn on it."""
    import cv2

    from slamsteer.drive.observe import Camera, camera_mount, observe
    from slamsteer.geometry import world_from_vehicle

    camera = Camera(
        config.observation,
        camera_mount(config.camera_yaw_deg, config.camera_pitch_deg, config.camera_y_m),
    )
    log = result.log
    n = result.steps
    size = 128 * scale
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.mp4")
    writer = cv2.VideoWriter(
        str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), config.control_hz, (size, size + 60)
    )
    if not writer.isOpened():
        raise UserError(f"{path}: OpenCV cannot write MP4 (mp4v) here")
    renderer = camera.renderer(town)
    try:
        for b0 in range(0, n, 32):
            ks = np.arange(b0, min(b0 + 32, n))
            wfv = np.stack(
                [world_from_vehicle(log["x"][k], log["y"][k], log["yaw"][k]) for k in ks]
            )
            imgs = observe(renderer, camera, wfv, config.weather, result.episode.seed, ks)
            for img, k in zip(imgs, ks):
                frame = np.zeros((size + 60, size, 3), np.uint8)
                frame[:size] = cv2.resize(img, (size, size), interpolation=cv2.INTER_NEAREST)
                own, other, off = (
                    log[c][k] for c in ("in_own_lane", "other_lane_share", "off_road_share")
                )
                state = (
                    "IN LANE"
                    if own
                    else f"OTHER LANE {100 * other:.0f}%  OFF ROAD {100 * off:.0f}%"
                )
                colour = (60, 200, 60) if own else (230, 60, 60)
                dy, st = log["dy_m"][k], log["steering_rad"][k]
                cmd = COMMANDS[int(log["command"][k])]
                text1 = f"t {log['time'][k]:5.2f} s  {cmd}  lat {log['lateral_m'][k]:+.2f} m"
                text2 = (
                    f"dy {dy:+.3f} m  steer {math.degrees(st):+.1f} deg"
                    if np.isfinite(dy)
                    else "end"
                )
                cv2.putText(
                    frame, text1, (4, size + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1
                )
                cv2.putText(
                    frame, text2, (4, size + 34), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1
                )
                cv2.putText(frame, state, (4, size + 52), cv2.FONT_HERSHEY_SIMPLEX, 0.42, colour, 1)
                # the predicted dy as a bar from the image centre (1 px = 1 cm)
                if np.isfinite(dy):
                    x0 = size // 2
                    x1 = int(np.clip(x0 - 100 * dy, 0, size - 1))
                    cv2.line(frame, (x0, size - 8), (x1, size - 8), (255, 220, 0), 3)
                writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
        renderer.close()
    os.replace(tmp, path)


def summary_dict(controller_spec: str, config: DriveConfig, result, seconds: float) -> dict:
    return {
        "kind": KIND,
        "slamsteer_version": slamsteer.__version__,
        "identity": identity(controller_spec, config),
        "controller": controller_spec,
        "config": config.model_dump(mode="json"),
        "episodes": result.metrics["episodes"],
        "metrics": result.metrics["aggregate"],
        "by_manoeuvre": result.metrics["by_manoeuvre"],
        "steps_per_s": result.stats.steps_per_s,
        "loop": result.stats.as_dict(),
        "wall_s": seconds,
        "per_episode": result.metrics["per_episode"],
    }


def write_outputs(
    out: Path, controller_spec: str, config: DriveConfig, town, result, seconds: float
) -> dict:
    """summary.json, episodes.parquet, topdown.png and config.yaml into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    config.save(out / "config.yaml")
    write_parquet(out / "episodes.parquet", step_table(result.results))
    plot_topdown(
        out / "topdown.png",
        town,
        result.results,
        f"{controller_spec} in {town.name} ({config.weather}): in lane "
        f"{100 * result.metrics['aggregate']['in_lane']['value']:.1f} % of the steps",
    )
    summary = summary_dict(controller_spec, config, result, seconds)
    write_json(out / "summary.json", summary)
    return summary
