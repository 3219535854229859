"""The studies of issue 13 (eval/studies): the cell cache, the quick suite end to end on tiny
data, the pooled interval, the label-error model of (g) and the perturbation hook.

The camera hook (a +5 deg yaw moves the image content right by fx tan 5 deg) is tested in
tests/test_drive.py::test_camera_changes_move_the_image_the_right_way; here only that the
studies' camera settings reach those DriveConfig fields."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from eval.studies import common
from eval.studies.g_label_quality import perturb_poses, perturbed_map, up_axis
from slamsteer.drive import DriveConfig, load_controller, make_episodes, run_episodes
from slamsteer.io.poses import read_kitti_poses
from tests.test_labels import line, to_map, write_map, write_run


def _tiny_map(root: Path) -> Path:
    """Three runs along a 90 m straight road (offsets 0.4 m left, 0, 0.3 m right) as a map of
    the labels stage (map poses = ground truth in the first camera's frame)."""
    arc = np.arange(0.0, 90.0, 0.5)
    runs, origin = {}, None
    for name, off in (("run_a", 0.4), ("run_b", 0.0), ("run_c", -0.3)):
        world = line(arc, off)
        origin = world[0] if origin is None else origin
        steer = np.zeros(len(arc))
        path = write_run(root / "rec" / name, world, steer, "CloudyNoon", size=(32, 32))
        runs[name] = (path, to_map(world, origin), ["tracked"] * len(arc))
    return write_map(root / "map", runs, "run_b")


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory) -> Path:
    """A study data folder (no manifest: map/ and ds/, read as town1's) from the tiny map."""
    from slamsteer.labels.config import LabelConfig
    from slamsteer.labels.dataset import build_dataset

    root = tmp_path_factory.mktemp("studydata")
    map_dir = _tiny_map(root)
    build_dataset(map_dir, root / "ds", LabelConfig(dx_m=2.0, report_dx_m=[2.0]), progress=False)
    return root


def tiny_settings() -> common.Settings:
    """The quick suite's lists with 2 short episodes per drive and 1 epoch."""
    return common.Settings(
        quick=True,
        episodes=2,
        grid_episodes=2,
        epochs=1,
        seeds=1,
        drive={"observation": "native128", "after_m": 4.0, "bootstrap": 200},
    )


def test_cache_second_run_does_no_work_and_gives_the_same_json(tmp_path):
    calls = []

    def work(folder: Path) -> dict:
        calls.append(folder)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "file.bin").write_bytes(b"x")
        return {"value": 0.1 + 0.2, "arr": [1, 2]}

    cache = common.Cache(tmp_path, quiet=True)
    a = cache.cell("s", {"k": 3}, work, config={"c": 1}, inputs={"labels": "abc"})
    b = common.Cache(tmp_path, quiet=True).cell("s", {"k": 3}, work, {"c": 1}, {"labels": "abc"})
    assert a == b and len(calls) == 1
    # another config, another input identity: another cell
    cache.cell("s", {"k": 3}, work, config={"c": 2}, inputs={"labels": "abc"})
    cache.cell("s", {"k": 3}, work, config={"c": 1}, inputs={"labels": "abd"})
    assert len(calls) == 3
    assert [r.cached for r in cache.records] == [False, False, False]
    assert cache.report()["computed"] == 3
    cache.cell("t", {"k": 3}, work, config={"c": 1}, inputs={"labels": "abc"})  # asked again
    cache.cell("t", {"k": 3}, work, config={"c": 1}, inputs={"labels": "abc"})
    rep = cache.report()
    assert len(calls) == 4 and rep["cells"] == 4 and rep["requests"] == 5


def test_pooled_interval_of_one_drive_is_the_drive_metrics_interval():
    from slamsteer.sim.town import load_town

    town = load_town("town1")
    config = DriveConfig(episodes=8, kinds=["corner"], after_m=6, bootstrap=300)
    eps = make_episodes(town, config)
    result = run_episodes(load_controller("zero"), eps, config, town)
    cell = common.summarise(result, config)
    pooled = common.pooled_in_lane([cell], bootstrap=300, seed=config.seed)
    agg = result.metrics["aggregate"]["in_lane"]
    assert pooled["low"] < pooled["high"]  # zero steering leaves the lane on some corners
    for k in ("value", "low", "high"):
        assert pooled[k] == pytest.approx(agg[k], abs=1e-12)
    need = common.episodes_for_halfwidth(cell, target=0.03)
    assert need["episodes"] > 8 and need["check_halfwidth"] == pytest.approx(0.03, abs=0.006)


def test_zero_perturbation_is_bit_identical_to_none():
    from slamsteer.sim.town import load_town

    town = load_town("town1")
    base = dict(episodes=3, kinds=["corner"], after_m=6, bootstrap=100)
    eps = make_episodes(town, DriveConfig(**base))
    logs = {}
    for name, extra in (
        ("none", {}),
        ("pct0", {"perturb_pct": 0.0, "perturb_deg": 30.0}),
        ("deg0", {"perturb_pct": 60.0, "perturb_deg": 0.0}),
        ("on", {"perturb_pct": 60.0}),
    ):
        res = run_episodes(load_controller("pure-pursuit"), eps, DriveConfig(**base, **extra), town)
        logs[name] = [r.log for r in res.results]
    for name in ("pct0", "deg0"):
        for a, b in zip(logs["none"], logs[name]):
            for col in ("x", "y", "yaw", "steering_rad"):
                assert np.array_equal(a[col], b[col], equal_nan=True), (name, col)
    assert not all(
        np.array_equal(a["steering_rad"], b["steering_rad"], equal_nan=True)
        for a, b in zip(logs["none"], logs["on"])
    )


def test_study_camera_settings_reach_the_drive_config():
    from eval.studies.b_trajectories_camera import camera_config

    s = common.Settings()
    assert camera_config(s, "yaw", 5.0).camera_yaw_deg == 5.0
    assert camera_config(s, "pitch", -5.0).camera_pitch_deg == -5.0
    assert camera_config(s, "y", 0.5).camera_y_m == 0.5
    assert camera_config(s, "none", 0.0) == common.drive_config(s)


def test_the_k_filter_leaves_out_the_other_k_values_and_run_refuses_bad_ones(capsys):
    from types import SimpleNamespace

    from eval.studies import run as suite
    from eval.studies.b_trajectories_camera import ks

    def ctx(settings):
        return SimpleNamespace(settings=settings, max_k=lambda: 10)

    assert ks(ctx(common.Settings())) == list(range(1, 11))
    assert ks(ctx(common.Settings(ks=(10, 1, 5)))) == [1, 5, 10]  # the study's order
    assert ks(ctx(common.Settings.make(True, (10,)))) == [10]  # quick: 1 and the largest
    assert common.Settings(ks=(2, 12)).only_ks((2, 4, 6)) == [2]
    for bad in ("0", "1,x"):
        rc = suite.main(["--data", "nowhere", "--cache", "nowhere", "--k", bad, "b"])
        assert rc == 1 and "expected k values" in capsys.readouterr().err


def _count_cells(root: str, log: str, n: int) -> list[dict]:
    """Compute cells 0..n-1 of a shared cache; each computation appends a line to ``log``."""
    import os
    import time

    cache = common.Cache(Path(root), quiet=True)

    def work(folder: Path, i: int) -> dict:
        with open(log, "a") as out:
            out.write(f"{os.getpid()} {i}\n")
        time.sleep(0.3)  # long enough that the other process asks for the same cell meanwhile
        return {"i": i}

    return [cache.cell("s", {"i": i}, lambda f, i=i: work(f, i)) for i in range(n)]


def test_two_processes_on_one_cache_compute_each_cell_once(tmp_path):
    import multiprocessing

    log = tmp_path / "log.txt"
    with multiprocessing.get_context("fork").Pool(2) as pool:
        outs = pool.starmap(_count_cells, [(str(tmp_path / "c"), str(log), 3)] * 2)
    assert outs[0] == outs[1] == [{"i": 0}, {"i": 1}, {"i": 2}]
    lines = log.read_text().split("\n")[:-1]
    assert sorted(int(line.split()[1]) for line in lines) == [0, 1, 2]  # each cell once


def test_a_non_waiting_cache_sets_a_locked_cell_aside(tmp_path):
    import fcntl
    import os

    cache = common.Cache(tmp_path, quiet=True, wait=False)
    path, _ = cache.paths("s", {"i": 0}, cache.key("s", {"i": 0}))
    path.parent.mkdir(parents=True)
    fd = os.open(path.with_suffix(".lock"), os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)  # another worker computes the cell
    calls = []
    with pytest.raises(common.CellBusy, match="s/i=0"):
        cache.cell("s", {"i": 0}, lambda f: calls.append(1) or {"v": 1})
    assert calls == []
    os.close(fd)  # that worker died: its lock goes with it
    assert cache.cell("s", {"i": 0}, lambda f: calls.append(1) or {"v": 1}) == {"v": 1}
    assert calls == [1]


def test_work_queue_comes_back_to_a_busy_study_and_rotates_its_start(capsys):
    from eval.studies.run import work_queue

    busy = {"a": 2}
    ran = []

    def run_one(name):
        ran.append(name)
        if busy.get(name, 0) > 0:
            busy[name] -= 1
            raise common.CellBusy(f"{name}/cell")

    assert work_queue(["a", "b", "c"], run_one, poll_s=0.0) == ["b", "c", "a"]
    assert ran == ["a", "b", "c", "a", "a"]
    assert "a: set aside" in capsys.readouterr().err
    assert work_queue(["a", "b", "c"], lambda n: None, poll_s=0.0, start=2) == ["c", "a", "b"]


def test_the_report_counts_a_cell_where_a_worker_computed_it():
    cache = common.Cache(Path("unused"), quiet=True)
    cache.records += [  # worker 1 read the cell worker 2 computed; worker 2's record comes later
        common.CellRecord("a", "x", "key", 5.0, True),
        common.CellRecord("g", "x", "key", 5.0, False),
        common.CellRecord("g", "y", "key2", 1.0, True),
    ]
    rep = cache.report()
    assert (rep["cells"], rep["computed"], rep["computed_s"]) == (2, 1, 5.0)
    assert rep["by_study_s"] == {"g": 6.0}


def test_run_refuses_no_workers_a_missing_gan_and_no_student_steps(capsys, tmp_path):
    from eval.studies import run as suite

    base = ["--data", "nowhere", "--cache", "nowhere"]
    assert suite.main([*base, "--jobs", "0", "b"]) == 1
    assert "--jobs 0" in capsys.readouterr().err
    assert suite.main([*base, "--gan", str(tmp_path / "g.pt"), "a"]) == 1
    assert "g.pt: no such checkpoint file" in capsys.readouterr().err
    assert suite.main([*base, "--student-steps", "0", "a"]) == 1
    assert "--student-steps 0" in capsys.readouterr().err


def test_paired_change_compares_the_same_episodes_only():
    def cell(names, inl, cnt):
        return {"per_episode": {"name": names, "in_lane_steps": inl, "counted_steps": cnt}}

    base = cell(["a", "b", "c", "d"], [10, 10, 5, 0], [10, 10, 10, 10])  # 340-episode cell
    same = common.paired_change(base, base)
    assert (same["value"], same["low"], same["high"], same["episodes"]) == (0.0, 0.0, 0.0, 4)
    grid = cell(["a", "b"], [5, 10], [10, 10])  # a 68-episode prefix: a and b only
    ch = common.paired_change(grid, base)
    assert ch["episodes"] == 2 and ch["base"] == 1.0
    assert ch["value"] == pytest.approx(0.75 - 1.0)  # not against base's 0.625 on all four
    assert ch["low"] <= ch["value"] <= ch["high"] <= 0.0
    assert common.paired_change(cell(["x"], [1], [2]), base)["episodes"] == 0


def test_label_error_model(tmp_path):
    arc = np.arange(0.0, 400.0, 0.5)
    poses = to_map(line(arc), line(arc)[0])
    up = up_axis([poses])
    assert up @ poses[0, :3, 1] < -0.99  # up is the cameras' -y (pitched 0.04 rad)
    assert np.array_equal(perturb_poses(poses, up), poses)
    lateral = np.cross(up, poses[1, :3, 3] - poses[0, :3, 3])
    lateral /= np.linalg.norm(lateral)
    drifted = perturb_poses(poses, up, drift_pct=2.0, seed=1)
    e = (drifted[:, :3, 3] - poses[:, :3, 3]) @ lateral
    rate = np.abs(np.diff(e)) / 0.5
    assert rate.max() == pytest.approx(0.02, rel=1e-6)  # 2 % of the distance driven
    assert np.abs(e).max() <= 0.02 * 25.0 + 1e-9  # bounded by the triangle's amplitude
    assert np.ptp(e) > 0.9  # it does move: 1 m over a half period
    jittered = perturb_poses(poses, up, jitter_m=0.1, seed=2)
    d = jittered[:, :3, 3] - poses[:, :3, 3]
    assert np.std(d @ lateral) == pytest.approx(0.1, rel=0.1)
    assert np.abs(d @ up).max() < 1e-12  # horizontal only


def test_zero_label_error_gives_the_labels_of_the_map(tiny_data, tmp_path):
    import pyarrow.parquet as pq

    from slamsteer.labels.config import LabelConfig
    from slamsteer.labels.dataset import build_dataset

    copy = perturbed_map(tiny_data / "map", tmp_path / "copy")
    for run in ("run_a", "run_b", "run_c"):
        a = (tiny_data / "map" / "runs" / run / "poses_kitti.txt").read_bytes()
        assert (copy / "runs" / run / "poses_kitti.txt").read_bytes() == a
    cfg = LabelConfig.load(tiny_data / "ds" / "config.yaml")
    build_dataset(copy, tmp_path / "labels", cfg, images=False, progress=False)
    a = pq.read_table(tiny_data / "ds" / "labels.parquet").to_pydict()
    b = pq.read_table(tmp_path / "labels" / "labels.parquet").to_pydict()
    for col in ("run", "frame", "dx", "dy", "steering_rad", "command", "gt_dy"):
        assert a[col] == b[col], col
    drifted = perturbed_map(tiny_data / "map", tmp_path / "drift", drift_pct=5.0)
    p0 = read_kitti_poses(tiny_data / "map" / "runs" / "run_a" / "poses_kitti.txt")
    p1 = read_kitti_poses(drifted / "runs" / "run_a" / "poses_kitti.txt")
    assert np.abs(p1[:, :3, 3] - p0[:, :3, 3]).max() > 0.5


@pytest.fixture(scope="module")
def quick_suite(tiny_data, tmp_path_factory):
    """The quick suite run once on the tiny data: (results folder, cache folder, its report)."""
    from eval.studies import run as suite

    root = tmp_path_factory.mktemp("quick")
    results, cache = root / "results", root / "cache"
    return (
        results,
        cache,
        suite.run(tiny_data, cache, None, results=results, settings=tiny_settings()),
    )


@pytest.mark.slow
def test_quick_suite_end_to_end_and_cached(tiny_data, quick_suite):
    from eval.studies import run as suite

    results, cache, first = quick_suite
    for name in suite.ORDER:
        assert (results / f"{name}.json").is_file(), name
        doc = json.loads((results / f"{name}.json").read_text())
        if name == "f_town_transfer":
            assert "town2" in doc["skipped"]  # the tiny data has no town2
            continue
        assert "skipped" not in doc, (name, doc.get("skipped"))
        assert (results / f"{name}.png").is_file(), name
    assert (results / "d_perturbation_spread.json").is_file()
    a = json.loads((results / "a_weathers.json").read_text())
    assert set(a["models"]) == {"vo_multi", "vo_single", "gt_labels"}
    assert "oracle" in a["not_run"] and "vo_multi_robust" in a["not_run"]
    g = json.loads((results / "g_label_quality.json").read_text())
    clean, drift = g["rows"]
    assert drift["label_dy_mae_m"] > clean["label_dy_mae_m"]
    i = json.loads((results / "i_recovery.json").read_text())
    assert i["grid"]["pure-pursuit"]["0m,0deg"]["recovered_3s"] == 1.0
    h = json.loads((results / "h_offline_online.json").read_text())
    names = [p["model"] for p in h["pairs"]]  # vo_single is the k = 1 model: one row
    assert "vo_single = vo_k1" in names and "vo_k1" not in names
    assert len({p["checkpoint_sha256"] for p in h["pairs"]}) == len(names) == h["checkpoints"]
    assert all(p["rows"] > 0 and p["common_mae_dy_m"] >= 0 for p in h["pairs"])
    # vo_multi trains on every run, so its own validation set is the shared one: same MAE
    multi = next(p for p in h["pairs"] if p["model"].startswith("vo_multi"))
    assert multi["common_mae_dy_m_vs_labels"] == pytest.approx(multi["val_mae_dy_m"], rel=0.02)
    assert first["suite"]["computed"] > 0

    saved = {p.name: p.read_bytes() for p in results.glob("*.json") if p.name != "suite.json"}
    second = suite.run(tiny_data, cache, None, results=results, settings=tiny_settings())
    assert second["suite"]["computed"] == 0
    assert second["suite"]["cached"] == first["suite"]["cells"]
    for name, data in saved.items():
        assert (results / name).read_bytes() == data, name


def test_study_data_reads_the_data_steps_manifest(tiny_data, tmp_path):
    root = tmp_path / "data"
    root.mkdir()
    (root / "manifest.json").write_text(
        json.dumps(
            {
                "config": {"oracle_town": "town1"},
                "datasets": {"town1": str(tiny_data / "ds"), "town2": "town2/ds", "oracle": "o/ds"},
                "maps": {"town1": str(tiny_data / "map"), "town2": "town2/map"},
            }
        )
    )
    data = common.StudyData.load(root)
    assert data.get("town1", "labels") == tiny_data / "ds"
    assert data.get("town1", "map") == tiny_data / "map"
    # listed but not written yet: missing, so their studies skip
    assert data.towns["town2"]["labels"] == root / "town2" / "ds"
    assert data.get("town2", "labels") is None and data.get("town1", "oracle") is None
    assert data.runs("town1") == 3
    with pytest.raises(common.UserError):
        common.StudyData.load(tmp_path / "nothing")


def test_a_given_checkpoint_replaces_the_training_cell(tiny_data, tmp_path):
    from slamsteer.learn.trainer import train
    from tests.test_learn import small_config

    train(small_config(tiny_data / "ds", epochs=1), tmp_path / "t")
    best = tmp_path / "t" / "best.pt"
    ctx = common.Context(
        common.Cache(tmp_path / "cache", quiet=True),
        common.StudyData.load(tiny_data),
        tiny_settings(),
        tmp_path / "results",
        {"vo_multi": best},
    )
    cell = ctx.model("vo_multi", "a_weathers")
    assert cell["checkpoint"] == str(best.resolve()) and cell["given"]
    assert cell["checkpoint_sha256"] == common.file_sha256(best)
    assert not ctx.cache.records  # nothing trained


def test_split_by_road_pools_each_side_and_recorded_road_reads_the_runs(tmp_path):
    from tests.test_episodes_on_road import _run_with_path

    cell = {
        "per_episode": {
            "name": ["a", "b", "c"],
            "in_lane_steps": [10, 0, 5],
            "counted_steps": [10, 10, 10],
        }
    }
    split = common.split_by_road(cell, {"a", "c"})
    assert split["on"]["value"] == pytest.approx(15 / 20) and split["on"]["episodes"] == 2
    assert split["off"]["value"] == 0.0 and split["off"]["episodes"] == 1

    # a recorded drive along one town1 corner: that episode is on the recorded road, most not
    from slamsteer.sim.town import load_town

    every = make_episodes(load_town("town1"), DriveConfig(town="town1"))
    turn = next(e for e in every if e.kind == "corner")
    s = np.arange(turn.start_s - 5.0, turn.end_s + 5.0, 0.5)
    x, y, _ = turn.route.pose_at(s)
    _run_with_path(tmp_path / "runs" / "run_000", np.stack([x, y], axis=1))
    data = common.StudyData(tmp_path, {"town1": {}}, {"town1": tmp_path / "runs"})
    ctx = common.Context(common.Cache(tmp_path / "cache", quiet=True), data, tiny_settings())
    road = ctx.recorded_road("town1")
    assert turn.name in road and len(road) < len(every) // 4
    assert ctx.recorded_road("oracle") == frozenset()  # no such runs: nothing is on its road
    # the data step links the oracle's runs (oracle/runs/NN_W -> ../rec/NN_W/run_000)
    links = tmp_path / "oracle_runs"
    links.mkdir()
    (links / "02_CloudyNoon").symlink_to(tmp_path / "runs" / "run_000")
    linked = common.StudyData(tmp_path, {"town1": {}}, {"oracle": links})
    assert linked.recorded_runs("oracle") == [links / "02_CloudyNoon"]


def test_vo_multi_and_vo_single_are_the_vo_k_models_of_all_runs_and_of_one(tiny_data, tmp_path):
    """(a)'s vo_multi / vo_single reuse (b)'s vo_k cells of k = all runs / k = 1: the same
    runs in the same order train the same weights, bit for bit."""
    import torch

    from slamsteer.learn.trainer import train
    from tests.test_learn import small_config

    weights = {}
    for name, kw in {
        "multi": {"model": "vo_multi"},
        "k3": {"model": "vo_k", "k": 3},
        "single": {"model": "vo_single"},
        "k1": {"model": "vo_k", "k": 1},
        "k2": {"model": "vo_k", "k": 2},
    }.items():
        train(small_config(tiny_data / "ds", epochs=1, **kw), tmp_path / name)
        ckpt = torch.load(tmp_path / name / "last.pt", map_location="cpu", weights_only=False)
        weights[name] = ckpt["model"]

    def same(a, b):
        return all(torch.equal(weights[a][k], weights[b][k]) for k in weights[a])

    assert same("multi", "k3") and same("single", "k1")
    assert not same("k2", "k3")  # other runs: other weights (the comparison can fail)
    ctx = common.Context(
        common.Cache(tmp_path / "cache", quiet=True),
        common.StudyData.load(tiny_data),
        tiny_settings(),
    )
    assert ctx.same_as_vo_k("vo_multi") == 3 and ctx.same_as_vo_k("vo_single") == 1
    assert ctx.same_as_vo_k("gt_labels") is None and ctx.same_as_vo_k("oracle") is None


@pytest.mark.slow
def test_b_headline_cells_probe_and_road_split_are_cached(
    tiny_data, quick_suite, tmp_path, monkeypatch
):
    """On the quick suite's cache: (b)'s k cells and the references are found there (nothing
    trained or driven again), the probes are new cells, and a second run computes nothing."""
    from eval.studies import b_headline

    cache = quick_suite[1]

    monkeypatch.setattr(
        b_headline, "PROBE", {"step_m": 150.0, "offsets": [-0.5, 0.0, 0.5], "yaws_deg": [0.0, 5.0]}
    )

    def context():
        return common.Context(
            common.Cache(cache, quiet=True),
            common.StudyData.load(tiny_data),
            tiny_settings(),
            tmp_path / "results",
        )

    ctx = context()
    doc = b_headline.run(ctx, [3, 1])
    computed = {r.study for r in ctx.cache.records if not r.cached}
    assert computed == {"b_headline"}  # only the two probes: (b)'s cells were there
    assert sum(not r.cached for r in ctx.cache.records) == 2
    assert sorted(doc["k"]) == ["1", "3"]
    for r in doc["k"].values():
        on, off = r["by_road"]["on"], r["by_road"]["off"]
        assert on["episodes"] + off["episodes"] == r["episodes"] == 2
        assert r["lateral_gain"]["label_median"] == pytest.approx(-1.0, abs=0.05)
        assert r["probe_positions"] > 0
    assert set(doc["references"]) == {"zero", "pure-pursuit"}
    saved = (tmp_path / "results" / "b_headline.json").read_bytes()
    assert (tmp_path / "results" / "b_headline.png").is_file()
    again = context()
    b_headline.run(again, [3, 1])
    assert again.cache.records and all(r.cached for r in again.cache.records)
    assert (tmp_path / "results" / "b_headline.json").read_bytes() == saved


def test_a_trains_its_robust_student_once_from_the_gan_given(tiny_data, tmp_path):
    """With ``Settings.gan``, (a)'s models hold ``vo_multi_robust``: the student of the
    vo_multi teacher, SAP bit for bit the teacher's, cached (a second context trains nothing),
    its key holding the GAN's bytes; without a GAN it is listed as not run, with the reason."""
    import torch

    from eval.studies import a_weathers
    from slamsteer.learn import gan as G
    from slamsteer.learn.trainer import train
    from tests.test_gan import TINY, _line, _write_dataset
    from tests.test_learn import small_config

    train(small_config(tiny_data / "ds", epochs=1), tmp_path / "t")
    teacher = tmp_path / "t" / "best.pt"
    tgt, tgt_runs = _write_dataset(
        tmp_path / "tgt", {"rain": ("HardRainNoon", _line(90, y=50.0))}, seed=3
    )
    gan_cfg = G.GANConfig(
        source=str(tiny_data / "ds"),
        source_runs=str(tiny_data / "rec"),
        data=str(tgt),
        data_runs=str(tgt_runs),
        weathers=["HardRainNoon"],
        tile_m=5.0,
        epochs=1,
        steps_per_epoch=1,
        val_images=2,
        **TINY,
    )
    G.train_gan(gan_cfg, tmp_path / "g")
    gan = tmp_path / "g" / "last.pt"

    def context(settings: common.Settings) -> common.Context:
        return common.Context(
            common.Cache(tmp_path / "cache", quiet=True),
            common.StudyData.load(tiny_data),
            settings,
            tmp_path / "results",
            {"vo_multi": teacher},
        )

    ctx = context(tiny_settings())
    _, missing = a_weathers.models(ctx)
    assert "--gan" in missing[a_weathers.ROBUST]
    settings = tiny_settings()
    settings.gan, settings.student_steps, settings.threads = str(gan), 2, 1
    ctx = context(settings)
    trained, missing = a_weathers.models(ctx)
    cell = trained[a_weathers.ROBUST]
    assert a_weathers.ROBUST not in missing and np.isfinite(cell["val_feature_mse"])
    assert set(cell["val_by_weather"]) == {"CloudyNoon", "HardRainNoon"}
    t = torch.load(teacher, weights_only=False)["model"]
    s = torch.load(cell["checkpoint"], weights_only=False)["model"]
    sap = [k for k in t if k.startswith("sap.")]
    assert sap and all(torch.equal(t[k], s[k]) for k in sap)
    computed = [r.name for r in ctx.cache.records if not r.cached]
    assert computed == ["model=vo_multi_robust,town=town1,teacher=vo_multi"]
    again = context(settings)
    assert a_weathers.models(again)[0][a_weathers.ROBUST]["checkpoint"] == cell["checkpoint"]
    assert all(r.cached for r in again.cache.records)
    ckpt = torch.load(gan, weights_only=False)
    ckpt["note"] = "the same weights, other bytes"
    torch.save(ckpt, tmp_path / "g2.pt")
    settings.gan = str(tmp_path / "g2.pt")
    third = context(settings)  # another translation: another student cell, trained again
    assert a_weathers.models(third)[0][a_weathers.ROBUST]["checkpoint"] != cell["checkpoint"]
    assert [r.name for r in third.cache.records if not r.cached] == computed


def test_robustness_compares_the_same_episodes_with_its_own_source_and_the_teacher():
    from eval.studies.a_weathers import ROBUST, robustness, weather_drops

    def cell(inl):
        names = [f"e{i}" for i in range(len(inl))]
        return {"per_episode": {"name": names, "in_lane_steps": inl, "counted_steps": [10] * 4}}

    table = {
        ROBUST: {"CloudyNoon": cell([9, 9, 8, 8]), "HardRainNoon": cell([8, 9, 8, 8])},
        "vo_multi": {"CloudyNoon": cell([9, 9, 9, 9]), "HardRainNoon": cell([2, 3, 2, 1])},
    }
    r = robustness(table)
    rain = r["per_weather"]["HardRainNoon"]
    assert rain["vs_own_source"]["value"] == pytest.approx(-0.025)
    assert rain["vs_teacher"]["value"] == pytest.approx(0.825 - 0.2)
    assert r["weathers_within_0.05"] == 2 and r["weathers"] == 2
    assert robustness({"vo_multi": table["vo_multi"]}) == {}
    # every model's own weather drop, the same paired change: the teacher loses 0.9 - 0.2
    assert weather_drops(table["vo_multi"])["HardRainNoon"]["value"] == pytest.approx(-0.7)
    assert weather_drops({"HardRainNoon": table["vo_multi"]["HardRainNoon"]}) == {}
