"""What the control rate changes: one controller on the same episodes at several
``DriveConfig.control_hz``, through the studies' cell cache:
``python -m eval.studies.control_rate CONTROLLER --cache DIR [--hz 15 30] [--episodes 68]
[--results DIR]``.

CONTROLLER: a checkpoint of ``slamsteer train`` or a reference name. Writes
``RESULTS/control_rate.json`` (per rate: the in-lane ratio with its interval, left-road share,
steps and steps/s)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from eval.studies import common


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("controller")
    parser.add_argument("--cache", required=True)
    parser.add_argument("--hz", type=float, nargs="+", default=[15.0, 30.0])
    parser.add_argument("--episodes", type=int, default=68)
    parser.add_argument("--results", default=str(common.RESULTS))
    args = parser.parse_args(argv)
    cache = common.Cache(Path(args.cache))
    settings = common.Settings(episodes=args.episodes, grid_episodes=args.episodes)
    rows = {}
    for hz in args.hz:
        cfg = common.drive_config(settings, control_hz=hz)
        cell = common.drive_cell(
            cache, common.DRIVES, {"model": Path(args.controller).parent.name, "hz": hz},
            args.controller, cfg, label="control_rate",
        )  # fmt: skip
        rows[f"{hz:g}"] = {
            k: cell[k] for k in ("in_lane", "left_road", "by_manoeuvre", "steps", "steps_per_s")
        }
        print(f"{hz:g} Hz: in-lane {common.interval(cell['in_lane'])}, {cell['steps']} steps")
    common.write_result(
        "control_rate",
        {"controller": args.controller, "episodes": args.episodes, "rates": rows},
        Path(args.results),
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
