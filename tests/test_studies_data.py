"""eval.studies.data: the studies' data command at a tiny scale (short drives, small images).

One build serves the module: it is first killed inside a town's relocalization step, then
resumed; the tests read the finished folder.
"""

from __future__ import annotations

import fcntl
import json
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
    with pytest.raises(Killed):
        studies_data.run(cfg, out)
    mp.undo()
    before = json.loads((out / "manifest.json").read_text())
    resume_log: list[str] = []
    mp = pytest.MonkeyPatch()
    _forbid(mp, "slamsteer.sim.record.record", "slamsteer.mapping.build.build_map")
    try:
        first = studies_data.run(cfg, out, log=resume_log.append)
    finally:
        mp.undo()
    return {"out": out, "cfg": cfg, "killed": before, "resume_log": resume_log, "first": first}


def test_resume_after_a_killed_step(built):
    status = {s["name"]: s["status"] for s in built["killed"]["steps"]}
    assert status["oracle/discard-images"] == "done"
    assert status["town1/record"] == "done" and status["town1/map/base"] == "done"
    assert status["town1/map/add-run_001"] == "pending"
    assert status["town1/labels"] == "pending"
    log = built["resume_log"]
    # record and build_map were forbidden: the resumed run started at the killed step
    assert all(line.endswith("cached") for line in log[:5]), log
    assert any(line.startswith("[6/") and "add-run_001: running" in line for line in log), log
    assert built["first"]["complete"] is True


def test_manifest_lists_every_output(built):
    out, m = built["out"], built["first"]
    assert m == json.loads((out / "manifest.json").read_text())
    names = [s["name"] for s in m["steps"]]
    assert names[0].startswith("oracle/record/") and names.index("oracle/labels-gt") < names.index(
        "town1/record"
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
    m = studies_data.run(cfg, tmp_path, log=log.append)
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
