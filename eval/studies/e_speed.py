"""(e) Throttle from 0.5 upwards: the mean speed driven (m/s, measured over the episodes'
steps) and the in-lane ratio for k = 2, 4, 6, 8, 10 (those the data has), town1 CloudyNoon.
The vehicle's steady-state speed is ``throttle x max_speed`` (11 m/s), reached with a 1 s
time constant from the episode's start speed. Each throttle's cell also gives its in-lane ratio
less the lowest throttle's on the same episodes (``vs_lowest``, :func:`common.paired_change`:
the grid's 68 are the first of the headline's 340)."""

from __future__ import annotations

from eval.studies import common

STUDY = "e_speed"
THROTTLES = (0.5, 0.6, 0.7, 0.8, 0.9)
QUICK_THROTTLES = (0.5, 0.8)
KS = (2, 4, 6, 8, 10)


def run(ctx: common.Context) -> dict:
    settings = ctx.settings
    if ctx.data.get("town1", "labels") is None:
        return common.skipped(STUDY, "needs town1's labels", ctx.results)
    top = ctx.max_k()
    ks = [k for k in KS if k <= top] or [top]
    if settings.quick:
        ks = [ks[-1]]
    ks = settings.only_ks(ks)
    throttles = QUICK_THROTTLES if settings.quick else THROTTLES
    rows = {}
    for k in ks:
        cell = ctx.model("vo_k", STUDY, k=k)
        rows[k] = {
            t: ctx.drive(
                STUDY, f"vo_k{k}", cell["checkpoint"], common.drive_config(settings, throttle=t)
            )
            for t in throttles
        }
    doc = {
        "study": STUDY,
        "quick": settings.quick,
        "episodes_per_cell": settings.episodes,
        "only_ks": None if settings.ks is None else list(settings.ks),
        "k": {
            str(k): {
                f"{t:g}": {
                    "mean_speed_mps": c["mean_speed_mps"],
                    "in_lane": c["in_lane"],
                    "vs_lowest": common.paired_change(c, by_t[min(by_t)]),
                }
                for t, c in by_t.items()
            }
            for k, by_t in rows.items()
        },
    }
    common.write_result(STUDY, doc, ctx.results)
    plt, save = common.figure(ctx.results, STUDY)
    fig, ax = plt.subplots(figsize=(6, 4))
    for k, by_t in rows.items():
        cells = list(by_t.values())
        v = [c["in_lane"] for c in cells]
        ax.errorbar(
            [c["mean_speed_mps"] for c in cells], [c["value"] for c in v],
            yerr=[[c["value"] - c["low"] for c in v], [c["high"] - c["value"] for c in v]],
            marker="o", capsize=2, label=f"k={k}",
        )  # fmt: skip
    ax.set_xlabel("mean speed (m/s)")
    ax.set_ylabel("in-lane ratio")
    ax.set_ylim(0, 1.05)
    ax.set_title("(e) speed (throttle 0.5 upwards), town1 CloudyNoon")
    ax.legend(fontsize=7)
    save(fig)
    return doc
