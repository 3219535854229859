"""Relocalization across weathers (issue 17): rendered drives of the small synthetic street
(:func:`slamsteer.sim.render.synthetic_scene`, 256 px) in CloudyNoon make the map (its own VO's
keyframes); drives 0.4 m to the left in rain are relocalized into it (their own VO, ORB of their
left images). The truth of a frame is its renderer pose relative to the map drive's frame nearest
to it, placed at that frame's VO pose in the map (what a lateral label sees).

What stops ORB in hard rain is its haze: HardRainNoon without its fog (its streaks, blur, noise,
contrast loss and wet road kept) relocalizes every frame by ORB; with its fog (0.03 / m) ORB
descriptors at the true pixel are about 83 of 256 bits from the clear ones and ORB places none.
The KLT fallback (:mod:`slamsteer.mapping.flow`: the map keyframes' images and the frame's, both
contrast normalised, tracked by pyramidal Lucas-Kanade, checked by tracking back and by patch
correlation) places them; a drive where the map has no keyframe must still place none.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from slamsteer.camera import StereoRig
from slamsteer.geometry import invert
from slamsteer.io.sequence import StereoFrame
from slamsteer.mapping.config import RelocalizeConfig
from slamsteer.mapping.map_index import MapIndex
from slamsteer.mapping.multisession import optimize_multisession
from slamsteer.mapping.relocalize import extract_features, make_orb, relocalize_run
from slamsteer.sim.weather import get_weather
from slamsteer.vo.odometry import run_odometry

SIZE, FRAMES, STEP_M = 256, 24, 0.5
RIG = StereoRig(width=SIZE, height=SIZE)


class RenderedDrive:
    """An in-memory stereo sequence (``len``, ``[i]``, ``calib``, ``name``) of rendered frames."""

    def __init__(self, frames: list[StereoFrame]) -> None:
        self.frames, self.calib, self.name = frames, RIG.calib, "synthetic"

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> StereoFrame:
        return self.frames[i]


def drive(renderer, weather, left_m: float, seed: int):
    """A straight drive along the street (world +x) ``left_m`` metres left of the road's centre
    line in ``weather``: (sequence, (N, 4, 4) world_from_cam of the left camera, its VO)."""
    frames, poses = [], []
    for i in range(FRAMES):
        world_from_vehicle = np.eye(4)
        world_from_vehicle[:2, 3] = -20.0 + STEP_M * i, left_m
        left, right = renderer.render_stereo(RIG, world_from_vehicle, weather, seed, i)
        frames.append(StereoFrame(i, 0.1 * i, left, right, RIG.calib))
        poses.append(RIG.world_from_left(world_from_vehicle))
    seq = RenderedDrive(frames)
    return seq, np.stack(poses), run_odometry(seq, progress=False)


@pytest.fixture(scope="module")
def street():
    """The renderer and the CloudyNoon map: (renderer, MapIndex, the map drive's truth (N, 4, 4)
    world_from_cam and its VO poses (N, 4, 4) map_from_cam)."""
    from slamsteer.sim.render import Renderer, synthetic_scene

    with Renderer(synthetic_scene(), SIZE, SIZE, RIG.K) as renderer:
        seq, poses, vo = drive(renderer, "CloudyNoon", -2.0, seed=1)
        map_vo = np.stack([f.world_from_cam for f in vo.frames])
        index = MapIndex.from_keyframes(
            vo.keyframes, image_of=lambda kf: gray(seq.frames[kf.frame_index])
        )
        yield renderer, index, poses, map_vo


def gray(frame: StereoFrame) -> np.ndarray:
    return cv2.cvtColor(frame.left, cv2.COLOR_RGB2GRAY)


def relocalize(street, weather, config: RelocalizeConfig | None = None, index=None):
    """The run in ``weather`` relocalized into the map (``index``, default the street's): the
    (RunRelocalization, its MultiSessionResult, (N,) position error of each accepted placement
    against the truth, m)."""
    renderer, street_index, map_gt, map_vo = street
    index = index or street_index
    seq, poses, vo = drive(renderer, weather, -2.4, seed=2)
    config = config or RelocalizeConfig()
    orb = make_orb(config)
    feats = [extract_features(gray(f), orb, config) for f in seq.frames]
    out = relocalize_run(index, vo, RIG.calib, config, features=feats, progress=False)
    # the truth relative to the map drive beside each frame (as a label sees it, free of the map
    # VO's own drift): map_from_cam_j @ cam_j_from_world @ world_from_cam_i, j nearest in truth
    near = np.argmin(np.linalg.norm(poses[:, None, :3, 3] - map_gt[None, :, :3, 3], axis=2), 1)
    truth = map_vo[near] @ invert(map_gt[near]) @ poses
    err = np.array(
        [
            np.linalg.norm(r.world_from_cam[:3, 3] - truth[i][:3, 3])
            for i, r in enumerate(out.relocs)
            if r is not None
        ]
    )
    merged = optimize_multisession(vo, out.relocs)
    if merged.relocalized:
        graph_err = np.linalg.norm(merged.world_from_cam[:, :3, 3] - truth[:, :3, 3], axis=1)
        assert graph_err.max() < 1.0, graph_err.max()  # merged: never more than 1 m off
    return out, merged, err


def test_hard_rain_without_its_fog_relocalizes_into_a_noon_map(street):
    """Streaks, blur, sensor noise, contrast loss and the wet road of HardRainNoon: every frame
    placed within 0.4 m of the truth (median 0.14 m at 256 px)."""
    hard = get_weather("HardRainNoon")
    out, merged, err = relocalize(
        street, hard.with_(fog_density=get_weather("CloudyNoon").fog_density)
    )
    assert out.accepted.mean() >= 0.9, out.stats.as_dict()
    assert merged.relocalized
    assert np.median(err) < 0.2 and err.max() < 0.4, err


@pytest.fixture(scope="module")
def hard_rain(street):
    return relocalize(street, "HardRainNoon")


def test_hard_rain_run_is_placed_within_1_m(hard_rain):
    """No placement the hard-rain run accepts, and no pose of its merge, is more than 1 m off
    (the merge's poses are checked in ``relocalize``)."""
    out, _, err = hard_rain
    assert len(err) == out.accepted.sum() and np.all(err < 1.0), err


def test_hard_rain_run_relocalizes_into_a_noon_map(hard_rain):
    """With its fog, by the KLT fallback (contrast-normalised images of the map's keyframes):
    at least 80 % of the frames placed, median within 0.1 m of the truth at 256 px (24 of 24,
    median 0.04 m, max 0.09 m here)."""
    out, merged, err = hard_rain
    print("hard rain:", out.stats.as_dict(), "median error m", np.median(err), "max", err.max())
    assert out.accepted.mean() >= 0.8 and merged.relocalized, out.stats.as_dict()
    assert out.stats.flow_ok > 0
    assert np.median(err) < 0.1 and err.max() < 0.4, err


def test_hard_rain_relocalizes_the_same_from_images_stored_in_the_map(street, hard_rain, tmp_path):
    """The map's keyframe images stored as a map folder keeps them (keyframe_images.npz), and
    the index read from them with no run image at hand: the same frames accepted, the same poses,
    to the last bit."""
    from slamsteer.mapping.flow import StoredKeyframeImages, write_keyframe_images

    _, index, _, _ = street
    path = tmp_path / "keyframe_images.npz"  # keyed by the keyframe's position in the index
    write_keyframe_images(path, range(len(index)), index.images)
    stored = StoredKeyframeImages(path)
    from_store = dataclasses.replace(index, images=stored.gray, thumbnails=stored.thumbnail)
    assert from_store.thumbnails(0, 32, 2.0) is not None
    out, _, err = relocalize(street, "HardRainNoon", index=from_store)
    want, _, want_err = hard_rain
    assert out.stats.flow_ok > 0 and out.stats == want.stats, (out.stats, want.stats)
    np.testing.assert_array_equal(out.accepted, want.accepted)
    for a, b in zip(out.relocs, want.relocs, strict=True):
        assert (a is None) == (b is None)
        assert a is None or np.array_equal(a.world_from_cam, b.world_from_cam)
    np.testing.assert_array_equal(err, want_err)


def test_hard_rain_without_the_klt_fallback_is_refused(street):
    """ORB alone places no hard-rain frame (the haze: descriptors ~83 bits off): what places
    them above is the KLT fallback."""
    out, merged, err = relocalize(street, "HardRainNoon", RelocalizeConfig(flow_fallback=False))
    print("hard rain, ORB only:", out.stats.as_dict())
    assert out.accepted.mean() < 0.2 and not merged.relocalized, out.stats.as_dict()


def test_hard_rain_drive_beyond_the_map_places_no_frame(street):
    """A hard-rain drive 18 m beyond the end of the map's (x from +10 m, never a keyframe near
    it): the thumbnails propose the map's last keyframes, whose KLT tracks land somewhere in
    every frame; the patch-correlation gate (``flow_min_ncc``) drops them, so that no frame
    passes PnP (without it 6 of 24 did, 28-40 m off, refused only by the lock-on rule)."""
    renderer, index, _, _ = street
    frames = []
    for i in range(FRAMES):
        world_from_vehicle = np.eye(4)
        world_from_vehicle[:2, 3] = 10.0 + STEP_M * i, -2.4
        left, right = renderer.render_stereo(RIG, world_from_vehicle, "HardRainNoon", 2, i)
        frames.append(StereoFrame(i, 0.1 * i, left, right, RIG.calib))
    seq = RenderedDrive(frames)
    vo = run_odometry(seq, progress=False)
    config = RelocalizeConfig()
    orb = make_orb(config)
    feats = [extract_features(gray(f), orb, config) for f in seq.frames]
    out = relocalize_run(index, vo, RIG.calib, config, features=feats, progress=False)
    print("beyond the map:", out.stats.as_dict())
    assert out.stats.tried > 0 and out.stats.pnp_ok == 0, out.stats.as_dict()
    assert not optimize_multisession(vo, out.relocs).relocalized
