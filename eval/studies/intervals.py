"""How many episodes a drive cell needs for a 95 % interval of ±TARGET on the in-lane ratio:
``python -m eval.studies.intervals SUMMARY.json [SUMMARY.json ...] [--target 0.03]``.

SUMMARY: a ``slamsteer drive`` output's ``summary.json`` (its per-episode in-lane shares,
steps and status give each episode's in-lane and counted steps, as
:mod:`slamsteer.drive.metrics` counts them). For each it prints the bootstrap interval of its
own episodes (:func:`eval.studies.common.pooled_in_lane`, the drive's own estimator), the same
for the first 68 episodes (one per town1 manoeuvre), and the episodes needed for ±TARGET
(:func:`eval.studies.common.episodes_for_halfwidth`: episodes distributed like these).
"""

from __future__ import annotations

import argparse
import json
import sys

from eval.studies import common


def cell_of_summary(path: str, first: int | None = None) -> dict:
    """The per-episode pooling sums of a drive's ``summary.json`` (``first`` episodes)."""
    doc = json.loads(open(path).read())
    per = doc["per_episode"][:first]
    counted, num = [], []
    for p in per:
        early = p["status"] in ("left_road", "failed")
        c = max(p["steps"], p["nominal_steps"]) if early else p["steps"]
        counted.append(c)
        num.append(round(p["in_lane"] * c))
    return {"per_episode": {"in_lane_steps": num, "counted_steps": counted}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("summaries", nargs="+")
    parser.add_argument("--target", type=float, default=0.03)
    args = parser.parse_args(argv)
    for path in args.summaries:
        total = len(cell_of_summary(path)["per_episode"]["counted_steps"])
        for first in (None, 68) if total > 68 else (None,):
            cell = cell_of_summary(path, first)
            n = len(cell["per_episode"]["counted_steps"])
            own = common.pooled_in_lane([cell])
            need = common.episodes_for_halfwidth(cell, args.target)
            print(
                f"{path} ({n} episodes): in-lane {common.interval(own)} (half-width "
                f"{(own['high'] - own['low']) / 2:.3f}); ±{args.target:g} needs "
                f"{need['episodes']} episodes like these (bootstrap of resampled sets that size: "
                f"half-width {need['check_halfwidth']:.3f})"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
