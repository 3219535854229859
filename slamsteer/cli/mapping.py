"""``slamsteer build-map``: stereo VO, loop closure and a GTSAM pose graph into a map folder."""

from __future__ import annotations

from pathlib import Path

import typer

from slamsteer.cli.app import app, ray_option


@app.command("build-map")
def build_map_command(
    runs: list[Path] = typer.Argument(
        ...,
        metavar="RUN",
        help="Run folder (our runs, KITTI odometry/raw, image_l/image_r).",
    ),
    out: Path = typer.Option(
        ..., "--out", "-o", metavar="MAP", help="Map folder to write (replaced atomically)."
    ),
    rerun: Path | None = typer.Option(
        None, "--rerun", metavar="FILE.rrd", help="Also write a rerun recording (.rrd) here."
    ),
    config: Path | None = typer.Option(
        None, "--config", "-c", metavar="FILE.yaml", help="MapConfig YAML (defaults otherwise)."
    ),
    ray: str | None = ray_option("Run each run's work"),
    dense: bool = typer.Option(
        False,
        "--dense",
        help="Then densify the map (as 'slamsteer densify MAP'): MAP/dense/mesh.ply for replay.",
    ),
    dense_config: Path | None = typer.Option(
        None,
        "--dense-config",
        metavar="FILE.yaml",
        help="DenseConfig YAML for --dense (defaults otherwise).",
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars."),
) -> None:
    """Build a map from a stereo run: VO, loop closures, GTSAM pose graph.

    Writes poses (KITTI, TUM), status, keyframes and landmarks, graph.g2o, a COLMAP model and,
    when the run has ground truth, metrics.json; with --dense also the fused mesh of
    'slamsteer densify' (MAP/dense/).
    """
    from rich.console import Console
    from rich.table import Table

    from slamsteer.analysis import evaluate_map
    from slamsteer.mapping.build import build_map
    from slamsteer.mapping.config import MapConfig
    from slamsteer.view import Logger, open_logger

    cfg = MapConfig.load(config) if config else MapConfig()
    if dense_config is not None and not dense:
        from slamsteer.errors import UserError

        raise UserError("--dense-config is only read with --dense")
    dense_cfg = _dense_config(dense_config) if dense else None  # a bad YAML fails before work
    if ray is None:
        with open_logger(save=rerun) if rerun else Logger() as logger:
            report = build_map(runs, out, cfg, progress=not quiet, logger=logger)
    else:
        from slamsteer.errors import UserError
        from slamsteer.fleet import build_map_fleet, make_executor

        if rerun is not None:
            raise UserError("--rerun is not written with --ray; build without --ray for it")
        with make_executor(ray) as executor:
            report = build_map_fleet(runs, out, cfg, executor)
    evaluation = evaluate_map(report.out)

    table = Table(title=f"map {report.out}", show_header=False)
    t = report.timings_s
    g = report.optimization
    rows = [
        ("frames", f"{report.frames}"),
        ("keyframes", f"{report.keyframes}"),
        ("landmarks", f"{report.landmarks}"),
        ("loop candidates verified", f"{report.loop_candidates}"),
        ("loops accepted (PnP)", f"{report.loops_accepted}"),
        ("loops kept (< 3 sigma after LM)", f"{report.loops_kept}"),
        ("lost frames", f"{report.lost_frames}"),
        (
            "graph error (robust) before -> after",
            f"{g.error_before:.4g} -> {g.error_after:.4g} ({g.iterations} LM iterations)",
        ),
        (
            "time: vo / loops / graph / write",
            (
                f"{t.get('vo', 0):.2f} / {t.get('loops', 0):.2f} / "
                f"{t.get('graph', 0):.2f} / {t.get('write', 0):.2f} s"
            ),
        ),
        ("fps (whole build)", f"{report.fps:.2f}"),
    ]
    for score, label in ((evaluation.vo, "VO only"), (evaluation.loop_closed, "loop closed")):
        if score is not None:  # '-' for what a short drive cannot give (no KITTI segment)
            rows.append((f"{label}: ATE rmse / t_rel / r_rel", score.text()))
    if report.rerun:
        rows.append(("rerun", str(report.rerun)))
    if len(report.map.runs) > 1 or report.additions:
        rows.append(("reference run (centermost)", report.map.reference_run))
    for key, value in rows:
        table.add_row(key, value)
    console = Console(stderr=False)
    console.print(table)
    if report.additions:
        console.print(relocalization_table(report.additions, evaluation))
    if dense_cfg is not None:
        typer.echo(_dense_line(_densify(report.out, dense_cfg, ray, quiet)))


def _densify(map_dir: Path, config, ray: str | None, quiet: bool):
    """``densify`` in this process, or with each run's depth step as a Ray task on ``ray``
    (:func:`slamsteer.fleet.densify_fleet`: the same files)."""
    if ray is None:
        from slamsteer.mapping.dense import densify

        return densify(map_dir, config, progress=not quiet)
    from slamsteer.fleet import densify_fleet, make_executor

    with make_executor(ray) as executor:
        return densify_fleet(map_dir, config, executor)


def _dense_config(path: Path | None):
    """The :class:`slamsteer.mapping.dense.DenseConfig` of a YAML file, or the defaults."""
    from slamsteer.mapping.dense import DenseConfig

    return DenseConfig.load(path) if path else DenseConfig()


def _dense_line(report) -> str:
    """One line on what a :class:`slamsteer.mapping.dense.DenseReport` wrote."""
    runs = ", ".join(f"{n} {report.seconds[n]:.0f} s" for n in report.runs_done) or "none"
    return (
        f"wrote {report.mesh}: {report.vertices} vertices, {report.triangles} triangles "
        f"({report.mesh_bytes / 2**20:.0f} MiB), grid {report.blocks} blocks "
        f"({report.grid_bytes / 2**20:.0f} MiB); runs fused now: {runs}; resumed: "
        f"{', '.join(report.runs_resumed) or 'none'}; road fill {100 * report.road_fill_share:.0f} "
        "% of the fused pixels"
    )


def relocalization_table(additions, evaluation):
    """A rich table: one row per relocalized (or refused) run, with GT errors when known
    (``evaluation``: a :class:`slamsteer.analysis.MapEvaluation`). "share beside map": the
    relocalized share of the frames near the base run's GT path (``analysis.BESIDE_MAP_M``), the
    ones the map covers."""
    from rich.table import Table

    table = Table(title="runs relocalized into the map")
    for col in (
        "run",
        "relocalized",
        "share",
        "share beside map",
        "fps",
        "lateral med (cm)",
        "position med (cm)",
        "heading med (deg)",
        "note",
    ):
        table.add_column(col)
    for a in additions:
        e = evaluation.relocalized.get(a.name)
        beside = None if e is None else e.share_beside_map
        err = (
            (
                f"{100 * e.lateral_median_m_vs_base:.1f}",
                f"{100 * e.position_median_m_vs_base:.1f}",
                f"{e.heading_median_deg_vs_base:.3f}",
            )
            if e
            else ("-", "-", "-")
        )
        table.add_row(
            a.name,
            "yes" if a.relocalized else "NO",
            f"{100 * a.share:.1f} %",
            "-" if beside is None else f"{100 * beside:.1f} %",
            f"{a.frames / a.seconds:.1f}" if a.seconds else "-",
            *err,
            a.reason,
        )
    return table


@app.command("relocalize")
def relocalize_command(
    map_dir: Path = typer.Argument(..., metavar="MAP", help="Map folder built by build-map."),
    runs: list[Path] = typer.Argument(..., metavar="RUN", help="Run folder(s) to add."),
    config: Path | None = typer.Option(
        None, "--config", "-c", metavar="FILE.yaml", help="MapConfig YAML (default: the map's)."
    ),
    ray: str | None = ray_option("Run each run's work"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars."),
) -> None:
    """Relocalize other runs into an existing map (PnP-RANSAC + multi-session GTSAM graph).

    The map folder is rewritten atomically with the new runs, the reference re-chosen. Exits
    with code 1 when a run could not be relocalized (it is then not merged).
    """
    from rich.console import Console

    from slamsteer.analysis import evaluate_map
    from slamsteer.mapping.build import relocalize_into_map
    from slamsteer.mapping.config import MapConfig
    from slamsteer.mapping.store import load_map

    cfg = MapConfig.load(config) if config else None
    if ray is None:
        additions = relocalize_into_map(map_dir, runs, cfg, progress=not quiet)
    else:  # a run that fails for its own reason is reported as refused, the others merged
        from slamsteer.fleet import make_executor, relocalize_fleet

        with make_executor(ray) as executor:
            additions = relocalize_fleet(map_dir, runs, cfg, executor)
    evaluation = evaluate_map(map_dir)
    m = load_map(map_dir)
    Console().print(relocalization_table(additions, evaluation))
    print(f"reference run: {m.reference_run}")
    refused = [a for a in additions if not a.relocalized]
    if refused:
        raise typer.Exit(1)


@app.command("keyframe-images")
def keyframe_images_command(
    map_dir: Path = typer.Argument(..., metavar="MAP", help="Map folder built by build-map."),
) -> None:
    """Store each run's keyframe images in the map (MAP/runs/<run>/keyframe_images.npz) while
    the runs' images exist, so that relocalization's KLT fallback (hard rain) keeps working once
    they are gone. Maps built now store them already; runs that have the file keep it."""
    from slamsteer.errors import UserError
    from slamsteer.mapping.store import add_keyframe_images

    done = add_keyframe_images(map_dir)
    for name, (what, size) in done.items():
        typer.echo(f"{name}: {what}" + (f" ({size / 1e6:.1f} MB)" if size else ""))
    missing = [name for name, (what, _) in done.items() if what == "no images"]
    if missing:
        raise UserError(f"{map_dir}: run {missing[0]!r} has no images on disk to store")


@app.command("densify")
def densify_command(
    map_dir: Path = typer.Argument(..., metavar="MAP", help="Map folder of 'slamsteer build-map'."),
    config: Path | None = typer.Option(
        None, "--config", "-c", metavar="FILE.yaml", help="DenseConfig YAML (defaults otherwise)."
    ),
    ray: str | None = ray_option(
        "Run each run's depth step (the grid is integrated here, in map order)"
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars."),
    ground_only: bool = typer.Option(
        False,
        "--ground-only",
        help="Only (re)make MAP/dense/ground.npz, the ground's texture, from the existing mesh.",
    ),
) -> None:
    """Fuse the stereo depth of every run's keyframes (and the road planes where stereo fails)
    into a coloured mesh, MAP/dense/mesh.ply, and the ground's top-down texture,
    MAP/dense/ground.npz, for the replay world. Without --ray it resumes after the runs an
    interrupted call finished."""
    if ground_only:
        from slamsteer.mapping.dense import texture_map

        path, texture = texture_map(map_dir, _dense_config(config), progress=not quiet)
        seen = int((texture.rgba[..., 3] > 0).sum())
        typer.echo(f"wrote {path}: {seen} texels of {texture.resolution_m:g} m with a colour")
        return
    typer.echo(_dense_line(_densify(map_dir, _dense_config(config), ray, quiet)))
