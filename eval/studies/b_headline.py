"""(b)'s headline cells first, in a priority order of k: each ``vo_k`` training cell, its drive
with the training camera (every episode of town1, CloudyNoon), the recovery probe of its
checkpoint (:func:`eval.probe_recovery.probe`: the lateral and heading gains of its dy at poses
moved off the lane; a recovering policy has a lateral gain of -1) and the in-lane ratio split by
whether an episode lies on the road the training drives covered
(:meth:`eval.studies.common.Context.recorded_road`). The training and drive cells are (b)'s own
(``python -m eval.studies.run b`` reuses them, and the camera grid around them is added there);
the probe is a cell of its own (``CACHE/probes/``). Zero steering and pure pursuit beside them.

    python -m eval.studies.b_headline --data DIR --cache DIR [--results DIR] [K ...]

K: the k values in the order to compute them (default :data:`ORDER`: the ends first, then
the middle); ``RESULTS/b_headline.{json,png}`` are rewritten after each k, so a killed run keeps
what it finished and a rerun resumes cell by cell.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from eval import probe_recovery
from eval.studies import b_trajectories_camera as b
from eval.studies import common
from slamsteer.errors import UserError

STUDY = "b_headline"
ORDER = (1, 10, 5, 3, 7, 2, 8, 4, 6, 9)
#: The probe's grid: every 20 m of the recording route, offsets (m, left +), yaws (deg, left +).
PROBE = {"step_m": 20.0, "offsets": [-1.0, -0.5, 0.0, 0.5, 1.0], "yaws_deg": [-5.0, 0.0, 5.0]}
REFERENCES = ("zero", "pure-pursuit")


def probe_cell(ctx: common.Context, model: dict, town: str = "town1") -> dict:
    """The recovery probe of a training cell's checkpoint (cached; keyed by its SHA-256 and the
    drive loop's observation)."""
    observation = common.drive_config(ctx.settings).observation

    def work(_folder) -> dict:
        out = probe_recovery.probe(
            model["checkpoint"],
            town,
            PROBE["step_m"],
            PROBE["offsets"],
            PROBE["yaws_deg"],
            observation,
        )
        out.pop("checkpoint")  # a path: the key holds the checkpoint's hash instead
        return out

    return ctx.cache.cell(
        "probes",
        {"model": model["model"], "town": town},
        work,
        config={**PROBE, "observation": observation},
        inputs={"checkpoint": model["checkpoint_sha256"]},
        label=STUDY,
    )


def row(ctx: common.Context, k: int, road: frozenset[str]) -> dict:
    """Every headline figure of one k."""
    model = ctx.model("vo_k", b.STUDY, k=k)
    drive = ctx.drive(b.STUDY, f"vo_k{k}", model["checkpoint"], common.drive_config(ctx.settings))
    probe = probe_cell(ctx, model)
    return {
        "k": k,
        "val_mae_dy_m": model["val_mae_dy_m"],
        "val_std_dy_m": model["val_std_dy_m"],
        "best_epoch": model["best_epoch"],
        "train_s": model["train_s"],
        "in_lane": drive["in_lane"],
        "left_road": drive["left_road"],
        "by_manoeuvre": drive["by_manoeuvre"],
        "by_road": common.split_by_road(drive, road),
        "episodes": drive["episodes"],
        "lateral_gain": probe["lateral_gain"],
        "heading_gain_m_per_rad": probe["heading_gain_m_per_rad"],
        "probe_positions": probe["positions"],
        "probe_turn_positions": probe["turn_positions"],
    }


def run(ctx: common.Context, order: list[int] | None = None) -> dict:
    if ctx.data.get("town1", "labels") is None:
        return common.skipped(STUDY, "needs town1's labels", ctx.results)
    wanted = [k for k in (order or ORDER) if k <= ctx.max_k()]
    road = ctx.recorded_road("town1")
    refs = {}
    for name in REFERENCES:
        cell = ctx.drive(b.STUDY, name, name, common.drive_config(ctx.settings))
        refs[name] = {"in_lane": cell["in_lane"], "by_road": common.split_by_road(cell, road)}
    rows: dict[int, dict] = {}
    doc: dict = {}
    for k in wanted:
        rows[k] = row(ctx, k, road)
        doc = {
            "study": STUDY,
            "town": "town1",
            "weather": "CloudyNoon",
            "runs_available": ctx.max_k(),
            "on_road_episodes": len(road),
            "probe": PROBE,
            "k": {str(j): rows[j] for j in sorted(rows)},
            "references": refs,
        }
        common.write_result(STUDY, doc, ctx.results)
        plot(ctx, rows, refs)
    return doc


def plot(ctx: common.Context, rows: dict[int, dict], refs: dict) -> None:
    plt, save = common.figure(ctx.results, STUDY)
    ks = sorted(rows)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 3.8))
    for what, label, marker in (
        (lambda r: r["in_lane"], "all episodes", "o"),
        (lambda r: r["by_road"]["on"], "on the recorded road", "s"),
        (lambda r: r["by_road"]["off"], "off it", "^"),
    ):
        common.errorbar(ax, ks, [what(rows[k]) for k in ks], marker=marker, label=label)
    for name, ref in refs.items():
        ax.axhline(ref["in_lane"]["value"], ls="--", lw=1, color="grey")
        ax.text(ks[-1], ref["in_lane"]["value"], name, fontsize=7, va="bottom", ha="right")
    ax.axhline(0.9, ls=":", lw=1, color="k")
    ax.set_xlabel("k (training trajectories)")
    ax.set_ylabel("in-lane ratio (95 % interval)")
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=7)
    bx.plot(ks, [rows[k]["lateral_gain"]["model_median"] for k in ks], "o-", label="all positions")
    bx.plot(ks, [rows[k]["lateral_gain"]["model_median_turns"] for k in ks], "s-", label="turns")
    bx.axhline(-1.0, ls=":", lw=1, color="k")
    bx.text(ks[0], -1.0, "label (recovers)", fontsize=7, va="bottom")
    bx.set_xlabel("k (training trajectories)")
    bx.set_ylabel("probe lateral gain d(dy)/d(offset)")
    bx.set_ylim(-1.2, 0.2)
    bx.legend(fontsize=7)
    fig.suptitle("(b) headline: k trajectories, training camera, town1 CloudyNoon")
    save(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ks", nargs="*", type=int, help="k values in order (default: ORDER)")
    parser.add_argument("--data", required=True, help="the data step's folder (manifest.json)")
    parser.add_argument("--cache", required=True, help="the cell cache folder")
    parser.add_argument("--results", default=str(common.RESULTS), help="JSON and figures")
    parser.add_argument("--quick", action="store_true", help="the quick settings")
    args = parser.parse_args(argv)
    try:
        ctx = common.Context(
            common.Cache(args.cache),
            common.StudyData.load(args.data),
            common.Settings.make(args.quick),
            Path(args.results),
        )
        doc = run(ctx, args.ks or None)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for k, r in doc.get("k", {}).items():
        iv, on, off = r["in_lane"], r["by_road"]["on"], r["by_road"]["off"]
        print(
            f"k={k}: in-lane {iv['value']:.3f} [{iv['low']:.3f}, {iv['high']:.3f}], on the "
            f"recorded road {on['value']:.3f} ({on['episodes']}), off {off['value']:.3f}; "
            f"lateral gain {r['lateral_gain']['model_median']:+.2f} "
            f"(turns {r['lateral_gain']['model_median_turns']:+.2f})"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
