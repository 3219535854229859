"""Shared test fixtures. The KITTI excerpt is read from ``$SLAMSTEER_SHARED/data`` (default
``../shared/data`` beside the repository; never copied in).

Without it, the tests that need it are skipped with one line saying where it was looked for;
under CI (the environment variable ``CI`` set) they fail instead, so a CI machine that lost the
data cannot pass by skipping.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from eval import KITTI_SEQ1


@pytest.fixture(scope="session")
def kitti_seq1() -> Path:
    """Path of the 51 real KITTI frames (``image_l``/``image_r``, unlabelled calib, poses)."""
    if not (KITTI_SEQ1 / "calib.txt").is_file():
        message = (
            f"shared KITTI frames not found at {KITTI_SEQ1}: put the shared folder beside the "
            "repository (../shared) or point SLAMSTEER_SHARED at it"
        )
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    return KITTI_SEQ1


@pytest.fixture(scope="session")
def small_map(tmp_path_factory):
    """Two rendered town1 runs of 6 s (256 px, 10 fps) and the map built from them: (runs, map)
    (the replay tests, issue 15)."""
    from slamsteer.mapping.build import build_map
    from slamsteer.sim.record import RecordConfig, record

    root = tmp_path_factory.mktemp("replay")
    cfg = RecordConfig(town="town1", runs=2, seconds=6.0, fps=10.0, size=256, seed=3)
    runs = [r.path for r in record(cfg, root / "runs", progress=False)]
    out = root / "map"
    build_map(runs, out, progress=False)
    return runs, out


#: The densify config of the small map (its 256 px images are matched at full size).
REPLAY_DENSE = {"scale": 1.0}


@pytest.fixture(scope="session")
def dense_map(small_map, tmp_path_factory):
    """A copy of ``small_map`` densified (slamsteer.mapping.dense): (runs, map, report)."""
    from slamsteer.mapping.dense import DenseConfig, densify

    runs, out = small_map
    copy = tmp_path_factory.mktemp("dense") / "map"
    shutil.copytree(out, copy)
    report = densify(copy, DenseConfig(**REPLAY_DENSE))
    return runs, copy, report
