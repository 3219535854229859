"""A model trained by ``slamsteer.learn`` drives through ``slamsteer.drive`` end to end: the
checkpoint loads through the drive layer's loader, the loop hands it the observation, and the
steering the loop applies is the controller's own answer for that image (atan(alpha dy),
clipped), step by step."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slamsteer.drive import DriveConfig, load_controller, make_episodes, run_episodes
from slamsteer.drive.observe import Camera, observe
from slamsteer.learn.trainer import train
from slamsteer.sim.town import load_town
from tests.test_learn import make_dataset, small_config


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    data = make_dataset(root / "dataset", runs=2, frames=40)
    train(small_config(data, epochs=2), root / "train")
    return root / "train" / "best.pt"


def test_a_trained_checkpoint_drives_and_the_loop_applies_its_steering(checkpoint):
    town = load_town("town1")
    config = DriveConfig(
        town="town1", episodes=2, observation="native128", batch=2, bootstrap=200, seed=3
    )
    episodes = make_episodes(town, config)[:2]
    controller = load_controller(str(checkpoint), town.lane_width)
    result = run_episodes(controller, episodes, config, town)

    assert len(result.results) == 2
    for r in result.results:
        assert r.status in ("completed", "left_road", "timeout"), (r.status, r.reason)
        log = r.log
        assert len(log["step"]) > 5
        dy, steer = log["dy_m"][:-1], log["steering_rad"][:-1]
        assert np.isfinite(dy).all() and np.isfinite(steer).all()
        # the loop applies the controller's law: delta = atan(alpha * dy), clipped to +-70 deg
        expected = np.clip(np.arctan(controller.alpha * dy), -math.radians(70), math.radians(70))
        np.testing.assert_allclose(steer, expected, atol=1e-6)
    agg = result.metrics["aggregate"]["in_lane"]
    assert 0.0 <= agg["low"] <= agg["value"] <= agg["high"] <= 1.0

    # the first step's dy is the controller's answer for the observation at the start pose
    # (rendered again here with the episode's own noise stream, frame 0)
    first, ep = result.results[0], episodes[0]
    state = ep.start_state(float(first.log["speed"][0]))
    camera = Camera(config.observation)
    with camera.renderer(town) as renderer:
        image = observe(
            renderer, camera, state.world_from_vehicle()[None], config.weather, ep.seed, 0
        )
    dy0 = controller.predict(image, np.array([int(first.log["command"][0])]))
    assert abs(float(dy0[0]) - first.log["dy_m"][0]) < 1e-5
