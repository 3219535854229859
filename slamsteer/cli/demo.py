"""``slamsteer demo``: the whole pipeline on the embedded default town, down to a report.

record (simulator) -> contact sheet of the 15 weathers -> build-map (VO, pose graph, the other
runs relocalized) -> labels -> training of vo_multi -> closed loop (that model, or the one
given with ``--model``, against the bounds pure pursuit and zero steering). Each stage writes
its usual folder under ``--out``; a stage whose output is already complete is skipped, so an
interrupted demo resumes where it stopped.

The drives: 55 s at 15 fps (825 frames each, about as many as the former 25 s at 30 fps) so
that each covers town1's first left turn (at about 148 m of its route) and its first right
turn (about 243 m): a model trained on them has seen turns of both directions
(:func:`drive_commands` counts them from the ground truth, by the labels' command rule).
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
    seconds: float = typer.Option(
        55.0, min=1.0, help="Length of each drive in seconds (55 s: a left and a right turn)."
    ),
    weather: str = typer.Option("CloudyNoon", help="Weather of the drives."),
    size: int = typer.Option(512, help="Image width = height (pixels)."),
    fps: float = typer.Option(15.0, help="Frames per second of the recording."),
    seed: int = typer.Option(0, min=0, help="Picks the drivers."),
    model: Path | None = typer.Option(
        None,
        "--model",
        help="Checkpoint for the closed-loop step (default: the demo's trained OUT/train/best.pt).",
    ),
    drive_episodes: int = typer.Option(
        24, min=1, help="Closed-loop episodes per controller (turns of both directions first)."
    ),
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

    console.rule(f"1/6 record {runs} drives of {seconds:.0f} s in {town} ({weather})")
    from slamsteer.sim.record import RecordConfig, record

    t0 = time.perf_counter()
    rec_config = RecordConfig(
        town=town, runs=runs, weather=weather, seconds=seconds, seed=seed, fps=fps, size=size
    )
    recorded = record(rec_config, out / "runs", overwrite=True, progress=progress)
    timings["record"] = time.perf_counter() - t0
    run_dirs = [r.path for r in recorded]

    console.rule("2/6 contact sheet of the 15 weathers")
    t0 = time.perf_counter()
    sheet = out / "weathers.png"
    if not sheet.is_file():
        _contact_sheet(town, sheet)
    timings["contact_sheet"] = time.perf_counter() - t0

    console.rule("3/6 build the shared map (VO + pose graph, other runs relocalized)")
    from slamsteer.analysis import evaluate_map
    from slamsteer.mapping.build import build_map
    from slamsteer.mapping.store import load_map

    t0 = time.perf_counter()
    map_dir = out / "map"
    if not (map_dir / "map.json").is_file():
        build_map(run_dirs, map_dir, progress=progress)
    if not (map_dir / "metrics.json").is_file():
        evaluate_map(map_dir)
    slam_map = load_map(map_dir)
    timings["build_map"] = time.perf_counter() - t0

    console.rule("4/6 labels")
    from slamsteer.labels.dataset import build_dataset

    t0 = time.perf_counter()
    dataset = out / "dataset"
    if (dataset / "report.json").is_file():
        import json

        label_report = json.loads((dataset / "report.json").read_text())
    else:
        label_report = build_dataset(map_dir, dataset, overwrite=True, progress=progress)
    timings["labels"] = time.perf_counter() - t0

    console.rule("5/6 train vo_multi on the labels")
    t0 = time.perf_counter()
    training = train_vo_multi(dataset, out / "train", console, progress)
    timings["train"] = time.perf_counter() - t0

    console.rule("6/6 closed loop: the model against pure pursuit and zero steering")
    t0 = time.perf_counter()
    closed_loop = closed_loop_step(
        out / "drive",
        town,
        weather,
        model_checkpoint=model if model is not None else out / "train" / "best.pt",
        episodes=drive_episodes,
        seed=seed,
    )
    timings["closed_loop"] = time.perf_counter() - t0

    report = _summary(out, recorded, slam_map, label_report, timings)
    report["drive_commands"] = drive_commands(run_dirs)
    report["closed_loop"] = closed_loop
    report["training"] = training
    write_json(out / "report.json", report)
    write_text(out / "report.md", _markdown(report))
    console.print(_markdown(report), markup=False, highlight=False)
    console.print(f"report: {out / 'report.md'}")


#: The demo's short training schedule (training/vo_multi.yaml's values otherwise).
DEMO_TRAIN_EPOCHS = 8


def _demo_block_m(dataset: Path, default_m: float = 10.0) -> float:
    """The split's block length for the demo's drives: the default 10 m where the labelled
    route is long enough for validation blocks (TrainConfig's val_offset 5 of every 10), else
    short enough that about two cycles of blocks fit (``--seconds 3`` drives cover ~15 m)."""
    import numpy as np
    import pyarrow.parquet as pq

    route_s = pq.read_table(dataset / "labels.parquet", columns=["route_s"])["route_s"]
    values = np.asarray(route_s.to_numpy(zero_copy_only=False), dtype=np.float64)
    extent = float(np.nanmax(values) - np.nanmin(values)) if len(values) else 0.0
    return default_m if extent >= 20 * default_m else max(extent / 20.0, 0.1)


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
    cfg = TrainConfig(
        data=str(dataset),
        epochs=DEMO_TRAIN_EPOCHS,
        progress=progress,
        block_m=_demo_block_m(dataset),
    )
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


def drive_commands(run_dirs: list[Path]) -> dict[str, dict[str, int]]:
    """Frames per command (left, straight, right) of each recorded drive, from its ground-truth
    path (``gt/vehicle.csv``) by the labels' command rule (default horizon and threshold)."""
    import numpy as np

    from slamsteer.labels.command import COMMANDS, commands_from_heading, heading_change
    from slamsteer.labels.config import LabelConfig
    from slamsteer.labels.pairs import ArcPath

    cfg = LabelConfig()
    out = {}
    for run in run_dirs:
        v = np.genfromtxt(run / "gt" / "vehicle.csv", delimiter=",", names=True)
        path = ArcPath.from_xy(np.stack([v["x"], v["y"]], axis=1))
        change = heading_change(path, path.s, cfg.dx_m, cfg.command_horizon_m)
        cmd = commands_from_heading(change, cfg.turn_threshold_deg)
        counts = np.bincount(cmd, minlength=3)
        out[run.name] = {name: int(c) for name, c in zip(COMMANDS, counts)}
    return out


def closed_loop_step(
    out: Path,
    town: str,
    weather: str,
    model_checkpoint: Path | None = None,
    episodes: int = 24,
    seed: int = 0,
) -> dict:
    """Closed-loop in-lane ratio of ``model_checkpoint`` (the demo's trained model; None: only
    the bounds) against pure pursuit (upper bound) and zero steering (lower bound), on the
    first ``episodes`` episodes of ``town`` (turns of both directions first). Each controller
    writes ``out/<name>/`` (summary.json, episodes.parquet, topdown.png); a folder whose
    summary matches is reused. Returns {name: {in_lane, low, high, left_road, episodes, ...}}."""
    import json

    from slamsteer.drive import DriveConfig, load_controller, make_episodes, run_episodes
    from slamsteer.drive.output import identity, write_outputs
    from slamsteer.sim.town import load_town

    config = DriveConfig(town=town, weather=weather, episodes=episodes, seed=seed)
    town_ = load_town(town)
    eps = make_episodes(town_, config)
    controllers = [("pure-pursuit", "pure-pursuit"), ("zero", "zero")]
    if model_checkpoint is not None:
        controllers.insert(0, ("model", str(model_checkpoint)))
    rows = {}
    for name, spec in controllers:
        folder = out / name
        summary_path = folder / "summary.json"
        summary = None
        if summary_path.is_file():
            summary = json.loads(summary_path.read_text())
            if summary.get("identity") != identity(spec, config):
                summary = None
        if summary is None:
            t0 = time.perf_counter()
            result = run_episodes(load_controller(spec, town_.lane_width), eps, config, town_)
            summary = write_outputs(folder, spec, config, town_, result, time.perf_counter() - t0)
        m = summary["metrics"]
        rows[name] = {
            "controller": spec,
            "episodes": summary["episodes"],
            "in_lane": m["in_lane"]["value"],
            "in_lane_low": m["in_lane"]["low"],
            "in_lane_high": m["in_lane"]["high"],
            "left_road": m["left_road"]["value"],
            "autonomy": m["autonomy"]["value"],
            "lateral_abs_mean_m": m["lateral_abs_mean_m"]["value"],
            "by_manoeuvre": {k: v["in_lane"] for k, v in summary["by_manoeuvre"].items()},
            "steps_per_s": summary["steps_per_s"],
            "topdown": str((folder / "topdown.png").relative_to(out.parent)),
        }
    return rows


def _contact_sheet(town: str, path: Path) -> None:
    from slamsteer.sim.render import town_contact_sheet

    town_contact_sheet(path, town, s=120.0, size=256)


def _summary(out: Path, recorded, slam_map, label_report: dict, timings: dict) -> dict:
    import dataclasses

    from slamsteer.analysis import MapEvaluation
    from slamsteer.mapping.store import MapStats

    evaluation = MapEvaluation.from_metrics(slam_map.metrics)
    stats = MapStats.from_stats(slam_map.stats)
    base = evaluation.loop_closed
    return {
        "out": str(out),
        "runs": [{"name": r.path.name, "frames": r.frames, "status": r.status} for r in recorded],
        "map": {
            "base_run": slam_map.base_run,
            "reference_run": slam_map.reference_run,
            "keyframes": stats.keyframes,
            "landmarks": stats.landmarks,
            "loops_kept": stats.loops_kept,
            "base_run_ate_m": None if base is None else base.ate_rmse_m,
            "base_run_t_rel_pct": None if base is None else base.t_rel_pct,
            "base_run_r_rel_deg_per_100m": None if base is None else base.r_rel_deg_per_100m,
            "relocalized": {
                name: dataclasses.asdict(run) for name, run in stats.relocalized_runs.items()
            },
            "relocalized_errors": {
                name: dataclasses.asdict(score) for name, score in evaluation.relocalized.items()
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
                f"; vs the base run beside it: lateral {100 * e['lateral_median_m_vs_base']:.1f} "
                f"cm, position {100 * e['position_median_m_vs_base']:.1f} cm, heading "
                f"{e['heading_median_deg_vs_base']:.3f} deg (medians); absolute lateral "
                f"{100 * e['lateral_median_m_absolute']:.1f} cm"
            )
        lines.append(line)
    lines += _labels_markdown(report)
    lines += _training_markdown(report)
    lines += _closed_loop_markdown(report)
    lines += ["", "## Time (s)", "", "| stage | s |", "|---|---:|"]
    lines += [f"| {k} | {v:.1f} |" for k, v in report["timings_s"].items()]
    return "\n".join(lines) + "\n"


def _labels_markdown(report: dict) -> list[str]:
    """The labels as a short table (frames, commands, agreement with ground truth) and the
    label report's plot (labels against ground truth)."""
    lab = report["labels"]
    ov = lab.get("overall", {})
    lines = ["", "## Labels", "", "| quantity | value |", "|---|---:|"]
    lines.append(f"| frames labelled | {lab.get('frames_labelled')} of {lab.get('frames_total')} |")
    cmds = lab.get("commands", {})
    lines.append(
        "| commands (left / straight / right) | "
        + " / ".join(str(cmds.get(c, 0)) for c in ("left", "straight", "right"))
        + " |"
    )
    for key, label, scale, unit in (
        ("dy_mae_m", "dy error vs ground truth (MAE)", 100.0, "cm"),
        ("dy_correlation", "dy correlation with ground truth", 1.0, ""),
        ("sign_agreement_turning", "steering sign agreement in turns", 100.0, "%"),
        ("steering_mae_deg", "steering error (MAE)", 1.0, "deg"),
    ):
        v = ov.get(key)
        lines.append(f"| {label} | {_fmt(None if v is None else scale * v, '.2f')} {unit} |")
    lines.append(f"| alpha (dy -> steering) | {_fmt(lab.get('alpha'), '.3f')} 1/m |")
    drives = report.get("drive_commands") or {}
    if drives:
        lines += [
            "",
            "| drive | left | straight | right (frames, ground truth) |",
            "|---|---:|---:|---:|",
        ]
        for run, c in drives.items():
            lines.append(f"| {run} | {c['left']} | {c['straight']} | {c['right']} |")
    lines += ["", "![labels against ground truth](dataset/report.png)"]
    return lines


def _training_markdown(report: dict) -> list[str]:
    """The demo model's offline validation error beside the spread of its target."""
    t = report.get("training")
    if not t:
        return []
    return [
        "",
        "## Training (vo_multi, offline; the closed loop below is what counts)",
        "",
        "| epochs | validation frames | MAE of dy | std of dy | steering MAE |",
        "|---:|---:|---:|---:|---:|",
        f"| {t['epoch']} | {t['val_samples']} | {100 * t['val_mae_dy_m']:.1f} cm | "
        f"{100 * t['val_std_dy_m']:.1f} cm | {t['val_mae_steering_deg']:.2f} deg |",
    ]


def _closed_loop_markdown(report: dict) -> list[str]:
    """The closed-loop in-lane ratio of the model against the bounds, and their top-down plots."""
    rows = report.get("closed_loop") or {}
    if not rows:
        return []
    lines = [
        "",
        "## Closed loop (share of control steps in the own lane, 95 % interval over episodes)",
        "",
        "| controller | episodes | in lane | left / straight / right | left the road | autonomy |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, r in rows.items():
        bm = r["by_manoeuvre"]
        per = " / ".join(_fmt(bm.get(k), ".2f") for k in ("left", "straight", "right"))
        lines.append(
            f"| {name} | {r['episodes']} | {r['in_lane']:.3f} [{r['in_lane_low']:.3f}, "
            f"{r['in_lane_high']:.3f}] | {per} | {100 * r['left_road']:.0f} % | "
            f"{r['autonomy']:.3f} |"
        )
    if "model" not in rows:
        lines += ["", "(no model checkpoint given to the demo: the bounds only)"]
    lines += [""] + [f"![{name}]({r['topdown']})" for name, r in rows.items()]
    return lines
