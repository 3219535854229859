"""``slamsteer demo``: the whole pipeline on the embedded default town, down to a report.

record (simulator) -> contact sheet of the 15 weathers -> build-map (VO, pose graph, the other
runs relocalized) -> labels. Each stage writes its usual folder under ``--out``; a stage whose
output is already complete is skipped, so an interrupted demo resumes where it stopped.
"""

from __future__ import annotations

import time
from pathlib import Path

import typer

from slamsteer.cli.app import app
from slamsteer.config import StageConfig


class DemoConfig(StageConfig):
    """Settings of ``slamsteer demo`` (saved as ``OUT/config.yaml``; a change redoes the map
    and the labels)."""

    town: str
    runs: int
    seconds: float
    weather: str
    size: int
    fps: float
    seed: int


@app.command()
def demo(
    out: Path = typer.Option(Path("out/demo"), "--out", help="Folder for every stage's output."),
    town: str = typer.Option("town1", help="Town name or .yaml path."),
    runs: int = typer.Option(
        3, min=2, help="Drives recorded (one builds the map, the others are relocalized)."
    ),
    seconds: float = typer.Option(25.0, min=1.0, help="Length of each drive in seconds."),
    weather: str = typer.Option("CloudyNoon", help="Weather of the drives."),
    size: int = typer.Option(512, help="Image width = height (pixels)."),
    fps: float = typer.Option(30.0, help="Frames per second of the recording."),
    seed: int = typer.Option(0, min=0, help="Picks the drivers."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Redo every stage from scratch."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars."),
) -> None:
    """Record a few drives, build the shared map, export the labels, and write a report."""
    import shutil

    from rich.console import Console

    from slamsteer.io.atomic import write_json, write_text

    console = Console()
    config = DemoConfig(
        town=town, runs=runs, seconds=seconds, weather=weather, size=size, fps=fps, seed=seed
    )
    if overwrite and out.exists():
        shutil.rmtree(out)
    previous = out / "config.yaml"
    if previous.is_file() and previous.read_text() != config.to_yaml():
        console.print(f"{out}: other demo settings than last time; the map and labels are redone")
        for stale in (out / "map", out / "dataset"):
            shutil.rmtree(stale, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    config.save(out / "config.yaml")
    timings: dict[str, float] = {}
    progress = not quiet

    console.rule(f"1/4 record {runs} drives of {seconds:.0f} s in {town} ({weather})")
    from slamsteer.sim.record import RecordConfig, record

    t0 = time.perf_counter()
    rec_config = RecordConfig(
        town=town, runs=runs, weather=weather, seconds=seconds, seed=seed, fps=fps, size=size
    )
    recorded = record(rec_config, out / "runs", overwrite=True, progress=progress)
    timings["record"] = time.perf_counter() - t0
    run_dirs = [r.path for r in recorded]

    console.rule("2/4 contact sheet of the 15 weathers")
    t0 = time.perf_counter()
    sheet = out / "weathers.png"
    if not sheet.is_file():
        _contact_sheet(town, sheet)
    timings["contact_sheet"] = time.perf_counter() - t0

    console.rule("3/4 build the shared map (VO + pose graph, other runs relocalized)")
    from slamsteer.mapping.build import build_map
    from slamsteer.mapping.store import load_map

    t0 = time.perf_counter()
    map_dir = out / "map"
    if not (map_dir / "map.json").is_file():
        build_map(run_dirs, map_dir, progress=progress)
    slam_map = load_map(map_dir)
    timings["build_map"] = time.perf_counter() - t0

    console.rule("4/4 labels")
    from slamsteer.labels.dataset import build_dataset

    t0 = time.perf_counter()
    dataset = out / "dataset"
    if (dataset / "report.json").is_file():
        import json

        label_report = json.loads((dataset / "report.json").read_text())
    else:
        label_report = build_dataset(map_dir, dataset, overwrite=True, progress=progress)
    timings["labels"] = time.perf_counter() - t0

    train_vo_multi(dataset, out / "train", console, progress)

    report = _summary(out, recorded, slam_map, label_report, timings)
    write_json(out / "report.json", report)
    write_text(out / "report.md", _markdown(report))
    console.print(_markdown(report), markup=False, highlight=False)
    console.print(f"report: {out / 'report.md'}")


#: The demo's short training schedule (training/vo_multi.yaml's values otherwise).
DEMO_TRAIN_EPOCHS = 8


def train_vo_multi(dataset: Path, out: Path, console, progress: bool) -> dict:
    """Train ``training/vo_multi.yaml`` on the demo's labels for ``DEMO_TRAIN_EPOCHS`` epochs
    into ``out`` and print the validation MAE of dy beside the spread (std) of dy. A finished run
    on the same labels table is reused; another one is replaced. Returns the last metrics line."""
    import shutil

    from slamsteer.errors import UserError
    from slamsteer.io.atomic import write_json
    from slamsteer.learn.config import TrainConfig
    from slamsteer.learn.data import dataset_identity
    from slamsteer.learn.trainer import train

    console.rule(f"train vo_multi ({DEMO_TRAIN_EPOCHS} epochs)")
    t0 = time.perf_counter()
    # training/vo_multi.yaml's values (TrainConfig's defaults), on every run of the demo's weather
    cfg = TrainConfig(data=str(dataset), epochs=DEMO_TRAIN_EPOCHS, progress=progress)
    last = None
    if (out / "last.pt").is_file():
        import torch

        ckpt = torch.load(out / "last.pt", map_location="cpu", weights_only=False)
        same = (
            ckpt.get("dataset", {}).get("labels_sha256")
            == dataset_identity(dataset)["labels_sha256"]
            and ckpt.get("config", {}).get("epochs") == DEMO_TRAIN_EPOCHS
        )
        if same and ckpt.get("epoch") == DEMO_TRAIN_EPOCHS:
            last = ckpt["history"][-1]
        elif same:
            try:
                last = train(cfg, out, resume=True)
            except UserError:  # other settings than the interrupted run's: start again
                last = None
    if last is None:
        shutil.rmtree(out, ignore_errors=True)
        last = train(cfg, out)
    console.print(
        f"vo_multi: validation MAE of dy {last['val_mae_dy_m']:.3f} m beside the std of dy "
        f"{last['val_std_dy_m']:.3f} m ({last['val_samples']} validation frames; steering MAE "
        f"{last['val_mae_steering_deg']:.2f} deg) after {last['epoch']} epochs, "
        f"{time.perf_counter() - t0:.0f} s -> {out}"
    )
    write_json(out / "demo_summary.json", last)
    return last


def _contact_sheet(town: str, path: Path) -> None:
    from slamsteer.geometry import world_from_vehicle
    from slamsteer.io.atomic import write_image
    from slamsteer.sim.render import Renderer, StereoRig, weather_contact_sheet
    from slamsteer.sim.town import load_town

    town_ = load_town(town)
    x, y, yaw = (float(v) for v in town_.route().pose_at(120.0))
    rig = StereoRig(width=256, height=256)
    with Renderer(town_.scene(), 256, 256, rig.K) as renderer:
        sheet = weather_contact_sheet(
            renderer, rig.world_from_left(world_from_vehicle(x, y, yaw)), 256, rig.K
        )
    write_image(path, sheet, png_compression=9)


def _summary(out: Path, recorded, slam_map, label_report: dict, timings: dict) -> dict:
    metrics = slam_map.metrics
    base = metrics.get("loop_closed", {})
    return {
        "out": str(out),
        "runs": [{"name": r.path.name, "frames": r.frames, "status": r.status} for r in recorded],
        "map": {
            "base_run": slam_map.stats.get("base_run"),
            "reference_run": slam_map.reference_run,
            "keyframes": slam_map.stats.get("keyframes"),
            "landmarks": slam_map.stats.get("landmarks"),
            "loops_kept": slam_map.stats.get("loops_kept"),
            "base_run_ate_m": base.get("ate", {}).get("rmse_m"),
            "base_run_t_rel_pct": base.get("kitti", {}).get("t_rel_pct"),
            "base_run_r_rel_deg_per_100m": base.get("kitti", {}).get("r_rel_deg_per_100m"),
            "relocalized": slam_map.stats.get("relocalized_runs", {}),
            "relocalized_errors": {
                name: {
                    "share": v.get("relocalized_share"),
                    "share_beside_map": v.get("relocalized_share_beside_map"),
                    "beside_map_radius_m": v.get("beside_map_radius_m"),
                    "lateral_median_m_vs_base": v["relative_to_base"]["lateral_m"]["median"],
                    "position_median_m_vs_base": v["relative_to_base"]["position_m"]["median"],
                    "heading_median_deg_vs_base": v["relative_to_base"]["heading_deg"]["median"],
                    "lateral_median_m_absolute": v["absolute"]["lateral_m"]["median"],
                }
                for name, v in metrics.get("relocalized_runs", {}).items()
            },
        },
        "labels": label_report,
        "timings_s": timings,
    }


def _fmt(value, spec: str = ".3f") -> str:
    return "-" if value is None else format(value, spec)


def _markdown(report: dict) -> str:
    m = report["map"]
    lines = [
        "# slamsteer demo",
        "",
        "Runs: " + ", ".join(f"{r['name']} ({r['frames']} frames)" for r in report["runs"]),
        "",
        "## Map",
        f"- base run {m['base_run']}, reference (centermost) {m['reference_run']}; "
        f"{m['keyframes']} keyframes, {m['landmarks']} landmarks, {m['loops_kept']} loops kept",
        f"- base run VO + pose graph vs ground truth: ATE {_fmt(m['base_run_ate_m'])} m, "
        f"t_rel {_fmt(m['base_run_t_rel_pct'], '.2f')} %, "
        f"r_rel {_fmt(m['base_run_r_rel_deg_per_100m'], '.3f')} deg/100 m",
    ]
    for name, r in m["relocalized"].items():
        e = m["relocalized_errors"].get(name)
        line = (
            f"- {name}: {'relocalized' if r['relocalized'] else 'NOT relocalized'} "
            f"({100 * r['share']:.1f} % of {r['frames']} frames, {r['fps']:.1f} frames/s)"
        )
        if e and e.get("share_beside_map") is not None:
            line += (
                f"; {100 * e['share_beside_map']:.1f} % of the frames within "
                f"{e['beside_map_radius_m']:g} m of the base run's path"
            )
        if e:
            line += (
                f"; vs the base run beside it: lateral {100 * e['lateral_median_m_vs_base']:.1f} cm, "
                f"position {100 * e['position_median_m_vs_base']:.1f} cm, heading "
                f"{e['heading_median_deg_vs_base']:.3f} deg (medians); absolute lateral "
                f"{100 * e['lateral_median_m_absolute']:.1f} cm"
            )
        lines.append(line)
    lab = report["labels"]
    lines += ["", "## Labels", "```", _compact(lab), "```", "", "## Time (s)"]
    lines += [f"- {k}: {v:.1f}" for k, v in report["timings_s"].items()]
    return "\n".join(lines) + "\n"


def _compact(obj, depth: int = 0) -> str:
    """A short, readable dump of the label report's top-level numbers."""
    if not isinstance(obj, dict):
        return str(obj)
    rows = []
    for k, v in obj.items():
        if isinstance(v, dict) and depth < 1:
            rows.append(f"{k}:")
            rows += ["  " + ln for ln in _compact(v, depth + 1).splitlines()]
        elif isinstance(v, (int, float, str, bool)) or v is None:
            rows.append(f"{k}: {v:.4g}" if isinstance(v, float) else f"{k}: {v}")
    return "\n".join(rows)
