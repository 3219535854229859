"""``slamsteer drive``: closed-loop evaluation of a controller in a town."""

from __future__ import annotations

from pathlib import Path

import typer

from slamsteer.cli.app import app


@app.command()
def drive(
    controller: str = typer.Argument(
        ..., help="A checkpoint of 'slamsteer train', or pure-pursuit, zero, route-autopilot."
    ),
    out: Path = typer.Option(..., "--out", help="Output folder (summary.json, episodes.parquet)."),
    town: str = typer.Option("town1", help="Town name or .yaml path."),
    weather: str = typer.Option("CloudyNoon", help="CARLA 0.8 weather name."),
    episodes: int | None = typer.Option(
        None, min=1, help="Keep the first N episodes (turns of both directions come first)."
    ),
    throttle: float | None = typer.Option(None, help="Fixed throttle in (0, 1] (default 0.5)."),
    speed: float | None = typer.Option(None, help="Fixed speed m/s instead of a throttle."),
    camera_yaw: float = typer.Option(0.0, help="Turn the camera on the car (deg, positive left)."),
    camera_pitch: float = typer.Option(0.0, help="Tilt the camera (deg, positive down)."),
    camera_y: float = typer.Option(0.0, help="Move the camera sideways (m, positive left)."),
    perturb: float = typer.Option(0.0, help="Percent of the steps with a steering perturbation."),
    start_offset: float = typer.Option(0.5, help="Lateral start offset of the variants (m)."),
    start_yaw: float = typer.Option(5.0, help="Heading error of the start variants (deg)."),
    seed: int = typer.Option(0, min=0, help="Picks the episode order, noise and perturbations."),
    video: str | None = typer.Option(
        None, help="Episode (index in this evaluation or name) to write as MP4."
    ),
    observation: str | None = typer.Option(
        None, help="Observation path: native128, native128-noise4, render256, render512."
    ),
    batch: int = typer.Option(32, min=1, help="Episodes stepped together (cameras per call)."),
    alpha: float | None = typer.Option(None, help="dy -> steering gain (default: the model's)."),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="Replace an output folder holding another evaluation."
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Drive the town's episodes (turns around corners and through intersections, straight
    stretches; lane-centre, offset and heading-error starts) with CONTROLLER in closed loop and
    report the in-lane share and the other metrics with 95 % intervals."""
    import time

    from slamsteer.drive.api import run_episodes
    from slamsteer.drive.config import DriveConfig
    from slamsteer.drive.controllers import load_controller
    from slamsteer.drive.episodes import make_episodes
    from slamsteer.drive.output import check_out_dir, identity, write_outputs, write_video
    from slamsteer.errors import UserError
    from slamsteer.sim.town import load_town
    from slamsteer.sim.weather import get_weather

    if throttle is not None and speed is not None:
        raise UserError("give --throttle or --speed, not both")
    fields = {
        "town": town,
        "weather": weather,
        "seed": seed,
        "episodes": episodes,
        "camera_yaw_deg": camera_yaw,
        "camera_pitch_deg": camera_pitch,
        "camera_y_m": camera_y,
        "perturb_pct": perturb,
        "start_offset_m": start_offset,
        "start_yaw_deg": start_yaw,
        "batch": batch,
        "alpha": alpha,
    }
    if throttle is not None:
        fields["throttle"] = throttle
    if speed is not None:
        fields["speed_mps"] = speed
    if observation is not None:
        fields["observation"] = observation
    config = DriveConfig.from_dict(fields, source="slamsteer drive options")
    get_weather(config.weather)
    town_ = load_town(config.town)
    ctrl = load_controller(controller, town_.lane_width)
    eps = make_episodes(town_, config)
    video_ep = None
    if video is not None:
        names = [e.name for e in eps]
        if video.isdigit() and int(video) < len(eps):
            video_ep = int(video)
        elif video in names:
            video_ep = names.index(video)
        else:
            raise UserError(
                f"--video {video}: no such episode (0..{len(eps) - 1} or a name like {names[0]})"
            )
    out = Path(out)
    check_out_dir(out, identity(controller, config), overwrite)
    from tqdm import tqdm

    bar = tqdm(total=len(eps), desc="episodes", unit="ep", disable=quiet, dynamic_ncols=True)

    def progress(done: int, total: int) -> None:
        bar.n = done
        bar.refresh()

    t0 = time.perf_counter()
    result = run_episodes(ctrl, eps, config, town_, progress=progress)
    bar.close()
    summary = write_outputs(out, controller, config, town_, result, time.perf_counter() - t0)
    if video_ep is not None:
        write_video(out / f"episode_{video_ep:03d}.mp4", town_, result.results[video_ep], config)
    m = summary["metrics"]

    def ci(key: str, pct: bool = True) -> str:
        v = m[key]
        f = 100.0 if pct else 1.0
        return f"{f * v['value']:.1f} [{f * v['low']:.1f}, {f * v['high']:.1f}]"

    typer.echo(
        f"{controller} in {town_.name} ({config.weather}), {summary['episodes']} episodes: in lane "
        f"{ci('in_lane')} % of the steps, left the road {ci('left_road')} % of the episodes, "
        f"autonomy {ci('autonomy')} %; {summary['steps_per_s']:.0f} control steps/s"
    )
    typer.echo(f"wrote {out}/summary.json, episodes.parquet, topdown.png")
