"""The KLT fallback's pieces (slamsteer.mapping.flow) on synthetic images: the contrast
normalisation undoes a haze-like affine change of intensity, KLT finds a sub-pixel shift through
it, and its true tracks pass the patch-correlation gate; the keyframe images stored in a map
folder read back bit for bit. (That the gate keeps unrelated views
from passing PnP is tested on rendered drives in test_relocalize_weather.py: on smooth random
textures KLT finds patches that correlate > 0.5 for 22 of 100 starts.)"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from slamsteer.errors import UserError
from slamsteer.mapping.config import MapConfig, RelocalizeConfig
from slamsteer.mapping.flow import (
    StoredKeyframeImages,
    contrast_normalise,
    patch_ncc,
    thumbnail,
    track_keyframe,
    write_keyframe_images,
)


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


def test_keyframe_images_file_round_trip(tmp_path):
    """write_keyframe_images / StoredKeyframeImages: each grey image back bit for bit, the
    thumbnails those of the images (for their settings only), a missing frame and a damaged
    file refused with a UserError naming the file."""
    images = {f: texture(f, 96) for f in (3, 7, 20)}
    path = tmp_path / "keyframe_images.npz"
    size = write_keyframe_images(path, list(images), images.__getitem__, 32, 2.0, workers=2)
    assert size == path.stat().st_size > 0
    store = StoredKeyframeImages(path)
    assert list(store.frame_index) == [3, 7, 20] and store.has(7) and not store.has(4)
    for f, img in images.items():
        got = store.gray(f)
        assert got.dtype == np.uint8 and np.array_equal(got, img), f
        np.testing.assert_array_equal(store.thumbnail(f, 32, 2.0), thumbnail(img, 32, 2.0))
    assert store.thumbnail(3, 16, 2.0) is None and store.thumbnail(3, 32, 1.0) is None
    with pytest.raises(UserError, match="frame 4"):
        store.gray(4)
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(UserError, match="keyframe_images.npz"):
        StoredKeyframeImages(path)


def test_map_keeps_keyframe_images_once_the_run_images_are_gone(tmp_path, capsys):
    """save_map stores each keyframe's grey image while the run's images exist; with them
    deleted, the map index reads the same arrays from the map folder; a map with neither says
    in one stderr line that the fallback is off. ``slamsteer keyframe-images`` adds the file to
    a map saved without it, and a rewrite of the map keeps it."""
    from slamsteer.mapping.map_index import map_index_from_map
    from slamsteer.mapping.store import add_keyframe_images, load_map, save_map
    from tests.test_mapstore import synthetic_map

    m = synthetic_map(tmp_path)
    run = m.runs["run_a"]
    (run.path / "image_2").mkdir(parents=True)
    truth = {}
    for i, name in enumerate(run.image_names):
        truth[i] = texture(100 + i, 64)
        cv2.imwrite(str(run.path / name), cv2.cvtColor(truth[i], cv2.COLOR_GRAY2BGR))
    bare = save_map(m, tmp_path / "bare", MapConfig(keyframe_images=False))
    assert not (bare / "runs/run_a/keyframe_images.npz").exists()
    out = save_map(m, tmp_path / "map")
    assert (out / "runs/run_a/keyframe_images.npz").is_file()
    for name in run.image_names:
        (run.path / name).unlink()
    index = map_index_from_map(load_map(out))
    assert index.images is not None and index.thumbnails is not None
    for k, kf in enumerate(run.keyframes):
        assert np.array_equal(index.images(k), truth[kf.frame_index])
        np.testing.assert_array_equal(
            index.thumbnails(k, 32, 2.0), thumbnail(truth[kf.frame_index], 32, 2.0)
        )
    capsys.readouterr()
    assert map_index_from_map(load_map(bare)).images is None
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "fallback" in err[0] and "is off" in err[0], err
    assert add_keyframe_images(bare)["run_a"] == ("no images", 0)
    # a map rewritten after its images went keeps the stored file (e.g. a run added)
    again = save_map(load_map(out), tmp_path / "again")
    assert (again / "runs/run_a/keyframe_images.npz").read_bytes() == (
        out / "runs/run_a/keyframe_images.npz"
    ).read_bytes()
    for i, name in enumerate(run.image_names):  # images back: the command adds the file
        cv2.imwrite(str(run.path / name), cv2.cvtColor(truth[i], cv2.COLOR_GRAY2BGR))
    what, size = add_keyframe_images(bare)["run_a"]
    assert what == "written" and size > 0
    stored = StoredKeyframeImages(bare / "runs/run_a/keyframe_images.npz")
    assert all(np.array_equal(stored.gray(f), truth[f]) for f in stored.frame_index)
