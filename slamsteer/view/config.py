"""The typed config of a recording: how much of each output is logged (downsampling)."""

from __future__ import annotations

from pydantic import Field

from slamsteer.config import StageConfig


class ViewConfig(StageConfig):
    """What a recording keeps of large outputs, so that a 1 km map stays small and quick.

    Images: at most ``max_images`` per image stream (a run's camera, a map run's keyframes, a
    labels run), evenly spaced (every k-th, k = ceil(count / max_images)), downscaled so the
    longer side is at most ``image_max_side`` px (cv2.INTER_AREA; the pinhole is scaled with
    them) and JPEG-encoded at ``jpeg_quality``. Landmarks: those seen by a map run's logged
    keyframes are coloured by the pixel of that keyframe's image at the feature, the others
    take their run's colour; at most ``max_landmarks`` over the whole map (every k-th).
    ``relocalization_every``: one link
    drawn per that many relocalized frames. ``label_arrows_every``: every k-th label's target
    arrow in the static overview (the per-frame arrow is always logged). ``drive_images``:
    observations re-rendered per episode (evenly spaced steps; 0: none).
    """

    image_max_side: int = Field(256, ge=16, le=4096)
    jpeg_quality: int = Field(80, ge=10, le=100)
    max_images: int = Field(100, ge=0)
    max_landmarks: int = Field(600_000, ge=0)
    relocalization_every: int = Field(10, ge=1)
    label_arrows_every: int = Field(10, ge=1)
    drive_images: int = Field(5, ge=0)
