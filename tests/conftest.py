"""Shared test fixtures. The KITTI excerpt is read from ``../shared/data`` (never copied in)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SLAMSTEER_SHARED", REPO.parent / "shared"))
KITTI_SEQ1 = SHARED / "data" / "kitti_seq1"


@pytest.fixture(scope="session")
def kitti_seq1() -> Path:
    """Path of the 51 real KITTI frames (``image_l``/``image_r``, unlabelled calib, poses)."""
    if not (KITTI_SEQ1 / "calib.txt").is_file():
        pytest.fail(f"shared KITTI frames not found at {KITTI_SEQ1} (set SLAMSTEER_SHARED)")
    return KITTI_SEQ1
