"""Run the studies of issue 13, every cell cached: ``python -m eval.studies.run --data DIR
--cache DIR [--quick] [--results DIR] [--k K,K,...] [--checkpoint NAME=PATH ...] [STUDY ...]``.

STUDY: ``a`` .. ``i`` or a module name (``a_weathers``, ...); none = all, in the order a, b, c
(with d), e, f, g, i, h (h reuses the cells of a and b). ``--quick``: 12 episodes per drive, 3
training epochs, 1 seed, fewer weathers, k values, camera positions, perturbations, throttles,
label errors and recovery starts (:class:`eval.studies.common.Settings`). Each computed cell
prints its wall time; the end prints the slowest cells and writes ``RESULTS/suite.json`` (the
settings, the per-study seconds, the slowest cells). ``--k 1,5,10``: only those k values in
(b), (c) and (e), so that the suite can be computed k by k (each study's JSON says which it
holds). ``--checkpoint vo_multi=best.pt`` drives an existing checkpoint as that town1 model
instead of training one (a lead's diagnosis model). ``--gan last.pt``: the weather translation
(``slamsteer train training/gan.yaml``) from which (a) trains and drives its robust model, the
student of ``training/student.yaml`` (its cell's key holds the GAN's bytes); ``--student-steps N``
its steps per epoch (default the config's: a longer schedule is another cell).

``--jobs N`` (default 1): N worker processes share the cache (cells are locked, see
:mod:`eval.studies.common`). Worker i starts its round of the studies at position i len/N of
the order and wraps round (two workers over the whole suite: one at (a), one at (f), which
then reaches (g), the suite's largest block of trainings, while the first is in (b)) and
sets a study aside while another worker computes a cell it needs, coming back to it later; each
worker's trainings use cores / N torch threads (a training on this network gains nothing from a
second thread: 239 against 240 samples/s, ``python -m eval.bench_train --profile``). When
every worker is done, one serial pass over the studies (every cell cached by then) writes the
results, so the JSON and figures are those of a one-process run.

Control rate: ``DriveConfig.control_hz`` (15 Hz, one control step every 2 recorded frames of
the 30 fps recording): the network sees a new image every 0.37 m at 5.5 m/s; halving the rate
halves the cost of a drive and doubles the delay between an error and its correction.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, replace
from multiprocessing import get_context
from pathlib import Path

from eval.studies import common
from slamsteer.errors import UserError

ORDER = (
    "a_weathers",
    "b_trajectories_camera",
    "c_perturbations",
    "e_speed",
    "f_town_transfer",
    "g_label_quality",
    "i_recovery",
    "h_offline_online",
)


def resolve(names: list[str]) -> list[str]:
    if not names:
        return list(ORDER)
    out = []
    for name in names:
        hits = [m for m in ORDER if m == name or m.split("_")[0] == name]
        if name == "d":
            hits = ["c_perturbations"]
        if not hits:
            raise UserError(f"unknown study {name!r}; one of a..i or {', '.join(ORDER)}")
        out += [h for h in hits if h not in out]
    return out


def work_queue(
    names: list[str], run_one: Callable[[str], None], poll_s: float = 30.0, start: int = 0
) -> list[str]:
    """Run every study of ``names`` once, beginning at index ``start`` and wrapping round; a
    study whose ``run_one`` raises :class:`common.CellBusy` goes to the back of the queue and
    is tried again (after ``poll_s`` once every study left was busy in a row). Returns the
    order the studies finished in."""
    pending = deque(names[start:] + names[:start])
    done, busy_in_a_row = [], 0
    while pending:
        name = pending.popleft()
        try:
            run_one(name)
        except common.CellBusy as busy:
            print(f"{name}: set aside, {busy} is being computed", file=sys.stderr, flush=True)
            pending.append(name)
            busy_in_a_row += 1
            if busy_in_a_row >= len(pending):
                time.sleep(poll_s)
                busy_in_a_row = 0
            continue
        done.append(name)
        busy_in_a_row = 0
    return done


def _worker(
    index: int,
    jobs: int,
    data: str,
    cache: str,
    names: list[str],
    results: str,
    settings: common.Settings,
    checkpoints: dict[str, Path],
    poll_s: float,
) -> list[dict]:
    """One of ``--jobs`` workers: its round of the studies (:func:`work_queue`) on a
    non-waiting cache; returns its cells' records (dicts of :class:`common.CellRecord`)."""
    ctx = common.Context(
        common.Cache(Path(cache), wait=False),
        common.StudyData.load(data),
        settings,
        Path(results),
        dict(checkpoints),
    )

    def run_one(name: str) -> None:
        importlib.import_module(f"eval.studies.{name}").run(ctx)

    work_queue(names, run_one, poll_s, start=index * len(names) // jobs)
    return [asdict(r) for r in ctx.cache.records]


def run(
    data: str | os.PathLike,
    cache: str | os.PathLike,
    studies: list[str] | None = None,
    quick: bool = False,
    results: str | os.PathLike = common.RESULTS,
    settings: common.Settings | None = None,
    checkpoints: dict[str, Path] | None = None,
    ks: list[int] | None = None,
    jobs: int = 1,
    poll_s: float = 30.0,
    gan: str | os.PathLike | None = None,
    student_steps: int | None = None,
) -> dict:
    """Run ``studies`` (module names, a..i; None: all); returns {study: result, "suite": the
    cache report}. ``checkpoints``: model name -> a checkpoint used instead of training it;
    ``ks``: only these k values in (b), (c), (e) (None: all of each study's); ``jobs``: worker
    processes (module docstring), ``poll_s`` how long a worker whose studies are all busy
    waits before trying again; ``gan``: the translation of (a)'s robust model."""
    settings = settings or common.Settings.make(quick, tuple(ks) if ks else None)
    if gan is not None:
        settings = replace(settings, gan=str(Path(gan).resolve()))
    if student_steps is not None:
        settings = replace(settings, student_steps=student_steps)
    names = resolve(list(studies or []))
    t0 = time.perf_counter()
    worker_records: list[common.CellRecord] = []
    if jobs > 1:
        if settings.threads is None:
            settings = replace(settings, threads=max(1, (os.cpu_count() or 1) // jobs))
        # spawn, not fork: torch and llvmpipe threads do not survive a fork
        with ProcessPoolExecutor(jobs, mp_context=get_context("spawn")) as pool:
            futures = [
                pool.submit(
                    _worker,
                    i,
                    jobs,
                    str(data),
                    str(cache),
                    names,
                    str(results),
                    settings,
                    dict(checkpoints or {}),
                    poll_s,
                )
                for i in range(jobs)
            ]
            for future in futures:
                worker_records += [common.CellRecord(**r) for r in future.result()]
    ctx = common.Context(
        common.Cache(Path(cache)),
        common.StudyData.load(data),
        settings,
        Path(results),
        dict(checkpoints or {}),
    )
    ctx.cache.records.extend(worker_records)  # the report counts a cell where it was computed
    out = {}
    for name in names:
        t1 = time.perf_counter()
        module = importlib.import_module(f"eval.studies.{name}")
        out[name] = module.run(ctx)
        print(f"{name}: {time.perf_counter() - t1:.1f} s", file=sys.stderr, flush=True)
    report = ctx.cache.report()
    report["wall_s"] = time.perf_counter() - t0
    report["settings"] = {
        "quick": settings.quick,
        "episodes": settings.episodes,
        "epochs": settings.epochs,
        "seeds": settings.seeds,
        "only_ks": None if settings.ks is None else list(settings.ks),
        "jobs": jobs,
        "gan": settings.gan,
        "student_steps": settings.student_steps,
    }
    report["control_hz"] = common.drive_config(settings).control_hz
    common.write_result("suite", report, Path(results))
    out["suite"] = report
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("studies", nargs="*", help="a..i or module names; none = all")
    parser.add_argument("--data", required=True, help="the data step's folder (manifest.json)")
    parser.add_argument("--cache", required=True, help="the cell cache folder")
    parser.add_argument("--results", default=str(common.RESULTS), help="JSON and figures")
    parser.add_argument("--quick", action="store_true", help="the <= 15 min version")
    parser.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        metavar="NAME=PATH",
        help="drive this checkpoint as model NAME (vo_multi, gt_labels, vo_k3, ...) of town1, "
        "seed 0, instead of training it",
    )
    parser.add_argument(
        "--gan",
        default=None,
        metavar="PATH",
        help="the weather translation's checkpoint (slamsteer train training/gan.yaml): (a) "
        "trains and drives the robust student from it",
    )
    parser.add_argument(
        "--student-steps",
        type=int,
        default=None,
        metavar="N",
        help="the robust student's steps per epoch (default: training/student.yaml's)",
    )
    parser.add_argument(
        "--k",
        default=None,
        metavar="K,K,...",
        help="only these k values in (b), (c), (e), comma-separated (the rest of each is left "
        "for a later run)",
    )
    parser.add_argument(
        "--jobs", type=int, default=1, help="worker processes sharing the cache (default 1)"
    )
    args = parser.parse_args(argv)
    try:
        given = {}
        for item in args.checkpoint:
            name, sep, path = item.partition("=")
            if not sep or not Path(path).is_file():
                raise UserError(f"--checkpoint {item!r}: expected NAME=PATH of a checkpoint file")
            given[name] = Path(path)
        ks = None
        if args.k is not None:
            try:
                ks = [int(k) for k in args.k.split(",")]
            except ValueError:
                ks = [0]
            if any(k < 1 for k in ks):
                raise UserError(f"--k {args.k!r}: expected k values 1, 2, ... separated by commas")
        if args.gan is not None and not Path(args.gan).is_file():
            raise UserError(f"--gan {args.gan}: no such checkpoint file")
        if args.student_steps is not None and args.student_steps < 1:
            raise UserError(f"--student-steps {args.student_steps}: expected 1 or more")
        if args.jobs < 1:
            raise UserError(f"--jobs {args.jobs}: expected 1 or more worker processes")
        out = run(
            args.data,
            args.cache,
            args.studies,
            args.quick,
            args.results,
            checkpoints=given,
            ks=ks,
            jobs=args.jobs,
            gan=args.gan,
            student_steps=args.student_steps,
        )
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    rep = out["suite"]
    print(
        f"{rep['cells']} cells ({rep['computed']} computed, {rep['cached']} cached) in "
        f"{rep['wall_s']:.0f} s; slowest:"
    )
    for c in rep["slowest"]:
        print(
            f"  {c['wall_s']:8.1f} s  {c['study']}: {c['cell']}{' (cached)' if c['cached'] else ''}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
