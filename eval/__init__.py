"""Benchmarks and diagnosis tools, run from the repository root as ``python -m eval.NAME``
(``make bench`` runs the benchmarks). They import :mod:`slamsteer` like any other program.

The shared data (the real KITTI excerpt) lies in ``$SLAMSTEER_SHARED`` (default ``../shared``
beside the repository): :data:`KITTI_SEQ1` is its 51-frame KITTI folder.
"""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: The shared data folder: ``$SLAMSTEER_SHARED``, else ``../shared`` beside the repository.
SHARED = Path(os.environ.get("SLAMSTEER_SHARED", REPO.parent / "shared"))
#: The real KITTI excerpt (``image_l``/``image_r``, unlabelled calib, poses).
KITTI_SEQ1 = SHARED / "data" / "kitti_seq1"
