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
    from slamsteer.errors import UserError
    from slamsteer.geometry import world_from_vehicle
    from slamsteer.io.atomic import write_image
    from slamsteer.sim.render import Renderer, StereoRig, weather_contact_sheet
    from slamsteer.sim.town import load_town

    if out.suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise UserError(f"{out}: the contact sheet must be a .png or .jpg file")
    town_ = load_town(town)
    route = town_.route()
    x, y, yaw = (float(v) for v in route.pose_at(s))
    rig = StereoRig(width=size, height=size)
    pose = rig.world_from_left(world_from_vehicle(x, y, yaw))
    with Renderer(town_.scene(), size, size, rig.K) as renderer:
        sheet = weather_contact_sheet(renderer, pose, size, rig.K, seed, frame, cols)
    write_image(out, sheet, png_compression=9)
    typer.echo(
        f"{out}: {town_.name} at s={s:.1f} m of {route.length:.0f} m "
        f"(x={x:.1f}, y={y:.1f}, yaw={yaw:.2f} rad), 15 weathers at {size}x{size}"
    )
