"""Every ``slamsteer`` command through the entry point a user calls.

Each command runs in a subprocess of the installed ``slamsteer`` script (``slamsteer.cli:main``)
with this checkout on ``PYTHONPATH``: success on a tiny input, a user error as one line on
stderr with exit code 1 (never a traceback), and ``--help``. One tiny recording (2 runs of 3 s
at 10 fps, 128x128: 30 frames, 15 m each) is made by ``slamsteer record`` and reused: the demo
runs on it (killed once while it builds the map, then resumed), and build-map, relocalize,
labels and metrics run on its runs and map.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SLAMSTEER = Path(sys.executable).with_name("slamsteer")
COMMANDS = (
    "towns",
    "record",
    "contact-sheet",
    "build-map",
    "relocalize",
    "metrics",
    "labels",
    "demo",
)
TINY = ["--runs", "2", "--seconds", "3", "--size", "128", "--fps", "10"]


def _env() -> dict[str, str]:
    return dict(
        os.environ,
        PYTHONPATH=str(REPO),
        PYTHONUNBUFFERED="1",
        COLUMNS="200",
        TERM="dumb",
    )


def cmd(*args: str) -> list[str]:
    if SLAMSTEER.is_file():
        return [str(SLAMSTEER), *map(str, args)]
    # the package is not installed as a script: the same main() through the interpreter
    return [sys.executable, "-c", "import sys; from slamsteer.cli import main; main()", *args]


def run(*args, cwd: Path | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        cmd(*args),
        check=False,
        capture_output=True,
        text=True,
        cwd=cwd or REPO,
        env=_env(),
        timeout=timeout,
    )


def ok(proc: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr, proc.stderr
    return proc


def user_error(proc: subprocess.CompletedProcess, *needles: str) -> str:
    """The one line on stderr of a refused command (exit 1, no traceback)."""
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1, (proc.returncode, proc.stdout[-2000:], proc.stderr[-2000:])
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def tree_bytes(root: Path, skip: tuple[str, ...] = ()) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and not any(str(p.relative_to(root)).startswith(s) for s in skip)
    }


def read_labels(path: Path):
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pandas()


# ---------------------------------------------------------------------------------------------
# the tiny recording, and the demo on it (killed during the map, resumed, then run again)


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("cli") / "demo"
    t0 = time.perf_counter()
    rec = ok(run("record", "--out", out / "runs", *TINY))
    assert "run_000" in rec.stdout + rec.stderr
    seconds = {"record": time.perf_counter() - t0}

    # first demo: SIGKILLed as soon as it starts building the map
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        cmd("demo", "--out", out, *TINY, "-q"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env=_env(),
    )
    seen = []
    try:
        for line in proc.stdout:
            seen.append(line)
            if "build the shared map" in line:  # the stage rule, whatever its number
                proc.send_signal(signal.SIGKILL)
                break
    finally:
        proc.kill()
        proc.wait(timeout=60)
    killed = {
        "returncode": proc.returncode,
        "stdout": "".join(seen),
        "stderr": proc.stderr.read(),
        "map_json": (out / "map" / "map.json").is_file(),
        "dataset": (out / "dataset").exists(),
        "sheet": (out / "weathers.png").is_file(),
    }
    proc.stderr.close()
    proc.stdout.close()
    seconds["demo_killed"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    resumed = ok(run("demo", "--out", out, *TINY, "-q"))
    seconds["demo_resumed"] = time.perf_counter() - t0
    first = {
        "report": json.loads((out / "report.json").read_text()),
        "tree": tree_bytes(out, skip=("report.",)),
    }
    t0 = time.perf_counter()
    again = ok(run("demo", "--out", out, *TINY, "-q"))
    seconds["demo_again"] = time.perf_counter() - t0
    return {
        "out": out,
        "killed": killed,
        "resumed": resumed,
        "again": again,
        "first": first,
        "seconds": seconds,
    }


def test_demo_killed_during_the_map_resumes_and_a_rerun_redoes_nothing(demo):
    out, killed = demo["out"], demo["killed"]
    assert killed["returncode"] == -signal.SIGKILL, killed
    assert " record 2 drives" in killed["stdout"] and " contact sheet " in killed["stdout"]
    assert killed["sheet"] and not killed["map_json"] and not killed["dataset"]

    report = demo["first"]["report"]
    # the resumed demo kept the runs the record command made (same settings) and the sheet
    assert [(r["name"], r["frames"], r["status"]) for r in report["runs"]] == [
        ("run_000", 30, "skipped"),
        ("run_001", 30, "skipped"),
    ]
    assert report["map"]["base_run"] == "run_000"
    assert report["map"]["relocalized"]["run_001"]["relocalized"] is True
    assert report["labels"]["frames_labelled"] > 0
    for name in ("map/map.json", "dataset/labels.parquet", "weathers.png", "config.yaml"):
        assert name in demo["first"]["tree"], name
    assert (out / "report.md").read_text().startswith("# slamsteer demo")
    # one rerun recording of the whole pipeline, and the report says what is in it
    assert "demo.rrd" in demo["first"]["tree"] and report["recording"]["megabytes"] > 0
    assert "## Recording: demo.rrd" in (out / "report.md").read_text()
    assert any(line.startswith("map map: 2 runs") for line in report["recording"]["contents"])

    # a third run finds every stage complete: no byte of any stage's output changes
    assert tree_bytes(out, skip=("report.",)) == demo["first"]["tree"]
    again = json.loads((out / "report.json").read_text())
    assert {k: v for k, v in again.items() if k != "timings_s"} == {
        k: v for k, v in report.items() if k != "timings_s"
    }
    # ... and does not redo the map or the labels (it loads them: a fraction of building them)
    for stage in ("build_map", "labels"):
        assert again["timings_s"][stage] < 0.5 * report["timings_s"][stage], (stage, again)
    print("demo seconds:", {k: round(v, 1) for k, v in demo["seconds"].items()})


def test_demo_refuses_an_unknown_weather_or_town_in_one_line_writing_nothing(tmp_path):
    user_error(
        run("demo", "--out", tmp_path / "d", "--weather", "Sunny", "-q"),
        "unknown weather 'Sunny'",
    )
    user_error(run("demo", "--out", tmp_path / "d", "--town", "nowhere", "-q"), "nowhere")
    assert not (tmp_path / "d").exists()


# ---------------------------------------------------------------------------------------------
# record, towns, contact-sheet


def test_record_made_kitti_style_runs(demo):
    from slamsteer.io.sequence import open_sequence

    for k in range(2):
        seq = open_sequence(demo["out"] / "runs" / f"run_00{k}")
        assert len(seq) == 30
        assert seq[0].left.shape == (128, 128, 3)
        assert seq.gt_world_from_cam.shape == (30, 4, 4)
    assert json.loads((demo["out"] / "runs" / "run_000" / "meta.json").read_text())["fps"] == 10


def test_towns_lists_both_towns():
    out = ok(run("towns")).stdout
    assert any(line.startswith("town1: route ") for line in out.splitlines()), out
    assert any(line.startswith("town2: route ") for line in out.splitlines()), out


def test_contact_sheet_writes_15_labelled_tiles(tmp_path):
    import cv2

    path = tmp_path / "sheet.png"
    proc = ok(run("contact-sheet", "--out", path, "--size", "32", "--cols", "5", "--s", "40"))
    assert "15 weathers at 32x32" in proc.stdout
    sheet = cv2.imread(str(path))
    h, w = sheet.shape[:2]
    assert w >= 5 * 32 and h >= 3 * 32, sheet.shape  # 3 rows of 5 tiles (and their labels)
    assert sheet.std() > 5


@pytest.mark.parametrize(
    "args, needles",
    [
        (["--out", "{tmp}/sheet.gif"], ["must be a .png or .jpg"]),
        (["--out", "{tmp}/s.png", "--town", "atlantis"], ["unknown town 'atlantis'"]),
        (["--out", "{tmp}/s.png", "--town", "{tmp}/none.yaml"], ["none.yaml"]),
    ],
)
def test_contact_sheet_user_errors(tmp_path, args, needles):
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    user_error(run("contact-sheet", "--size", "16", *args), *needles)
    assert not any(tmp_path.iterdir())


# ---------------------------------------------------------------------------------------------
# build-map, relocalize


@pytest.fixture(scope="module")
def cli_map(demo, tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("cli_map")
    runs = demo["out"] / "runs"
    built = ok(run("build-map", runs / "run_000", "-o", root / "map", "-q"))
    relocated = ok(run("relocalize", root / "map", runs / "run_001", "-q"))
    return {"root": root, "map": root / "map", "built": built, "relocated": relocated}


def test_build_map_then_relocalize_through_the_cli(cli_map, demo):
    from slamsteer.mapping.store import load_map

    assert "keyframes" in cli_map["built"].stdout and "loop closed" in cli_map["built"].stdout
    assert "reference run: " in cli_map["relocated"].stdout
    m = load_map(cli_map["map"])
    assert sorted(m.runs) == ["run_000", "run_001"]
    for run_name in ("run_000", "run_001"):
        poses = np.loadtxt(cli_map["map"] / "runs" / run_name / "poses_kitti.txt")
        assert poses.shape == (30, 12)
    # the CLI's map is the demo's map (the same library call on the same runs)
    for name in ("runs/run_000/poses_kitti.txt", "runs/run_001/poses_kitti.txt"):
        a = np.loadtxt(cli_map["map"] / name)
        b = np.loadtxt(demo["out"] / "map" / name)
        assert np.allclose(a, b, atol=1e-9), name


@pytest.fixture(scope="module")
def kitti4(tmp_path_factory, kitti_seq1) -> Path:
    """The first 4 frames of the shared KITTI excerpt (about 3 m of ground truth)."""
    root = tmp_path_factory.mktemp("kitti4") / "k4"
    for side in ("image_l", "image_r"):
        (root / side).mkdir(parents=True)
        for p in sorted((kitti_seq1 / side).iterdir())[:4]:
            shutil.copy(p, root / side / p.name)
    shutil.copy(kitti_seq1 / "calib.txt", root / "calib.txt")
    lines = (kitti_seq1 / "poses.txt").read_text().splitlines()[:4]
    (root / "poses.txt").write_text("\n".join(lines) + "\n")
    return root


# The crash of issue 19: t_rel is None on a path this short, and the table formatted it.
def test_build_map_on_4_kitti_frames_finishes_without_a_traceback(kitti4, tmp_path):
    proc = run("build-map", kitti4, "-o", tmp_path / "map", "-q")
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr[-1500:]
    assert np.loadtxt(tmp_path / "map" / "runs" / "k4" / "poses_kitti.txt").shape == (4, 12)
    assert "t_rel" in proc.stdout or "ATE" in proc.stdout


@pytest.mark.parametrize(
    "what, needles",
    [
        ("missing run", ["nope: not a folder"]),
        ("empty run folder", ["empty"]),
        ("bad config", ["bad.yaml"]),
    ],
)
def test_build_map_user_errors(tmp_path, what, needles):
    args = [tmp_path / "nope", "-o", tmp_path / "map"]
    if what == "empty run folder":
        (tmp_path / "empty").mkdir()
        args[0] = tmp_path / "empty"
    if what == "bad config":
        (tmp_path / "bad.yaml").write_text("no_such_key: 1\n")
        args = [REPO, "-o", tmp_path / "map", "-c", tmp_path / "bad.yaml"]
    user_error(run("build-map", *args, "-q"), *needles)
    assert not (tmp_path / "map").exists()


def test_relocalize_refuses_a_missing_map_a_folder_that_is_not_a_map_and_a_foreign_camera(
    cli_map, demo, kitti4, tmp_path
):
    runs = demo["out"] / "runs"
    user_error(run("relocalize", tmp_path / "nomap", runs / "run_001", "-q"), "nomap: not a folder")
    user_error(run("relocalize", runs, runs / "run_001", "-q"), "not a map (no map.json)")
    # a map of another camera rig (the KITTI excerpt's) refuses the simulator's run, and back
    copy = tmp_path / "map"
    shutil.copytree(cli_map["map"], copy)
    before = tree_bytes(copy)
    user_error(run("relocalize", copy, kitti4, "-q"), "camera differs from the map's")
    assert tree_bytes(copy) == before  # refused without touching the map
    user_error(run("relocalize", copy, tmp_path / "norun", "-q"), "norun")
    assert tree_bytes(copy) == before


# ---------------------------------------------------------------------------------------------
# labels: success, refusal, interrupted, --overwrite


def _same_labels(a, b) -> None:
    assert list(a.columns) == list(b.columns)
    assert len(a) == len(b) and len(a) > 0
    for col in a.columns:
        if a[col].dtype.kind == "f":
            assert np.array_equal(a[col].to_numpy(), b[col].to_numpy(), equal_nan=True), col
        else:
            assert a[col].tolist() == b[col].tolist(), col


def test_labels_writes_a_dataset_and_refuses_to_overwrite_it(demo, tmp_path):
    map_dir = demo["out"] / "map"
    out = tmp_path / "ds"
    proc = ok(run("labels", map_dir, "-o", out))
    assert "frames labelled (reference run run_" in proc.stdout
    _same_labels(
        read_labels(out / "labels.parquet"), read_labels(demo["out"] / "dataset" / "labels.parquet")
    )
    before = tree_bytes(out)
    user_error(run("labels", map_dir, "-o", out), "already holds a dataset", "--overwrite")
    assert tree_bytes(out) == before
    ok(run("labels", map_dir, "-o", out, "--overwrite", "--dx", "2.5"))
    relabelled = read_labels(out / "labels.parquet")
    assert np.allclose(relabelled["dx"], 2.5, atol=0.1)  # the new dataset, not the old one
    assert "dx_m: 2.5" in (out / "config.yaml").read_text()


@pytest.mark.parametrize(
    "args, needles",
    [
        (["{tmp}/nomap"], ["map.json: not found"]),
        (["{map}", "--reference", "run_999"], ["run_999"]),
        (["{map}", "--frame", "sideways"], ["key 'frame'", "'motion' or 'camera'"]),
        (["{map}", "--dx", "-1"], ["dx"]),
    ],
)
def test_labels_user_errors(demo, tmp_path, args, needles):
    args = [
        a.replace("{tmp}", str(tmp_path)).replace("{map}", str(demo["out"] / "map")) for a in args
    ]
    user_error(run("labels", *args, "-o", tmp_path / "ds"), *needles)
    assert not (tmp_path / "ds" / "labels.parquet").exists()


def test_labels_killed_midway_leaves_no_partial_dataset_and_overwrite_redoes_it(demo, tmp_path):
    map_dir, out = demo["out"] / "map", tmp_path / "ds"
    proc = subprocess.Popen(
        cmd("labels", map_dir, "-o", out),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=REPO,
        env=_env(),
    )
    try:
        deadline = time.monotonic() + 120
        while not (out / "images").exists() and proc.poll() is None:
            assert time.monotonic() < deadline
            time.sleep(0.002)
        proc.send_signal(signal.SIGKILL)  # the first output appeared: the images are under way
    finally:
        proc.kill()
        proc.communicate(timeout=60)
    # killed, not finished: after its images it still writes the parquet, report and plot
    assert proc.returncode == -signal.SIGKILL
    reference = read_labels(demo["out"] / "dataset" / "labels.parquet")
    if (out / "labels.parquet").exists():  # the kill came late: then the file is complete
        _same_labels(read_labels(out / "labels.parquet"), reference)
    for run_dir in (out / "images").iterdir():
        if not run_dir.name.startswith("."):  # a visible run's images are all there
            want = reference[reference["run"] == run_dir.name.removesuffix(".npy")]
            if run_dir.is_dir():
                assert len(list(run_dir.glob("*.png"))) == len(want), run_dir
    # the rerun names the way out, then --overwrite gives the dataset of an uninterrupted run
    user_error(run("labels", map_dir, "-o", out), "already holds a dataset", "--overwrite")
    ok(run("labels", map_dir, "-o", out, "--overwrite"))
    _same_labels(read_labels(out / "labels.parquet"), reference)
    assert sorted(p.name for p in (out / "images").iterdir()) == [
        "run_000",
        "run_000.npy",
        "run_001",
        "run_001.npy",
    ]  # no hidden temp folder of the killed run is left


# ---------------------------------------------------------------------------------------------
# metrics


def test_metrics_of_the_map_poses_against_the_ground_truth(demo, tmp_path):
    run_dir = demo["out"] / "runs" / "run_000"
    est = demo["out"] / "map" / "runs" / "run_000" / "poses_kitti.txt"
    proc = ok(run("metrics", run_dir / "gt" / "poses.txt", est, "--json", tmp_path / "m.json"))
    metrics = json.loads((tmp_path / "m.json").read_text())
    stored = json.loads((demo["out"] / "map" / "metrics.json").read_text())["loop_closed"]
    # the file holds 10 significant digits (%.9e): positions of ~100 m to ~1e-7 m, so the ATE
    # read back agrees to about 1e-7 relative, not to the last digit (2.3e-9 off measured)
    assert metrics["ate"]["rmse_m"] == pytest.approx(stored["ate"]["rmse_m"], rel=1e-6)
    assert "ATE" in proc.stdout
    same = ok(run("metrics", run_dir / "gt" / "poses.txt", run_dir / "gt" / "poses.txt",
                  "--json", tmp_path / "z.json"))  # fmt: skip
    assert json.loads((tmp_path / "z.json").read_text())["ate"]["rmse_m"] == pytest.approx(
        0.0, abs=1e-9
    )
    assert same.stdout


def test_metrics_user_errors(demo, tmp_path):
    gt = demo["out"] / "runs" / "run_000" / "gt" / "poses.txt"
    user_error(run("metrics", gt, tmp_path / "nofile"), "nofile: no such trajectory file")
    (tmp_path / "short.txt").write_text("\n".join(gt.read_text().splitlines()[:5]) + "\n")
    user_error(run("metrics", gt, tmp_path / "short.txt"), "short.txt")
    (tmp_path / "junk.txt").write_text("1 2 3\n4 5 6\n")
    user_error(run("metrics", gt, tmp_path / "junk.txt"), "junk.txt")


# ---------------------------------------------------------------------------------------------
# --help of every command, through main() in this process (fast) and one in a subprocess


def _help(monkeypatch, capsys, *args: str) -> str:
    from slamsteer.cli import main

    monkeypatch.setattr(sys, "argv", ["slamsteer", *args])
    monkeypatch.setenv("COLUMNS", "200")
    with pytest.raises(SystemExit) as exit_:
        main()
    assert exit_.value.code in (0, None)
    return capsys.readouterr().out


def test_top_level_help_lists_every_command(monkeypatch, capsys):
    out = _help(monkeypatch, capsys, "--help")
    for name in COMMANDS:
        assert f" {name} " in out, name
    proc = ok(run("--help"))
    assert "record" in proc.stdout and "demo" in proc.stdout


@pytest.mark.parametrize("name", COMMANDS)
def test_every_command_has_help(monkeypatch, capsys, name):
    out = _help(monkeypatch, capsys, name, "--help")
    # (in-process the usage names the interpreter's program before "slamsteer")
    assert "Usage: " in out and f"slamsteer {name} [OPTIONS]" in out and "--help" in out
    # the docstring's first line is the help's description
    from slamsteer.cli import app

    info = next(c for c in app.registered_commands if (c.name or c.callback.__name__) == name)
    first = (info.callback.__doc__ or "").strip().split()[:4]
    assert first and " ".join(first) in " ".join(out.split()), (name, first)
