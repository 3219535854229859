"""``slamsteer.io.atomic``: a reader sees the old file or the new one, never a part of either.

The kill test is the one that matters: a process that has written through ``atomic_open`` and
is SIGKILLed before the rename leaves the destination with its old bytes.
"""

from __future__ import annotations

import os
import signal
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from slamsteer.io.atomic import atomic_open, write_bytes, write_image, write_json, write_text

REPO = Path(__file__).resolve().parents[1]


def _others(folder: Path, keep: str) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name != keep)


def test_atomic_open_replaces_the_file_and_leaves_nothing_beside_it(tmp_path):
    dest = tmp_path / "sub" / "out.txt"  # the parent folder is made
    with atomic_open(dest) as f:
        f.write("first\n")
        assert not dest.exists()  # nothing at the destination before the block ends
    assert dest.read_text() == "first\n"
    with atomic_open(dest, "wb") as f:
        f.write(b"second")
        assert dest.read_text() == "first\n"  # the old content until the rename
    assert dest.read_bytes() == b"second"
    assert _others(dest.parent, "out.txt") == []
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(dest.stat().st_mode) == 0o666 & ~umask  # not mkstemp's 0600


def test_an_exception_in_the_block_keeps_the_old_file_and_removes_the_temp(tmp_path):
    dest = tmp_path / "out.json"
    dest.write_text("old")
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_open(dest) as f:
            f.write("half of the new")
            raise RuntimeError("boom")
    assert dest.read_text() == "old"
    assert _others(tmp_path, "out.json") == []
    with pytest.raises(KeyboardInterrupt):
        with atomic_open(dest) as f:
            f.write("x")
            raise KeyboardInterrupt
    assert dest.read_text() == "old" and _others(tmp_path, "out.json") == []


_WRITER = """
import sys, time
from slamsteer.io.atomic import atomic_open
with atomic_open(sys.argv[1], "w") as f:
    f.write("new content " * 1000)
    f.flush()
    print("written", flush=True)
    time.sleep(60)  # killed here: after the write, before fsync and rename
"""


def test_a_kill_between_write_and_rename_keeps_the_old_content(tmp_path):
    dest = tmp_path / "poses.txt"
    dest.write_text("old content\n")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(dest)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        line = proc.stdout.readline()
        assert line == "written\n", proc.stderr.read()
        # the new bytes are on disk, in a temp file beside the destination
        temps = _others(tmp_path, "poses.txt")
        assert len(temps) == 1 and (tmp_path / temps[0]).stat().st_size == 12 * 1000
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert dest.read_text() == "old content\n"
    # what a kill leaves is a hidden temp file that no reader takes for the destination
    for name in _others(tmp_path, "poses.txt"):
        assert name.startswith(".poses.txt.") and name.endswith(".tmp"), name


def test_the_write_helpers_go_through_atomic_open(tmp_path, monkeypatch):
    import slamsteer.io.atomic as atomic

    opened = []
    real = atomic.atomic_open

    def spy(path, mode="w"):
        opened.append((Path(path).name, mode))
        return real(path, mode)

    monkeypatch.setattr(atomic, "atomic_open", spy)
    write_text(tmp_path / "a.txt", "héllo")
    write_bytes(tmp_path / "b.bin", b"\x00\x01")
    write_json(tmp_path / "c.json", {"x": np.arange(3), "y": np.float32(0.5), "p": tmp_path})
    write_image(tmp_path / "d.png", np.full((4, 5, 3), (10, 20, 30), np.uint8))
    assert opened == [("a.txt", "w"), ("b.bin", "wb"), ("c.json", "w"),
                      ("d.png", "wb")]  # fmt: skip
    assert (tmp_path / "a.txt").read_text() == "héllo"
    assert (tmp_path / "b.bin").read_bytes() == b"\x00\x01"
    import json

    assert json.loads((tmp_path / "c.json").read_text()) == {
        "x": [0, 1, 2],
        "y": 0.5,
        "p": str(tmp_path),
    }
    import cv2

    bgr = cv2.imread(str(tmp_path / "d.png"))
    assert bgr.shape == (4, 5, 3) and tuple(bgr[0, 0]) == (30, 20, 10)  # written as RGB
    assert _others(tmp_path, "") == ["a.txt", "b.bin", "c.json", "d.png"]
