"""Benchmark of ``slamsteer view``: a map (by default /tmp/lap3/map, 3 laps of 1 km in town1 with
their landmarks) logged into an ``.rrd``. Target: under 30 s and under 200 MB.

It prints the seconds (the whole command as a user runs it: imports, reading the map, reading
and encoding the keyframe images, logging, the file written), the size, what was downsampled
(ViewConfig: images of every k-th keyframe at <= 256 px as JPEG, landmarks seen by those
keyframes, coloured from their images) and the load average before and after, since the
machine is shared.

    python -m eval.bench_view [MAP ...] [--out FILE.rrd] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="*", default=["/tmp/lap3/map"], metavar="PATH")
    parser.add_argument("--out", default=None, metavar="FILE.rrd")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    out = Path(args.out or Path(tempfile.mkdtemp(prefix="bench_view-")) / "view.rrd")
    cmd = [sys.executable, "-m", "slamsteer.cli", "view", *args.paths, "--save", str(out)]
    for item in args.set:
        cmd += ["--set", item]
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    seconds = time.perf_counter() - t0
    load_after = os.getloadavg()
    print(proc.stderr.rstrip())
    if proc.returncode != 0:
        sys.exit(proc.returncode)
    size_mb = out.stat().st_size / 1e6
    print(f"paths: {' '.join(args.paths)}")
    print(f"time: {seconds:.1f} s (target < 30 s)  size: {size_mb:.1f} MB (target < 200 MB)")
    print(
        "load average (1, 5, 15 min) before: "
        + ", ".join(f"{v:.2f}" for v in load_before)
        + "  after: "
        + ", ".join(f"{v:.2f}" for v in load_after)
        + f"  ({os.cpu_count()} CPUs)"
    )
    print(f"recording: {out}")


if __name__ == "__main__":
    main()
