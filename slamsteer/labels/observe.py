"""The network's observation: one function that makes the 128x128 image the CNN sees.

The labels stage writes its training images with :func:`observation`, and the closed loop
(``slamsteer.drive``) must make the image it hands the controller with the same function from
the same kind of source image (the recorder's full-size left render), so that what the network
sees while driving is made the way its training images were (DESIGN.md section 6).

Images are RGB uint8, (H, W, 3) or a batch (B, H, W, 3), the left camera of the rig.
"""

from __future__ import annotations

import numpy as np

#: Side of the square image the network sees (DESIGN.md section 3).
OBSERVATION_SIZE = 128


def observation(left_rgb: np.ndarray, size: int = OBSERVATION_SIZE) -> np.ndarray:
    """(H, W, 3) or (B, H, W, 3) uint8 RGB left image(s) -> (size, size, 3) or
    (B, size, size, 3) uint8, downscaled with ``cv2.INTER_AREA`` (an area average, which also
    averages the sensor noise of a full-size render away)."""
    import cv2

    image = np.asarray(left_rgb)
    if image.dtype != np.uint8 or image.shape[-1] != 3 or image.ndim not in (3, 4):
        raise ValueError(
            f"observation: expected uint8 (H, W, 3) or (B, H, W, 3), got "
            f"{image.dtype} {image.shape}"
        )
    if image.ndim == 4:
        return np.stack([observation(one, size) for one in image])
    if image.shape[:2] == (size, size):
        return np.ascontiguousarray(image)
    return cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)
