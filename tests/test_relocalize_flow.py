"""The KLT fallback's pieces (slamsteer.mapping.flow) on synthetic images: the contrast
normalisation undoes a haze-like affine change of intensity, KLT finds a sub-pixel shift through
it, and its true tracks pass the patch-correlation gate. (That the gate keeps unrelated views
from passing PnP is tested on rendered drives in test_relocalize_weather.py: on smooth random
textures KLT finds patches that correlate > 0.5 for 22 of 100 starts.)"""

from __future__ import annotations

import cv2
import numpy as np

from slamsteer.mapping.config import RelocalizeConfig
from slamsteer.mapping.flow import contrast_normalise, patch_ncc, thumbnail, track_keyframe


def texture(seed: int, size: int = 160) -> np.ndarray:
    """A smooth random texture, grey uint8 (size, size), standard deviation ~40 levels."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.normal(0, 1, (size, size)).astype(np.float32), (0, 0), 2.0)
    return np.clip(128 + 40 * img / img.std(), 0, 255).astype(np.uint8)


def haze(img: np.ndarray, t: float, airlight: float, noise: float, seed: int) -> np.ndarray:
    """``I t + A (1 - t)`` plus Gaussian sensor noise (levels), uint8."""
    rng = np.random.default_rng(seed)
    out = img.astype(np.float32) * t + airlight * (1 - t) + rng.normal(0, noise, img.shape)
    return np.clip(out, 0, 255).astype(np.uint8)


def test_contrast_normalisation_undoes_haze():
    """A transmission of 0.4 towards a bright airlight moves the raw image ~50 levels a pixel;
    normalised (40 levels a standard deviation), the two differ by at most 5 in the median."""
    img = texture(0)
    hazed = haze(img, 0.4, 220.0, 0.0, 1)
    raw = np.abs(img.astype(float) - hazed).mean()
    sigma = RelocalizeConfig().flow_lcn_sigma_px
    norm = np.abs(contrast_normalise(img, sigma).astype(float) - contrast_normalise(hazed, sigma))
    assert raw > 40 and np.median(norm) <= 5, (raw, np.median(norm))
    # thumbnails: the hazed image correlates with its clear self far better than with another
    a, b, c = (thumbnail(x, 32, 2.0) for x in (img, hazed, texture(7)))
    assert a @ b > 0.9 and abs(a @ c) < 0.3, (a @ b, a @ c)


def test_klt_through_haze_finds_a_sub_pixel_shift():
    config = RelocalizeConfig()
    sigma = config.flow_lcn_sigma_px
    img = texture(0)
    shift = np.array([3.4, -2.1])
    moved = cv2.warpAffine(
        img,
        np.float32([[1, 0, shift[0]], [0, 1, shift[1]]]),
        img.shape[::-1],
        flags=cv2.INTER_LINEAR,
    )
    query = contrast_normalise(haze(moved, 0.35, 210.0, 2.0, 2), sigma)
    key = contrast_normalise(img, sigma)
    grid = np.stack(np.meshgrid(np.arange(30, 130, 10), np.arange(30, 130, 10)), -1)
    start = grid.reshape(-1, 2).astype(np.float32)
    got = track_keyframe(key, query, start, None, config)
    ok = np.isfinite(got).all(axis=1)
    assert ok.mean() > 0.9, ok.mean()
    err = np.linalg.norm(got[ok] - (start[ok] + shift), axis=1)
    assert np.median(err) < 0.1, np.median(err)
    assert np.all(patch_ncc(key, query, start[ok], got[ok], config.flow_ncc_half_px) > 0.5)
