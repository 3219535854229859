"""(f) Town transfer: VO multi and the oracle trained in town2, driven in town1 in every
weather, beside the same models trained in town1 (the cells of (a): their drives carry (a)'s
model names, so that (a)'s cached drives are these, not a second copy)."""

from __future__ import annotations

from eval.studies import common
from eval.studies.a_weathers import weathers

STUDY = "f_town_transfer"


def run(ctx: common.Context) -> dict:
    settings = ctx.settings
    if ctx.data.get("town2", "labels") is None:
        return common.skipped(STUDY, "needs town2's labels (and its oracle data)", ctx.results)
    out: dict[str, dict] = {}
    missing = {}
    for kind in ("vo_multi", "oracle"):
        for trained_in in ("town2", "town1"):
            cell = ctx.model(kind, STUDY, town=trained_in)
            if cell is None:
                missing[f"{kind}@{trained_in}"] = f"no {trained_in} data for {kind}"
                continue
            name = kind if trained_in == "town1" else f"{kind}@{trained_in}"  # (a)'s drives
            out[f"{kind}@{trained_in}"] = {
                w: ctx.drive(
                    STUDY, name, cell["checkpoint"],
                    common.drive_config(settings, town="town1", weather=w),
                )
                for w in weathers(settings)
            }  # fmt: skip
    doc = {
        "study": STUDY,
        "quick": settings.quick,
        "episodes_per_cell": settings.episodes,
        "driven_in": "town1",
        "models": {
            name: {
                "in_lane": {w: c["in_lane"] for w, c in cells.items()},
                "pooled_all_weathers": common.pooled_in_lane(list(cells.values())),
            }
            for name, cells in out.items()
        },
        "not_run": missing,
    }
    common.write_result(STUDY, doc, ctx.results)
    plt, save = common.figure(ctx.results, STUDY)
    fig, ax = plt.subplots(figsize=(7, 4))
    ws = list(weathers(settings))
    for name, cells in out.items():
        v = [cells[w]["in_lane"] for w in ws]
        ax.errorbar(
            range(len(ws)), [c["value"] for c in v],
            yerr=[[c["value"] - c["low"] for c in v], [c["high"] - c["value"] for c in v]],
            marker="o", capsize=2, label=name,
        )  # fmt: skip
    ax.set_xticks(range(len(ws)), ws, rotation=45, ha="right", fontsize=7)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("in-lane ratio in town1")
    ax.set_title("(f) trained in town2 (or town1), driven in town1")
    ax.legend(fontsize=7)
    save(fig)
    return doc
