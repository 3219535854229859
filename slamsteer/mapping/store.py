"""The map folder (DESIGN.md section 5): save and load, exactly and atomically.

Layout written by :func:`save_map`::

    map.json                  manifest: version, runs [{name, path, frames, keyframes, ...}],
                              base_run, reference_run, calibration (P_left, P_right, width,
                              height), created, slamsteer version, stats
    graph.g2o                 the joint pose graph that was solved, Gaussian factors only
                              (:class:`slamsteer.mapping.posegraph.MapGraph`)
    loops.json                accepted loop closures (keyframe ids, relative pose, inliers)
    reference.json            the reference run and the summed lateral distances behind it
    vocabulary.npz            the ORB words of the loop detector (words (K, 32) uint8)
    metrics.json              trajectory metrics against ground truth, when a run has it
    config.yaml               the resolved MapConfig
    colmap/                   pycolmap.Reconstruction: the camera, keyframes, landmarks
    runs/<run>/poses_kitti.txt, poses_tum.txt   every frame, map_from_cam (optimised)
    runs/<run>/poses_vo_kitti.txt               every frame, VO only (same frame)
    runs/<run>/status.csv     frame, status, inliers, keyframe
    runs/<run>/frames.npz     exact per-frame arrays (poses, keyframe links, status, images)
    runs/<run>/keyframes.npz  keyframes (concatenated features with offsets) and VO edges
    runs/<run>/landmarks.npz  landmarks_world (M, 3) map frame, descriptors (M, 32) uint8
    runs/<run>/keyframe_images.npz  each keyframe's grey left image (lossless PNG) and
                              place thumbnail, for relocalization's KLT fallback once the run's
                              images are gone (format: :mod:`slamsteer.mapping.flow`); written
                              while the run's images exist (or kept from the map saved before)

The map frame (DESIGN.md section 2) is the first left camera of the base run (the run whose VO
built the map), OpenCV axes (x right, y down, z forward), metres; every pose of a map is
``map_from_cam``, kept in arrays named ``world_from_cam`` where the world is the map frame. The
reference run (the centermost, for labels) is another role and may be another run.

The whole folder is written into a temp folder beside ``out`` and renamed into place, so an
interrupted build leaves either the old map or the new one, never a mix.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import os
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from slamsteer import __version__
from slamsteer.errors import UserError
from slamsteer.io.atomic import atomic_open, write_json, write_text
from slamsteer.io.calib import StereoCalib
from slamsteer.io.poses import write_kitti_poses, write_tum_poses
from slamsteer.vo.types import Keyframe, OdometryEdge, TrackStatus

if TYPE_CHECKING:  # posegraph imports gtsam; a map loads without it
    from slamsteer.mapping.posegraph import MapGraph

MAP_VERSION = 1
#: A run's stored keyframe images (as :data:`slamsteer.mapping.flow.KEYFRAME_IMAGES_FILE`).
KEYFRAME_IMAGES = "keyframe_images.npz"


@dataclass
class MapLoop:
    """An accepted loop closure between keyframe ``a`` of run ``run_a`` and ``b`` of ``run_b``:
    ``a_from_b`` (4x4), 6x6 covariance (rx, ry, rz, tx, ty, tz), PnP inliers/matches, appearance
    score and the whitened residual (sigmas) it kept after optimisation."""

    run_a: str
    a: int
    run_b: str
    b: int
    a_from_b: np.ndarray
    covariance: np.ndarray
    inliers: int = 0
    matches: int = 0
    score: float = 0.0
    residual_sigma: float = float("nan")

    def edge(self) -> OdometryEdge:
        return OdometryEdge(self.a, self.b, self.a_from_b, self.covariance, kind="loop")

    def as_dict(self) -> dict:
        return {
            "run_a": self.run_a,
            "a": self.a,
            "run_b": self.run_b,
            "b": self.b,
            "a_from_b": self.a_from_b.tolist(),
            "covariance": self.covariance.tolist(),
            "inliers": self.inliers,
            "matches": self.matches,
            "score": self.score,
            "residual_sigma": None if not np.isfinite(self.residual_sigma) else self.residual_sigma,
        }

    @staticmethod
    def from_dict(d: dict) -> MapLoop:
        res = d.get("residual_sigma")
        return MapLoop(
            d["run_a"],
            int(d["a"]),
            d["run_b"],
            int(d["b"]),
            np.array(d["a_from_b"], np.float64),
            np.array(d["covariance"], np.float64),
            int(d["inliers"]),
            int(d["matches"]),
            float(d["score"]),
            float("nan") if res is None else float(res),
        )


@dataclass
class RunMap:
    """One run inside a map. Poses are 4x4 ``world_from_cam`` of the left camera with the map
    frame as the world (``map_from_cam``, see the module docstring); per frame (N):
    ``timestamps`` s, ``world_from_cam`` (optimised), ``vo_world_from_cam`` (VO only),
    ``status`` (TrackStatus values), ``inliers``, ``frame_keyframe`` (keyframe id),
    ``kf_from_cam`` (N, 4, 4), ``image_names`` (left image path relative to ``path``).
    ``landmark_ids`` of the keyframes index ``landmarks_world`` (M, 3) / ``landmark_descriptors``
    (M, 32) of this run. ``keyframe_images``: the run's stored ``keyframe_images.npz`` in the
    map folder it was loaded from (None: not stored; :mod:`slamsteer.mapping.flow`)."""

    name: str
    path: Path
    timestamps: np.ndarray
    world_from_cam: np.ndarray
    vo_world_from_cam: np.ndarray
    status: np.ndarray
    inliers: np.ndarray
    frame_keyframe: np.ndarray
    kf_from_cam: np.ndarray
    image_names: list[str]
    keyframes: list[Keyframe]
    edges: list[OdometryEdge]
    landmarks_world: np.ndarray
    landmark_descriptors: np.ndarray
    layout: str = ""
    keyframe_images: Path | None = None

    @property
    def frames(self) -> int:
        return len(self.timestamps)


@dataclass(frozen=True)
class RelocalizedRunSummary:
    """``map.json``'s line about one run relocalized into the map (or refused): its folder,
    whether it was merged, its frames and how many were relocalized (``share`` of them), why it
    was refused (empty when merged), seconds it took and frames per second."""

    path: str
    relocalized: bool
    frames: int
    relocalized_frames: int
    share: float
    reason: str
    seconds: float
    fps: float


@dataclass(frozen=True)
class MapStats:
    """The typed view of the summary numbers in ``map.json``'s ``stats`` (written by
    :func:`slamsteer.mapping.build.build_map`): the base run's frames, keyframes, landmarks,
    loop candidates verified / accepted / kept, lost frames, and a
    :class:`RelocalizedRunSummary` per other run; None where a map does not say. ``stats`` also
    holds the graph errors, VO statistics and timings as the stages give them."""

    frames: int | None = None
    keyframes: int | None = None
    landmarks: int | None = None
    loop_candidates: int | None = None
    loops_accepted: int | None = None
    loops_kept: int | None = None
    lost_frames: int | None = None
    relocalized_runs: dict[str, RelocalizedRunSummary] = field(default_factory=dict)

    @staticmethod
    def from_stats(stats: dict) -> MapStats:
        counts = {k: stats.get(k) for k in MapStats.__dataclass_fields__ if k != "relocalized_runs"}
        runs = {
            name: RelocalizedRunSummary(**summary)
            for name, summary in stats.get("relocalized_runs", {}).items()
        }
        return MapStats(**counts, relocalized_runs=runs)

    def as_stats(self) -> dict:
        """The ``stats`` entries of these numbers (JSON-ready)."""
        import dataclasses

        return dataclasses.asdict(self)


@dataclass
class Map:
    """A map: calibration of the (single) rig, runs by name (insertion order = key order of the
    pose graph), the base run, the reference run, loops, the loop detector's vocabulary and
    summary numbers. ``base_run``: the run whose VO built the map; its first left camera is the
    map frame (empty: the first run). ``reference_run``: the centermost run, for labels; it may
    be another run. ``reference_choice`` (``reference.json``) records why the reference was
    chosen: the summed lateral distance of each run to the others, metres; with one run it is
    that run, sum 0. ``graph``: the joint pose graph that was solved, in the pose-only Gaussian
    form ``graph.g2o`` holds (:class:`slamsteer.mapping.posegraph.MapGraph`); None: rebuilt from
    the runs' edges and the loops when saved (:func:`map_graph`)."""

    calib: StereoCalib
    runs: dict[str, RunMap]
    reference_run: str
    base_run: str = ""
    loops: list[MapLoop] = field(default_factory=list)
    vocabulary_words: np.ndarray | None = None
    created: str = ""
    version: int = MAP_VERSION
    stats: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)
    reference_choice: dict = field(default_factory=dict)
    graph: MapGraph | None = None

    def __post_init__(self) -> None:
        if not self.base_run and self.runs:
            self.base_run = next(iter(self.runs))

    def run_index(self, name: str) -> int:
        """Position of a run (its key range in the pose graph)."""
        return list(self.runs).index(name)

    @property
    def reference(self) -> RunMap:
        """The reference run's :class:`RunMap`."""
        return self.runs[self.reference_run]

    @property
    def base(self) -> RunMap:
        """The base run's :class:`RunMap` (its first left camera is the map frame)."""
        return self.runs[self.base_run]


# ---------------------------------------------------------------------------------- save


def _savez(path: Path, **arrays: np.ndarray) -> None:
    with atomic_open(path, "wb") as handle:
        np.savez(handle, **arrays)


def _keyframe_arrays(keyframes: list[Keyframe], edges: list[OdometryEdge]) -> dict[str, np.ndarray]:
    counts = [len(kf.keypoints) for kf in keyframes]
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    def cat(name: str, shape: tuple, dtype) -> np.ndarray:
        parts = [
            np.asarray(getattr(kf, name), dtype=dtype).reshape((-1,) + shape) for kf in keyframes
        ]
        return np.concatenate(parts) if parts else np.zeros((0,) + shape, dtype)

    globals_ = [kf.global_descriptor for kf in keyframes]
    has_global = bool(keyframes) and all(g is not None for g in globals_)
    out = {
        "ids": np.array([kf.id for kf in keyframes], np.int64),
        "frame_index": np.array([kf.frame_index for kf in keyframes], np.int64),
        "timestamps": np.array([kf.timestamp for kf in keyframes], np.float64),
        "world_from_cam": np.array([kf.world_from_cam for kf in keyframes], np.float64).reshape(
            -1, 4, 4
        ),
        "offsets": offsets,
        "keypoints": cat("keypoints", (2,), np.float32),
        "descriptors": cat("descriptors", (32,), np.uint8),
        "points_cam": cat("points_cam", (3,), np.float64),
        "landmark_ids": cat("landmark_ids", (), np.int64),
        "edge_a": np.array([e.a for e in edges], np.int64),
        "edge_b": np.array([e.b for e in edges], np.int64),
        "edge_a_from_b": np.array([e.a_from_b for e in edges], np.float64).reshape(-1, 4, 4),
        "edge_covariance": np.array([e.covariance for e in edges], np.float64).reshape(-1, 6, 6),
        "edge_kind": np.array([e.kind for e in edges], dtype=str),
    }
    if has_global:
        out["global_descriptors"] = np.stack([np.asarray(g) for g in globals_])
    return out


def single_run_reference(m: Map) -> dict:
    """``reference.json`` of a map whose reference was not chosen by lateral distances: with one
    run it is that run (sum 0); with several the distances are unknown (null) and the choice is
    the one given."""
    return given_reference(m.reference_run, list(m.runs))


def given_reference(reference_run: str, names: Sequence[str]) -> dict:
    """:func:`single_run_reference` of a map whose runs are ``names``."""
    if len(names) == 1:
        return {
            "reference_run": reference_run,
            "summed_lateral_distance_m": {reference_run: 0.0},
            "method": "single run: it is the reference",
        }
    return {
        "reference_run": reference_run,
        "summed_lateral_distance_m": {name: None for name in names},
        "method": "given (not chosen by lateral distance)",
    }


def write_status_csv(path: Path, run: RunMap) -> None:
    """``frame,status,inliers,keyframe`` a line per frame, atomically."""
    lines = ["frame,status,inliers,keyframe\n"]
    lines += [
        f"{i},{s},{int(n)},{int(k)}\n"
        for i, (s, n, k) in enumerate(zip(run.status, run.inliers, run.frame_keyframe))
    ]
    write_text(path, "".join(lines))


def run_entry(run: RunMap) -> dict:
    """``map.json``'s line about one run of the map."""
    return {
        "name": run.name,
        "path": str(Path(run.path).resolve()),
        "layout": run.layout,
        "frames": run.frames,
        "keyframes": len(run.keyframes),
        "landmarks": len(run.landmarks_world),
    }


def manifest(m: Map, runs: Sequence[dict] | None = None) -> dict:
    """``map.json`` of map ``m``; ``runs``: the lines about its runs (:func:`run_entry`; those
    of ``m.runs`` when None)."""
    return {
        "version": m.version,
        "slamsteer": __version__,
        "created": m.created,
        "base_run": m.base_run,
        "reference_run": m.reference_run,
        "runs": [run_entry(r) for r in m.runs.values()] if runs is None else list(runs),
        "calibration": {
            "P_left": m.calib.P_left.tolist(),
            "P_right": m.calib.P_right.tolist(),
            "width": m.calib.width,
            "height": m.calib.height,
            "baseline_m": m.calib.baseline,
        },
        "loops": len(m.loops),
        "stats": m.stats,
    }


#: The files :func:`write_run` writes into a run's folder of a map.
RUN_FILES = (
    "poses_kitti.txt",
    "poses_tum.txt",
    "poses_vo_kitti.txt",
    "status.csv",
    "frames.npz",
    "keyframes.npz",
    "landmarks.npz",
)


def write_run(folder: Path, run: RunMap) -> None:
    """Write one run's files into ``folder`` (``runs/<run>/`` of a map)."""
    folder.mkdir(parents=True, exist_ok=True)
    write_kitti_poses(folder / "poses_kitti.txt", run.world_from_cam)
    write_tum_poses(folder / "poses_tum.txt", run.timestamps, run.world_from_cam)
    write_kitti_poses(folder / "poses_vo_kitti.txt", run.vo_world_from_cam)
    write_status_csv(folder / "status.csv", run)
    _savez(
        folder / "frames.npz",
        timestamps=np.asarray(run.timestamps, np.float64),
        world_from_cam=np.asarray(run.world_from_cam, np.float64),
        vo_world_from_cam=np.asarray(run.vo_world_from_cam, np.float64),
        status=np.asarray(run.status, dtype=str),
        inliers=np.asarray(run.inliers, np.int64),
        frame_keyframe=np.asarray(run.frame_keyframe, np.int64),
        kf_from_cam=np.asarray(run.kf_from_cam, np.float64),
        image_names=np.asarray(run.image_names, dtype=str),
    )
    _savez(folder / "keyframes.npz", **_keyframe_arrays(run.keyframes, run.edges))
    _savez(
        folder / "landmarks.npz",
        landmarks_world=np.asarray(run.landmarks_world, np.float64).reshape(-1, 3),
        descriptors=np.asarray(run.landmark_descriptors, np.uint8).reshape(-1, 32),
    )


def write_run_keyframe_images(folder: Path, run: RunMap, config=None) -> str:
    """``keyframe_images.npz`` of one run into ``folder`` (``runs/<run>/``): a copy of the one
    the run was loaded with when it holds every keyframe, else made from the run's left images
    when they all exist. Returns what was done: ``"kept"``, ``"written"`` or ``"no images"``."""
    from slamsteer.mapping.flow import StoredKeyframeImages, write_keyframe_images
    from slamsteer.mapping.map_index import run_keyframe_files

    frames = [kf.frame_index for kf in run.keyframes]
    if run.keyframe_images is not None and run.keyframe_images.is_file():
        stored = StoredKeyframeImages(run.keyframe_images)
        if all(stored.has(f) for f in frames):
            shutil.copyfile(run.keyframe_images, folder / KEYFRAME_IMAGES)
            return "kept"
    files = run_keyframe_files(run)
    if files is None:
        return "no images"
    from slamsteer.io.sequence import read_image

    reloc = getattr(config, "relocalize", None)
    by_frame = dict(zip(frames, files, strict=True))
    write_keyframe_images(
        folder / KEYFRAME_IMAGES,
        frames,
        lambda f: read_image(by_frame[f], color=False),
        thumb_px=reloc.place_thumb_px if reloc is not None else 32,
        thumb_sigma_px=reloc.place_thumb_sigma_px if reloc is not None else 2.0,
    )
    return "written"


def add_keyframe_images(map_dir: str | os.PathLike, config=None) -> dict[str, tuple[str, int]]:
    """Store ``runs/<run>/keyframe_images.npz`` (:func:`write_run_keyframe_images`) in an existing
    map folder for each run that lacks it, each file written atomically (the map's other files
    untouched). Returns, per run, what was done and the file's size in bytes (0: none)."""
    map_dir = Path(map_dir)
    m = load_map(map_dir)
    if config is None and (map_dir / "config.yaml").is_file():
        from slamsteer.mapping.config import MapConfig

        config = MapConfig.load(map_dir / "config.yaml")
    done = {}
    for name, run in m.runs.items():
        folder = map_dir / "runs" / name
        if run.keyframe_images is not None:
            done[name] = ("kept", run.keyframe_images.stat().st_size)
            continue
        what = write_run_keyframe_images(folder, run, config)
        path = folder / KEYFRAME_IMAGES
        done[name] = (what, path.stat().st_size if path.is_file() else 0)
    return done


def check_map_destination(out: str | os.PathLike) -> Path:
    """``out`` as a Path if a map may be written there (absent, empty, or an existing map);
    otherwise a UserError, so a build can refuse before its work rather than after."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / "map.json").is_file():
        raise UserError(
            f"{out}: folder exists and is not a map (no map.json); refusing to overwrite it"
        )
    return out


def save_map(
    m: Map,
    out: str | os.PathLike,
    config=None,
    colmap_format: str = "text",
) -> Path:
    """Write the map folder ``out`` (see the module docstring) via a temp folder and a rename.

    ``config`` (a StageConfig) is saved as ``config.yaml``; ``m.graph`` (the joint graph that was
    solved) as ``graph.g2o``, or, when None, the graph :func:`map_graph` builds from the runs'
    edges and the loops. An existing ``out`` that is not a map folder is refused rather than
    replaced.
    """
    from slamsteer.mapping.colmap_export import export_colmap
    from slamsteer.mapping.posegraph import MapGraph, write_map_g2o

    out = check_map_destination(out)
    if m.reference_run not in m.runs:
        raise ValueError(f"reference run {m.reference_run!r} is not among the runs {list(m.runs)}")
    if m.base_run not in m.runs:
        raise ValueError(f"base run {m.base_run!r} is not among the runs {list(m.runs)}")
    if not m.created:
        m.created = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    store_images = getattr(config, "keyframe_images", True)
    with map_folder(out) as tmp:
        for run in m.runs.values():
            write_run(tmp / "runs" / run.name, run)
            if store_images:
                write_run_keyframe_images(tmp / "runs" / run.name, run, config)
        write_map_extras(tmp, m, config, list(m.runs))
        graph = m.graph
        if graph is None:
            graph = MapGraph()
            graph.add_solved(*map_graph(m))
        write_map_g2o(graph, tmp / "graph.g2o")
        export_colmap(m, tmp / "colmap", fmt=colmap_format)
        write_json(tmp / "map.json", manifest(m))  # last: its presence marks a complete map
    return out


def write_map_extras(folder: Path, m: Map, config, names: Sequence[str]) -> None:
    """``loops.json``, ``reference.json`` (:func:`given_reference` of the run ``names`` when the
    map holds no choice), ``vocabulary.npz``, ``metrics.json`` and ``config.yaml`` (``config``,
    a StageConfig or None) of map ``m`` into ``folder``."""
    write_json(folder / "loops.json", [loop.as_dict() for loop in m.loops])
    write_json(
        folder / "reference.json", m.reference_choice or given_reference(m.reference_run, names)
    )
    if m.vocabulary_words is not None:
        _savez(folder / "vocabulary.npz", words=np.asarray(m.vocabulary_words, np.uint8))
    if m.metrics:
        write_json(folder / "metrics.json", m.metrics)
    if config is not None:
        config.save(folder / "config.yaml")


@contextlib.contextmanager
def map_folder(out: Path) -> Iterator[Path]:
    """A temp folder beside ``out`` to write a map folder into, renamed to ``out`` (an old
    ``out`` moved aside and removed) when the block ends without an exception, removed
    otherwise. Leftovers of killed writers are removed first."""
    out.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_temps(out)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-{os.getpid()}-", dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it private; the map is an ordinary folder
    try:
        yield tmp
        _swap_into_place(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _swap_into_place(tmp: Path, out: Path) -> None:
    """Rename the finished temp folder to ``out``; an old ``out`` is moved aside first and removed
    after (a crash between the two renames leaves ``.<name>.old-*`` beside ``out``)."""
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-{os.getpid()}-", dir=out.parent))
        os.replace(out, old / out.name)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)
    _fsync_dir(out.parent)


def _remove_stale_temps(out: Path) -> None:
    """Remove ``.<name>.tmp-<pid>-*`` / ``.<name>.old-<pid>-*`` (and ``.<name>.parts-<pid>-*``,
    the staging folders of :mod:`slamsteer.fleet`) left by builds that were killed (their
    process is gone); those of running builds are left alone."""
    for leftover in out.parent.glob(f".{out.name}.*-*-*"):
        kind, _, rest = leftover.name[len(out.name) + 2 :].partition("-")
        pid = rest.split("-", 1)[0]
        if kind not in ("tmp", "old", "parts") or not pid.isdigit():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            shutil.rmtree(leftover, ignore_errors=True)
        except PermissionError:
            pass


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def map_graph(m: Map, config=None):
    """A pose graph of a map rebuilt from what the map holds (GTSAM graph + values at the map's
    keyframe poses): a prior on the base run's first keyframe, each run's odometry edges, the
    loops; no road planes and no relocalizations, so this is the solved graph only for a map of
    one run built without road planes (a built map carries the solved one, ``Map.graph``).
    ``config`` is a PoseGraphConfig (defaults when None)."""
    import gtsam

    from slamsteer.mapping.config import PoseGraphConfig
    from slamsteer.mapping.posegraph import (
        NoiseModels,
        build_graph,
        edges_across_losses,
        initial_values,
    )

    config = config or PoseGraphConfig()
    noise = NoiseModels.from_config(config)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for name, run in m.runs.items():
        index = m.run_index(name)
        prior = run.keyframes[0] if name == m.base_run and run.keyframes else None
        lost = edges_across_losses(run.edges, run.keyframes, list(run.status))
        graph.push_back(build_graph(run.edges, noise, prior, index, robust_edges=lost))
        initial_values(run.keyframes, index, values)
    ends = {i: (m.run_index(lp.run_a), m.run_index(lp.run_b)) for i, lp in enumerate(m.loops)}
    graph.push_back(build_graph([lp.edge() for lp in m.loops], noise, None, 0, ends))
    return graph, values


# ---------------------------------------------------------------------------------- load


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise UserError(f"{path}: missing map file")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise UserError(f"{path}: unreadable map file ({exc})") from None


def _require(data: dict, keys: tuple[str, ...], path: Path) -> None:
    missing = [k for k in keys if k not in data]
    if missing:
        raise UserError(f"{path}: missing arrays {', '.join(missing)}")


def _read_keyframes(path: Path) -> tuple[list[Keyframe], list[OdometryEdge]]:
    d = _load_npz(path)
    _require(
        d,
        (
            "ids",
            "frame_index",
            "timestamps",
            "world_from_cam",
            "offsets",
            "keypoints",
            "descriptors",
            "points_cam",
            "landmark_ids",
            "edge_a",
            "edge_b",
            "edge_a_from_b",
            "edge_covariance",
            "edge_kind",
        ),
        path,
    )
    off = d["offsets"]
    glob = d.get("global_descriptors")
    keyframes = [
        Keyframe(
            int(d["ids"][k]),
            int(d["frame_index"][k]),
            float(d["timestamps"][k]),
            d["world_from_cam"][k].copy(),
            d["keypoints"][off[k] : off[k + 1]].copy(),
            d["descriptors"][off[k] : off[k + 1]].copy(),
            d["points_cam"][off[k] : off[k + 1]].copy(),
            d["landmark_ids"][off[k] : off[k + 1]].copy(),
            None if glob is None else glob[k].copy(),
        )
        for k in range(len(d["ids"]))
    ]
    edges = [
        OdometryEdge(int(a), int(b), T.copy(), C.copy(), str(kind))
        for a, b, T, C, kind in zip(
            d["edge_a"], d["edge_b"], d["edge_a_from_b"], d["edge_covariance"], d["edge_kind"]
        )
    ]
    return keyframes, edges


def read_run(folder: Path, name: str, run_path: str | os.PathLike, layout: str = "") -> RunMap:
    """Read one run's files (``runs/<run>/`` of a map, written by :func:`write_run`) as the
    :class:`RunMap` named ``name`` whose run folder is ``run_path``; problems are UserErrors."""
    folder = Path(folder)
    fr = _load_npz(folder / "frames.npz")
    _require(
        fr,
        (
            "timestamps",
            "world_from_cam",
            "vo_world_from_cam",
            "status",
            "inliers",
            "frame_keyframe",
            "kf_from_cam",
            "image_names",
        ),
        folder / "frames.npz",
    )
    keyframes, edges = _read_keyframes(folder / "keyframes.npz")
    lm = _load_npz(folder / "landmarks.npz")
    _require(lm, ("landmarks_world", "descriptors"), folder / "landmarks.npz")
    return RunMap(
        name=name,
        path=Path(run_path),
        timestamps=fr["timestamps"],
        world_from_cam=fr["world_from_cam"],
        vo_world_from_cam=fr["vo_world_from_cam"],
        status=fr["status"],
        inliers=fr["inliers"],
        frame_keyframe=fr["frame_keyframe"],
        kf_from_cam=fr["kf_from_cam"],
        image_names=[str(x) for x in fr["image_names"]],
        keyframes=keyframes,
        edges=edges,
        landmarks_world=lm["landmarks_world"],
        landmark_descriptors=lm["descriptors"],
        layout=layout,
        keyframe_images=kf_images if (kf_images := folder / KEYFRAME_IMAGES).is_file() else None,
    )


def load_map(path: str | os.PathLike, runs: Sequence[str] | None = None) -> Map:
    """Read a map folder written by :func:`save_map`; problems are one-line UserErrors.

    ``runs``: read only these runs' files (e.g. ``[base_run]`` for a relocalization worker, which
    needs the base run's keyframes and not the other runs'); the Map then holds only them, while
    ``base_run`` and ``reference_run`` keep the manifest's names."""
    path = Path(path)
    manifest_path = path / "map.json"
    if not path.is_dir():
        raise UserError(f"{path}: not a folder")
    if not manifest_path.is_file():
        raise UserError(f"{path}: not a map (no map.json)")
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise UserError(f"{manifest_path}: unreadable manifest ({exc})") from None
    if manifest.get("version") != MAP_VERSION:
        raise UserError(
            f"{manifest_path}: map version {manifest.get('version')!r}, "
            f"this slamsteer reads {MAP_VERSION}"
        )
    try:
        cal = manifest["calibration"]
        calib = StereoCalib(
            np.array(cal["P_left"], np.float64),
            np.array(cal["P_right"], np.float64),
            int(cal["width"]),
            int(cal["height"]),
        )
        run_entries = manifest["runs"]
        reference = manifest["reference_run"]
    except (KeyError, TypeError) as exc:
        raise UserError(f"{manifest_path}: missing key {exc}") from None
    wanted = None if runs is None else set(runs)
    if wanted is not None and (unknown := wanted - {e["name"] for e in run_entries}):
        raise UserError(f"{manifest_path}: no run named {sorted(unknown)[0]!r}")
    run_maps: dict[str, RunMap] = {}
    for entry in run_entries:
        if wanted is not None and entry["name"] not in wanted:
            continue
        run_maps[entry["name"]] = read_run(
            path / "runs" / entry["name"], entry["name"], entry["path"], entry.get("layout", "")
        )
    if wanted is None and reference not in run_maps:
        raise UserError(f"{manifest_path}: reference_run {reference!r} is not among the runs")
    # maps written before base_run was a field kept it in stats, older ones not at all (the
    # reference run was the base run then)
    stats = manifest.get("stats", {})
    base_run = manifest.get("base_run") or stats.get("base_run") or reference
    if wanted is None and base_run not in run_maps:
        raise UserError(f"{manifest_path}: base_run {base_run!r} is not among the runs")
    loops_path = path / "loops.json"
    loops = (
        [MapLoop.from_dict(d) for d in json.loads(loops_path.read_text())]
        if loops_path.is_file()
        else []
    )
    vocab_path = path / "vocabulary.npz"
    words = _load_npz(vocab_path)["words"] if vocab_path.is_file() else None
    metrics_path = path / "metrics.json"
    metrics = json.loads(metrics_path.read_text()) if metrics_path.is_file() else {}
    reference_path = path / "reference.json"
    reference_choice = json.loads(reference_path.read_text()) if reference_path.is_file() else {}
    return Map(
        calib=calib,
        runs=run_maps,
        reference_run=reference,
        base_run=base_run,
        loops=loops,
        vocabulary_words=words,
        created=manifest.get("created", ""),
        version=manifest["version"],
        stats=stats,
        metrics=metrics,
        reference_choice=reference_choice,
    )


def frame_status_counts(run: RunMap) -> dict[str, int]:
    """Frames per TrackStatus value."""
    return {s.value: int(np.sum(run.status == s.value)) for s in TrackStatus}
