"""The relocalization state machine as a stateful core: RunRelocalizer fed frames one by one.

Synthetic world and runs of ``test_relocalize.py`` (a straight road between two textured walls,
a second drive 0.45 m to the left of the map's). Each test drives one transition of the lock-on
state machine and checks the per-frame statuses and the typed stats it must give.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from test_relocalize import CALIB, make_map, make_run, make_world, run_gt

from slamsteer.mapping.config import RelocalizeConfig
from slamsteer.mapping.map_index import MapIndex
from slamsteer.mapping.relocalize import (
    RelocalizationStats,
    RelocStatus,
    RunRelocalizer,
    relocalize_run,
)
from slamsteer.vo.types import TrackStatus

S, F, P, A, R = (
    RelocStatus.SKIPPED,
    RelocStatus.FAILED,
    RelocStatus.PENDING,
    RelocStatus.ACCEPTED,
    RelocStatus.REJECTED,
)


@pytest.fixture(scope="module")
def world():
    rng = np.random.default_rng(3)
    points, descs = make_world(3)
    return points, descs, MapIndex.from_keyframes(make_map(points, descs, np.arange(0, 90, 3), rng))


def clutter(n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Features of an image that shows nothing of the map: random keypoints and descriptors."""
    kp = rng.uniform([0, 0], [CALIB.width, CALIB.height], (n, 2)).astype(np.float32)
    return kp, rng.integers(0, 256, (n, 32), dtype=np.uint8)


def track_all(relocalizer: RunRelocalizer, run, feats) -> list:
    return [relocalizer.track(f, feats[i]) for i, f in enumerate(run.frames)]


def test_frames_one_by_one_equal_the_runner_and_the_stats_count_them(world):
    """Lock-on, a view blocked longer than ``max_predict_frames`` (unlock), a LOST VO frame
    (unlock), each followed by a new lock-on; the steps' accepted frames are the runner's."""
    points, descs, index = world
    rng = np.random.default_rng(11)
    run, feats = make_run(points, descs, run_gt(n=60), rng)
    for i in range(15, 25):  # the map unseen for 10 frames
        feats[i] = clutter(300, rng)
    run.frames[40].status = TrackStatus.LOST
    cfg = RelocalizeConfig(max_predict_frames=6, feature_workers=0)
    core = RunRelocalizer(index, CALIB, cfg)
    steps = track_all(core, run, feats)
    status = [s.status for s in steps]
    assert status[:3] == [P, P, A] and steps[2].accepted == (0, 1, 2)
    assert status[3:15] == [A] * 12 and all(s.accepted == (s.index,) for s in steps[3:15])
    assert status[15:25] == [F] * 10 and not steps[21].locked and steps[20].locked
    assert status[25:28] == [P, P, A] and steps[27].accepted == (25, 26, 27)
    assert status[28:40] == [A] * 12 and steps[39].locked and not steps[40].locked
    assert status[40:43] == [P, P, A] and status[43:] == [A] * 17
    assert [s.index for s in steps] == list(range(60))
    # every step's accepted frames, together, are the runner's relocalizations
    out = relocalize_run(index, run, CALIB, cfg, features=feats, progress=False)
    accepted = sorted(j for s in steps for j in s.accepted)
    assert accepted == list(np.flatnonzero(out.accepted))
    for j in accepted:
        assert np.array_equal(out.relocs[j].world_from_cam, steps[j].attempt.world_from_cam)
    assert core.result().stats == out.stats
    # the typed stats count what the steps show
    st = out.stats
    assert isinstance(st, RelocalizationStats)
    assert (st.frames, st.locks, st.unlocks, st.rejected_disagree) == (60, 3, 2, 0)
    assert st.tried == sum(s.status != S for s in steps) == 60
    assert st.pnp_ok == sum(s.attempt is not None for s in steps) == 50
    assert st.accepted == len(accepted) == sum(s.status == A for s in steps) + 2 * 3
    assert st.as_dict() == {**dataclasses.asdict(st), "accepted_fraction": st.accepted / 60}
    assert list(st.as_dict()) == [
        "frames",
        "tried",
        "pnp_ok",
        "accepted",
        "rejected_disagree",
        "locks",
        "unlocks",
        "flow_ok",
        "accepted_fraction",
    ]
    assert st.flow_ok == 0  # the map index brings no images: no KLT fallback


def test_disagreeing_relocalizations_are_rejected_then_unlock(world):
    """From frame 20 the images show the road 1.5 m to the left of where the VO drives: locked
    on, each such relocalization disagrees with the prediction; ``max_disagreements`` of them
    unlock, and the last one starts the lock-on onto the new, self-consistent track."""
    points, descs, index = world
    rng = np.random.default_rng(12)
    gt = run_gt(n=32)
    run, feats = make_run(points, descs, gt, rng)
    moved = gt.copy()
    moved[:, 1, 3] += 1.5
    _, feats_moved = make_run(points, descs, moved, rng)
    feats[20:] = feats_moved[20:]
    core = RunRelocalizer(index, CALIB, RelocalizeConfig(max_disagreements=3))
    steps = track_all(core, run, feats)
    status = [s.status for s in steps]
    assert status[:20] == [P, P] + [A] * 18
    assert status[20:25] == [R, R, R, P, A] and steps[24].accepted == (22, 23, 24)
    assert status[25:] == [A] * 7
    assert steps[21].locked and not steps[22].locked and steps[24].locked
    st = core.stats
    assert (st.rejected_disagree, st.unlocks, st.locks, st.accepted) == (3, 1, 2, 20 + 3 + 7)
    lateral = steps[30].map_from_cam[1, 3] - steps[10].map_from_cam[1, 3]
    assert lateral == pytest.approx(moved[30, 1, 3] - gt[10, 1, 3], abs=0.1)
    assert steps[20].map_from_cam is None and steps[20].attempt is not None


def test_search_backs_off_and_the_runner_reads_only_tried_frames(world):
    """A run that never sees the map: after ``search_backoff_frames`` failures only every k-th
    frame is tried (k = 1 + failures // backoff, at most ``search_max_stride``), and the runner
    does not compute the features of the frames skipped."""
    _, _, index = world
    rng = np.random.default_rng(13)
    run, _ = make_run(*make_world(77), run_gt(n=30), rng)
    feats = [clutter(300, rng) for _ in range(30)]
    cfg = RelocalizeConfig(search_backoff_frames=5, search_max_stride=3, feature_workers=0)
    core = RunRelocalizer(index, CALIB, cfg)
    steps = []
    for i, f in enumerate(run.frames):
        steps.append(core.track(f, feats[i] if core.needs_features() else None))
    tried = [s.index for s in steps if s.status != S]
    # 5 failures, then stride 2 (failures 5..9), then stride 3
    assert tried == [0, 1, 2, 3, 4, 6, 8, 10, 12, 14, 15, 18, 21, 24, 27]
    assert all(s.status == F for s in steps if s.status != S)
    assert (core.stats.tried, core.stats.pnp_ok, core.stats.locks) == (len(tried), 0, 0)
    calls = []

    def features(i):
        calls.append(i)
        return feats[i]

    out = relocalize_run(index, run, CALIB, cfg, features=features, progress=False)
    assert calls == tried and out.stats == core.stats


def test_track_skips_a_frame_without_features_and_takes_a_grey_sequence(kitti_seq1):
    """``features=None`` skips a frame (the keyframes-only mode); the features of a folder
    sequence come from its left image read as grey (StereoSequence.left_gray)."""
    from slamsteer.io.sequence import open_sequence

    seq = open_sequence(kitti_seq1)
    gray = seq.left_gray(3)
    assert gray.shape == (seq.calib.height, seq.calib.width) and gray.dtype == np.uint8
    assert np.array_equal(gray, cv2.imread(str(seq.left_paths[3]), cv2.IMREAD_GRAYSCALE))
    assert seq.layout == "lr" and len(seq.left_paths) == len(seq)
