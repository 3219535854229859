"""The replay world (issue 15, slamsteer.replay): the replay of a recorded pose against the
recorded image, the corridor against the true lane, ``--world`` against ``--town``, a map
without dense geometry (tests/conftest.py ``small_map``, ``dense_map``)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from slamsteer.errors import UserError

K = np.array([[128.0, 0.0, 127.5], [0.0, 128.0, 127.5], [0.0, 0.0, 1.0]])

#: PSNR (dB) of the replay at a recorded pose against the recorded image, 128x128 observations.
#: Measured on this fixture's map (2 runs of 6 s, 256 px; frames 10..40 of run_000):
#: python -m pytest tests/test_replay.py -k recorded -s prints the values; floor a few dB below.
PSNR_FLOOR_DB = 17.0
#: The same with the map's ground texture and far views (what the replay world draws): measured
#: 26.0 .. 35.3 dB (the vertex colours 18.6 .. 19.7); at a recorded pose the far views show the
#: reference run's own keyframe images in the holes, so this floor is the easier one.
PSNR_FLOOR_TEXTURED_DB = 23.0


def test_a_map_without_dense_geometry_says_how_to_make_it(small_map):
    from slamsteer.replay.world import ReplayWorld

    _, out = small_map
    with pytest.raises(UserError, match=r"slamsteer densify"):
        ReplayWorld(out)


@pytest.fixture(scope="module")
def world(dense_map):
    from slamsteer.replay.world import ReplayWorld

    return ReplayWorld(dense_map[1])


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return 10 * math.log10(255.0**2 / mse)


def test_replay_at_a_recorded_pose_reproduces_the_recorded_image(world, dense_map):
    from slamsteer.io.sequence import read_image
    from slamsteer.labels.observe import observation
    from slamsteer.replay.render import MeshRenderer

    runs, _, _ = dense_map
    run = world.map.runs["run_000"]
    frames = np.arange(10, 41, 10)
    poses = world.frame.ground_from_map @ run.world_from_cam[frames]
    moved = poses.copy()  # 1.5 m to the left (ground y) and turned 15 degrees
    c, s = math.cos(math.radians(15)), math.sin(math.radians(15))
    moved[:, :3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ moved[:, :3, :3]
    moved[:, 1, 3] += 1.5
    recorded = observation(
        np.stack([read_image(runs[0] / "image_2" / f"{f:06d}.png", True) for f in frames])
    )
    assert world.ground is not None and world.far_views is not None
    for name, floor, extra in (
        ("vertex colours, row backdrop", PSNR_FLOOR_DB, {}),
        (
            "ground texture (decimated ground), far views",
            PSNR_FLOOR_TEXTURED_DB,
            {"ground": (world.ground, world.tex_from_ground)},
        ),
    ):
        views = () if not extra else (world.far_views,)
        mesh = world.render_mesh if extra else (world.positions, world.colors, world.triangles)
        renderer = MeshRenderer(
            *mesh, backdrop=(world.backdrop_rgb, world.backdrop_K, *views), **extra
        )
        try:
            out = renderer.render(np.concatenate([poses, moved]), K=K, width=256, height=256)
        finally:
            renderer.close()
        replay, replay_moved = np.split(observation(out.rgb), 2)
        psnr = [_psnr(a, b) for a, b in zip(replay, recorded)]
        print(f"replay PSNR (dB) at recorded poses, {name}:", [round(p, 2) for p in psnr])
        assert min(psnr) >= floor
        # ... and a pose moved and turned is another image (the test can fail)
        assert max(_psnr(a, b) for a, b in zip(replay_moved, recorded)) < min(psnr)


def test_the_corridor_contains_the_true_lane_centre(world, dense_map):
    """The true lane centre (gt/vehicle.csv: the rear axle moved by -lateral_offset_m) brought
    into the ground frame by a rigid fit of the base run's positions lies inside the band."""
    from slamsteer.io.recording import read_gt_poses

    runs, _, _ = dense_map
    run = world.map.runs["run_000"]
    gt = read_gt_poses(runs[0] / "gt" / "poses.txt", run.frames)
    veh = np.genfromtxt(runs[0] / "gt" / "vehicle.csv", delimiter=",", names=True)
    est = (world.frame.ground_from_map @ run.world_from_cam)[:, :3, 3]
    src, dst = gt[:, :3, 3], est
    mu_s, mu_d = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((dst - mu_d).T @ (src - mu_s))
    R = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    yaw = veh["yaw"]
    centre_town = np.stack(
        [
            veh["x"] + veh["lateral_offset_m"] * np.sin(yaw),
            veh["y"] - veh["lateral_offset_m"] * np.cos(yaw),
            np.zeros(len(yaw)),
        ],
        axis=1,
    )
    centre = (centre_town - mu_s) @ R.T + mu_d
    s, _ = world.route.project(centre[:, :2])
    inside = (s > 2.0) & (s < world.route.length - 2.0)
    band, road, _ = world.corridor.classify(centre[inside, :2])
    assert band.all() and road.all()
    # a line 3 m to the left of the reference is outside the band (the test can fail)
    pts = world.route.points + 3.0 * np.stack(
        [-np.sin(world.route.heading), np.cos(world.route.heading)], axis=1
    )
    assert not world.corridor.classify(pts)[0].any()


def test_world_and_town_give_the_same_episode_api(world):
    from slamsteer.drive.api import run_episodes
    from slamsteer.drive.config import DriveConfig
    from slamsteer.drive.controllers import load_controller
    from slamsteer.drive.world import world_episodes
    from slamsteer.replay.world import OFF_MAP_REASON
    from slamsteer.sim.town import load_town

    cfg = DriveConfig(kinds=["straight"], straight_m=12.0, episodes=2, variants=["centre"])
    town = load_town("town1")
    results = {}
    for name, w in (("replay", world), ("town", town)):
        eps = world_episodes(w, cfg)
        assert eps and all(e.route is not None for e in eps)
        results[name] = run_episodes(load_controller("pure-pursuit"), eps[:1], cfg, w)
    a, b = results["replay"], results["town"]
    assert set(a.metrics["aggregate"]) == set(b.metrics["aggregate"])
    assert set(a.results[0].log) == set(b.results[0].log)
    assert a.results[0].status == "completed"
    assert a.metrics["aggregate"]["in_lane"]["value"] > 0.9
    # steering hard left leaves the mapped corridor, with the reason
    ep = world_episodes(world, cfg)[0]

    class Left:
        alpha = 1.0
        needs_images = False

        def act(self, step):
            return np.full(len(step.episodes), 0.5)

    out = run_episodes(Left(), [ep], cfg.model_copy(update={"max_time_factor": 3.0}), world)
    r = out.results[0]
    assert r.status == "left_road" and r.reason == OFF_MAP_REASON


def test_drive_cli_on_a_map(dense_map, small_map, tmp_path):
    _, path, _ = dense_map
    env_cmd = [sys.executable, "-m", "slamsteer.cli", "drive", "zero"]
    args = ["--world", str(path), "--episodes", "1", "--out", str(tmp_path / "d"), "-q"]
    out = subprocess.run(env_cmd + args, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    summary = json.loads((tmp_path / "d" / "summary.json").read_text())
    assert summary["config"]["world"] == str(path)
    bare = subprocess.run(
        env_cmd + ["--world", str(small_map[1]), "--out", str(tmp_path / "e")],
        capture_output=True,
        text=True,
    )
    assert bare.returncode == 1
    assert "slamsteer densify" in bare.stderr and "Traceback" not in bare.stderr


def test_the_road_raster_finds_a_road_below_the_reference_height():
    """The fused road lies a few cm under the height the reference's poses give (5-10 cm on the
    3-lap town1 map): the raster takes the road's height from the mesh near the centre, so a
    road 9 cm low is found and the kerb (15 cm above it) still ends it; on the far side, whose
    kerb the mesh smooths, the road's colour ends it. The old raster, with the reference's
    height, found no road here (the test fails on it)."""
    from slamsteer.replay.corridor import CorridorConfig, lane_from_road, road_edges, road_raster
    from slamsteer.sim.town import Route

    x = np.arange(0.0, 60.0, 0.25)
    route = Route(np.stack([x, np.zeros_like(x)], 1), False, np.zeros(len(x), bool), nodes=[])
    gx, gy = np.meshgrid(np.arange(-5.0, 65.0, 0.1), np.arange(-6.0, 6.0, 0.1))
    road = np.abs(gy - 1.25) <= 3.5  # a 7 m road, the reference 1.25 m right of its middle
    z = np.where(road, -0.09, 0.06)  # the kerb level 15 cm above the road
    z[gy > 4.75] = -0.09  # ... but the far kerb smoothed away: the far sidewalk at road height
    grey = np.where(road, 0.27, 0.55).ravel()  # asphalt against pavement
    points = np.stack([gx.ravel(), gy.ravel(), z.ravel()], 1)
    colors = np.repeat(grey[:, None], 3, axis=1)
    cfg = CorridorConfig()
    raster = road_raster(points, route, cfg, np.zeros(len(x)), colors)
    probe = np.array([[30.0, 0.0], [30.0, 4.5], [30.0, -2.0], [30.0, -2.5], [30.0, 5.0]])
    assert raster.contains(probe).tolist() == [True, True, True, False, False]
    blind = road_raster(points, route, cfg, np.zeros(len(x)))  # without colour the far side
    assert blind.contains(probe[4:]).all()  # runs on (the test can fail)
    to_left, to_right = road_edges(route, raster, cfg)
    left, right, valid = lane_from_road(to_left, to_right, cfg)
    inner = slice(40, -40)
    assert valid[inner].all()
    np.testing.assert_allclose(right[inner], 2.25, atol=0.15)  # the lane's right edge
    np.testing.assert_allclose(left[inner], 1.25, atol=0.2)  # the road's middle


def test_a_far_side_running_over_its_kerb_neither_widens_the_lane_nor_drops_the_band():
    """Where the far side's raster runs on to max_lateral_m (the far kerb smoothed away), the
    lane width comes from the samples of a plausible road width and the right edge still holds."""
    from slamsteer.replay.corridor import CorridorConfig, lane_from_road

    cfg = CorridorConfig()
    to_right = np.full(100, 2.0)
    to_left = np.where(np.arange(100) < 30, 5.0, cfg.max_lateral_m)  # 7 m here, "10 m" there
    left, right, valid = lane_from_road(to_left, to_right, cfg)
    assert valid.all()
    np.testing.assert_allclose(left, 1.5)
    np.testing.assert_allclose(right, 2.0)


def test_far_cells_from_the_simplified_copy_look_like_the_full_mesh(world):
    """``lod_m``: cells beyond it come from a simplified copy (fewer triangles), and the images
    stay close to the full mesh's; with a copy of 5 m clusters they do not (the test can fail)."""
    from slamsteer.replay.render import MeshRenderer

    run = world.map.runs["run_000"]
    poses = world.frame.ground_from_map @ run.world_from_cam[np.arange(10, 41, 10)]
    mesh = (world.positions, world.colors, world.triangles)
    images = {}
    for name, kw in (("full", {}), ("lod", {"lod_m": 8.0}), ("coarse", {"lod_m": 8.0})):
        if name == "coarse":
            kw["lod_voxel_m"] = 5.0
        r = MeshRenderer(*mesh, cell_m=4.0, **kw)
        try:
            images[name] = r.render(poses, K=K, width=256, height=256).rgb
            if name != "full":
                assert 0 < r.lod_triangles < len(world.triangles) / 2
        finally:
            r.close()
    lod = [_psnr(a, b) for a, b in zip(images["lod"], images["full"])]
    coarse = [_psnr(a, b) for a, b in zip(images["coarse"], images["full"])]
    print("LOD PSNR (dB) against the full mesh:", [round(p, 1) for p in lod], "coarse", coarse)
    assert min(lod) >= 24.0 and max(lod) < 99.0  # measured 25.4 .. 31.9 dB; not the same pixels
    assert np.mean(coarse) < np.mean(lod) - 2.0  # measured 23.9 against 28.3


def test_a_second_coarser_copy_draws_the_cells_beyond_its_distance(world):
    """``lod_far``: cells beyond its distance come from a second, coarser copy: its cells have
    fewer triangles than the first copy's, and with 5 m clusters the images change from those
    of the first copy alone (the test fails when the second copy is not drawn); a distance not
    beyond ``lod_m`` is refused."""
    from slamsteer.replay.render import MeshRenderer

    run = world.map.runs["run_000"]
    poses = world.frame.ground_from_map @ run.world_from_cam[np.arange(10, 41, 10)]
    mesh = (world.positions, world.colors, world.triangles)
    images = {}
    for name, kw in (("one", {}), ("two", {"lod_far": (6.0, 5.0)})):
        r = MeshRenderer(*mesh, cell_m=2.0, lod_m=3.0, lod_voxel_m=0.3, **kw)
        try:
            images[name] = r.render(poses, K=K, width=256, height=256).rgb
            if name == "two":
                assert r.lod_counts.shape[0] == 2
                assert 0 < r.lod_counts[1].sum() < r.lod_counts[0].sum()
        finally:
            r.close()
    two = [_psnr(a, b) for a, b in zip(images["two"], images["one"])]
    print("second copy PSNR (dB) against the first copy alone:", [round(p, 1) for p in two])
    assert max(two) < 99.0  # not the same pixels
    with pytest.raises(ValueError, match="lod_far"):
        MeshRenderer(*mesh, lod_m=8.0, lod_far=(8.0, 1.0))


def _backdrop_as_whole_images(bd, K, width, height, poses):
    """The backdrop of each camera computed for every pixel (the first version's way)."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    out = []
    for pose in poses:
        d = ray @ pose[:3, :3].T
        tan_down = -d[..., 2] / np.maximum(np.hypot(d[..., 0], d[..., 1]), 1e-9)
        row = np.clip(np.rint(bd.K[1, 2] + bd.K[1, 1] * tan_down), 0, len(bd.rgb) - 1)
        out.append(np.rint(bd.rgb[row.astype(np.int64)]).astype(np.uint8))
    return np.stack(out)


def test_the_backdrop_paints_the_holes_as_whole_images_would_and_nothing_else():
    """``Backdrop.fill`` computes the holes' pixels only: they must be those of the whole
    backdrop image of each camera (its tilt and pitch; here each camera's own), and the pixels
    that are not holes must keep their colour."""
    from slamsteer.geometry import make_pose, rot_z
    from slamsteer.replay.render import Backdrop

    rng = np.random.default_rng(3)
    bd = Backdrop(rng.uniform(0, 255, (96, 3)), np.array([[90.0, 0, 64], [0, 90.0, 48], [0, 0, 1]]))
    level = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # OpenCV camera looking along +x
    poses = []
    for _ in range(6):
        pitch = math.radians(rng.uniform(-8, 8))
        c, s = math.cos(pitch), math.sin(pitch)
        tilt = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        poses.append(make_pose(rot_z(rng.uniform(-3, 3)) @ tilt @ level, rng.normal(size=3)))
    poses = np.stack(poses)
    h, w = 64, 80
    rgb = rng.integers(0, 256, (6, h, w, 3), dtype=np.uint8)
    hole = rng.random((6, h, w)) < 0.4
    before = rgb.copy()
    bd.fill(rgb, hole, poses, K)
    whole = _backdrop_as_whole_images(bd, K, w, h, poses)
    assert len(np.unique(whole.reshape(-1, 3), axis=0)) > 20  # the rows differ: a real test
    np.testing.assert_array_equal(rgb[hole], whole[hole])
    np.testing.assert_array_equal(rgb[~hole], before[~hole])
    np.testing.assert_array_equal(bd.image(K, w, h, poses[2]), whole[2])


def test_vertices_renumbered_in_first_use_order_keep_the_same_triangles():
    """``first_use_order``: the renumbered triangles are the same triangles (their corners'
    positions, in the same order), their vertices numbered as first used; unused ones last."""
    from slamsteer.replay.render import first_use_order

    rng = np.random.default_rng(5)
    positions = rng.normal(size=(50, 3))
    tri = rng.integers(0, 45, (80, 3))  # vertices 45..49 unused
    new, order = first_use_order(tri, len(positions))
    np.testing.assert_array_equal(positions[order][new], positions[tri])
    assert sorted(order.tolist()) == list(range(50))
    flat = new.ravel()
    _, first = np.unique(flat, return_index=True)
    np.testing.assert_array_equal(flat[np.sort(first)], np.arange(len(first)))
    assert set(order[len(first) :].tolist()) == set(range(50)) - set(tri.ravel().tolist())


def test_the_backdrop_paints_holes_from_the_nearest_view_facing_the_same_way():
    """With ``views``, a camera at a view's pose shows that view's own pixels in its holes (the
    same intrinsics and size: a direction is its pixel), its other pixels untouched; a camera
    facing away from every view gets the row colours (the test fails for a wrong frame)."""
    from slamsteer.geometry import make_pose, rot_z
    from slamsteer.replay.render import Backdrop

    rng = np.random.default_rng(4)
    h = w = 64
    vk = np.array([[40.0, 0, 31.5], [0, 40.0, 31.5], [0, 0, 1]])
    level = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # OpenCV camera looking along +x
    views = np.stack(
        [make_pose(rot_z(a) @ level, [10.0 * k, 0, 1.5]) for k, a in enumerate((0.0, 0.3, -0.2))]
    )
    images = rng.integers(0, 256, (3, h, w, 3), dtype=np.uint8)
    bd = Backdrop(rng.uniform(0, 255, (h, 3)), vk, (images, views, vk))
    rgb = rng.integers(0, 256, (3, h, w, 3), dtype=np.uint8)
    hole = rng.random((3, h, w)) < 0.5
    before = rgb.copy()
    turned = make_pose(rot_z(0.3 + 0.1) @ level, [10.3, 0.2, 1.5])  # 0.1 rad left of view 1
    away = make_pose(rot_z(math.pi) @ level, [10.2, 0.3, 1.5])
    cams = np.stack([views[1], turned, away])
    bd.fill(rgb, hole, cams, vk)
    np.testing.assert_array_equal(rgb[0][hole[0]], images[1][hole[0]])
    np.testing.assert_array_equal(rgb[~hole], before[~hole])
    # the turned camera: each hole pixel's world direction, seen in view 1 (edge pixels beyond)
    v, u = np.nonzero(hole[1])
    ray = np.stack([(u - vk[0, 2]) / vk[0, 0], (v - vk[1, 2]) / vk[1, 1], np.ones(len(u))], 1)
    d = (np.linalg.inv(views[1][:3, :3]) @ turned[:3, :3] @ ray.T).T
    pu = np.clip(np.rint(vk[0, 0] * d[:, 0] / d[:, 2] + vk[0, 2]), 0, w - 1).astype(int)
    pv = np.clip(np.rint(vk[1, 1] * d[:, 1] / d[:, 2] + vk[1, 2]), 0, h - 1).astype(int)
    assert (pu == 0).any() and (pu > 0).any()  # part of it beyond the view's left edge
    np.testing.assert_array_equal(rgb[1][v, u], images[1][pv, pu])
    rows = Backdrop(bd.rgb, vk)  # no views: the row colours
    np.testing.assert_array_equal(rgb[2][hole[2]], rows.image(vk, w, h, away)[hole[2]])
    assert bd.nearest_view(turned) == 1 and bd.nearest_view(away) is None


def test_the_decimated_ground_draws_the_images_of_the_fused_ground(world, dense_map):
    """The replay world draws the textured ground from the map's decimated copy
    (``DenseConfig.ground_keep``): far fewer triangles, nearly the same images as the fused
    ground's (the texture gives the colour); a copy decimated to a few triangles does not look
    the same (the test can fail)."""
    from slamsteer.mapping.dense import decimate_ground
    from slamsteer.replay.render import MeshRenderer
    from slamsteer.replay.world import ReplayWorld

    fused = ReplayWorld(dense_map[1], ground_decimated=False)
    g = world.ground
    assert g.replaced is not None and len(world.render_mesh[2]) < 0.85 * len(world.triangles)
    assert len(fused.render_mesh[2]) == len(world.triangles)
    run = world.map.runs["run_000"]
    poses = world.frame.ground_from_map @ run.world_from_cam[np.arange(10, 41, 10)]
    crude = decimate_ground(
        world.positions, world.colors, world.triangles, g, world.tex_from_ground, 0.002
    )
    crude_mesh = (
        np.concatenate([world.positions, crude[1]]),
        np.concatenate([world.colors, crude[2]]),
        np.concatenate([world.triangles[~crude[0]], crude[3] + len(world.positions)]),
    )
    images = {}
    for name, mesh in (
        ("fused", fused.render_mesh),
        ("decimated", world.render_mesh),
        ("crude", crude_mesh),
    ):
        r = MeshRenderer(*mesh, ground=(g, world.tex_from_ground))
        try:
            images[name] = r.render(poses, K=K, width=256, height=256).rgb
        finally:
            r.close()
    dec = [_psnr(a, b) for a, b in zip(images["decimated"], images["fused"])]
    crude = [_psnr(a, b) for a, b in zip(images["crude"], images["fused"])]
    print("decimated ground PSNR (dB) against the fused:", [round(p, 1) for p in dec], crude)
    assert min(dec) >= 30.0
    assert np.mean(crude) < np.mean(dec) - 5.0


def test_the_benchmarks_closed_part_resumes_from_its_json(world, tmp_path, monkeypatch):
    """eval.bench_replay's closed part saves its rows as each controller is measured, beside the
    run's other parts; a rerun with the same episodes drives only the controllers not saved."""
    import slamsteer.drive.api as api
    from eval import bench_replay as br

    monkeypatch.setattr(br, "part_corridor", lambda world: {"stub": "the corridor part"})
    path = tmp_path / "bench.json"
    args = ["--map", str(world.path), "--episodes", "1", "--batch", "1", "--json", str(path)]
    br.main(["--parts", "corridor,closed", "--controllers", "zero", *args])
    first = json.loads(path.read_text())
    assert [r["controller"] for r in first["closed"]["rows"]] == ["zero"]
    calls = []
    real = api.run_episodes

    def counting(ctrl, *a, **kw):
        calls.append(ctrl)
        return real(ctrl, *a, **kw)

    monkeypatch.setattr(api, "run_episodes", counting)
    import slamsteer.io.atomic as atomic

    saved = []
    write = atomic.write_json

    def spy(p, doc):
        saved.append(json.loads(json.dumps(doc)))
        write(p, doc)

    monkeypatch.setattr(atomic, "write_json", spy)
    br.main(["--parts", "corridor,closed", "--controllers", "zero,pure-pursuit", *args])
    second = json.loads(path.read_text())
    assert second["closed"]["rows"][0] == first["closed"]["rows"][0]
    assert len(calls) == 2  # pure pursuit on the replay and on the town; zero read back
    assert [r["controller"] for r in second["closed"]["rows"]] == ["zero", "pure-pursuit"]
    # the partial save after pure pursuit kept the corridor part measured before it
    assert saved[0]["corridor"] == {"stub": "the corridor part"}
    assert [r["controller"] for r in saved[0]["closed"]["rows"]] == ["zero", "pure-pursuit"]
