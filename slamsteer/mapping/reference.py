"""The reference run of a map: the centermost of its runs (paper section 2.3, DESIGN.md
section 3).

For every run A and every other run B, the lateral distance of each frame of A to the closest
point of B's path is averaged over the frames of A that lie alongside B; a run's score is the sum
of its averages over all other runs, and the run with the smallest sum is the reference. The map
owns this choice (``Map.reference_run``, ``reference.json``); the labels read it.
"""

from __future__ import annotations

import numpy as np

from slamsteer.errors import UserError
from slamsteer.paths import (
    ArcPath,
    GroundPlane,
    PathIndex,
    check_trajectory,
    estimate_ground_plane,
    path_directions,
)

#: A run lies alongside another when at least this fraction of its frames do.
MIN_ALONGSIDE = 0.2


def lateral_distance_table(
    trajectories: dict[str, np.ndarray],
    plane: GroundPlane | None = None,
    max_heading_diff_deg: float = 60.0,
) -> dict:
    """Mean lateral distance (m) of each run's frames to each other run's path.

    Returns ``{"mean_lateral_m": {a: {b: m or None}}, "alongside_fraction": {a: {b: f}}}``;
    None where no frame of ``a`` lies alongside ``b``.
    """
    names = list(trajectories)
    poses = {n: check_trajectory(n, trajectories[n]) for n in names}
    plane = plane or estimate_ground_plane(poses.values())
    paths = {n: ArcPath.from_xy(plane.to_2d(poses[n][:, :3, 3])) for n in names}
    index = {n: PathIndex(p) for n, p in paths.items()}
    dirs = {n: path_directions(p) for n, p in paths.items()}
    mean: dict[str, dict[str, float | None]] = {a: {} for a in names}
    frac: dict[str, dict[str, float]] = {a: {} for a in names}
    for a in names:
        for b in names:
            if a == b:
                continue
            cp = index[b].closest(paths[a].xy, dirs[a], max_heading_diff_deg)
            ok = cp.alongside
            mean[a][b] = float(np.abs(cp.lateral[ok]).mean()) if ok.any() else None
            frac[a][b] = float(ok.mean())
    return {"mean_lateral_m": mean, "alongside_fraction": frac, "ground_plane": plane.as_dict()}


def choose_reference(
    trajectories: dict[str, np.ndarray],
    plane: GroundPlane | None = None,
    max_heading_diff_deg: float = 60.0,
) -> tuple[str, dict]:
    """The centermost run: smallest sum over the other runs of its mean lateral distance to them.

    ``trajectories``: run name -> (N, 4, 4) ``world_from_cam`` in one shared frame (the map).
    Returns ``(name, table)``; ``table`` holds ``mean_lateral_m`` (run -> other run -> metres),
    ``alongside_fraction``, ``partners`` (run -> how many other runs it lies alongside, i.e. with
    at least :data:`MIN_ALONGSIDE` of its frames beside their path), ``sum_m`` (run -> sum of its
    mean distances to its partners, None without partners), ``reference`` and ``rule``. Only
    runs with the most partners compete (a run that shares less road would win by omission); ties
    go to the first name in sorted order. UserError if no run lies alongside another.
    """
    if not trajectories:
        raise UserError("choose_reference: no runs given")
    names = sorted(trajectories)
    if len(names) == 1:
        check_trajectory(names[0], trajectories[names[0]])
        table = {
            "mean_lateral_m": {names[0]: {}},
            "alongside_fraction": {names[0]: {}},
            "partners": {names[0]: 0},
            "sum_m": {names[0]: 0.0},
        }
        reference = names[0]
    else:
        table = lateral_distance_table(
            {n: trajectories[n] for n in names}, plane, max_heading_diff_deg
        )
        partners = {
            a: [
                b
                for b, v in table["mean_lateral_m"][a].items()
                if v is not None and table["alongside_fraction"][a][b] >= MIN_ALONGSIDE
            ]
            for a in names
        }
        table["partners"] = {a: len(p) for a, p in partners.items()}
        table["sum_m"] = {
            a: float(sum(table["mean_lateral_m"][a][b] for b in p)) if p else None
            for a, p in partners.items()
        }
        most = max(table["partners"].values())
        if most == 0:
            raise UserError(
                f"runs {', '.join(names)}: no run lies alongside another; cannot choose a reference"
            )
        reference = min((table["sum_m"][a], a) for a in names if table["partners"][a] == most)[1]
    table["rule"] = (
        "among the runs alongside the most others: sum over those runs of the mean "
        "|lateral distance| of this run's frames to "
        "the closest point of the other run's path; smallest sum = centermost = reference"
    )
    return reference, table
