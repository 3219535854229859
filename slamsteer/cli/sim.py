"""``slamsteer record`` (stereo drives through a town) and ``slamsteer towns`` (what is shipped)."""

from __future__ import annotations

from pathlib import Path

import typer

from slamsteer.cli.app import app, ray_option


@app.command()
def record(
    out: Path = typer.Option(..., "--out", help="Output folder; one run_NNN folder per drive."),
    town: str = typer.Option("town1", help="Town name (see 'slamsteer towns') or a .yaml path."),
    runs: int = typer.Option(5, min=1, help="Number of drives (each with its own driver)."),
    weather: str = typer.Option("CloudyNoon", help="CARLA 0.8 weather name."),
    seconds: float | None = typer.Option(
        None, help="Length of each run in seconds (default: one whole lap of the route)."
    ),
    seed: int = typer.Option(0, min=0, help="Picks the drivers, start offsets, rain and noise."),
    fps: float = typer.Option(30.0, help="Frames per second."),
    size: int = typer.Option(512, help="Image width = height in pixels (the square rig)."),
    rig: str = typer.Option(
        "square",
        help="Camera rig: 'square' (SIZE x SIZE, 90 deg, 0.5 m baseline) or 'kitti' (1241x376, "
        "fx 718.9 px, 0.537 m baseline, 1.65 m above the road).",
    ),
    start_m: float | None = typer.Option(
        None, help="Start every run this far along the route (m; default: a random 0-10 m)."
    ),
    noise_share: float = typer.Option(
        0.0,
        help="Noise injection: share of the time (0-0.8) the car executes the autopilot's "
        "steering plus a triangular perturbation; gt/vehicle.csv then also holds the clean "
        "command (autopilot_steering_rad). 0: off.",
    ),
    noise_duration: tuple[float, float] = typer.Option(
        (0.5, 2.0), metavar="MIN MAX", help="Length of a perturbation, seconds."
    ),
    noise_amplitude: tuple[float, float] = typer.Option(
        (0.1, 0.4), metavar="MIN MAX", help="Peak of a perturbation, rad (random sign)."
    ),
    noise_mode: str = typer.Option(
        "add",
        help="'add': the perturbation is added to the autopilot's steering; 'drift': during a "
        "perturbation the autopilot's feedback is off (the car executes the path's feed-forward "
        "plus the perturbation, the error builds up, then the autopilot recovers).",
    ),
    png_compression: int = typer.Option(1, help="PNG zlib level 0-9 (speed vs disk size)."),
    workers: int = typer.Option(2, help="PNG writer threads."),
    batch: int = typer.Option(4, help="Stereo pairs drawn per render call."),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="Replace runs in OUT that hold a different recording."
    ),
    ray: str | None = ray_option("Record each drive"),
) -> None:
    """Drive the town's route with the autopilot and record KITTI-style stereo runs.

    Each run folder holds image_2/ and image_3/ PNGs, calib.txt, times.txt, meta.json and the
    simulator's ground truth under gt/ (poses.txt of the left camera, vehicle.csv). An
    interrupted recording resumes when run again with the same settings.
    """
    from slamsteer.sim.record import RecordConfig
    from slamsteer.sim.record import record as record_runs

    config = RecordConfig.from_dict(
        {
            "town": town,
            "runs": runs,
            "weather": weather,
            "seconds": seconds,
            "seed": seed,
            "fps": fps,
            "size": size,
            "png_compression": png_compression,
            "workers": workers,
            "batch": batch,
            "rig": rig,
            "start_m": start_m,
            "noise_share": noise_share,
            "noise_duration_s": noise_duration,
            "noise_amplitude_rad": noise_amplitude,
            "noise_mode": noise_mode,
        },
        source="slamsteer record options",
    )
    if ray is not None:
        from slamsteer.fleet import make_executor, record_fleet

        with make_executor(ray) as executor:
            done = record_fleet(config, out, executor, overwrite=overwrite)
        for d in done:
            typer.echo(
                f"{d['name']}: FAILED ({d['error']})"
                if "error" in d
                else f"{d['path']}: {d['status']}, {d['frames']} frames ({d['rendered']} "
                f"rendered now), {d['bytes'] / 1e6:.1f} MB"
            )
        if any("error" in d for d in done):
            raise typer.Exit(1)
        return
    results = record_runs(config, out, overwrite=overwrite)
    for r in results:
        rate = f", {r.rendered / r.seconds:.1f} frames/s" if r.rendered and r.seconds > 0 else ""
        typer.echo(
            f"{r.path}: {r.status}, {r.frames} frames ({r.rendered} rendered now{rate}), "
            f"{r.bytes / 1e6:.1f} MB"
        )


@app.command()
def towns() -> None:
    """List the shipped towns with their recording route."""
    from slamsteer.errors import UserError
    from slamsteer.sim.town import list_towns, load_town

    names = list_towns()
    if not names:
        typer.echo("no towns found (maps/ folder or $SLAMSTEER_MAPS)")
        return
    for name in names:
        try:
            t = load_town(name)
            route = t.route()
            xmin, ymin, xmax, ymax = t.bounds
            turns = route.turns()
            left = sum(1 for _, a in turns if a > 0)
            typer.echo(
                f"{name}: route {route.length:.0f} m ({'loop' if route.closed else 'open'}, "
                f"{left} left / {len(turns) - left} right turns), lane width "
                f"{t.lane_width:.2f} m, area {xmax - xmin:.0f} x {ymax - ymin:.0f} m"
            )
        except UserError as exc:
            typer.echo(f"{name}: unusable ({exc})")
