"""``slamsteer view`` of a drive on a replayed map (issue 15): the map's corridor instead of the
town's lanes, the episodes of the map's corridor (their true dy), and the observations
re-rendered from the map's mesh through the map's own camera
(:func:`slamsteer.drive.world.world_camera`), as the drive loop made them (tests/conftest.py
``dense_map``)."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
from test_view import _record, read_back


@pytest.fixture(scope="module")
def replay_drive(dense_map, tmp_path_factory):
    """(world, config, output folder, result) of the zero controller's first two episodes on
    the densified small map."""
    from slamsteer.drive import DriveConfig, load_controller, run_episodes
    from slamsteer.drive.output import write_outputs
    from slamsteer.drive.world import world_episodes
    from slamsteer.replay.world import ReplayWorld

    path = dense_map[1]
    world = ReplayWorld(path)
    config = DriveConfig(world=str(path), episodes=2, bootstrap=100)
    result = run_episodes(load_controller("zero"), world_episodes(world, config), config, world)
    out = tmp_path_factory.mktemp("view_replay") / "zero"
    write_outputs(out, "zero", config, world, result, 1.0)
    return world, config, out, result


def test_a_replay_drive_is_drawn_in_its_map(replay_drive, tmp_path):
    import pyarrow.parquet as pq

    world, _, out, _ = replay_drive
    rows = read_back(_record(tmp_path, "drive", out))
    assert rows["/world/map/lanes"]["static"] == 1
    assert "/world/town/lanes" not in rows  # not town1's roads under the map's paths
    table = pq.read_table(out / "episodes.parquet").to_pandas()
    names = table["episode_name"].unique()
    assert len(names) == 2
    for name in names:
        ep = name.replace(":", "_")
        steps = int((table["episode_name"] == name).sum())
        assert rows[f"/world/drive/zero/{ep}/car"]["frame"] == steps
        # the episode is found among the map's corridor episodes: its true dy is logged
        assert rows[f"/plots/drive/zero/{ep}/dy_m/true"]["frame"] == steps
        assert rows[f"/images/drive/zero/{ep}"]["frame"] == 3


def _logged_poses(result, steps):
    from slamsteer.geometry import world_from_vehicle

    log = result.log
    return np.stack([world_from_vehicle(log["x"][k], log["y"][k], log["yaw"][k]) for k in steps])


def test_the_view_renders_the_maps_mesh_as_the_drive_loop_did(replay_drive):
    """The view's images of a replay drive are the drive loop's (the map's mesh renderer and
    the map's camera), pixel for pixel, and not the town's renders of the same poses."""
    from slamsteer.drive.observe import Camera, camera_mount, observe
    from slamsteer.drive.world import make_renderer, world_camera
    from slamsteer.sim.town import load_town
    from slamsteer.view.drive import _Observer

    world, config, _, result = replay_drive
    r = result.results[0]
    steps = np.array([0, r.steps // 2, r.steps - 1])
    log = r.log
    observer = _Observer(world, config)
    try:
        got = np.stack(observer(r.episode, config.weather, log["x"], log["y"], log["yaw"], steps))
    finally:
        observer.close()
    wfv = _logged_poses(r, steps)
    camera = world_camera(world, config)
    renderer = make_renderer(world, camera)
    try:
        want = observe(renderer, camera, wfv, config.weather, r.episode.seed, steps)
    finally:
        renderer.close()
    np.testing.assert_array_equal(got, want)
    town_camera = Camera(config.observation, camera_mount())
    town_renderer = town_camera.renderer(load_town(config.town))
    try:
        town = observe(town_renderer, town_camera, wfv, config.weather, r.episode.seed, steps)
    finally:
        town_renderer.close()
    assert np.abs(town.astype(float) - got).mean() > 5.0  # another image: a test that can fail


def test_the_view_uses_the_maps_own_camera(replay_drive):
    """A map recorded with another camera (here: the small map's calibration made 320x200 with
    other intrinsics) is re-rendered through that camera, not the town's square rig."""
    from slamsteer.drive.observe import Camera
    from slamsteer.drive.world import world_camera
    from slamsteer.view.drive import _Observer

    world, config, _, result = replay_drive
    other = copy.copy(world)
    P = np.array([[240.0, 0, 150.0, 0], [0, 230.0, 90.0, 0], [0, 0, 1, 0]])
    Pr = P.copy()
    Pr[0, 3] = -240.0 * 0.5
    other.map = dataclasses.replace(
        world.map,
        calib=dataclasses.replace(world.map.calib, P_left=P, P_right=Pr, width=320, height=200),
    )
    r = result.results[0]
    observer = _Observer(other, config)
    try:
        observer(r.episode, config.weather, r.log["x"], r.log["y"], r.log["yaw"], [0])
        np.testing.assert_allclose(observer.camera.K, world_camera(other, config).K)
        assert not np.allclose(observer.camera.K, Camera(config.observation).K)
    finally:
        observer.close()
