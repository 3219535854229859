"""``slamsteer drive``: outputs, the refusal of another evaluation's folder, bad input."""

from __future__ import annotations

import json
import sys

import pytest

from slamsteer.cli import main


def _run(args: list[str], capsys) -> tuple[int, str, str]:
    old = sys.argv
    sys.argv = ["slamsteer", *args]
    code = 0
    try:
        main()
    except SystemExit as exc:
        code = int(exc.code or 0)
    finally:
        sys.argv = old
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def test_drive_outputs_and_refusal(tmp_path, capsys):
    import pyarrow.parquet as pq

    out = tmp_path / "eval"
    args = ["drive", "zero", "--out", str(out), "--episodes", "3", "-q"]
    code, stdout, _ = _run(args, capsys)
    assert code == 0, stdout
    assert "in lane" in stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["controller"] == "zero" and summary["episodes"] == 3
    for key in ("in_lane", "other_lane_share", "off_road_share", "autonomy", "left_road"):
        m = summary["metrics"][key]
        assert m["low"] <= m["value"] <= m["high"]
    assert summary["steps_per_s"] > 0
    table = pq.read_table(out / "episodes.parquet").to_pydict()
    for col in ("episode", "time", "x", "y", "yaw", "speed", "steering_rad", "dy_m"):
        assert col in table
    for col in ("lateral_m", "lane_state", "command"):
        assert col in table
    assert set(table["episode"]) == {0, 1, 2}
    assert set(table["lane_state"]) <= {"in_lane", "other_lane", "off_road"}
    assert (out / "topdown.png").stat().st_size > 1000
    # the same evaluation again is fine; another one is refused unless --overwrite
    assert _run(args, capsys)[0] == 0
    other = ["drive", "pure-pursuit", "--out", str(out), "--episodes", "3", "-q"]
    code, _, err = _run(other, capsys)
    assert code == 1 and "holds another evaluation" in err and len(err.strip().splitlines()) == 1
    assert json.loads((out / "summary.json").read_text())["controller"] == "zero"
    code, _, _ = _run(other + ["--overwrite"], capsys)
    assert code == 0
    assert json.loads((out / "summary.json").read_text())["controller"] == "pure-pursuit"


@pytest.mark.parametrize(
    "extra, message",
    [
        (["nonesuch"], "no such checkpoint"),
        (["zero", "--town", "town9"], "unknown town"),
        (["zero", "--weather", "Sunny"], "unknown weather"),
        (["zero", "--start-offset", "1.3"], "off the road"),
        (["zero", "--throttle", "0.5", "--speed", "5"], "not both"),
        (["zero", "--video", "nonesuch"], "no such episode"),
    ],
)
def test_drive_bad_input_is_one_line(tmp_path, capsys, extra, message):
    code, _, err = _run(["drive", *extra, "--out", str(tmp_path / "x"), "-q"], capsys)
    assert code == 1
    assert message in err
    assert len(err.strip().splitlines()) == 1


def test_drive_video(tmp_path, capsys):
    import cv2

    out = tmp_path / "v"
    args = ["drive", "pure-pursuit", "--out", str(out), "--episodes", "1", "--video", "0", "-q"]
    assert _run(args, capsys)[0] == 0
    cap = cv2.VideoCapture(str(out / "episode_000.mp4"))
    frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    steps = json.loads((out / "summary.json").read_text())["per_episode"][0]["steps"]
    assert frames == steps


def test_demo_closed_loop_step_and_report(tmp_path):
    from slamsteer.cli.demo import _closed_loop_markdown, closed_loop_step

    rows = closed_loop_step(tmp_path / "drive", "town1", "CloudyNoon", episodes=3)
    assert set(rows) == {"pure-pursuit", "zero"}
    assert rows["pure-pursuit"]["in_lane"] == 1.0
    assert rows["zero"]["in_lane"] < rows["pure-pursuit"]["in_lane"]
    assert (tmp_path / rows["zero"]["topdown"]).is_file()
    text = "\n".join(_closed_loop_markdown({"closed_loop": rows}))
    assert "| pure-pursuit | 3 | 1.000" in text and "bounds only" in text
    # a second call reuses the evaluations (same summary files)
    stamp = (tmp_path / "drive" / "zero" / "summary.json").stat().st_mtime_ns
    closed_loop_step(tmp_path / "drive", "town1", "CloudyNoon", episodes=3)
    assert (tmp_path / "drive" / "zero" / "summary.json").stat().st_mtime_ns == stamp
