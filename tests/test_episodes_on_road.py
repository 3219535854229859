"""slamsteer.drive.episodes.on_recorded_road: the episodes a drive covered."""

from __future__ import annotations

import numpy as np
import pytest

from slamsteer.drive import DriveConfig, make_episodes
from slamsteer.drive.episodes import on_recorded_road
from slamsteer.errors import UserError
from slamsteer.sim.town import load_town


def _run_with_path(folder, xy: np.ndarray):
    (folder / "gt").mkdir(parents=True)
    rows = ["frame,x,y,yaw"] + [f"{i},{x},{y},0" for i, (x, y) in enumerate(xy)]
    (folder / "gt" / "vehicle.csv").write_text("\n".join(rows) + "\n")
    return folder


def test_on_recorded_road_keeps_the_driven_manoeuvre_and_direction(tmp_path):
    town = load_town("town1")
    eps = make_episodes(town, DriveConfig(variants=["centre"]))
    turn = next(e for e in eps if e.kind == "corner")
    s = np.arange(turn.start_s - 5.0, turn.end_s + 5.0, 0.5)
    x, y, _ = turn.route.pose_at(s)
    run = _run_with_path(tmp_path / "run_000", np.stack([x, y], axis=1) + 0.4)
    keep = set(on_recorded_road(eps, [run]))
    assert turn.index in keep
    # the same corner driven the other way lies on the other lane (3.5 m away): not covered
    back = [e for e in eps if e.kind == "corner" and e.nodes == turn.nodes[::-1]]
    assert back and all(e.index not in keep for e in back)
    assert len(keep) < len(eps) // 4


def test_on_recorded_road_needs_ground_truth(tmp_path):
    eps = make_episodes(load_town("town1"), DriveConfig(variants=["centre"], episodes=2))
    (tmp_path / "run_000").mkdir()
    with pytest.raises(UserError, match="gt/vehicle.csv"):
        on_recorded_road(eps, [tmp_path / "run_000"])
