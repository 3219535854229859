"""Dense geometry of a map (issue 15, slamsteer.mapping.dense): the depth helpers against exact
geometry, the mapping wall, densify on a small rendered map (tests/conftest.py ``dense_map``):
its mesh and report, resumable after an interruption, atomic."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from slamsteer.mapping.dense import (
    DenseConfig,
    densify,
    load_mesh,
    make_matcher,
    road_depth,
    stereo_depth,
)
from tests.conftest import REPLAY_DENSE

K = np.array([[128.0, 0.0, 127.5], [0.0, 128.0, 127.5], [0.0, 0.0, 1.0]])
DENSE = DenseConfig(**REPLAY_DENSE)


def test_road_depth_meets_the_plane_and_nothing_above_the_horizon():
    normal = np.array([0.0, -1.0, 0.0])  # a level road 1.5 m below the camera
    depth = road_depth(normal, 1.5, K, (256, 256), max_m=20.0)
    v = np.arange(256)
    expected = np.where(v > 127.5, 1.5 * 128.0 / np.maximum(v - 127.5, 1e-9), 0.0)
    expected[expected >= 20.0] = 0.0
    np.testing.assert_allclose(depth[:, 100], expected, rtol=1e-5)
    assert not depth[:128].any()  # above the horizon: no road


def test_stereo_depth_of_a_shifted_texture():
    rng = np.random.default_rng(0)
    left = cv2.resize(rng.integers(0, 255, (64, 64), dtype=np.uint8), (256, 256))
    shift = 16
    right = np.zeros_like(left)
    right[:, :-shift] = left[:, shift:]  # a fronto-parallel plane at fx * b / 16
    cfg = DenseConfig()
    depth = stereo_depth(left, right, 128.0, 0.5, make_matcher(cfg), cfg)
    inner = depth[20:-20, 80:-20]
    assert np.median(inner) == pytest.approx(128.0 * 0.5 / shift, rel=0.01)
    assert np.mean(np.abs(inner - 4.0) < 0.1) > 0.9


def test_dense_keeps_the_mapping_wall():
    code = (
        "import sys, slamsteer.mapping.dense\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'rerun') "
        "or m.startswith('slamsteer.sim')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_densify_writes_a_mesh_with_its_report(dense_map):
    _, path, report = dense_map
    assert report.runs_done == ["run_000", "run_001"] and report.runs_resumed == []
    mesh = load_mesh(path)
    assert len(mesh.triangles) == report.triangles > 1000
    assert 0.0 <= mesh.colors.min() and mesh.colors.max() <= 1.0
    info = json.loads((path / "dense" / "dense.json").read_text())
    assert info["triangles"] == report.triangles and info["grid_bytes"] > 0
    # CPU seconds of every step beside the wall seconds (a shared machine's wall is waiting)
    steps = {"run_000", "run_001", "extract", "ground_texture", "ground_decimation", "far_views"}
    assert set(info["cpu_seconds"]) == steps and set(info["seconds"]) == steps
    assert all(v > 0 for v in info["cpu_seconds"].values())
    assert (path / "dense" / "config.yaml").is_file()
    # the road fill took part: the road is textureless in places
    assert 0.0 < report.road_fill_share < 1.0


def _sorted_rows(a: np.ndarray) -> np.ndarray:
    return a[np.lexsort(a.T[::-1])]


def test_densify_resumes_after_an_interruption_to_the_same_mesh(small_map, dense_map, tmp_path):
    _, out = small_map
    _, straight, _ = dense_map
    path = tmp_path / "map"
    shutil.copytree(out, path)
    first = densify(path, DENSE, stop_after=1, progress=True)  # the bars too (a crash once)
    assert first.runs_done == ["run_000"]
    dense = path / "dense"
    assert not (dense / "mesh.ply").exists()  # interrupted: no mesh, no temp files
    assert sorted(p.name for p in (dense / "state").iterdir()) == [
        "grid-1.npz",
        "identity.json",
        "side-1.npz",
    ]
    assert not list(dense.glob(".*"))
    second = densify(path, DENSE)
    assert second.runs_resumed == ["run_000"] and second.runs_done == ["run_001"]
    assert not (dense / "state").exists()  # finished: the resume state is gone
    a, b = load_mesh(path), load_mesh(straight)  # the same surface (the hash map's order
    assert len(a.triangles) == len(b.triangles)  # after a reload may differ)
    np.testing.assert_array_equal(_sorted_rows(a.positions), _sorted_rows(b.positions))
    np.testing.assert_array_equal(_sorted_rows(a.colors), _sorted_rows(b.colors))
    # another config starts over
    third = densify(path, DENSE.model_copy(update={"voxel_m": 0.25}), stop_after=1)
    assert third.runs_resumed == []


def test_build_map_dense_writes_what_build_map_then_densify_writes(small_map, dense_map, tmp_path):
    """``slamsteer build-map --dense`` = ``build-map`` then ``densify``: the same poses, the same
    mesh (sorted rows) and road planes as the ``dense_map`` fixture; ``--dense-config`` alone is
    refused in one line."""
    runs, out = small_map
    _, densified, _ = dense_map
    cfg = tmp_path / "dense.yaml"
    DENSE.save(cfg)
    path = tmp_path / "map"
    cmd = [sys.executable, "-m", "slamsteer.cli", "build-map", *map(str, runs), "--out", str(path)]
    done = subprocess.run([*cmd, "--dense", "--dense-config", str(cfg), "-q"], capture_output=True)
    assert done.returncode == 0, done.stderr.decode()
    assert b"wrote " in done.stdout and b"mesh.ply" in done.stdout
    for run in ("run_000", "run_001"):
        name = f"runs/{run}/poses_kitti.txt"
        assert (path / name).read_text() == (out / name).read_text()
    a, b = load_mesh(path), load_mesh(densified)
    assert len(a.triangles) == len(b.triangles)
    np.testing.assert_array_equal(_sorted_rows(a.positions), _sorted_rows(b.positions))
    np.testing.assert_array_equal(_sorted_rows(a.colors), _sorted_rows(b.colors))
    with np.load(path / "dense" / "road.npz") as x, np.load(densified / "dense" / "road.npz") as y:
        assert sorted(x.files) == sorted(y.files)
        for key in x.files:
            np.testing.assert_array_equal(x[key], y[key])
    assert (path / "dense" / "config.yaml").read_text() == cfg.read_text()
    bad = subprocess.run(
        [*cmd[:-1], str(tmp_path / "other"), "--dense-config", str(cfg)], capture_output=True
    )
    assert bad.returncode == 1 and b"--dense" in bad.stderr and b"Traceback" not in bad.stderr


def _town_from_map(m) -> np.ndarray:
    """4x4 rigid fit (Kabsch) of every run's map camera positions to its gt/poses.txt."""
    from slamsteer.io.recording import read_gt_poses

    src = np.concatenate([r.world_from_cam[:, :3, 3] for r in m.runs.values()])
    dst = np.concatenate(
        [read_gt_poses(r.path / "gt" / "poses.txt", r.frames)[:, :3, 3] for r in m.runs.values()]
    )
    mu_s, mu_d = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((dst - mu_d).T @ (src - mu_s))
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, mu_d - R @ mu_s
    return out


def test_the_ground_texture_keeps_the_lane_markings_the_mesh_colours_lose(dense_map):
    """dense/ground.npz (and far.npz) are written; on the town's painted markings (its ground
    raster, the map brought into the town frame by a rigid fit of the camera positions to
    gt/poses.txt) the texture is far brighter than on its asphalt, and by much more than the
    fused mesh's vertex colours there are (a texture misplaced by a marking's width, or smeared
    like the vertex colours, fails)."""
    from slamsteer.mapping.dense import load_far_views, load_ground_texture
    from slamsteer.mapping.store import load_map
    from slamsteer.replay.render import ground_weights
    from slamsteer.sim.scene import Material
    from slamsteer.sim.town import load_town

    _, path, report = dense_map
    tex = load_ground_texture(path)
    assert tex is not None and report.texture_texels == int((tex.rgba[..., 3] > 0).sum()) > 1000
    far = load_far_views(path)
    m = load_map(path)
    assert far is not None and len(far.images) == len(m.reference.keyframes)
    ground = load_town(json.loads((m.base.path / "meta.json").read_text())["town"]).scene().ground
    town_from_map = _town_from_map(m) @ np.linalg.inv(tex.tex_from_map)

    def material(p_tex):  # town material under TEX-frame points (P, 3)
        p = p_tex @ town_from_map[:3, :3].T + town_from_map[:3, 3]
        j = np.floor((p[:, 0] - ground.origin_xy[0]) / ground.resolution).astype(int)
        i = np.floor((p[:, 1] - ground.origin_xy[1]) / ground.resolution).astype(int)
        return ground.material[
            i.clip(0, len(ground.material) - 1), j.clip(0, ground.material.shape[1] - 1)
        ]

    ii, jj = np.nonzero(tex.rgba[..., 3] > 0)
    pts = np.stack([(jj + 0.5), (ii + 0.5), np.zeros_like(ii)], 1) * tex.resolution_m
    pts[:, 2] = tex.height[ii, jj]
    grey = tex.rgba[ii, jj, :3].mean(axis=1)
    mat = material(pts)
    tex_contrast = grey[mat == Material.MARKING].mean() - grey[mat == Material.ASPHALT].mean()
    mesh = load_mesh(path)
    on = ground_weights(mesh.positions, mesh.triangles, tex, tex.tex_from_map) > 0
    p = mesh.positions[on] @ tex.tex_from_map[:3, :3].T + tex.tex_from_map[:3, 3]
    vmat = material(p)
    vgrey = 255 * mesh.colors[on].mean(axis=1)
    mesh_contrast = vgrey[vmat == Material.MARKING].mean() - vgrey[vmat == Material.ASPHALT].mean()
    print(f"marking - asphalt grey: texture {tex_contrast:.1f}, vertex colours {mesh_contrast:.1f}")
    assert tex_contrast > 70.0  # measured 84.3
    assert tex_contrast > mesh_contrast + 15.0  # measured 57.5 for the vertex colours


def test_densify_ground_only_adds_the_texture_and_views_to_a_densified_map(dense_map, tmp_path):
    """``slamsteer densify MAP --ground-only`` on a map densified without them writes
    dense/ground.npz and far.npz (the same texture as densify's) and leaves the mesh alone."""
    from slamsteer.mapping.dense import load_ground_texture

    _, path, _ = dense_map
    copy = tmp_path / "map"
    shutil.copytree(path, copy)
    for name in ("ground.npz", "far.npz"):
        (copy / "dense" / name).unlink()
    mesh_before = (copy / "dense" / "mesh.ply").read_bytes()
    cfg = tmp_path / "dense.yaml"
    DENSE.save(cfg)
    cmd = [sys.executable, "-m", "slamsteer.cli", "densify", str(copy), "--ground-only"]
    done = subprocess.run([*cmd, "-c", str(cfg), "-q"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "ground.npz" in done.stdout and len(done.stdout.strip().splitlines()) == 1
    assert (copy / "dense" / "far.npz").is_file()
    assert (copy / "dense" / "mesh.ply").read_bytes() == mesh_before
    a, b = load_ground_texture(copy), load_ground_texture(path)
    np.testing.assert_array_equal(a.rgba, b.rgba)
    np.testing.assert_array_equal(a.ground_triangles, b.ground_triangles)
