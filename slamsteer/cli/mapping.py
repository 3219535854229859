"""``slamsteer build-map``: stereo VO, loop closure and a GTSAM pose graph into a map folder."""

from __future__ import annotations

from pathlib import Path

import typer

from slamsteer.cli.app import app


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
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars."),
) -> None:
    """Build a map from a stereo run: VO, loop closures, GTSAM pose graph.

    Writes poses (KITTI, TUM), status, keyframes and landmarks, graph.g2o, a COLMAP model and,
    when the run has ground truth, metrics.json.
    """
    from rich.console import Console
    from rich.table import Table

    from slamsteer.mapping.build import build_map
    from slamsteer.mapping.config import MapConfig

    cfg = MapConfig.load(config) if config else MapConfig()
    report = build_map(runs, out, cfg, rerun=rerun, progress=not quiet)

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
    for key, label in (("vo", "VO only"), ("loop_closed", "loop closed")):
        mt = report.metrics.get(key)
        if mt:
            rows.append(
                (
                    f"{label}: ATE rmse / t_rel / r_rel",
                    (
                        f"{mt['ate']['rmse_m']:.3f} m / {mt['kitti']['t_rel_pct']:.2f} % / "
                        f"{mt['kitti']['r_rel_deg_per_100m']:.3f} deg/100m"
                    ),
                )
            )
    if report.rerun:
        rows.append(("rerun", str(report.rerun)))
    if len(report.map.runs) > 1 or report.additions:
        rows.append(("reference run (centermost)", report.map.reference_run))
    for key, value in rows:
        table.add_row(key, value)
    console = Console(stderr=False)
    console.print(table)
    if report.additions:
        console.print(relocalization_table(report.additions, report.map.metrics))


def relocalization_table(additions, metrics: dict):
    """A rich table: one row per relocalized (or refused) run, with GT errors when known. "share
    beside map": the relocalized share of the frames near the base run's GT path
    (``build.BESIDE_MAP_M``), the ones the map covers."""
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
    errors = metrics.get("relocalized_runs", {})
    for a in additions:
        beside = errors.get(a.name, {}).get("relocalized_share_beside_map")
        e = errors.get(a.name, {}).get("relative_to_base")
        err = (
            (
                f"{100 * e['lateral_m']['median']:.1f}",
                f"{100 * e['position_m']['median']:.1f}",
                f"{e['heading_deg']['median']:.3f}",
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
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars."),
) -> None:
    """Relocalize other runs into an existing map (PnP-RANSAC + multi-session GTSAM graph).

    The map folder is rewritten atomically with the new runs, the reference re-chosen. Exits
    with code 1 when a run could not be relocalized (it is then not merged).
    """
    from rich.console import Console

    from slamsteer.mapping.build import relocalize_into_map
    from slamsteer.mapping.config import MapConfig
    from slamsteer.mapping.store import load_map

    cfg = MapConfig.load(config) if config else None
    additions = relocalize_into_map(map_dir, runs, cfg, progress=not quiet)
    m = load_map(map_dir)
    Console().print(relocalization_table(additions, m.metrics))
    print(f"reference run: {m.reference_run}")
    refused = [a for a in additions if not a.relocalized]
    if refused:
        raise typer.Exit(1)
