"""eval.studies.data: the studies' data command at a tiny scale (short drives, small images).

One build serves the module: it is first killed inside a town's relocalization step, then
resumed; the tests read the finished folder.
"""

from __future__ import annotations

import fcntl
import json
import sys
from pathlib import Path

import pytest

from eval.studies import data as studies_data
from slamsteer.errors import UserError

pytestmark = pytest.mark.slow


def tiny(**kw) -> studies_data.DataConfig:
    cfg = studies_data.DataConfig.quick()
    return cfg.model_copy(update={"oracle_weathers": ["HardRainNoon"], **kw})


def _forbid(monkeypatch, *targets: str) -> None:
    """Make the named cores fail if called (proves a step did no work)."""
    import importlib

    for target in targets:
        module, name = target.rsplit(".", 1)

        def boom(*a, _t=target, **k):
            raise AssertionError(f"{_t} was called")

        monkeypatch.setattr(importlib.import_module(module), name, boom)


class Killed(BaseException):
    """Stands for the process being killed inside a step."""


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("studies_data")
    cfg = tiny()
    mp = pytest.MonkeyPatch()
    import slamsteer.mapping.build as build

    def killed(*a, **k):
        raise Killed

    mp.setattr(build, "relocalize_into_map", killed)
    seen: dict[str, dict[str, tuple[bool, bool]]] = {}
    _spy_images(mp, build, "build_map", out / "town1" / "runs", seen, "base")
    with pytest.raises(Killed):
        studies_data.run(cfg, out)
    mp.undo()
    before = json.loads((out / "manifest.json").read_text())
    resume_log: list[str] = []
    mp = pytest.MonkeyPatch()
    _forbid(
        mp,
        "slamsteer.sim.record.record",
        "slamsteer.sim.record.record_run",
        "slamsteer.mapping.build.build_map",
    )
    _spy_images(mp, build, "relocalize_into_map", out / "town1" / "runs", seen, "relocalize")
    import slamsteer.labels.dataset as dataset

    _spy_images(mp, dataset, "build_dataset", out / "town1" / "runs", seen, "labels")
    try:
        first = studies_data.run(cfg, out, log=resume_log.append)
    finally:
        mp.undo()
    return {
        "out": out,
        "cfg": cfg,
        "killed": before,
        "resume_log": resume_log,
        "first": first,
        "seen": seen,
    }


def _spy_images(mp, module, name: str, runs: Path, seen: dict, key: str) -> None:
    """Wrap ``module.name`` to note, when it is called, which runs under ``runs`` have their
    left (image_2) and right (image_3) images: ``seen[key][run] = (left, right)``."""
    real = getattr(module, name)

    def spy(*a, **k):
        seen[key] = {
            r.name: ((r / "image_2").is_dir(), (r / "image_3").is_dir())
            for r in sorted(runs.glob("run_*"))
        }
        return real(*a, **k)

    mp.setattr(module, name, spy)


def test_resume_after_a_killed_step(built):
    status = {s["name"]: s["status"] for s in built["killed"]["steps"]}
    assert status["oracle/discard-images"] == "done"
    assert status["town1/record/run_000"] == "done" and status["town1/map/base"] == "done"
    assert status["town1/discard-right/run_000"] == "done"
    assert status["town1/record/run_001"] == "done"
    assert status["town1/map/add-run_001"] == "pending"
    assert status["town1/labels"] == "pending"
    log = built["resume_log"]
    # record and build_map were forbidden: the resumed run started at the killed step
    assert all(line.endswith("cached") for line in log[:7]), log
    assert any(line.startswith("[8/") and "add-run_001: running" in line for line in log), log
    assert built["first"]["complete"] is True


def test_town_steps_go_run_by_run():
    """Record run k, map it, drop its right images, then the next run; labels at the end."""
    names = [s.name for s in studies_data.town_steps(tiny(), Path("/nonexistent"), "town1")]
    assert names == [
        "town1/record/run_000",
        "town1/map/base",
        "town1/discard-right/run_000",
        "town1/record/run_001",
        "town1/map/add-run_001",
        "town1/discard-right/run_001",
        "town1/map/metrics",
        "town1/labels",
        "town1/discard-images",
    ]
    kept = studies_data.town_steps(tiny(discard_images=False), Path("/nonexistent"), "town1")
    assert [s.name for s in kept] == [n for n in names if "discard" not in n]


def test_right_images_go_once_the_run_is_mapped_and_labels_read_left_only(built):
    """The base map is built before run_001 is recorded; while run_001 is relocalized only its
    own right images are on disk (run_000's went after the base map); the labels ran on
    left-only runs."""
    seen = built["seen"]
    assert seen["base"] == {"run_000": (True, True)}
    assert seen["relocalize"] == {"run_000": (True, False), "run_001": (True, True)}
    assert seen["labels"] == {"run_000": (True, False), "run_001": (True, False)}
    labels = next(s for s in built["first"]["steps"] if s["name"] == "town1/labels")
    assert labels["info"]["frames_labelled"] > 0
    metrics = json.loads((built["out"] / "town1" / "map" / "metrics.json").read_text())
    assert "run_001" in metrics["relocalized_runs"]  # evaluate_map opened the left-only run


def test_manifest_lists_every_output(built):
    out, m = built["out"], built["first"]
    assert m == json.loads((out / "manifest.json").read_text())
    names = [s["name"] for s in m["steps"]]
    assert names[0].startswith("oracle/record/") and names.index("oracle/labels-gt") < names.index(
        "town1/record/run_000"
    )
    for s in m["steps"]:
        assert s["status"] == "done" and s["seconds"] is not None and s["outputs"]
        for rel in s["outputs"]:
            assert (out / rel).exists(), rel
    for ds in m["datasets"].values():
        assert (out / ds / "labels.parquet").is_file()
        assert list((out / ds / "images").glob("*.npy"))
    labels = next(s for s in m["steps"] if s["name"] == "town1/labels")
    assert labels["info"]["frames_labelled"] > 0 and labels["info"]["dy_mae_m"] < 0.5
    # the 512x512 (here tiny) PNGs are gone; what identifies the run stays
    for run in (out / "town1" / "runs").glob("run_*"):
        assert not (run / "image_2").exists() and (run / "gt" / "poses.txt").is_file()
    assert m["total_bytes"] > 0


def test_second_run_does_no_work(built, monkeypatch):
    out = built["out"]
    before = (out / "manifest.json").read_text()
    _forbid(
        monkeypatch,
        "slamsteer.sim.record.record",
        "slamsteer.sim.record.record_run",
        "slamsteer.mapping.build.build_map",
        "slamsteer.mapping.build.relocalize_into_map",
        "slamsteer.labels.dataset.build_dataset",
        "slamsteer.labels.gt_dataset.build_gt_dataset",
        "slamsteer.analysis.evaluate_map",
    )
    log: list[str] = []
    m = studies_data.run(built["cfg"], out, log=log.append)
    assert all(line.endswith("cached") for line in log[:-1]), log
    assert (out / "manifest.json").read_text() == before
    assert m == built["first"]


def test_oracle_labels_resume_and_discarded_images_come_back(tmp_path, monkeypatch):
    """Killed in labels-gt: the recording is kept; a later change to the labels step re-records
    the discarded images (byte-identical) before labelling again."""
    cfg = tiny(towns=[])
    import slamsteer.labels.gt_dataset as gtd

    real = gtd.build_gt_dataset

    def killed(runs, out, *a, **k):
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "half-written").write_text("x")
        raise Killed

    monkeypatch.setattr(gtd, "build_gt_dataset", killed)
    with pytest.raises(Killed):
        studies_data.run(cfg, tmp_path)
    assert not (tmp_path / "oracle" / "ds").exists()
    monkeypatch.setattr(gtd, "build_gt_dataset", real)
    log: list[str] = []
    m = studies_data.run(cfg, tmp_path, log=log.append)
    assert log[0].endswith("cached") and "labels-gt: running" in log[1]
    assert m["complete"] and not (tmp_path / "oracle" / "ds" / "half-written").exists()
    run = tmp_path / "oracle" / "rec" / "06_HardRainNoon" / "run_000"
    assert not (run / "image_2").exists()
    labels_before = (tmp_path / "oracle" / "ds" / "labels.parquet").read_bytes()

    # the labels-gt step's record is stale (as after a config change): it must run again and
    # needs the discarded images, which come back from the recorder
    rec = tmp_path / "steps" / "oracle__labels-gt.json"
    rec.write_text(json.dumps({**json.loads(rec.read_text()), "hash": "stale"}))
    log = []
    seen: dict = {}  # labels-gt reads the left images only: the re-recorded right ones go at once
    _spy_images(monkeypatch, gtd, "build_gt_dataset", run.parent, seen, "labels")
    m = studies_data.run(cfg, tmp_path, log=log.append)
    assert seen["labels"] == {"run_000": (True, False)}
    assert [line.split(": ")[1].split(" ")[0] for line in log[:-1]] == [
        "cached",
        "running",
        "done",
        "running",
        "done",
    ], log
    assert (tmp_path / "oracle" / "ds" / "labels.parquet").read_bytes() == labels_before
    assert not (run / "image_2").exists() and m["complete"]


def test_a_second_process_is_refused(tmp_path):
    tmp_path.joinpath(".lock").touch()
    with open(tmp_path / ".lock") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        with pytest.raises(UserError, match="another"):
            studies_data.run(tiny(towns=[]), tmp_path)


def test_unknown_weather_is_one_line(tmp_path, capsys):
    assert studies_data.main(["--out", str(tmp_path), "--set", "oracle_weathers=[Foggy]"]) == 1
    assert "unknown weather Foggy" in capsys.readouterr().err


#: The config hashes that the first step order (eval/studies/data.py at a52c694, before the
#: per-run order) gave the town steps of ``tiny()``: a folder it made must keep them.
OLD_ORDER_HASHES = {
    "town1/record": "20ec8f78b0ed96ed",
    "town1/map/base": "f176cd2dc1e8810c",
    "town1/map/add-run_001": "53aad251654e66f9",
    "town1/map/metrics": "6a0f4d939fc87230",
    "town1/labels": "07f9d10b3d634ded",
    "town1/discard-images": "6282112248cf3bc0",
}


def _copy_oracle(built: dict, out: Path) -> None:
    """The built folder's finished oracle (its steps cached in ``out``): saves re-recording."""
    import shutil

    shutil.copytree(built["out"] / "oracle", out / "oracle", symlinks=True)
    (out / "steps").mkdir(parents=True)
    for rec in (built["out"] / "steps").glob("oracle__*.json"):
        shutil.copy(rec, out / "steps" / rec.name)


def _map_poses(out: Path) -> dict[str, bytes]:
    return {
        p.parent.name: p.read_bytes() for p in (out / "town1/map/runs").glob("*/poses_kitti.txt")
    }


def test_a_town_finished_in_the_old_order_resumes_with_nothing_redone(built, tmp_path):
    """A folder whose town was made by the old order (one record step of all runs, the images
    of both cameras kept until the labels, then discarded): the new code keeps that town's steps
    and hashes, redoes none of them, and only adds the (empty) right-image drops. Its labels and
    map are those of the per-run order to the byte."""
    cfg = tiny()
    _copy_oracle(built, tmp_path)
    mp = pytest.MonkeyPatch()  # the old code: its plan is the legacy one without the drops
    real_town_steps = studies_data.town_steps
    mp.setattr(studies_data, "legacy_town", lambda *a: True)
    mp.setattr(
        studies_data,
        "town_steps",
        lambda *a: [s for s in real_town_steps(*a) if "/discard-right/" not in s.name],
    )
    old_log: list[str] = []
    try:
        studies_data.run(cfg, tmp_path, log=old_log.append)
    finally:
        mp.undo()
    assert [ln.split("] ")[1] for ln in old_log if ln.endswith("cached")] == [
        "oracle/record/06_HardRainNoon: cached",
        "oracle/labels-gt: cached",
        "oracle/discard-images: cached",
    ]
    records = sorted(p.name for p in (tmp_path / "steps").glob("town1__*.json"))
    assert records == sorted(n.replace("/", "__") + ".json" for n in OLD_ORDER_HASHES)
    for name, h in OLD_ORDER_HASHES.items():  # what the old code wrote
        rec = json.loads((tmp_path / "steps" / (name.replace("/", "__") + ".json")).read_text())
        assert rec["hash"] == h, name

    mp = pytest.MonkeyPatch()
    _forbid(
        mp,
        "slamsteer.sim.record.record",
        "slamsteer.sim.record.record_run",
        "slamsteer.mapping.build.build_map",
        "slamsteer.mapping.build.relocalize_into_map",
        "slamsteer.labels.dataset.build_dataset",
        "slamsteer.analysis.evaluate_map",
    )
    log: list[str] = []
    try:
        m = studies_data.run(cfg, tmp_path, log=log.append)
    finally:
        mp.undo()
    ran = sorted({ln.split("] ")[1].split(":")[0] for ln in log if ": running" in ln})
    assert ran == ["town1/discard-right/run_000", "town1/discard-right/run_001"], log
    assert m["complete"]
    assert {s["name"]: s["hash"] for s in m["steps"] if s["name"] in OLD_ORDER_HASHES} == (
        OLD_ORDER_HASHES
    )
    same = "town1/ds/labels.parquet"
    assert (tmp_path / same).read_bytes() == (built["out"] / same).read_bytes()
    assert _map_poses(tmp_path) == _map_poses(built["out"]) and _map_poses(tmp_path)


def test_a_town_killed_mid_record_by_the_old_order_resumes_run_by_run(built, tmp_path):
    """The old order's record step (all runs in one recorder call) killed inside run_001: the
    new code keeps run_000 (skipped, not re-rendered), resumes run_001 at its last batch, and
    ends with the same labels as an uninterrupted per-run build."""
    from slamsteer.sim.record import record

    cfg = tiny()
    _copy_oracle(built, tmp_path)
    rc = studies_data.town_record_config(cfg, "town1")
    frames0 = json.loads((built["out"] / "town1/runs/run_000/meta.json").read_text())["frames"]
    with pytest.raises(KeyboardInterrupt):
        record(
            rc, tmp_path / "town1" / "runs", overwrite=True, progress=False, stop_after=frames0 + 9
        )
    assert studies_data._has_images(tmp_path / "town1/runs/run_000")
    assert not studies_data._complete(tmp_path / "town1/runs/run_001")
    assert not studies_data.legacy_town(tmp_path, "town1", rc)
    m = studies_data.run(cfg, tmp_path, log=lambda s: None)
    info = {s["name"]: s["info"] for s in m["steps"]}
    r0 = info["town1/record/run_000"]["runs"]["run_000"]
    r1 = info["town1/record/run_001"]["runs"]["run_001"]
    assert (r0["status"], r0["rendered_now"]) == ("skipped", 0)
    assert r1["status"] == "resumed" and 0 < r1["rendered_now"] < r1["frames"]
    assert m["complete"]
    same = "town1/ds/labels.parquet"
    assert (tmp_path / same).read_bytes() == (built["out"] / same).read_bytes()


@pytest.fixture(scope="module")
def left_only(tmp_path_factory) -> tuple[Path, object]:
    """A short recorded run, its right images then dropped: (run, its stereo sequence before)."""
    from slamsteer.io.sequence import open_sequence
    from slamsteer.sim.record import RecordConfig, record

    rc = RecordConfig(town="town1", runs=1, seconds=1.0, fps=5.0, size=64)
    run = record(rc, tmp_path_factory.mktemp("left_only") / "runs", progress=False)[0].path
    stereo = open_sequence(run)
    assert stereo.stereo and len(stereo[0].right)
    studies_data._discard([run], ("image_3",))
    return run, stereo


def test_a_stereo_stage_on_a_left_only_run_is_one_line(left_only, tmp_path, capsys, monkeypatch):
    """A run without image_3/ opens (left images, calibration, ground truth); reading a stereo
    pair (VO) is a one-line UserError naming the run, and ``slamsteer build-map`` exits 1 with
    that line."""
    from slamsteer.cli import main as cli_main
    from slamsteer.io.sequence import open_sequence

    run, stereo = left_only
    seq = open_sequence(run)
    assert not seq.stereo and len(seq) == len(stereo) and seq.right_paths == []
    assert seq.left_paths == stereo.left_paths
    assert (seq.left_gray(0) == stereo.left_gray(0)).all()
    assert (seq.gt_world_from_cam == stereo.gt_world_from_cam).all()
    with pytest.raises(UserError, match=f"{run}: left images only") as err:
        seq[0]
    assert "\n" not in str(err.value)
    assert not studies_data._has_images(run) and studies_data._has_images(run, ("image_2",))
    monkeypatch.setattr(
        sys, "argv", ["slamsteer", "build-map", str(run), "-o", str(tmp_path / "m")]
    )
    with pytest.raises(SystemExit) as code:
        cli_main()
    assert code.value.code == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and str(run) in lines[0] and "left images only" in lines[0], lines


def test_the_viewer_logs_a_left_only_run(left_only, tmp_path):
    from slamsteer.view import open_logger

    run, stereo = left_only
    rrd = tmp_path / "run.rrd"
    with open_logger(save=rrd) as logger:
        assert logger.log_path(run) == "run"
    import rerun as rr

    rows: dict[str, int] = {}
    for chunk in rr.chunk.RrdReader(rrd).stream():
        if not chunk.is_static and "frame" in chunk.timeline_names:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    base = f"/world/runs/{run.name}/cam"
    assert rows[f"{base}/left"] >= 1 and f"{base}/right" not in rows


def test_oracle_noise_injection_reaches_its_recordings_and_off_changes_nothing():
    """``oracle_noise_share`` goes into the oracle's RecordConfig (so into its steps' hashes:
    a changed share records again); 0 leaves the step configs as they were (no noise keys)."""
    out = Path("/nonexistent")
    off = studies_data.oracle_steps(tiny(), out)
    on = studies_data.oracle_steps(tiny(oracle_noise_share=0.2), out)
    rec_off = [s for s in off if "/record/" in s.name]
    rec_on = [s for s in on if "/record/" in s.name]
    assert rec_off and all(not any("noise" in k for k in s.config) for s in rec_off)
    assert all(s.config["noise_share"] == 0.2 for s in rec_on)
    assert [s.config for s in rec_off] != [s.config for s in rec_on]
    towns_off = studies_data.town_steps(tiny(), out, "town1")
    towns_on = studies_data.town_steps(tiny(oracle_noise_share=0.2), out, "town1")
    assert [s.config for s in towns_off] == [s.config for s in towns_on]  # the towns: no noise


def test_an_extra_oracle_town_adds_its_own_steps_and_leaves_the_others_unchanged(tmp_path):
    """``extra_oracle_towns``: town2's oracle steps (its town in every recording, its own
    folder) come after the towns, every other step keeps its name and hash, and the manifest's
    ``oracle_town2`` dataset is read as town2's oracle."""
    from eval.studies.common import StudyData

    assert studies_data.DataConfig().extra_oracle_towns == ["town2"]  # the full data: (f)'s
    base, more = tiny(), tiny(extra_oracle_towns=["town2"])
    h0 = studies_data.hashes(studies_data.plan(base, tmp_path))
    plan = studies_data.plan(more, tmp_path)
    h1 = studies_data.hashes(plan)
    added = [s for s in plan if s.name not in h0]
    assert {k: h1[k] for k in h0} == h0
    assert [s.name for s in added] == [
        "oracle_town2/record/06_HardRainNoon", "oracle_town2/labels-gt",
        "oracle_town2/discard-images",
    ]  # fmt: skip
    assert added[0].config["town"] == "town2" and added[0].outputs[0].startswith("oracle_town2/")
    assert plan[-len(added) :] == added  # after the towns
    (tmp_path / "oracle_town2" / "ds").mkdir(parents=True)
    (tmp_path / "oracle_town2" / "ds" / "labels.parquet").write_bytes(b"")
    m = studies_data.manifest(more, tmp_path, plan)
    assert m["datasets"]["oracle_town2"] == "oracle_town2/ds"
    (tmp_path / "manifest.json").write_text(json.dumps(m))
    data = StudyData.load(tmp_path)
    assert data.get("town2", "oracle") == tmp_path / "oracle_town2" / "ds"
    assert data.get("town1", "oracle") is None  # not written
    assert "oracle_town2" not in data.towns
