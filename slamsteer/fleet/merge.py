"""The driver's merge, streamed one run at a time: the map folder of an old map (its runs kept)
plus the runs the tasks relocalized (their parts, :mod:`slamsteer.fleet.tasks`), written without
holding more than one run's keyframes, landmarks and graph in memory.

The files are those :func:`slamsteer.mapping.build.finish_map_update` writes with every run in
memory (:func:`slamsteer.mapping.store.save_map`), byte for byte:

- ``runs/<run>/``: the files of the old map's run or of the part, hard-linked (copied where the
  file system cannot link); ``save_map`` writes the same arrays again.
- ``graph.g2o``: its node lines are in key order, which is run order, and its edge lines in run
  order, so each run's lines are appended as the run comes (edges to a temp file, appended after
  the nodes). An old map's lines go through ``gtsam.readG2o`` in chunks of
  :data:`G2O_CHUNK_LINES` lines, as the local path reads the whole file back
  (:func:`slamsteer.mapping.posegraph.read_map_g2o`; the round trip changes last digits).
- ``colmap/``: one ``pycolmap.Reconstruction`` per run (image and point ids continue across
  runs), its ``images``, ``frames`` and ``points3D`` records appended, the counts and means of
  the headers summed over the runs.
- the reference choice: the only step that needs every run, it gets each run's usable poses
  (N, 4, 4) and nothing else (:func:`slamsteer.mapping.build.usable_poses`).

What stays in memory grows with the runs only by those poses and a manifest line per run.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slamsteer.fleet import tasks
from slamsteer.io.atomic import write_json

#: Lines of an old ``graph.g2o`` read back by ``gtsam.readG2o`` at a time.
G2O_CHUNK_LINES = 20_000
#: COLMAP model files holding one record per image, frame and point (appended run by run).
COLMAP_RECORDS = ("images", "frames", "points3D")


@dataclass(frozen=True)
class RunSource:
    """One run of the map being written: its map ``name``, the ``folder`` holding its map files
    (:data:`slamsteer.mapping.store.RUN_FILES`), its run folder ``path`` and ``layout``, and
    ``part`` (its relocalization part, which holds its multi-session graph) for a run added now;
    None for a run of the old map, whose graph lines are in the old ``graph.g2o``."""

    name: str
    folder: Path
    path: str
    layout: str = ""
    part: Path | None = None


def old_sources(map_dir: Path, entries: Sequence[dict]) -> list[RunSource]:
    """The :class:`RunSource` of every run of the map folder ``map_dir`` (``entries``: its
    ``map.json`` runs)."""
    return [
        RunSource(e["name"], map_dir / "runs" / e["name"], e["path"], e.get("layout", ""))
        for e in entries
    ]


def link_files(src: Path, dst: Path, names: Sequence[str]) -> None:
    """Hard-link the files ``names`` of folder ``src`` into ``dst`` (copy when linking fails)."""
    dst.mkdir(parents=True, exist_ok=True)
    for name in names:
        try:
            os.link(src / name, dst / name)
        except OSError:
            shutil.copyfile(src / name, dst / name)


# ---------------------------------------------------------------------------------- g2o


def _g2o_chunks(path: Path) -> Iterator[tuple[str, list[str]]]:
    """``("VERTEX" | "EDGE", lines)`` of a map's ``graph.g2o`` in file order, at most
    :data:`G2O_CHUNK_LINES` lines of one kind each; the ``FIX`` line is left out."""
    kind, chunk = "", []
    with open(path) as handle:
        for line in handle:
            this = (
                "VERTEX" if line.startswith("VERTEX") else "EDGE" if line.startswith("EDGE") else ""
            )
            if not this:
                continue
            if chunk and (this != kind or len(chunk) >= G2O_CHUNK_LINES):
                yield kind, chunk
                chunk = []
            kind = this
            chunk.append(line)
    if chunk:
        yield kind, chunk


def reread_g2o_lines(path: Path, scratch: Path) -> Iterator[tuple[str, str]]:
    """``("VERTEX" | "EDGE", line)`` of a map's ``graph.g2o`` as writing it back after
    :func:`~slamsteer.mapping.posegraph.read_map_g2o` gives them (the map origin's node and the
    ``FIX`` line left out), one chunk in memory at a time (``scratch``: a temp file path)."""
    from slamsteer.mapping.posegraph import (
        g2o_edge_line,
        g2o_vertex_line,
        map_origin_key,
        read_map_g2o,
    )

    origin = map_origin_key()
    for kind, lines in _g2o_chunks(path):
        scratch.write_text("".join(lines))
        graph = read_map_g2o(scratch)
        if kind == "VERTEX":
            for key in sorted(graph.values.keys()):
                if key != origin:
                    yield kind, g2o_vertex_line(key, graph.values.atPose3(key))
        else:
            for i in range(graph.factors.size()):
                yield kind, g2o_edge_line(graph.factors.at(i))
    scratch.unlink(missing_ok=True)


def copied_g2o_lines(path: Path) -> Iterator[tuple[str, str]]:
    """``("VERTEX" | "EDGE", line)`` of a ``graph.g2o`` written from the solved graph itself (a
    base map just built), as they are (the origin's node and ``FIX`` left out)."""
    from slamsteer.mapping.posegraph import MAP_ORIGIN_INDEX

    origin = f"VERTEX_SE3:QUAT {MAP_ORIGIN_INDEX} "
    with open(path) as handle:
        for line in handle:
            if line.startswith("EDGE"):
                yield "EDGE", line.rstrip("\n")
            elif line.startswith("VERTEX") and not line.startswith(origin):
                yield "VERTEX", line.rstrip("\n")


class G2oWriter:
    """``graph.g2o`` (``path``, inside the map's temp folder) written as runs come: node lines
    into the file, edge lines into a temp file appended at :meth:`close` after the origin's
    node, then ``FIX``."""

    def __init__(self, path: Path) -> None:
        self._out = open(path, "w")  # noqa: SIM115 (closed by close or abort)
        self._edges = tempfile.TemporaryFile("w+", dir=path.parent)

    def add(self, kind: str, line: str) -> None:
        (self._out if kind == "VERTEX" else self._edges).write(line + "\n")

    def add_run(self, index: int, run_graph, world_from_cam: np.ndarray, key_char: str) -> None:
        """Lines of a run's multi-session graph as run ``index`` of the map."""
        from slamsteer.mapping.build import add_run_graph
        from slamsteer.mapping.posegraph import (
            MapGraph,
            g2o_edge_line,
            g2o_vertex_line,
            map_origin_key,
        )

        graph = MapGraph()
        add_run_graph(graph, index, run_graph, world_from_cam, key_char)
        for key in sorted(graph.values.keys()):
            if key != map_origin_key():
                self.add("VERTEX", g2o_vertex_line(key, graph.values.atPose3(key)))
        for i in range(graph.factors.size()):
            self.add("EDGE", g2o_edge_line(graph.factors.at(i)))

    def close(self) -> None:
        import gtsam

        from slamsteer.mapping.posegraph import G2O_FIX_LINE, g2o_vertex_line, map_origin_key

        self._out.write(g2o_vertex_line(map_origin_key(), gtsam.Pose3()) + "\n")
        self._edges.seek(0)
        shutil.copyfileobj(self._edges, self._out)
        self._out.write(G2O_FIX_LINE + "\n")
        self.abort()

    def abort(self) -> None:
        self._edges.close()
        self._out.close()


# ---------------------------------------------------------------------------------- COLMAP

_TEXT_NUMBER = re.compile(rb"^# Number of \w+: (\d+)")
_TEXT_COUNT = {
    "images": "# Number of images: {n}, mean observations per image: {mean}",
    "frames": "# Number of frames: {n}",
    "points3D": "# Number of points: {n}, mean track length: {mean}",
}


class ColmapWriter:
    """A map's ``colmap/`` model written run by run (``fmt`` ``text`` or ``binary``, as
    :func:`slamsteer.mapping.colmap_export.export_colmap`): each run as its own reconstruction
    written into a scratch folder, its records appended to the model's files."""

    def __init__(self, folder: Path, calib, fmt: str, colour_from: Path | None) -> None:
        if fmt not in ("text", "binary"):
            raise ValueError(f"colmap format {fmt!r}: text or binary")
        self.folder, self.calib, self.fmt, self.colour_from = folder, calib, fmt, colour_from
        self.ext = ".txt" if fmt == "text" else ".bin"
        self.scratch = folder.parent / f".{folder.name}.run-{os.getpid()}"
        self.image_id = 0
        self.landmark_offset = 0
        self.counts = {"images": 0, "frames": 0, "points3D": 0}
        self.observations = 0
        self._bodies = {k: tempfile.TemporaryFile("w+b", dir=folder.parent) for k in COLMAP_RECORDS}
        self._template: dict[str, bytes] = {}

    def _write(self, rec) -> dict[str, bytes]:
        shutil.rmtree(self.scratch, ignore_errors=True)
        self.scratch.mkdir(parents=True)
        (rec.write_text if self.fmt == "text" else rec.write_binary)(str(self.scratch))
        files = {p.name: p.read_bytes() for p in self.scratch.iterdir()}
        shutil.rmtree(self.scratch)
        return files

    def add_run(self, run) -> None:
        """Append one run (a :class:`~slamsteer.mapping.store.RunMap`, the next in map order)."""
        from slamsteer.mapping.colmap_export import add_run_to_reconstruction, new_reconstruction

        rec = new_reconstruction(self.calib)
        self.image_id = add_run_to_reconstruction(rec, run, self.image_id, self.landmark_offset)
        self.landmark_offset += len(run.landmarks_world)
        if self.colour_from is not None:
            rec.extract_colors_for_all_images(str(self.colour_from))
        self.observations += rec.compute_num_observations()
        for kind, data in self._write(rec).items():
            stem = kind.removesuffix(self.ext)
            if stem not in COLMAP_RECORDS:
                continue
            if self.fmt == "text":
                lines = data.splitlines(keepends=True)
                body = b"".join(x for x in lines if not x.startswith(b"#"))
                (count,) = (int(m[1]) for x in lines if (m := _TEXT_NUMBER.match(x)))
                self.counts[stem] += count
            else:
                body = data[8:]
                self.counts[stem] += int.from_bytes(data[:8], "little")
            self._bodies[stem].write(body)

    def close(self) -> None:
        """Write the model into ``folder`` (a new folder inside the map's temp folder)."""
        from slamsteer.mapping.colmap_export import new_reconstruction

        self.folder.mkdir(parents=True)
        for name, data in self._write(new_reconstruction(self.calib)).items():
            stem = name.removesuffix(self.ext)
            body = self._bodies.get(stem)
            with open(self.folder / name, "wb") as handle:
                if body is None:  # cameras, rigs: those of the empty model
                    handle.write(data)
                    continue
                if self.fmt == "text":
                    handle.write(self._text_header(stem, data))
                else:
                    handle.write(self.counts[stem].to_bytes(8, "little"))
                body.seek(0)
                shutil.copyfileobj(body, handle)
        self.abort()

    def _text_header(self, stem: str, empty: bytes) -> bytes:
        n = self.counts[stem]
        per = self.counts["images"] if stem == "images" else self.counts["points3D"]
        mean = "%.17g" % (self.observations / per if per else 0.0)
        count = _TEXT_COUNT[stem].format(n=n, mean=mean)
        lines = [x for x in empty.splitlines() if x.startswith(b"#")]
        return b"".join((count.encode() if _TEXT_NUMBER.match(x) else x) + b"\n" for x in lines)

    def abort(self) -> None:
        for body in self._bodies.values():
            body.close()
        shutil.rmtree(self.scratch, ignore_errors=True)


def colour_source(sources: Sequence[RunSource]) -> Path | None:
    """:func:`~slamsteer.mapping.colmap_export.colour_folder` of the runs, from their keyframes'
    image names only (read lazily from ``frames.npz`` and ``keyframes.npz``)."""
    from slamsteer.mapping.colmap_export import colour_folder, keyframe_image_name

    parents = {Path(s.path).resolve().parent for s in sources}
    if len(parents) != 1:
        return None

    def names() -> Iterator[str]:
        for s in sources:
            with np.load(s.folder / "frames.npz") as fr, np.load(s.folder / "keyframes.npz") as kf:
                image_names = [str(x) for x in fr["image_names"]]
                for kf_id, frame in zip(kf["ids"], kf["frame_index"]):
                    yield keyframe_image_name(s.name, image_names, int(kf_id), int(frame))

    return colour_folder([s.path for s in sources], names())


# ---------------------------------------------------------------------------------- the map


def write_merged_map(
    m,
    out: Path,
    old_dir: Path,
    entries: Sequence[dict],
    added: Sequence[RunSource],
    additions: Sequence,
    config,
    reread_graph: bool,
):
    """Write map folder ``out`` (atomically, via :func:`slamsteer.mapping.store.map_folder`):
    the runs of the map folder ``old_dir`` (``entries``: its manifest's runs; their graph lines
    from its ``graph.g2o``, read back when ``reread_graph``, as they are otherwise) then the runs
    ``added``, as :func:`slamsteer.mapping.build.finish_map_update` writes them. ``m``: the old
    map's manifest-level :class:`~slamsteer.mapping.store.Map` (``load_map(old_dir, runs=[])``,
    no runs), updated in place (reference, stats) and returned; ``additions``: the
    :class:`~slamsteer.mapping.build.RunAddition` of every run tried."""
    from slamsteer.mapping.build import reference_choice, relocalization_summary, usable_poses
    from slamsteer.mapping.store import (
        KEYFRAME_IMAGES,
        RUN_FILES,
        manifest,
        map_folder,
        read_run,
        run_entry,
        write_map_extras,
        write_run_keyframe_images,
    )

    sources = old_sources(old_dir, entries) + list(added)
    key_char = config.multisession.key_char
    colour_from = colour_source(sources)
    run_entries, usable = [], {}
    with map_folder(out) as tmp:
        g2o = G2oWriter(tmp / "graph.g2o")
        colmap = ColmapWriter(tmp / "colmap", m.calib, config.colmap_format, colour_from)
        try:
            old_g2o = old_dir / "graph.g2o"
            if old_g2o.is_file():
                lines = (
                    reread_g2o_lines(old_g2o, tmp / ".graph-chunk.g2o")
                    if reread_graph
                    else copied_g2o_lines(old_g2o)
                )
                for kind, line in lines:
                    g2o.add(kind, line)
            for index, s in enumerate(sources):
                run = read_run(s.folder, s.name, s.path, s.layout)
                link_files(s.folder, tmp / "runs" / s.name, RUN_FILES)
                if getattr(config, "keyframe_images", True):  # as save_map stores them
                    if run.keyframe_images is not None:
                        link_files(s.folder, tmp / "runs" / s.name, [KEYFRAME_IMAGES])
                    else:
                        write_run_keyframe_images(tmp / "runs" / s.name, run, config)
                if s.part is not None:
                    run_graph = tasks.read_part_graph(s.part)
                    g2o.add_run(index, run_graph, run.world_from_cam, key_char)
                colmap.add_run(run)
                run_entries.append(run_entry(run))
                usable[s.name] = usable_poses(run)
                del run
        except BaseException:
            g2o.abort()
            colmap.abort()
            raise
        g2o.close()
        colmap.close()
        if len(sources) >= 2:
            m.reference_run, m.reference_choice = reference_choice(usable, m.base_run)
        else:
            m.reference_choice = {}
        del usable
        summary = dict(m.stats.get("relocalized_runs", {}))
        summary.update({a.name: relocalization_summary(a) for a in additions})
        m.stats["relocalized_runs"] = summary
        m.metrics = {}  # the map changed: slamsteer.analysis.evaluate_map writes metrics.json
        write_map_extras(tmp, m, config, [s.name for s in sources])
        write_json(tmp / "map.json", manifest(m, run_entries))  # last: marks a complete map
    return m
