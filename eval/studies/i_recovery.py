"""(i) Recovery: a grid of start offsets (lateral 0 to 1.5 m, heading 0 to 15 deg, both at
once), the share of episodes back in the lane within 3 s, per model, town1 CloudyNoon.

Each cell drives the town's manoeuvres from the lane centre variant, moved ``lateral_m`` and
turned ``heading_deg``: half the episodes (alternating) to the left (+lateral, +heading), half
to the right (mirrored). A start whose box is off the road is dropped and counted. "Back in the
lane within 3 s": from some step at or before 3 s on, the car's box is wholly in its own lane
for 1 s (or to the episode's end) (:func:`eval.studies.common.recovered_within`)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from eval.studies import common

STUDY = "i_recovery"
LATERALS = (0.0, 0.5, 1.0, 1.5)
HEADINGS = (0.0, 5.0, 10.0, 15.0)
QUICK_LATERALS = (0.0, 1.0)
QUICK_HEADINGS = (0.0, 10.0)


def offset_episodes(lateral_m: float, heading_deg: float, town):
    """The transform of a list of centre-variant episodes into the cell's starts (module
    docstring); episodes whose start is off the road are dropped."""
    from slamsteer.drive.episodes import check_start
    from slamsteer.errors import UserError
    from slamsteer.sim.vehicle import VehicleParams

    params = VehicleParams()

    def transform(episodes: list) -> list:
        out = []
        for j, ep in enumerate(episodes):
            sign = 1.0 if j % 2 == 0 else -1.0
            moved = dataclasses.replace(
                ep,
                start_offset_m=sign * lateral_m,
                start_yaw_rad=sign * math.radians(heading_deg),
                name=f"{ep.name}:off{sign * lateral_m:+g}m{sign * heading_deg:+g}deg",
            )
            try:
                check_start(town, moved, params)
            except UserError:
                continue
            out.append(moved)
        return out

    return transform


def controllers(ctx: common.Context) -> dict[str, str]:
    out = {"pure-pursuit": "pure-pursuit", "zero": "zero"}
    for kind in ("vo_multi", "gt_labels", "oracle"):
        cell = ctx.model(kind, STUDY)
        if cell is not None:
            out[kind] = cell["checkpoint"]
    return out


def run(ctx: common.Context) -> dict:
    settings = ctx.settings
    if ctx.data.get("town1", "labels") is None:
        return common.skipped(STUDY, "needs town1's labels", ctx.results)
    lats = QUICK_LATERALS if settings.quick else LATERALS
    heads = QUICK_HEADINGS if settings.quick else HEADINGS
    cfg = common.drive_config(settings, variants=["centre"])
    t = common.town(cfg.town)
    from slamsteer.drive import make_episodes

    candidates = len(make_episodes(t, cfg))
    grid: dict[str, dict] = {}
    for name, spec in controllers(ctx).items():
        grid[name] = {}
        for lat in lats:
            for head in heads:
                cell = ctx.drive(
                    STUDY, name, spec, cfg,
                    tag={"lateral_m": lat, "heading_deg": head},
                    episodes=offset_episodes(lat, head, t),
                    episodes_key={"recovery": [lat, head], "mirrored": "alternate"},
                )  # fmt: skip
                rec = np.asarray(cell["per_episode"]["recovered_3s"], bool)
                grid[name][f"{lat:g}m,{head:g}deg"] = {
                    "lateral_m": lat,
                    "heading_deg": head,
                    "episodes": int(len(rec)),
                    "dropped_off_road": candidates - int(len(rec)),
                    "recovered_3s": float(rec.mean()) if len(rec) else None,
                    "in_lane": cell["in_lane"],
                }
    doc = {
        "study": STUDY,
        "quick": settings.quick,
        "episodes_per_cell": settings.episodes,
        "within_s": 3.0,
        "hold_s": 1.0,
        "grid": grid,
    }
    common.write_result(STUDY, doc, ctx.results)
    plt, save = common.figure(ctx.results, STUDY)
    fig, axs = plt.subplots(1, len(grid), figsize=(3.2 * len(grid), 3), squeeze=False)
    for ax, (name, cells) in zip(axs[0], grid.items()):
        img = np.array([[cells[f"{la:g}m,{h:g}deg"]["recovered_3s"] or 0.0 for h in heads]
                        for la in lats])  # fmt: skip
        ax.imshow(img, vmin=0, vmax=1, cmap="viridis", origin="lower")
        for i in range(len(lats)):
            for j in range(len(heads)):
                ax.text(j, i, f"{img[i, j]:.2f}", ha="center", va="center", fontsize=7, color="w")
        ax.set_xticks(range(len(heads)), [f"{h:g}" for h in heads])
        ax.set_yticks(range(len(lats)), [f"{la:g}" for la in lats])
        ax.set_xlabel("start heading error (deg)")
        ax.set_ylabel("start lateral offset (m)")
        ax.set_title(name, fontsize=8)
    fig.suptitle("(i) share back in the lane within 3 s")
    save(fig)
    return doc
