"""(a) The paper's four models (oracle, VO multi, VO single, VO multi robust) and ``gt_labels``,
trained in town1 CloudyNoon (the oracle on its 15-weather ``labels-gt`` data), driven in every
weather; pure pursuit and zero steering beside them (they see no image: one drive each).

The robust model (issue 14: ``vo_multi_robust``, the student of ``training/student.yaml``) is
trained from the ``vo_multi`` teacher with the translation given as ``--gan PATH``
(``Settings.gan``); without one it is listed as not run, its cells not faked. Its rows add, per
weather and on the same episodes, its in-lane ratio less its own CloudyNoon one (issue 14's
target: within 0.05 everywhere) and less the teacher's (the gain robustness buys).
"""

from __future__ import annotations

from eval.studies import common
from slamsteer.sim.weather import WEATHER_NAMES

STUDY = "a_weathers"
QUICK_WEATHERS = ("CloudyNoon", "HardRainNoon")
REFERENCES = ("pure-pursuit", "zero")
ROBUST = "vo_multi_robust"
SOURCE_WEATHER = "CloudyNoon"


def weathers(settings: common.Settings) -> tuple[str, ...]:
    return QUICK_WEATHERS if settings.quick else WEATHER_NAMES


def models(ctx: common.Context) -> tuple[dict[str, dict], dict[str, str]]:
    """The trained models of (a) ({name: training cell}) and the reasons for those missing."""
    out, missing = {}, {}
    for kind in common.KINDS:
        cell = ctx.model(kind, STUDY)
        if cell is None:
            what = "labels-gt (oracle)" if kind == "oracle" else "labels"
            missing[kind] = f"no town1 {what} dataset in the study data"
        else:
            out[kind] = cell
    if "vo_multi" not in out:
        missing[ROBUST] = "no vo_multi teacher to train the student from"
    elif ctx.settings.gan is None:
        missing[ROBUST] = "no weather translation given (--gan PATH of slamsteer train gan)"
    else:
        out[ROBUST] = ctx.student(STUDY, out["vo_multi"])
    return out, missing


def offline_online(ctx: common.Context) -> list[dict]:
    """(h)'s pairs of (a): every model's validation MAE and its CloudyNoon in-lane ratio."""
    trained, _ = models(ctx)
    rows = []
    for name, cell in trained.items():
        if name == ROBUST:  # validated against its teacher's features, not against labels
            continue
        drive = ctx.drive(
            STUDY, name, cell["checkpoint"], common.drive_config(ctx.settings, weather="CloudyNoon")
        )
        rows.append({"study": "a", "model": name, **_pair(cell, drive)})
    return rows


def _pair(cell: dict, drive: dict) -> dict:
    return {
        "checkpoint": cell["checkpoint"],
        "checkpoint_sha256": cell["checkpoint_sha256"],
        "val_mae_dy_m": cell["val_mae_dy_m"],
        "val_std_dy_m": cell["val_std_dy_m"],
        "in_lane": drive["in_lane"],
    }


#: A training cell's validation figures the JSON copies (those each kind of cell has).
VALIDATION = (
    "val_mae_dy_m", "val_std_dy_m", "val_feature_mse", "val_dy_mae_vs_teacher_m", "train_s",
)  # fmt: skip


def weather_drops(cells: dict[str, dict]) -> dict[str, dict]:
    """One model's in-lane ratio in each weather less its own in CloudyNoon, on the episodes
    both drove (:func:`common.paired_change`); {} without a CloudyNoon cell. For every model of
    (a): how much a weather costs a model that saw it in training (the oracle) says what the
    renderer's weather takes from the images, apart from what the labels miss."""
    if SOURCE_WEATHER not in cells:
        return {}
    own = cells[SOURCE_WEATHER]
    return {w: common.paired_change(c, own) for w, c in cells.items()}


def robustness(table: dict[str, dict[str, dict]]) -> dict:
    """Per weather, on the episodes both drove (:func:`common.paired_change`): the robust
    model's in-lane ratio less its own in CloudyNoon ("vs_own_source", :func:`weather_drops`;
    issue 14's target is |value| <= 0.05 in every weather) and less the teacher's in that
    weather ("vs_teacher"); {} without a robust model."""
    cells, teacher = table.get(ROBUST), table.get("vo_multi")
    if cells is None or teacher is None or SOURCE_WEATHER not in cells:
        return {}
    drops = weather_drops(cells)
    rows = {
        w: {"vs_own_source": drops[w], "vs_teacher": common.paired_change(c, teacher[w])}
        for w, c in cells.items()
    }
    within = [abs(r["vs_own_source"]["value"]) <= 0.05 for r in rows.values()]
    return {"per_weather": rows, "weathers_within_0.05": int(sum(within)), "weathers": len(rows)}


def run(ctx: common.Context) -> dict:
    settings = ctx.settings
    trained, missing = models(ctx)
    if not trained:
        return common.skipped(STUDY, "; ".join(missing.values()), ctx.results)
    table: dict[str, dict[str, dict]] = {}
    for name, cell in trained.items():
        table[name] = {}
        for weather in weathers(settings):
            cfg = common.drive_config(settings, weather=weather)
            table[name][weather] = ctx.drive(STUDY, name, cell["checkpoint"], cfg)
    refs = {r: ctx.drive(STUDY, r, r, common.drive_config(settings)) for r in REFERENCES}

    def road(name: str) -> frozenset[str]:
        """The episodes on the road ``name``'s training drives covered (the oracle: its own)."""
        return ctx.recorded_road("oracle" if name == "oracle" else "town1")

    doc = {
        "study": STUDY,
        "quick": settings.quick,
        "episodes_per_cell": settings.episodes,
        "trained_in": "town1 CloudyNoon (oracle: its labels-gt weathers)",
        "models": {
            name: {
                **{k: trained[name][k] for k in VALIDATION if k in trained[name]},
                "epochs": trained[name]["epochs"],
                "in_lane": {w: c["in_lane"] for w, c in table[name].items()},
                "left_road": {w: c["left_road"] for w, c in table[name].items()},
                "by_manoeuvre": {w: c["by_manoeuvre"] for w, c in table[name].items()},
                "pooled_all_weathers": common.pooled_in_lane(list(table[name].values())),
                "vs_own_cloudynoon": weather_drops(table[name]),
                "by_road": {w: common.split_by_road(c, road(name)) for w, c in table[name].items()},
            }
            for name in table
        },
        "on_road_episodes": {name: len(road(name)) for name in table},
        "references": {
            r: {
                "in_lane": c["in_lane"],
                "episodes": c["episodes"],
                "by_road": common.split_by_road(c, road("town1")),
            }
            for r, c in refs.items()
        },
        "robust": robustness(table),
        "not_run": missing,
    }  # fmt: skip
    common.write_result(STUDY, doc, ctx.results)
    plt, save = common.figure(ctx.results, STUDY)
    ws = list(weathers(settings))
    fig, ax = plt.subplots(figsize=(max(6, 0.6 * len(ws) + 3), 4))
    width = 0.8 / max(1, len(table))
    for j, (name, cells) in enumerate(table.items()):
        xs = [i + (j - (len(table) - 1) / 2) * width for i in range(len(ws))]
        v = [cells[w]["in_lane"] for w in ws]
        ax.bar(xs, [c["value"] for c in v], width, label=name)
        ax.errorbar(
            xs, [c["value"] for c in v],
            yerr=[[c["value"] - c["low"] for c in v], [c["high"] - c["value"] for c in v]],
            fmt="none", ecolor="k", capsize=2,
        )  # fmt: skip
    for r, c in refs.items():
        ax.axhline(c["in_lane"]["value"], ls="--", lw=1, color="grey")
        ax.text(len(ws) - 0.5, c["in_lane"]["value"], r, fontsize=7, va="bottom", ha="right")
    ax.set_xticks(range(len(ws)), ws, rotation=45, ha="right", fontsize=7)
    ax.set_ylabel("in-lane ratio (95 % interval)")
    ax.set_ylim(0, 1.05)
    ax.set_title("(a) models trained in town1 CloudyNoon, driven in each weather")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    save(fig)
    return doc
