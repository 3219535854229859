"""(h) Offline against online: for every checkpoint of (a) and (b), the validation MAE of dy
(m, the trainer's best epoch) against the closed-loop in-lane ratio (town1 CloudyNoon, the
training camera), and their Spearman rank correlation (a good offline metric would give a
strongly negative one: lower error, more time in lane). The cells are (a)'s and (b)'s own
(cached once they have run)."""

from __future__ import annotations

from eval.studies import a_weathers, b_trajectories_camera, common

STUDY = "h_offline_online"


def run(ctx: common.Context) -> dict:
    if ctx.data.get("town1", "labels") is None:
        return common.skipped(STUDY, "needs town1's labels", ctx.results)
    pairs = a_weathers.offline_online(ctx) + b_trajectories_camera.offline_online(ctx)
    x = [p["val_mae_dy_m"] for p in pairs]
    y = [p["in_lane"]["value"] for p in pairs]
    doc = {
        "study": STUDY,
        "quick": ctx.settings.quick,
        "episodes_per_cell": ctx.settings.episodes,
        "pairs": pairs,
        "spearman_val_mae_vs_in_lane": common.spearman(x, y),
        "checkpoints": len(pairs),
    }
    common.write_result(STUDY, doc, ctx.results)
    plt, save = common.figure(ctx.results, STUDY)
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for p in pairs:
        v = p["in_lane"]
        ax.errorbar(
            p["val_mae_dy_m"], v["value"], yerr=[[v["value"] - v["low"]], [v["high"] - v["value"]]],
            fmt="o", capsize=2,
        )  # fmt: skip
        ax.annotate(p["model"], (p["val_mae_dy_m"], v["value"]), fontsize=6)
    ax.set_xlabel("validation MAE of dy (m)")
    ax.set_ylabel("closed-loop in-lane ratio")
    ax.set_title(f"(h) offline vs online, Spearman {doc['spearman_val_mae_vs_in_lane']:.2f}")
    save(fig)
    return doc
