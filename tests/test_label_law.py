"""The label-law reference (slamsteer.drive.controllers.LabelLaw): it is the labels' own
definition (slamsteer.labels.label.label_run) evaluated on the car's true pose, so a network that
predicted its labels exactly would drive it."""

from __future__ import annotations

import numpy as np
import pytest

from slamsteer.drive import DriveConfig, make_episodes, run_episodes
from slamsteer.drive.controllers import LabelLaw, load_controller
from slamsteer.labels.config import LabelConfig
from slamsteer.labels.label import label_run, make_reference
from slamsteer.paths import GroundPlane
from slamsteer.sim.town import load_town


@pytest.fixture(scope="module")
def town1():
    return load_town("town1")


def _turns(town, n: int = 4):
    config = DriveConfig(kinds=["corner", "intersection"], variants=["centre"])
    eps = [e for e in make_episodes(town, config) if e.manoeuvre != "straight"]
    return eps[:n], config


def _poses(xy: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses at ground points ``xy`` (N, 2), z = 0 (the labels read translations)."""
    poses = np.tile(np.eye(4), (len(xy), 1, 1))
    poses[:, :2, 3] = xy
    return poses


def test_label_law_dy_is_the_labels_dy_of_its_own_drive(town1):
    (ep,), config = _turns(town1, 1)
    law = LabelLaw()
    result = run_episodes(law, [ep], config, town1)
    log = result.results[0].log
    driven = np.stack([log["x"], log["y"]], axis=1)
    plane = GroundPlane(np.array([0.0, 0, 1]), np.array([1.0, 0, 0]), np.array([0.0, 1, 0]), "z")
    labels = LabelConfig(smoother="none", max_gap_m=5.0)
    lane = ep.route.points[(ep.route.s > ep.start_s - 10) & (ep.route.s < ep.end_s + 10)]
    reference = make_reference("lane", _poses(lane), plane, config=labels)
    lab = label_run("car", _poses(driven), plane, reference, labels)
    assert len(lab) > 0.6 * len(driven)
    dy_law = np.asarray(log["dy_m"])[lab.frames]
    # the same definition; the two discretise the reference (route samples vs the labels' path
    # index) and the driven path behind slightly differently
    assert np.max(np.abs(dy_law - lab.dy)) < 0.02
    assert np.max(np.abs(lab.dy)) > 0.5  # a real turn, not a trivially small dy


def test_label_law_keeps_its_lane_and_the_heading_frame_understeers(town1):
    eps, config = _turns(town1, 6)
    motion = run_episodes(LabelLaw(), eps, config, town1).metrics["aggregate"]["in_lane"]
    heading = run_episodes(LabelLaw(frame="heading"), eps, config, town1)
    heading_in = heading.metrics["aggregate"]["in_lane"]
    assert motion["value"] > 0.95
    # x' along the heading drops the chord's curvature term: half the curvature on a circle
    assert heading_in["value"] < motion["value"] - 0.05


def test_label_law_by_name_and_bad_frame():
    assert load_controller("label-law").name == "label-law"
    with pytest.raises(ValueError, match="frame"):
        LabelLaw(frame="camera")


def test_one_label_law_driving_the_same_episodes_twice_forgets_the_first_drive(town1):
    eps, config = _turns(town1, 2)
    law = LabelLaw()
    first = run_episodes(law, eps, config, town1).results
    again = run_episodes(law, eps, config, town1).results  # the same Episode objects
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a.log["dy_m"], b.log["dy_m"])
