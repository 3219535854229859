"""The per-run tasks: files in, that run's part of the output written by the task itself, a
small dict back (see :mod:`slamsteer.fleet.executor`).

A dense *depth part* (:func:`dense_depth_task`): ``depth.npy``, ``colour.npy`` and ``side.npz``
of one run's keyframes (:func:`slamsteer.mapping.dense.write_depth_part`).

A relocalization *part* (one folder per run, written into a staging folder beside the map and
renamed into place when complete, so a retried task starts clean)::

    part.json     run path, layout, frames, relocalized, the multi-session report, seconds
    run/          the run's map files as :func:`slamsteer.mapping.store.write_run` writes them
                  (only when relocalized), poses ``map_from_cam`` in the map frame
    graph.txt     its multi-session GTSAM graph (``NonlinearFactorGraph.serialize``, exact
                  doubles), keys ``gtsam.symbol(key_char, frame)`` (only when relocalized)

The base map's index (the base run's keyframes, descriptors and vocabulary) is loaded once per
worker process and reused by every task that process runs (Ray reuses its workers), not once
per task.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np

from slamsteer.io.atomic import write_json, write_text
from slamsteer.io.lock import refuse_if_locked, run_lock

#: Loads of a base map's index by this process (the once-per-worker claim is tested on it).
INDEX_LOADS = 0
_INDEX_CACHE: dict[tuple, tuple] = {}


def base_index(map_dir: str | os.PathLike, reloc_config) -> tuple:
    """``(calib, MapIndex)`` of the map's base run, cached in this process: loaded again only
    when ``map.json`` changed or for another map or RelocalizeConfig (one entry is kept)."""
    global INDEX_LOADS
    from slamsteer.mapping.map_index import map_index_from_map
    from slamsteer.mapping.store import load_map

    map_dir = Path(map_dir).resolve()
    stat = (map_dir / "map.json").stat()
    key = (str(map_dir), stat.st_mtime_ns, stat.st_size, reloc_config.model_dump_json())
    if key not in _INDEX_CACHE:
        _INDEX_CACHE.clear()
        base = load_map(map_dir, runs=[]).base_run
        m = load_map(map_dir, runs=[base])
        _INDEX_CACHE[key] = (m.calib, map_index_from_map(m, reloc_config, runs=[base]))
        INDEX_LOADS += 1
    return _INDEX_CACHE[key]


def _fresh(part: Path) -> Path:
    """An empty temp folder for ``part`` (what a killed earlier try left there is removed)."""
    tmp = part.with_name(part.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    return tmp


def _publish(tmp: Path, part: Path) -> None:
    shutil.rmtree(part, ignore_errors=True)
    os.replace(tmp, part)


def relocalize_task(map_dir: str, run: str, part: str, config) -> dict:
    """Relocalize run folder ``run`` into the map ``map_dir`` (read only: its base run's index
    and camera) and write the part folder ``part`` (module docstring). ``config``: the
    :class:`~slamsteer.mapping.config.MapConfig`. Raises (and is reported, not retried) on bad
    data: unreadable run, other camera, a run folder another task is writing."""
    from slamsteer.mapping.build import place_run

    t0 = time.perf_counter()
    refuse_if_locked(run)
    loads = INDEX_LOADS
    calib, index = base_index(map_dir, config.relocalize)
    placed = place_run(calib, run, config, index, progress=False)
    part_dir = Path(part)
    tmp = _fresh(part_dir)
    merged = placed.merged
    if merged.relocalized:
        from slamsteer.mapping.store import write_run

        write_run(tmp / "run", placed.run_map(Path(run).name))
        write_text(tmp / "graph.txt", merged.graph.serialize())
    info = {
        "path": str(Path(run).resolve()),
        "layout": placed.sequence.layout,
        "frames": len(placed.vo.frames),
        "relocalized": bool(merged.relocalized),
        "report": merged.report,
        "seconds": time.perf_counter() - t0,
        "pid": os.getpid(),
        "index_loaded": INDEX_LOADS > loads,  # False: this worker's cached index served it
    }
    write_json(tmp / "part.json", info)
    _publish(tmp, part_dir)
    return {k: info[k] for k in ("relocalized", "frames", "seconds", "pid", "index_loaded")}


def read_part(part: str | os.PathLike) -> dict:
    """``part.json`` of a relocalization part."""
    return json.loads((Path(part) / "part.json").read_text())


def read_part_graph(part: str | os.PathLike):
    """The multi-session graph a relocalization part holds (a gtsam.NonlinearFactorGraph)."""
    import gtsam

    graph = gtsam.NonlinearFactorGraph()
    graph.deserialize((Path(part) / "graph.txt").read_text())
    return graph


def map_base_task(run: str, out: str, config) -> dict:
    """VO, loop closure and pose graph of the base run ``run`` into a one-run map folder
    ``out`` (:func:`slamsteer.mapping.build.build_map`); its ``graph.g2o`` is written from the
    solved graph, so the driver copies its lines."""
    from slamsteer.mapping.build import build_map

    refuse_if_locked(run)
    report = build_map([run], out, config, progress=False)
    return {"frames": report.frames, "keyframes": report.keyframes, "pid": os.getpid()}


def label_images_task(name: str, run: str, frames: np.ndarray, out_dir: str, config) -> list[str]:
    """The 128x128 images of one run's labelled ``frames`` into ``out_dir/images/`` (see
    :func:`slamsteer.labels.dataset.write_images`); their paths relative to ``out_dir``."""
    from slamsteer.labels.dataset import write_images

    refuse_if_locked(run)
    return write_images(name, Path(run), np.asarray(frames), Path(out_dir), config, False)


def record_task(config, out: str, index: int) -> dict:
    """Record drive ``index`` of ``config`` into ``out`` (``run_NNN``, as ``slamsteer record``
    does it), holding the run folder's lock meanwhile."""
    from slamsteer.sim.record import RUN_PREFIX, record_run

    run_dir = Path(out) / f"{RUN_PREFIX}{index:03d}"
    with run_lock(run_dir, f"record {run_dir.name}"):
        r = record_run(config, Path(out), index, progress=False)
    return {
        "path": str(r.path),
        "status": r.status,
        "frames": r.frames,
        "rendered": r.rendered,
        "seconds": r.seconds,
        "bytes": r.bytes,
    }


def dense_depth_task(map_dir: str, name: str, part: str, config) -> dict:
    """The grid-free half of dense fusion (stereo depth, road fill, backdrop sums) of the map
    run ``name`` of ``map_dir`` (read only) into the part folder ``part``
    (:func:`slamsteer.mapping.dense.write_depth_part`); ``config``: the DenseConfig. The
    driver integrates the parts in map order (:func:`slamsteer.fleet.pipeline.densify_fleet`)."""
    from slamsteer.mapping.dense import map_ground_config, write_depth_part
    from slamsteer.mapping.store import load_map

    t0 = time.perf_counter()
    m = load_map(map_dir, runs=[name])
    run = m.runs[name]
    refuse_if_locked(run.path)
    part_dir = Path(part)
    tmp = _fresh(part_dir)
    counts = write_depth_part(run, m.calib, config, map_ground_config(Path(map_dir)), tmp)
    _publish(tmp, part_dir)
    return {**counts, "seconds": time.perf_counter() - t0, "pid": os.getpid()}
