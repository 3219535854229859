"""Renderer: OpenCV-exact projection, stereo disparity, determinism, weathers, rain."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from slamsteer.camera import StereoRig
from slamsteer.errors import UserError
from slamsteer.geometry import invert, vehicle_from_cam, world_from_vehicle
from slamsteer.sim.render import (
    Renderer,
    box_mesh,
    depth_from_window_z,
    gl_projection,
    synthetic_scene,
)
from slamsteer.sim.scene import Material, Mesh, Scene
from slamsteer.sim.weather import WEATHER_NAMES, WEATHERS, get_weather

SIZE = 128
CLEAN = get_weather("ClearNoon").with_(noise_sigma=0.0, name="clean")


@pytest.fixture(scope="module")
def scene() -> Scene:
    return synthetic_scene()


@pytest.fixture(scope="module")
def renderer(scene) -> Renderer:
    r = Renderer(scene, SIZE, SIZE)
    yield r
    r.close()


def street_pose(x: float = -20.0, y: float = -2.0, yaw: float = 0.05) -> np.ndarray:
    """world_from_cam of a camera 1.5 m above the road looking along the street."""
    return world_from_vehicle(x, y, yaw) @ vehicle_from_cam(1.6, 0.0, 1.5)


def test_the_camera_model_and_the_recorder_plan_need_no_gl():
    # the drive loop and a replay renderer use the rig without a GL context
    import subprocess
    import sys

    code = (
        "import sys, slamsteer.camera, slamsteer.sim.record\n"
        "rig = slamsteer.camera.StereoRig(width=64, height=48)\n"
        "assert rig.calib.width == 64 and rig.K[0, 2] == 31.5\n"
        "bad = [m for m in ('moderngl', 'slamsteer.sim.render') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_gl_projection_maps_opencv_pixels_to_gl_pixel_centres():
    K = np.array([[100.0, 0.0, 61.3], [0.0, 90.0, 70.8], [0.0, 0.0, 1.0]])
    W, H = 128, 140
    P = gl_projection(K, W, H)
    X = np.array([[0.3, -0.2, 2.0], [-1.0, 0.7, 9.0], [0.01, 0.02, 0.5]])
    uv = (K @ X.T).T
    uv = uv[:, :2] / uv[:, 2:]
    clip = (P @ np.c_[X, np.ones(3)].T).T
    ndc = clip[:, :3] / clip[:, 3:]
    window = np.c_[(ndc[:, 0] + 1) * W / 2, (ndc[:, 1] + 1) * H / 2]
    np.testing.assert_allclose(window, uv + 0.5, atol=1e-9)
    depth = depth_from_window_z((ndc[:, 2] + 1) / 2)
    np.testing.assert_allclose(depth, X[:, 2], rtol=1e-5)
    assert np.isinf(depth_from_window_z(np.array([1.0]))).all()


def _facing_box_scene(
    u0: float, u1: float, v0: float, v1: float, dist: float, K: np.ndarray
) -> tuple[Scene, np.ndarray]:
    """A wall-like box whose front face projects exactly onto [u0, u1] x [v0, v1] (pixels)."""
    base = synthetic_scene(size_m=20.0, resolution=0.2)
    world_from_cam = world_from_vehicle(0.0, 0.0, 0.0) @ vehicle_from_cam(0.0, 0.0, 5.0)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # camera x = -world y, camera y = -(world z - 5), camera z = world x
    y_left, y_right = -(u0 - cx) * dist / fx, -(u1 - cx) * dist / fx
    z_top, z_bottom = 5.0 - (v0 - cy) * dist / fy, 5.0 - (v1 - cy) * dist / fy
    box = box_mesh((dist, y_right, z_bottom), (dist + 1.0, y_left, z_top), Material.SIGN, 0)
    return Scene("box", base.ground, box, base.curb_height), world_from_cam


def test_known_box_corner_lands_on_the_predicted_pixel():
    """Edges at fractional pixels .3 and .7: a half-pixel offset in either axis changes coverage."""
    K = np.array([[80.0, 0.0, 31.5], [0.0, 80.0, 31.5], [0.0, 0.0, 1.0]])
    scene, pose = _facing_box_scene(20.3, 40.7, 10.3, 30.7, 12.0, K)
    with Renderer(scene, 64, 64, K, shadows=False) as r:
        out = r.render(pose, CLEAN, depth=True, material=True)
    sign = out.material[0] == Material.SIGN
    rows, cols = np.nonzero(sign)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (11, 30, 21, 40)
    assert sign[11:31, 21:41].all()
    # the face is at camera depth 12 m exactly
    np.testing.assert_allclose(out.depth[0][sign], 12.0, rtol=1e-4)
    # world corner -> pixel through our own projection of the pose
    corner_world = np.array(
        [12.0, -(20.3 - 31.5) * 12.0 / 80.0, 5.0 - (10.3 - 31.5) * 12.0 / 80.0, 1]
    )
    cam = invert(pose) @ corner_world
    uv = K @ cam[:3]
    np.testing.assert_allclose(uv[:2] / uv[2], (20.3, 10.3), atol=1e-9)


def test_same_inputs_give_the_same_pixels(renderer):
    poses = np.stack([street_pose(), street_pose(-10.0, 1.0, -0.1)])
    a = renderer.render(poses, "HardRainNoon", seed=3, frame=7, depth=True, material=True)
    renderer.render(street_pose(5.0), "WetSunset", seed=1, frame=2)  # other state in between
    b = renderer.render(poses, "HardRainNoon", seed=3, frame=7, depth=True, material=True)
    assert a.rgb.shape == (2, SIZE, SIZE, 3) and a.rgb.dtype == np.uint8
    assert np.array_equal(a.rgb, b.rgb)
    assert np.array_equal(a.depth, b.depth)
    assert np.array_equal(a.material, b.material)


def test_a_batch_renders_like_single_cameras(renderer):
    poses = np.stack([street_pose(-25.0 + 4 * k, -2.0 + 0.5 * k, 0.03 * k) for k in range(5)])
    batch = renderer.render(poses, "CloudyNoon", seed=2, frame=9, depth=True)
    for k in (0, 2, 4):
        single = renderer.render(poses[k], "CloudyNoon", seed=2, frame=9, depth=True)
        diff = np.abs(batch.rgb[k].astype(int) - single.rgb[0].astype(int))
        assert (diff > 2).mean() < 0.002
        finite = np.isfinite(single.depth[0])
        np.testing.assert_allclose(batch.depth[k][finite], single.depth[0][finite], rtol=1e-3)


def test_frustum_culling_keeps_the_pixels(scene, renderer):
    poses = np.stack([street_pose(-30.0), street_pose(25.0, 3.0, 3.1), street_pose(0.0, 0.0, 1.5)])
    culled = renderer.render(poses, "WetCloudyNoon", seed=1, frame=1, depth=True)
    with Renderer(scene, SIZE, SIZE, cull=False) as r:
        full = r.render(poses, "WetCloudyNoon", seed=1, frame=1, depth=True)
    assert np.array_equal(culled.rgb, full.rgb)
    assert np.array_equal(culled.depth, full.depth)


def test_depth_and_material_buffers(renderer):
    out = renderer.render(street_pose(), CLEAN, depth=True, material=True)
    depth, mat = out.depth[0], out.material[0]
    assert depth.dtype == np.float32 and mat.dtype == np.uint8
    sky = mat == Material.SKY
    assert sky[:10].mean() > 0.3 and np.isinf(depth[sky]).all()
    assert np.isfinite(depth[~sky]).all()
    # the road straight ahead below the horizon: flat ground 1.5 m below the camera
    assert mat[120, 64] in (Material.ASPHALT, Material.MARKING)
    K = renderer.K
    v = 120
    expected = K[1, 1] * 1.5 / (v - K[1, 2])  # z of the road plane seen in row v (yaw only)
    assert depth[v, 64] == pytest.approx(expected, rel=0.02)
    assert {Material.FACADE, Material.SIDEWALK} <= set(np.unique(mat).tolist())


def test_stereo_disparity_matches_f_b_over_z():
    """Sub-pixel check of the right camera: warping the right image by the disparity f*b/Z from
    the left depth reproduces the left image best at zero extra shift; SGBM agrees within 0.5 px."""
    rig = StereoRig(width=192, height=192, hfov_deg=90.0, baseline=0.5)
    scene = synthetic_scene()
    wfv = world_from_vehicle(-22.0, -2.0, 0.04)
    with Renderer(scene, rig.width, rig.height, rig.K) as r:
        left, right = r.render_stereo(rig, wfv, CLEAN)
        ld = r.render(rig.world_from_left(wfv), CLEAN, K=rig.K, depth=True)
        assert (np.abs(ld.rgb[0].astype(int) - left.astype(int)) > 2).mean() < 0.002
    depth = ld.depth[0]
    f, b = rig.calib.fx, rig.calib.baseline
    assert b == pytest.approx(0.5)
    disp = np.where(np.isfinite(depth), f * b / depth, 0.0).astype(np.float32)
    gl, gr = (cv2.cvtColor(im, cv2.COLOR_RGB2GRAY).astype(np.float32) for im in (left, right))
    H, W = gl.shape
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    gx = cv2.Sobel(gl, cv2.CV_32F, 1, 0)
    textured = (np.abs(gx) > 20) & (disp > 1.0) & (disp < 40) & (uu > 45)
    textured &= cv2.erode(np.isfinite(depth).astype(np.uint8), np.ones((5, 5))) > 0
    errors = {}
    for shift in (-0.5, 0.0, 0.5):
        warped = cv2.remap(gr, uu - disp + shift, vv, cv2.INTER_LINEAR)
        errors[shift] = float(np.mean(np.abs(warped - gl)[textured]))
    assert errors[0.0] < 0.8 * min(errors[-0.5], errors[0.5]), errors
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=64,
        blockSize=5,
        P1=8 * 25,
        P2=32 * 25,
        uniquenessRatio=10,
        mode=cv2.STEREO_SGBM_MODE_HH,
    )
    est = sgbm.compute(left[..., ::-1].copy(), right[..., ::-1].copy()).astype(np.float32) / 16.0
    ok = textured & (est > 0)
    assert ok.sum() > 500
    err = est[ok] - disp[ok]
    assert np.median(np.abs(err)) < 0.5 and abs(np.median(err)) < 0.25


def test_all_15_weathers_render_and_differ(renderer):
    assert len(WEATHER_NAMES) == 15 and WEATHER_NAMES[0] == "Default"
    pose = street_pose()
    images = {}
    for name in WEATHER_NAMES:
        images[name] = renderer.render(pose, name, seed=0, frame=0, width=64, height=64).rgb[0]
        assert images[name].std() > 5, name
    flat = np.stack([im.reshape(-1).astype(np.float32) for im in images.values()])
    pair = np.abs(flat[:, None] - flat[None]).mean(axis=2)
    off = pair[~np.eye(15, dtype=bool)]
    assert off.min() > 1.0
    lum = {k: v.mean() for k, v in images.items()}
    assert (
        lum["WetNoon"] < lum["ClearNoon"]
        or images["WetNoon"][40:].mean() < images["ClearNoon"][40:].mean()
    )
    # hard rain lowers contrast (standard deviation of the image) compared with clear noon
    assert images["HardRainNoon"].std() < 0.8 * images["ClearNoon"].std()


@pytest.fixture(scope="module")
def weather_stats(renderer) -> dict[str, dict[str, float]]:
    """Per weather, at one street pose (128x128, seed 0): red/blue balance of the non-sky
    pixels, the spread of the luminance within one material (p90 / p10 on sidewalks and facades:
    sun against shadow; p90 - p10 on asphalt: reflections) and the RMS contrast (std of the
    luminance) of the non-sky pixels."""
    stats = {}
    for name in WEATHER_NAMES:
        out = renderer.render(street_pose(), name, seed=0, frame=0, material=True)
        rgb, mat = out.rgb[0].astype(np.float64), out.material[0]
        lum = rgb @ np.array([0.299, 0.587, 0.114])
        scene = mat != Material.SKY

        def pct(material, q, lum=lum, mat=mat):
            return float(np.percentile(lum[mat == material], q))

        stats[name] = {
            "red_over_blue": rgb[scene][:, 0].mean() / rgb[scene][:, 2].mean(),
            "sidewalk_shadow": pct(Material.SIDEWALK, 90) / pct(Material.SIDEWALK, 10),
            "facade_shadow": pct(Material.FACADE, 90) / pct(Material.FACADE, 10),
            "asphalt_spread": pct(Material.ASPHALT, 90) - pct(Material.ASPHALT, 10),
            "contrast": float(lum[scene].std()),
        }
    return stats


NOON_SUNSET = [
    ("ClearNoon", "ClearSunset"),
    ("CloudyNoon", "CloudySunset"),
    ("WetNoon", "WetSunset"),
    ("WetCloudyNoon", "WetCloudySunset"),
    ("MidRainyNoon", "MidRainSunset"),
    ("HardRainNoon", "HardRainSunset"),
    ("SoftRainNoon", "SoftRainSunset"),
]


@pytest.mark.parametrize("noon, sunset", NOON_SUNSET)
def test_sunset_is_warmer_than_noon(weather_stats, noon, sunset):
    # measured: red/blue 0.81-0.93 at noon, 1.06-1.33 at sunset (smallest ratio 1.15, hard rain)
    assert weather_stats[sunset]["red_over_blue"] > 1.1 * weather_stats[noon]["red_over_blue"]


@pytest.mark.parametrize(
    "clear, cloudy", [("ClearNoon", "CloudyNoon"), ("ClearSunset", "CloudySunset")]
)
def test_cloudy_light_is_diffuse_with_weaker_shadows(weather_stats, clear, cloudy):
    # measured p90/p10 on sidewalks 2.66 -> 1.41 (noon), 1.63 -> 1.28 (sunset); facades 2.51 ->
    # 1.66, 2.41 -> 1.70: cloudy keeps at most 0.79 of the clear sky's sun-to-shadow ratio
    for key in ("sidewalk_shadow", "facade_shadow"):
        assert weather_stats[cloudy][key] < 0.85 * weather_stats[clear][key], key


@pytest.mark.parametrize(
    "dry, wet",
    [
        ("ClearNoon", "WetNoon"),
        ("CloudyNoon", "WetCloudyNoon"),
        ("ClearSunset", "WetSunset"),
        ("CloudySunset", "WetCloudySunset"),
    ],
)
def test_wet_road_is_specular(weather_stats, dry, wet):
    # the same asphalt texture under the same light: a dry road's p10..p90 spans 9-21 grey
    # levels, a wet one reflecting sky and facades 40-61 (smallest ratio 2.9, sunset)
    assert weather_stats[wet]["asphalt_spread"] > 2.5 * weather_stats[dry]["asphalt_spread"]


@pytest.mark.parametrize("time_of_day", ["Noon", "Sunset"])
def test_rain_lowers_contrast_the_harder_the_more(weather_stats, time_of_day):
    wet = weather_stats[f"Wet{time_of_day}"]["contrast"]
    mid = "MidRainyNoon" if time_of_day == "Noon" else "MidRainSunset"
    soft, hard = f"SoftRain{time_of_day}", f"HardRain{time_of_day}"
    c = {k: weather_stats[k]["contrast"] for k in (soft, mid, hard)}
    # measured (noon, sunset): wet road without rain 40.8, 40.5; soft 29.6, 27.4; mid 28.4,
    # 26.0; hard 23.1, 21.3 grey levels of luminance std
    assert c[hard] < c[mid] < c[soft] < 0.8 * wet, (wet, c)


def test_rain_is_deterministic_per_seed_frame_and_eye(renderer):
    pose = street_pose()
    a = renderer.render(pose, "HardRainNoon", seed=1, frame=10).rgb[0]
    b = renderer.render(pose, "HardRainNoon", seed=1, frame=10).rgb[0]
    c = renderer.render(pose, "HardRainNoon", seed=1, frame=11).rgb[0]
    d = renderer.render(pose, "HardRainNoon", seed=2, frame=10).rgb[0]
    e = renderer.render(pose, "HardRainNoon", seed=1, frame=10, eye=1).rgb[0]
    assert np.array_equal(a, b)
    for other in (c, d, e):
        assert (np.abs(a.astype(int) - other.astype(int)) > 20).mean() > 0.01
    # without rain or noise the image does not depend on the frame
    f0 = renderer.render(pose, CLEAN, seed=1, frame=10).rgb[0]
    f1 = renderer.render(pose, CLEAN, seed=1, frame=11).rgb[0]
    assert np.array_equal(f0, f1)


def test_hard_rain_is_hard_for_stereo_matching():
    rig = StereoRig(width=192, height=192)
    scene = synthetic_scene()
    wfv = world_from_vehicle(-22.0, -2.0, 0.04)
    orb = cv2.ORB_create(800)
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
    good = {}
    with Renderer(scene, rig.width, rig.height, rig.K) as r:
        for name in ("CloudyNoon", "HardRainNoon"):
            left, right = r.render_stereo(rig, wfv, name, seed=0, frame=0)
            kl, dl = orb.detectAndCompute(cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), None)
            kr, dr = orb.detectAndCompute(cv2.cvtColor(right, cv2.COLOR_RGB2GRAY), None)
            ms = matcher.match(dl, dr) if dl is not None and dr is not None else []
            good[name] = sum(
                1
                for m in ms
                if abs(kl[m.queryIdx].pt[1] - kr[m.trainIdx].pt[1]) < 1.0
                and 0 < kl[m.queryIdx].pt[0] - kr[m.trainIdx].pt[0] < 60
            )
    assert good["CloudyNoon"] > 50
    assert good["HardRainNoon"] < 0.6 * good["CloudyNoon"], good


def test_unknown_weather_names_the_valid_ones(renderer):
    with pytest.raises(UserError) as info:
        get_weather("Drizzle")
    message = str(info.value)
    assert "Drizzle" in message and all(name in message for name in WEATHERS)
    with pytest.raises(UserError):
        renderer.render(street_pose(), "Drizzle")


def test_stereo_rig_geometry():
    rig = StereoRig(width=512, height=512, hfov_deg=90.0, baseline=0.5)
    calib = rig.calib
    assert calib.fx == pytest.approx(256.0) and calib.cx == pytest.approx(255.5)
    assert calib.baseline == pytest.approx(0.5)
    wfv = world_from_vehicle(3.0, 4.0, 0.7)
    left, right = rig.world_from_left(wfv), rig.world_from_right(wfv)
    offset = invert(left) @ right
    np.testing.assert_allclose(offset[:3, 3], (0.5, 0.0, 0.0), atol=1e-12)
    # the right camera is to the right of the car's heading (vehicle -y)
    in_vehicle = invert(wfv) @ right[:, 3]
    assert in_vehicle[1] == pytest.approx(rig.vehicle_from_cam[1, 3] - 0.5)
    # the camera looks forward: its z axis is the vehicle x axis
    np.testing.assert_allclose((invert(wfv) @ left)[:3, 2], (1.0, 0.0, 0.0), atol=1e-12)


def test_empty_mesh_scene_renders(scene):
    bare = Scene("bare", scene.ground, Mesh.empty(), scene.curb_height)
    with Renderer(bare, 32, 32) as r:
        out = r.render(street_pose(), "SoftRainSunset", material=True)
    assert out.rgb.shape == (1, 32, 32, 3)
    assert Material.SKY in out.material and Material.ASPHALT in out.material


def test_flushed_camera_groups_keep_the_pixels(scene, renderer):
    """Cameras drawn in groups flushed to the rasteriser threads one by one (the default at
    this size: 4 per group) give the pixels of one flush at the end, in every tile."""
    poses = np.stack([street_pose(-28.0 + 5 * k, -2.0 + 0.4 * k, 0.04 * k) for k in range(9)])
    assert renderer.flush_pixels // (SIZE * SIZE) == 4
    grouped = renderer.render(poses, "WetSunset", seed=4, frame=2, depth=True, material=True)
    saved = renderer.flush_pixels
    renderer.flush_pixels = 0
    try:
        single = renderer.render(poses, "WetSunset", seed=4, frame=2, depth=True, material=True)
    finally:
        renderer.flush_pixels = saved
    assert np.array_equal(grouped.rgb, single.rgb)
    assert np.array_equal(grouped.depth, single.depth)
    assert np.array_equal(grouped.material, single.material)
    # every tile holds its own camera: neighbouring tiles differ
    assert all(np.abs(grouped.rgb[k].astype(int) - grouped.rgb[k + 1]).mean() > 2 for k in range(8))


def test_colour_does_not_depend_on_the_buffers_asked_for(renderer):
    """The material attachment is only written when asked for (other programs, another framebuffer):
    the colour must not change with it, in a rain weather (post pass) and a dry one."""
    poses = np.stack([street_pose(), street_pose(-12.0, 1.5, -0.08)])
    for weather in ("WetNoon", "MidRainyNoon"):
        plain = renderer.render(poses, weather, seed=5, frame=3)
        full = renderer.render(poses, weather, seed=5, frame=3, depth=True, material=True)
        assert plain.depth is None and plain.material is None
        assert np.array_equal(plain.rgb, full.rgb), weather
        assert (full.material[0] == Material.ASPHALT).mean() > 0.1
