"""Fleet scale (slamsteer.fleet): the per-run stages as Ray tasks on a local 2-CPU cluster give
the same files as the local path; a task whose worker dies once is retried; a bad run is
reported and the others merged; an unreachable cluster and a run folder being written are
refused; dense fusion with the depth step as tasks is the serial mesh, byte for byte. Three
rendered town1 runs of 5 s at 10 fps, 256 px."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from slamsteer.errors import UserError
from slamsteer.fleet import (
    LocalExecutor,
    RayExecutor,
    build_map_fleet,
    densify_fleet,
    label_images_fleet,
    record_fleet,
    relocalize_fleet,
    tasks,
)
from slamsteer.io.lock import LOCK_NAME, run_lock
from slamsteer.labels.config import LabelConfig
from slamsteer.labels.dataset import build_dataset
from slamsteer.mapping.build import build_map, relocalize_into_map
from slamsteer.mapping.dense import DenseConfig, densify
from slamsteer.mapping.store import load_map
from slamsteer.sim.record import RecordConfig, record

#: map.json / report.json keys that hold wall-clock times (they differ between any two runs).
TIMING_KEYS = {
    "created",
    "timings_s",
    "timing_s",
    "seconds",
    "cpu_seconds",
    "fps",
    "stage_s",
    "wall_s",
    "wall_ms_per_frame",
    "track_ms_per_frame",
    "record_seconds",
    "record_fps",
}


def _strip(obj):
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in TIMING_KEYS}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def assert_same_files(a: Path, b: Path, json_names=("map.json",)) -> int:
    """Every file of folder ``a`` equals ``b``'s byte for byte, the JSON files ``json_names``
    except for their timing keys; returns the number of files compared."""
    fa = {str(p.relative_to(a)): p for p in a.rglob("*") if p.is_file()}
    fb = {str(p.relative_to(b)): p for p in b.rglob("*") if p.is_file()}
    assert set(fa) == set(fb), sorted(set(fa) ^ set(fb))
    for name, path in fa.items():
        if Path(name).name in json_names:
            assert _strip(json.loads(path.read_text())) == _strip(
                json.loads(fb[name].read_text())
            ), name
        else:
            assert path.read_bytes() == fb[name].read_bytes(), name
    return len(fa)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> list[Path]:
    cfg = RecordConfig(town="town1", runs=3, seconds=5.0, fps=10.0, size=256, seed=3)
    return [r.path for r in record(cfg, tmp_path_factory.mktemp("runs"), progress=False)]


@pytest.fixture(scope="module")
def executor():
    ex = RayExecutor("local:2")
    yield ex
    ex.close()


@pytest.fixture(scope="module")
def base(runs, tmp_path_factory) -> Path:
    """A map of run_000 alone (the fixed base map the other runs relocalize into)."""
    out = tmp_path_factory.mktemp("base") / "map"
    build_map(runs[:1], out, progress=False)
    return out


@pytest.fixture(scope="module")
def local_reloc(runs, base, tmp_path_factory) -> Path:
    """run_001 and run_002 relocalized into a copy of ``base`` by the local path."""
    out = tmp_path_factory.mktemp("local") / "map"
    shutil.copytree(base, out)
    relocalize_into_map(out, runs[1:], progress=False)
    return out


def test_ray_relocalize_writes_the_local_paths_files(runs, base, local_reloc, tmp_path, executor):
    out = tmp_path / "map"
    shutil.copytree(base, out)
    additions = relocalize_fleet(out, runs[1:], executor=executor)
    assert [a.relocalized for a in additions] == [True, True]
    assert assert_same_files(local_reloc, out) > 20
    assert not list(tmp_path.glob(".map.parts-*"))  # the staging parts are gone


def test_ray_build_map_writes_the_local_paths_files(runs, tmp_path, executor):
    build_map(runs, tmp_path / "local", progress=False)
    report = build_map_fleet(runs, tmp_path / "ray", executor=executor)
    manifest = json.loads((tmp_path / "ray" / "map.json").read_text())
    assert len(manifest["runs"]) == 3 and report.frames == 50
    assert report.map.runs == {}  # the driver's map: the manifest, no run's arrays
    assert report.map.reference_run == manifest["reference_run"]
    assert_same_files(tmp_path / "local", tmp_path / "ray")


def _runs_alive_at_once(monkeypatch) -> list[int]:
    """Patch :func:`slamsteer.mapping.store.read_run` to count the RunMaps it made that are
    still alive; the returned list gets the count after every call."""
    import weakref

    import slamsteer.mapping.store as store

    read_run, alive, counts = store.read_run, [0], []

    def counted(*args, **kwargs):
        run = read_run(*args, **kwargs)
        alive[0] += 1
        weakref.finalize(run, lambda: alive.__setitem__(0, alive[0] - 1))
        counts.append(alive[0])
        return run

    monkeypatch.setattr(store, "read_run", counted)
    return counts


def test_the_driver_holds_one_run_at_a_time_and_reads_a_graph_back_as_the_local_path(
    runs, local_reloc, tmp_path, monkeypatch
):
    """Into a map of 3 runs: one more run (a copy of run_000, so it is named
    ``<parent>-run_000``), by the local path and by the fleet path with the old graph.g2o read
    back in chunks of 5 lines; same files, and the driver's merge never held two runs."""
    from slamsteer.fleet import merge

    again = tmp_path / "again" / "run_000"
    shutil.copytree(runs[0], again)
    local, fleet = tmp_path / "local", tmp_path / "fleet"
    shutil.copytree(local_reloc, local)
    shutil.copytree(local_reloc, fleet)
    relocalize_into_map(local, [again], progress=False)
    tasks.base_index(fleet, _config(fleet).relocalize)  # the in-process task's index, cached
    counts = _runs_alive_at_once(monkeypatch)
    monkeypatch.setattr(merge, "G2O_CHUNK_LINES", 5)
    (addition,) = relocalize_fleet(fleet, [again])
    assert addition.relocalized and addition.name == "again-run_000"
    assert len(counts) == 4 and max(counts) == 1, counts  # 4 runs read, one at a time
    assert assert_same_files(local, fleet) == 4 * 8 + 11  # 8 files a run (keyframe images too)


def test_a_binary_colmap_model_is_the_local_one(runs, base, tmp_path):
    from slamsteer.mapping.config import MapConfig

    data = _config(base).model_dump()
    data["colmap_format"] = "binary"
    cfg = MapConfig.from_dict(data, source="test")
    local, fleet = tmp_path / "local", tmp_path / "fleet"
    shutil.copytree(base, local)
    shutil.copytree(base, fleet)
    relocalize_into_map(local, runs[1:2], cfg, progress=False)
    relocalize_fleet(fleet, runs[1:2], cfg)
    assert sorted(p.name for p in (fleet / "colmap").iterdir())[0] == "cameras.bin"
    assert_same_files(local, fleet)


def test_base_index_is_loaded_once_per_worker(runs, base, tmp_path, executor):
    calls = [
        (str(base), str(r), str(tmp_path / f"p{i}"), _config(base)) for i, r in enumerate(runs)
    ]
    outcomes = executor.map(tasks.relocalize_task, calls * 2, ["r"] * 6)
    assert all(o.ok for o in outcomes), [o.error for o in outcomes]
    pids = {o.value["pid"] for o in outcomes}
    loaded = [o.value["pid"] for o in outcomes if o.value["index_loaded"]]
    assert sorted(loaded) == sorted(pids), (loaded, pids)  # once per worker process, 6 tasks
    local = LocalExecutor().map(tasks.relocalize_task, calls[:2], ["a", "b"])
    assert [o.value["index_loaded"] for o in local] == [True, False]


def _config(map_dir: Path):
    from slamsteer.mapping.config import MapConfig

    return MapConfig.load(map_dir / "config.yaml")


def dies_on_first_try(markers: Path):
    """:func:`tasks.relocalize_task`, except that the first try of each run kills its worker
    process (``os._exit``); ``markers/<run>.died`` records the pid that died."""

    def task(map_dir: str, run: str, part: str, config) -> dict:
        marker = markers / f"{Path(run).name}.died"
        if not marker.exists():
            marker.write_text(str(os.getpid()))
            os._exit(1)
        return tasks.relocalize_task(map_dir, run, part, config)

    return task


def test_a_task_whose_worker_dies_is_retried_and_the_map_is_complete(
    runs, base, local_reloc, tmp_path, executor
):
    out = tmp_path / "map"
    shutil.copytree(base, out)
    markers = tmp_path / "markers"
    markers.mkdir()
    task = dies_on_first_try(markers)
    additions = relocalize_fleet(out, runs[1:], executor=executor, task=task)
    assert sorted(p.name for p in markers.iterdir()) == ["run_001.died", "run_002.died"]
    assert [a.relocalized for a in additions] == [True, True], [a.reason for a in additions]
    assert_same_files(local_reloc, out)


def test_a_bad_run_is_reported_and_the_others_merged(runs, base, tmp_path, executor):
    bad = tmp_path / "bad" / "run_009"  # another camera: fx 10 % larger
    shutil.copytree(runs[2], bad)
    lines = (bad / "calib.txt").read_text().splitlines()
    for k, line in enumerate(lines):
        key, values = line.split(":", 1)
        numbers = [float(v) for v in values.split()]
        numbers[0] *= 1.1
        lines[k] = f"{key}: " + " ".join(repr(v) for v in numbers)
    (bad / "calib.txt").write_text("\n".join(lines) + "\n")
    out = tmp_path / "map"
    shutil.copytree(base, out)
    additions = relocalize_fleet(out, [runs[1], bad], executor=executor)
    assert [a.relocalized for a in additions] == [True, False]
    assert "camera differs" in additions[1].reason
    m = load_map(out)
    assert list(m.runs) == ["run_000", "run_001"]
    status = m.stats["relocalized_runs"]["run_009"]
    assert status["relocalized"] is False and "camera differs" in status["reason"]


def test_a_run_folder_being_written_is_refused(runs, base, tmp_path):
    run = tmp_path / "run_007"
    shutil.copytree(runs[1], run)
    other = {"host": socket.gethostname(), "pid": os.getppid(), "what": "record run_007"}
    (run / LOCK_NAME).write_text(json.dumps(other))  # a live process holds it
    out = tmp_path / "map"
    shutil.copytree(base, out)
    (addition,) = relocalize_fleet(out, [run])
    assert not addition.relocalized and "being written by another task" in addition.reason
    with pytest.raises(UserError, match="being written by another task"):
        with run_lock(run, "second writer"):
            pass
    (run / LOCK_NAME).write_text(json.dumps({**other, "pid": 2**22 + 12345}))  # died: stale
    with run_lock(run, "takes over") as lock:
        assert json.loads(lock.read_text())["pid"] == os.getpid()
    assert not (run / LOCK_NAME).exists()


@pytest.mark.parametrize("command", ["relocalize", "labels", "densify"])
def test_an_unreachable_cluster_is_one_line_exit_1_and_nothing_written(
    base, runs, tmp_path, command
):
    out = tmp_path / "map"
    shutil.copytree(base, out)
    before = {str(p): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    args = {
        "relocalize": [str(out), str(runs[1])],
        "labels": [str(out), "-o", str(tmp_path / "ds")],
        "densify": [str(out)],
    }[command]
    cli = [sys.executable, "-c", "from slamsteer.cli import main; main()"]
    done = subprocess.run(
        [*cli, command, *args, "--ray", f"127.0.0.1:{port}"], capture_output=True, text=True
    )
    assert done.returncode == 1, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and "unreachable" in done.stderr
    assert {str(p): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map"]


def test_ray_label_images_are_the_local_ones(local_reloc, tmp_path, executor):
    cfg = LabelConfig(dx_m=2.0)
    build_dataset(local_reloc, tmp_path / "local", cfg, progress=False)
    build_dataset(
        local_reloc,
        tmp_path / "ray",
        cfg,
        progress=False,
        images_writer=label_images_fleet(executor),
    )
    n = assert_same_files(tmp_path / "local", tmp_path / "ray", json_names=("report.json",))
    assert n > 100 and len(list((tmp_path / "ray" / "images").glob("*.npy"))) == 3


def test_ray_recording_is_the_local_one(tmp_path, executor):
    cfg = RecordConfig(town="town1", runs=2, seconds=0.4, fps=10.0, size=64, batch=2, seed=5)
    record(cfg, tmp_path / "local", progress=False)
    done = record_fleet(cfg, tmp_path / "ray", executor)
    assert [d["status"] for d in done] == ["recorded", "recorded"]
    assert_same_files(tmp_path / "local", tmp_path / "ray", json_names=("meta.json",))
    assert not list((tmp_path / "ray").rglob(LOCK_NAME))
    again = record_fleet(cfg, tmp_path / "ray", executor)  # complete runs are skipped
    assert [d["status"] for d in again] == ["skipped", "skipped"]
    assert np.all([d["frames"] == 4 for d in again])


#: Dense fusion of the 256 px test runs at full size (as the replay tests densify).
DENSE = DenseConfig(scale=1.0)


def dense_files(map_dir: Path) -> dict:
    """The files of ``map_dir/dense`` (bytes), ``dense.json`` without its timings and path."""
    out = {}
    for p in sorted((map_dir / "dense").rglob("*")):
        if p.name == "dense.json":
            d = _strip(json.loads(p.read_text()))
            d.pop("mesh")
            out[p.name] = d
        elif p.is_file():
            out[str(p.relative_to(map_dir))] = p.read_bytes()
    return out


def test_dense_depth_as_ray_tasks_gives_the_serial_mesh_byte_for_byte(
    local_reloc, tmp_path, executor
):
    serial, fleet = tmp_path / "serial", tmp_path / "fleet"
    shutil.copytree(local_reloc, serial)
    shutil.copytree(local_reloc, fleet)
    a = densify(serial, DENSE)
    b = densify_fleet(fleet, DENSE, executor)
    assert a.triangles > 1000 and (a.vertices, a.triangles) == (b.vertices, b.triangles)
    files = dense_files(serial)
    assert set(files) == {
        "dense/config.yaml",
        "dense/mesh.ply",
        "dense/road.npz",
        "dense/ground.npz",
        "dense/far.npz",
        "dense.json",
    }
    assert files == dense_files(fleet)
    assert not list(tmp_path.glob(".fleet.parts-*"))  # the depth parts are removed
    # the CLI's --ray: the same files again (a local cluster of one CPU)
    cli = tmp_path / "cli"
    shutil.copytree(local_reloc, cli)
    (cli / "dense.yaml").write_text("scale: 1.0\n")
    done = subprocess.run(
        [sys.executable, "-c", "from slamsteer.cli import main; main()", "densify", str(cli)]
        + ["--config", str(cli / "dense.yaml"), "--ray", "local:1", "--quiet"],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    assert dense_files(cli) == files


def fails_for_run_001(map_dir: str, name: str, part: str, config) -> dict:
    if name == "run_001":
        raise ValueError("bad images")
    return tasks.dense_depth_task(map_dir, name, part, config)


def test_a_failed_depth_task_names_the_run_and_writes_nothing(local_reloc, tmp_path):
    out = tmp_path / "map"
    shutil.copytree(local_reloc, out)
    with pytest.raises(UserError, match="run_001: ValueError: bad images"):
        densify_fleet(out, DENSE, LocalExecutor(), task=fails_for_run_001)
    assert not (out / "dense").exists()
    assert not list(tmp_path.glob(".map.parts-*"))
