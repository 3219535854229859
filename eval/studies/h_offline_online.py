"""(h) Offline against online: for every distinct checkpoint of (a) and (b), an offline error
against the closed-loop in-lane ratio (town1 CloudyNoon, the training camera) and their Spearman
rank correlation (a good offline metric would give a strongly negative one: lower error, more
time in lane). The drives are (a)'s and (b)'s own cells (cached once they have run).

Two offline errors: ``val_mae_dy_m``, each trainer's own best-epoch validation MAE (what a user
sees; its validation set is the held-out route blocks of that model's own runs and labels, so it
differs between models: k = 1 is validated on one run, the oracle on its 15-weather laps), and
``common_mae_dy_m``: every checkpoint's dy (``Controller.predict``; the oracle's
tan(steering)/alpha) against the true ``gt_dy`` on one shared set, the held-out route blocks
(:func:`slamsteer.learn.data.split_masks`, no model trained on them) of all of town1's runs,
computed once per checkpoint (a cached cell). Checkpoints with the same bytes (vo_multi is the
k = 10 model, vo_single the k = 1 one) count once. The weather-robust student is left out: its
validation is against its teacher's features, not labels."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eval.studies import a_weathers, b_trajectories_camera, common

STUDY = "h_offline_online"
OFFLINE = "offline"
METRICS = ("val_mae_dy_m", "common_mae_dy_m")


def common_error(ctx: common.Context, checkpoint: str, sha256: str) -> dict:
    """{"common_mae_dy_m", "common_mae_dy_m_vs_labels" (the VO labels), "rows"} of one
    checkpoint on the shared held-out set (module docstring), cached."""
    from slamsteer.learn.config import TrainConfig
    from slamsteer.learn.controller import Controller
    from slamsteer.learn.data import read_labels, split_masks

    data = ctx.data.get("town1", "labels")

    def work(folder: Path) -> dict:
        cols = read_labels(data, ("run", "image_index", "command_id", "route_s", "dy", "gt_dy"))
        _, val = split_masks(cols["route_s"], TrainConfig())
        rows = np.flatnonzero(val & np.isfinite(cols["gt_dy"]))
        if len(rows) == 0:  # no ground truth in the labels table
            return {"common_mae_dy_m": None, "common_mae_dy_m_vs_labels": None, "rows": 0}
        ctl = Controller.load(checkpoint, backend="torch")
        pred = np.empty(len(rows))
        for run in sorted(set(cols["run"][rows].tolist())):
            mine = np.flatnonzero(cols["run"][rows] == run)
            stack = np.load(Path(data) / "images" / f"{run}.npy", mmap_mode="r")
            for s in range(0, len(mine), 256):
                r = rows[mine[s : s + 256]]
                images = np.ascontiguousarray(stack[cols["image_index"][r]])
                pred[mine[s : s + 256]] = ctl.predict(images, cols["command_id"][r])
        return {
            "common_mae_dy_m": float(np.abs(pred - cols["gt_dy"][rows]).mean()),
            "common_mae_dy_m_vs_labels": float(np.abs(pred - cols["dy"][rows]).mean()),
            "rows": len(rows),
        }

    return ctx.cache.cell(
        OFFLINE,
        {"checkpoint": sha256[:16]},
        work,
        inputs={"labels": common.labels_identity(data), "controller": sha256},
        label=STUDY,
    )


def distinct(pairs: list[dict]) -> list[dict]:
    """``pairs`` with one row per checkpoint's bytes (the first; ``model`` joins the names)."""
    out: dict[str, dict] = {}
    for p in pairs:
        sha = p["checkpoint_sha256"]
        if sha in out:
            out[sha]["model"] += f" = {p['model']}"
        else:
            out[sha] = dict(p)
    return list(out.values())


def run(ctx: common.Context) -> dict:
    if ctx.data.get("town1", "labels") is None:
        return common.skipped(STUDY, "needs town1's labels", ctx.results)
    pairs = distinct(a_weathers.offline_online(ctx) + b_trajectories_camera.offline_online(ctx))
    for p in pairs:
        p.update(common_error(ctx, p["checkpoint"], p["checkpoint_sha256"]))
    y = [p["in_lane"]["value"] for p in pairs]

    def spearman(metric: str) -> float | None:
        if any(p[metric] is None for p in pairs):
            return None
        return common.spearman([p[metric] for p in pairs], y)

    doc = {
        "study": STUDY,
        "quick": ctx.settings.quick,
        "episodes_per_cell": ctx.settings.episodes,
        "pairs": pairs,
        "checkpoints": len(pairs),
        **{f"spearman_{m}_vs_in_lane": spearman(m) for m in METRICS},
    }
    common.write_result(STUDY, doc, ctx.results)
    plt, save = common.figure(ctx.results, STUDY)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    axis_names = (
        "each model's own validation MAE of dy (m)",
        "MAE of dy against gt_dy on the shared held-out set (m)",
    )
    for ax, metric, what in zip(axes, METRICS, axis_names):
        for p in (p for p in pairs if p[metric] is not None):
            v = p["in_lane"]
            ax.errorbar(
                p[metric], v["value"], yerr=[[v["value"] - v["low"]], [v["high"] - v["value"]]],
                fmt="o", capsize=2,
            )  # fmt: skip
            ax.annotate(p["model"], (p[metric], v["value"]), fontsize=6)
        ax.set_xlabel(what)
        rho = doc[f"spearman_{metric}_vs_in_lane"]
        ax.set_title("Spearman " + ("n/a" if rho is None else f"{rho:.2f}"), fontsize=9)
    axes[0].set_ylabel("closed-loop in-lane ratio (CloudyNoon)")
    fig.suptitle("(h) offline against online")
    save(fig)
    return doc
