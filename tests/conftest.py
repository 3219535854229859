"""Shared test fixtures. The KITTI excerpt is read from ``$SLAMSTEER_SHARED/data`` (default
``../shared/data`` beside the repository; never copied in).

Without it, the tests that need it are skipped with one line saying where it was looked for;
under CI (the environment variable ``CI`` set) they fail instead, so a CI machine that lost the
data cannot pass by skipping.
"""

from __future__ import annotations

import os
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
