"""``slamsteer contact-sheet``: one pose of a town rendered in all 15 weathers, as a labelled
grid."""

from __future__ import annotations

from pathlib import Path

import typer

from slamsteer.cli.app import app


@app.command("contact-sheet")
def contact_sheet(
    out: Path = typer.Option(..., "--out", help="Output picture (.png or .jpg)."),
    town: str = typer.Option("town1", help="Town name (see 'slamsteer towns') or a .yaml path."),
    s: float = typer.Option(120.0, "--s", help="Position along the town's route, metres."),
    size: int = typer.Option(256, min=16, max=2048, help="Tile width = height in pixels."),
    seed: int = typer.Option(0, min=0, help="Rain streak and sensor noise seed."),
    frame: int = typer.Option(0, min=0, help="Frame index (rain streaks change per frame)."),
    cols: int = typer.Option(5, min=1, max=15, help="Tiles per row."),
) -> None:
    """Render the left camera of the car's stereo rig at one route position in all 15 CARLA 0.8
    weathers and write a labelled contact sheet."""
    from slamsteer.sim.render import town_contact_sheet

    town_, (x, y, yaw) = town_contact_sheet(out, town, s, size, seed, frame, cols)
    typer.echo(
        f"{out}: {town_.name} at s={s:.1f} m of {town_.route().length:.0f} m "
        f"(x={x:.1f}, y={y:.1f}, yaw={yaw:.2f} rad), 15 weathers at {size}x{size}"
    )
