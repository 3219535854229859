"""The reference choice at fleet scale: the screened choice (:func:`choose_reference` above
``exhaustive_max_runs``) against the rule as written (:func:`choose_reference_exhaustive`), on
crafted runs: noisy drivers on a curving road, exact ties, runs that do not overlap, a run near
the partner threshold, and a screen so coarse that only its safeguards keep the answer."""

from __future__ import annotations

import numpy as np
import pytest

from slamsteer.errors import UserError
from slamsteer.geometry import make_pose, rot_z, vehicle_from_cam
from slamsteer.mapping import reference
from slamsteer.mapping.reference import (
    _screen_samples,
    choose_reference,
    choose_reference_exhaustive,
)
from slamsteer.paths import ArcPath, estimate_ground_plane

CAM = vehicle_from_cam(0.0, 0.0, 1.6, pitch=0.04)


def road(
    u: np.ndarray, offset: float, wobble: float = 0.0, phase: float = 0.0, x0: float = 0.0
) -> np.ndarray:
    """(N, 4, 4) world_from_cam of a vehicle at road parameter ``u`` (N,) metres along a curving
    centreline (x0 + u, 8 sin(u / 25)), ``offset`` metres left of it plus a slow sideways wobble
    of amplitude ``wobble`` (m); z up."""
    x, y = x0 + u, 8.0 * np.sin(u / 25.0)
    dx, dy = np.ones_like(u), 8.0 / 25.0 * np.cos(u / 25.0)
    norm = np.hypot(dx, dy)
    left = offset + wobble * np.sin(u / 13.0 + phase)
    px, py = x - dy / norm * left, y + dx / norm * left
    yaw = np.arctan2(dy, dx)
    return np.stack([make_pose(rot_z(h), (a, b, 0.0)) @ CAM for a, b, h in zip(px, py, yaw)])


def drivers(n: int, seed: int, length: float = 150.0) -> dict[str, np.ndarray]:
    """``n`` runs of one road: own lateral preference, wobble, speed profile and a stop."""
    rng = np.random.default_rng(seed)
    runs = {}
    for k in range(n):
        step = rng.uniform(0.3, 1.2) * (1 + 0.5 * np.sin(np.arange(400) / rng.uniform(5, 30)))
        u = np.cumsum(step) - step[0] + rng.uniform(0, 5)
        u = u[u < length]
        stop = rng.integers(5, len(u) - 5)
        u = np.concatenate([u[:stop], np.full(rng.integers(5, 60), u[stop]), u[stop:]])
        runs[f"r{k:02d}"] = road(u, rng.normal(0, 0.6), rng.uniform(0, 0.4), rng.uniform(0, 6))
    return runs


def same_choice(runs: dict[str, np.ndarray], **screen) -> tuple[str, dict, dict]:
    """Both choices on ``runs`` (the screened one forced at every size); asserts the same
    reference and, for every run the screen compared exactly, the exhaustive rule's rows and
    sum to the last bit."""
    old, old_table = choose_reference_exhaustive(runs)
    new, table = choose_reference(runs, exhaustive_max_runs=0, **screen)
    assert new == old
    exact = table["screen"]["exact_runs"]
    assert old in exact
    for a in exact:
        assert table["mean_lateral_m"][a] == old_table["mean_lateral_m"][a]
        assert table["alongside_fraction"][a] == old_table["alongside_fraction"][a]
        assert table["sum_m"][a] == old_table["sum_m"][a]
        assert table["partners"][a] == old_table["partners"][a]
    return new, table, old_table


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_screened_choice_equals_the_exhaustive_rule_on_noisy_drivers(seed):
    runs = drivers(14, seed)
    _, table, _ = same_choice(runs)
    # the screen spared work: not every run compared exactly
    assert len(table["screen"]["exact_runs"]) < len(runs)


def test_exact_tie_goes_to_the_first_name_as_in_the_exhaustive_rule():
    runs = drivers(9, 5)
    old = choose_reference_exhaustive(runs)[0]
    twin = {**runs, "a_twin": runs[old].copy(), "z_twin": runs[old].copy()}
    twin.pop(old)  # the centermost run under two names, neither the first alphabetically
    new, table, old_table = same_choice(twin)
    assert old_table["sum_m"]["a_twin"] == old_table["sum_m"]["z_twin"]
    assert new == "a_twin"
    # the tie is exact only if the other twin was compared too
    assert "z_twin" in table["screen"]["exact_runs"]


def test_runs_that_do_not_overlap_and_the_partner_count():
    # road A: 6 drivers; road B: 4 drivers on the road's continuation past A's end (no foot of
    # a perpendicular on the other road's path: not alongside); a bridge run covering the end of
    # A and the start of B (about a quarter of its frames alongside each).
    runs = drivers(6, 7, length=120.0)
    rng = np.random.default_rng(8)
    for k in range(4):
        u = np.arange(0, 100, rng.uniform(0.4, 0.9))
        runs[f"s{k}"] = road(u + 250.0, rng.normal(0, 0.5), 0.2, k)
    runs["bridge"] = road(np.arange(90.0, 280.0, 0.5), 0.3)
    new, table, old_table = same_choice(runs)
    assert old_table["alongside_fraction"]["s0"]["r00"] == 0.0
    assert new.startswith("r")  # road A has the most partners
    assert 0.1 < old_table["alongside_fraction"]["bridge"]["r00"] < 0.3  # near the threshold
    assert table["screen"]["exact_pairs"] > len(table["screen"]["exact_runs"]) * (len(runs) - 1)


@pytest.mark.parametrize("step_m", [60.0, 1000.0])
def test_a_coarse_screen_widens_the_search_instead_of_answering_differently(step_m):
    # one sample frame per run at 1000 m: the screen's sums are far off; the answer may not be
    runs = drivers(12, 3)
    _, table, _ = same_choice(runs, screen_step_m=step_m, pair_error_m=0.0)
    assert table["screen"]["largest_pair_error_seen_m"] > 0.0


def test_small_maps_keep_the_exhaustive_table():
    runs = drivers(5, 4)
    assert choose_reference(runs) == choose_reference_exhaustive(runs)


def test_no_run_alongside_another_is_a_user_error_both_ways():
    runs = {f"r{k}": road(np.arange(0, 40, 0.5) + 200.0 * k, 0.0) for k in range(10)}
    with pytest.raises(UserError, match="no run lies alongside another"):
        choose_reference_exhaustive(runs)
    with pytest.raises(UserError, match="no run lies alongside another"):
        choose_reference(runs, exhaustive_max_runs=0)


@pytest.mark.parametrize(("seed", "jump"), [(1, 2.0), (4, 1.0)])
def test_a_one_frame_jump_at_a_sampled_frame_does_not_hide_the_centermost_run(seed, jump):
    # the centermost run jumps sideways for one frame, the very frame the screen samples for a
    # 10 m stretch: the screen overestimates its sum by the stretch's weight times the jump;
    # the error indicator (its neighbours disagree with it) keeps it a contender
    runs = drivers(12, seed)
    name = choose_reference_exhaustive(runs)[0]
    plane = estimate_ground_plane([runs[k] for k in sorted(runs)])
    poses = runs[name]
    for _ in range(3):  # the jump lengthens the path and moves the stretches: settle the sample
        samples, _ = _screen_samples(ArcPath.from_xy(plane.to_2d(poses[:, :3, 3])), 10.0)
        poses = runs[name].copy()
        poses[samples[len(samples) // 2], 1, 3] += jump
    assert (
        samples[len(samples) // 2]
        == _screen_samples(ArcPath.from_xy(plane.to_2d(poses[:, :3, 3])), 10.0)[0][
            len(samples) // 2
        ]
    )
    new, _, _ = same_choice({**runs, name: poses})
    assert new == name  # still the centermost: one frame in ~200


@pytest.mark.parametrize("seed", [0, 1, 3])
def test_the_search_stops_only_when_no_run_left_out_could_be_smaller(seed, monkeypatch):
    # indicator off and no assumed error: only the widening by the errors seen and the audit
    # keep runs in the search; the table must show both were applied
    monkeypatch.setattr(reference, "SCREEN_SPREAD_SHARE", 0.0)
    runs = drivers(16, seed)
    _, table, _ = same_choice(runs, screen_step_m=40.0, pair_error_m=0.0)
    sc = table["screen"]
    assert sc["largest_pair_error_beyond_indicator_m"] > 0.0
    assert sc["pair_error_bound_m"] == 2 * sc["largest_pair_error_beyond_indicator_m"]
    most = max(table["partners"].values())
    exact = set(sc["exact_runs"])
    best = min(table["sum_m"][a] for a in exact if table["partners"][a] == most)
    competing = sorted((sc["screened_sum_m"][a], a) for a in runs if table["partners"][a] == most)
    left_out = [(s, a) for s, a in competing if a not in exact]
    # every run left out could not be smaller, by the bound
    assert all(s - sc["pair_error_bound_m"] * most > best for s, _ in left_out)
    # and the audit compared the runs nearest to contending: the exact runs are the smallest
    # screened sums, SCREEN_AUDIT_RUNS more than those within the bound
    within = sum(s - sc["pair_error_bound_m"] * most <= best for s, _ in competing)
    assert {a for _, a in competing[: len(exact)]} == exact
    assert len(exact) >= min(within + reference.SCREEN_AUDIT_RUNS, len(competing))
