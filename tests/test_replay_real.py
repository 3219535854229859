"""The replay world on real data (issue 15): the shared KITTI excerpt (51 frames, about 60 m,
``kitti_seq1`` of tests/conftest.py) mapped with ``build-map`` and densified with the real-street
settings (:data:`slamsteer.mapping.dense.REAL_STREET`), replayed through the drive loop's camera
(:func:`slamsteer.drive.world.world_camera`: the map's own intrinsics and mount) at the recorded
planar poses, against the recorded frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

#: PSNR (dB) floor of the replay at the recorded poses against the recorded frames, 128x128
#: observations, every 5th frame of the excerpt. Measured: mean 16.1 dB over all 51 frames
#: (``python -m eval.bench_replay --map /tmp/replay2/kitti_real --real-run
#: /work/shared/data/kitti_seq1 --parts real --poses 51``); the per-frame minimum the test prints
#: with -s was 15.3 dB; the floor sits a dB under it.
KITTI_PSNR_FLOOR_DB = 14.3


@pytest.fixture(scope="module")
def kitti_world(kitti_seq1, tmp_path_factory):
    from slamsteer.mapping.build import build_map
    from slamsteer.mapping.dense import REAL_STREET, DenseConfig, densify
    from slamsteer.replay.world import ReplayWorld

    out = tmp_path_factory.mktemp("kitti_replay") / "map"
    build_map([kitti_seq1], out, progress=False)
    densify(out, DenseConfig(**REAL_STREET))
    return ReplayWorld(out)


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return 10 * math.log10(255.0**2 / mse)


def _recorded(world, frames):
    from slamsteer.io.sequence import open_sequence, read_image
    from slamsteer.labels.observe import observation

    run = world.map.reference
    seq = open_sequence(run.path, run.layout or None)
    return np.stack([observation(read_image(seq.left_paths[int(f)], color=True)) for f in frames])


def test_the_drive_camera_of_a_real_map_is_the_maps_own(kitti_world):
    from slamsteer.camera import scale_intrinsics
    from slamsteer.drive.config import DriveConfig
    from slamsteer.drive.observe import Camera
    from slamsteer.drive.world import world_camera

    camera = world_camera(kitti_world, DriveConfig(observation="render256"))
    calib = kitti_world.map.calib
    assert (calib.width, calib.height) == (1226, 370)
    np.testing.assert_allclose(camera.K, scale_intrinsics(calib.K, 256 / 1226, 256 / 370))
    np.testing.assert_allclose(camera.vehicle_from_cam, kitti_world.frame.vehicle_from_cam)
    assert not np.allclose(camera.K, Camera("render256").K)  # not the town's square camera


def test_replay_of_kitti_at_the_recorded_poses_reproduces_the_recorded_frames(kitti_world):
    from slamsteer.drive.config import DriveConfig
    from slamsteer.drive.observe import Camera, observe
    from slamsteer.drive.world import make_renderer, world_camera
    from slamsteer.geometry import world_from_vehicle

    world = kitti_world
    run = world.map.reference
    frames = np.arange(0, run.frames, 5)
    veh = world.vehicles[run.name][frames]
    x, y = veh[:, 0, 3], veh[:, 1, 3]
    yaw = np.arctan2(veh[:, 1, 0], veh[:, 0, 0])

    def poses(d=0.0, psi=0.0):  # planar, as the drive loop poses the car; d m left, psi rad
        return np.stack(
            [
                world_from_vehicle(a - d * math.sin(c), b + d * math.cos(c), c + psi)
                for a, b, c in zip(x, y, yaw)
            ]
        )

    recorded = _recorded(world, frames)
    camera = world_camera(world, DriveConfig(observation="render256"))
    renderer = make_renderer(world, camera)
    try:
        replay = observe(renderer, camera, poses(), "CloudyNoon", 0, 0)
        moved = observe(renderer, camera, poses(1.5, math.radians(15)), "CloudyNoon", 0, 0)
        town_camera = Camera("render256", camera.vehicle_from_cam)
        town_view = observe(renderer, town_camera, poses(), "CloudyNoon", 0, 0)
    finally:
        renderer.close()
    psnr = [_psnr(a, b) for a, b in zip(replay, recorded)]
    print("KITTI replay PSNR (dB) at recorded poses:", [round(p, 2) for p in psnr])
    assert min(psnr) >= KITTI_PSNR_FLOOR_DB
    # a pose moved and turned is another image, and so is the town's camera (the test can fail)
    assert np.mean([_psnr(a, b) for a, b in zip(moved, recorded)]) < np.mean(psnr) - 1.0
    assert np.mean([_psnr(a, b) for a, b in zip(town_view, recorded)]) < np.mean(psnr) - 1.0
