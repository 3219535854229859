"""The CPU runtime of every trainer: torch threads and the OpenMP wait policy.

libgomp's worker threads spin-wait at every op by default; on a machine busier than its cores
a spinning thread holds a core its partner waits for. Measured here (2 cores, load 14-21,
``python -m eval.bench_gan speed``): a 2-thread GAN step cost 6-8x the CPU and ran 8-11x
slower than with ``OMP_WAIT_POLICY=PASSIVE``, which computes the same weights bit for bit.
``import slamsteer`` therefore sets ``OMP_WAIT_POLICY=PASSIVE`` unless the environment says
otherwise or torch was imported first (libgomp reads it once, at torch's import).
"""

from __future__ import annotations

import os
import sys

import torch


def spin_warning(threads: int | None = None, load: float | None = None) -> str | None:
    """A one-line warning when ``threads`` (default: torch's) > 1 OpenMP threads would
    spin-wait on a machine whose 1-minute ``load`` (default: now) is at least its core count,
    unless ``OMP_WAIT_POLICY=PASSIVE`` is set (module docstring)."""
    threads = torch.get_num_threads() if threads is None else threads
    load = os.getloadavg()[0] if load is None else load
    cores = os.cpu_count() or 1
    if threads <= 1 or load < cores or os.environ.get("OMP_WAIT_POLICY", "").upper() == "PASSIVE":
        return None
    return (
        f"warning: load average {load:.1f} on {cores} cores and {threads} torch threads that "
        "spin-wait: start with OMP_WAIT_POLICY=PASSIVE (or --set threads=1), several times "
        "faster here"
    )


def set_threads(threads: int | None) -> None:
    """Use ``threads`` torch threads (None: torch's default) and print :func:`spin_warning`'s
    line to stderr when it applies."""
    if threads is not None:
        torch.set_num_threads(threads)
    warning = spin_warning()
    if warning:
        print(warning, file=sys.stderr)
