"""Rectified stereo calibration from KITTI-style files.

Accepted: ``calib.txt`` with labelled ``P0:``..``P3:`` lines (KITTI odometry, our runs write
``P2:``/``P3:``), two unlabelled 3x4 lines (left, right), and KITTI raw ``calib_cam_to_cam.txt``
(``P_rect_0k:`` lines).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slamsteer.errors import UserError


@dataclass(frozen=True)
class StereoCalib:
    """A rectified stereo pair. ``P_left``/``P_right`` are 3x4 projection matrices (pixels).

    The right camera sits ``baseline`` metres along +x of the left camera (OpenCV frame).
    """

    P_left: np.ndarray
    P_right: np.ndarray
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsics of the left camera (pixels)."""
        return self.P_left[:, :3].copy()

    @property
    def fx(self) -> float:
        return float(self.P_left[0, 0])

    @property
    def fy(self) -> float:
        return float(self.P_left[1, 1])

    @property
    def cx(self) -> float:
        return float(self.P_left[0, 2])

    @property
    def cy(self) -> float:
        return float(self.P_left[1, 2])

    @property
    def baseline(self) -> float:
        """Stereo baseline in metres: (P_left[0,3] - P_right[0,3]) / fx."""
        return float((self.P_left[0, 3] - self.P_right[0, 3]) / self.P_left[0, 0])

    def to_kitti_text(self) -> str:
        """The ``calib.txt`` of a run: ``P2:`` (left) and ``P3:`` (right) lines."""
        return "".join(
            f"{name}: " + " ".join(f"{v:.12e}" for v in P.reshape(-1)) + "\n"
            for name, P in (("P2", self.P_left), ("P3", self.P_right))
        )

    @staticmethod
    def from_intrinsics(
        fx: float,
        cx: float,
        cy: float,
        baseline: float,
        width: int,
        height: int,
        fy: float | None = None,
    ) -> StereoCalib:
        """Calibration of an ideal rectified rig (square pixels unless ``fy`` is given)."""
        K = np.array([[fx, 0.0, cx], [0.0, fy or fx, cy], [0.0, 0.0, 1.0]])
        P_left = np.hstack([K, np.zeros((3, 1))])
        P_right = np.hstack([K, np.array([[-fx * baseline], [0.0], [0.0]])])
        return StereoCalib(P_left, P_right, int(width), int(height))

    def same_camera(self, other: StereoCalib, rtol: float = 1e-6) -> bool:
        """Whether two calibrations describe the same rig (intrinsics, baseline, image size)."""
        return (self.width, self.height) == (other.width, other.height) and bool(
            np.allclose(self.K, other.K, rtol=rtol)
            and np.isclose(self.baseline, other.baseline, rtol=rtol)
        )


def _parse_matrix(path: Path, key: str, values: list[str]) -> np.ndarray:
    try:
        numbers = np.array([float(v) for v in values], dtype=np.float64)
    except ValueError:
        raise UserError(f"{path}: line {key!r} holds something that is not a number") from None
    if numbers.size != 12:
        raise UserError(f"{path}: line {key!r} has {numbers.size} numbers, a 3x4 matrix needs 12")
    return numbers.reshape(3, 4)


def read_projection_pair(
    path: str | os.PathLike, left: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Read the left and right 3x4 projection matrices of a calibration file.

    ``left`` picks the camera index of labelled files (0 for grey ``P0/P1``, 2 for colour
    ``P2/P3``); ``None`` prefers 2/3 when present, then 0/1.
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: calibration file not found")
    try:
        lines = [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: calibration file unreadable ({exc})") from None
    labelled: dict[str, np.ndarray] = {}
    unlabelled: list[np.ndarray] = []
    for i, line in enumerate(lines):
        if ":" in line:
            key, rest = line.split(":", 1)
            key = key.strip()
            if key.startswith("P"):
                labelled[key] = _parse_matrix(path, key, rest.split())
        else:
            unlabelled.append(_parse_matrix(path, f"line {i + 1}", line.split()))
    for prefix in ("P_rect_0", "P"):
        order = [left] if left is not None else [2, 0]
        for idx in order:
            a, b = f"{prefix}{idx}", f"{prefix}{idx + 1}"
            if a in labelled and b in labelled:
                return labelled[a], labelled[b]
    if not labelled and len(unlabelled) >= 2:
        return unlabelled[0], unlabelled[1]
    raise UserError(
        f"{path}: no stereo pair of projection matrices (need P2:/P3:, P0:/P1:, "
        "P_rect_02:/P_rect_03: or two unlabelled 3x4 lines)"
    )


def read_calib(
    path: str | os.PathLike, width: int, height: int, left: int | None = None
) -> StereoCalib:
    """Read a :class:`StereoCalib` and check it is a plausible rectified pair."""
    P_left, P_right = read_projection_pair(path, left)
    calib = StereoCalib(P_left, P_right, int(width), int(height))
    if calib.fx <= 0 or not np.allclose(P_left[:, :3], P_right[:, :3], rtol=1e-4, atol=1e-3):
        raise UserError(f"{path}: left and right intrinsics differ; the pair is not rectified")
    if not calib.baseline > 0:
        raise UserError(
            f"{path}: baseline {calib.baseline:.4f} m is not positive (left/right swapped?)"
        )
    return calib
