"""``slamsteer view``: open any stage's output folder in rerun."""

from __future__ import annotations

from pathlib import Path

import typer

from slamsteer.cli.app import app


@app.command("view")
def view_command(
    paths: list[Path] = typer.Argument(
        ...,
        metavar="PATH",
        help="Output folder(s): a run, a map, a labels dataset, a training or a drive output.",
    ),
    save: Path | None = typer.Option(
        None, "--save", metavar="FILE.rrd", help="Write a rerun recording here (headless)."
    ),
    spawn: bool = typer.Option(False, "--spawn", help="Start the rerun viewer and stream to it."),
    connect: str | None = typer.Option(
        None,
        "--connect",
        metavar="ADDR",
        help="Stream to a running viewer (e.g. rerun+http://127.0.0.1:9876/proxy).",
    ),
    config: Path | None = typer.Option(
        None, "--config", "-c", metavar="FILE.yaml", help="ViewConfig YAML (downsampling)."
    ),
    set_: list[str] = typer.Option(
        [], "--set", metavar="KEY=VALUE", help="Override a ViewConfig value (repeatable)."
    ),
) -> None:
    """Open PATH in rerun: images, poses, trajectories, landmarks, labels, curves, episodes.

    The kind of each folder is read from its files; several folders go into one recording
    (one world: runs, maps and drives of a town line up). Large outputs are downsampled
    (ViewConfig: images every k-th, downscaled, JPEG; landmarks of the logged keyframes).
    """
    from rich.console import Console

    from slamsteer.view import detect_kind, open_logger
    from slamsteer.view.config import ViewConfig

    kinds = [(p, detect_kind(p)) for p in paths]  # refuse a wrong path before any work
    cfg = ViewConfig.load(config) if config else ViewConfig()
    if set_:
        cfg = cfg.with_overrides(set_)
    console = Console(stderr=True)
    with open_logger(save=save, spawn=spawn, connect=connect, config=cfg) as logger:
        for path, kind in kinds:
            getattr(logger, f"log_{kind}")(path)
    for entry in logger.logged:
        for line in entry["notes"]:
            console.print(line, markup=False, highlight=False)
        console.print(f"  ({entry['seconds']:.1f} s)", markup=False)
    if save is not None:
        console.print(f"recording: {save} ({save.stat().st_size / 1e6:.1f} MB)", markup=False)
