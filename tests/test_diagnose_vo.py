"""eval.diagnose_vo: its ground-truth stand-ins agree with the images they replace."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from slamsteer.io.sequence import open_sequence
from slamsteer.sim.record import RecordConfig, record
from slamsteer.vo.config import VOConfig
from slamsteer.vo.frontend import Pyramid, detect_features


@pytest.fixture(scope="module")
def diagnose():
    from eval import diagnose_vo

    return diagnose_vo


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("diag")
    record(RecordConfig(town="town1", runs=1, seconds=4 / 30, size=256, batch=2, seed=7), out)
    return out / "run_000"


def test_oracle_disparity_and_flow_agree_with_klt(diagnose, run):
    """On a clean render most KLT matches land within a pixel of the oracle: it uses the same
    poses, depth and rig as the images (a wrong baseline, frame or axis would leave none)."""
    seq = open_sequence(run)
    cfg = VOConfig()
    oracle = diagnose.Oracle(run, seq.gt_world_from_cam)
    try:
        gray = [seq[i].gray() for i in range(2)]
        left = [Pyramid.build(g[0], cfg.klt_window, cfg.stereo_levels) for g in gray]
        right = Pyramid.build(gray[0][1], cfg.klt_window, cfg.stereo_levels)
        pts = detect_features(gray[0][0], np.zeros((0, 2)), cfg)
        assert len(pts) > 100

        oracle.frame = 0
        klt_disparity, klt_ok = oracle.stereo_match(left[0], right, pts, 8.0, cfg)
        disparity, ok = oracle.true_stereo(left[0], right, pts, 8.0, cfg)
        assert ok.mean() > 0.5 and not (ok & ~klt_ok).any()
        # the truth is not KLT's answer passed through, but KLT agrees with it to sub-pixel
        assert not np.array_equal(disparity[ok], klt_disparity[ok])
        rel = np.abs(disparity[ok] - klt_disparity[ok]) / disparity[ok]
        assert np.median(rel) < 0.03, np.median(rel)  # a baseline 5 % off would show

        oracle.frame = 1
        klt_tracked, _ = oracle.track_features(left[0], left[1], pts, pts, cfg)
        tracked, ok = oracle.true_flow(left[0], left[1], pts, pts, cfg)
        assert ok.mean() > 0.5
        moved = np.linalg.norm(tracked[ok] - pts[ok], axis=1)
        assert np.median(moved) > 0.5  # the car moved: the truth is not the start point
        off = np.linalg.norm(tracked[ok] - klt_tracked[ok], axis=1)
        assert np.median(off) < 0.1 * np.median(moved), (np.median(off), np.median(moved))
    finally:
        oracle.renderer.close()


def test_chord_ratio(diagnose):
    gt = np.tile(np.eye(4), (400, 1, 1))
    gt[:, 0, 3] = np.arange(400) * 0.2
    short = gt.copy()
    short[:, :3, 3] *= 0.99
    assert diagnose.chord_ratio(gt, gt) == pytest.approx(1.0)
    assert diagnose.chord_ratio(gt, short) == pytest.approx(0.99)
