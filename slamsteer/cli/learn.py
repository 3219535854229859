"""``slamsteer train`` (the steering network) and ``slamsteer labels-gt`` (ground-truth labels
for the oracle)."""

from __future__ import annotations

from pathlib import Path

import typer

from slamsteer.cli.app import app


@app.command("train")
def train_command(
    config: Path = typer.Argument(..., help="training config YAML (training/*.yaml)"),
    data: Path | None = typer.Option(
        None, "--data", help="labels dataset folder (overrides the config's data)"
    ),
    out: Path | None = typer.Option(
        None, "--out", "-o", help="output folder (default out/train/<config name>)"
    ),
    epochs: int | None = typer.Option(None, "--epochs", min=1, help="number of epochs"),
    resume: bool = typer.Option(False, "--resume", help="continue the run in --out"),
    sets: list[str] = typer.Option([], "--set", help="KEY=VALUE override of a config key"),
) -> None:
    """Train the FEM + SAP steering network: writes best.pt, last.pt, metrics.jsonl,
    config.yaml (the values used) and model.onnx."""
    from slamsteer.errors import UserError
    from slamsteer.learn.config import TrainConfig
    from slamsteer.learn.trainer import train

    if not config.is_file():
        raise UserError(f"{config}: no such training config")
    cfg = TrainConfig.load(config).with_overrides(list(sets))
    updates = {"data": str(data) if data is not None else None, "epochs": epochs}
    updates = {k: v for k, v in updates.items() if v is not None}
    if updates:
        cfg = TrainConfig.from_dict({**cfg.model_dump(), **updates}, source="command line")
    out = out if out is not None else Path("out/train") / config.stem
    last = train(cfg, out, resume=resume)
    if last:
        typer.echo(
            f"{cfg.model} ({cfg.target_column}) epoch {last['epoch']}: val MAE dy "
            f"{last['val_mae_dy_m']:.4f} m beside the std of dy {last['val_std_dy_m']:.4f} m, "
            f"steering {last['val_mae_steering_deg']:.2f} deg beside the std "
            f"{last.get('val_std_steering_deg', float('nan')):.2f} deg; "
            f"{last['samples_per_s']:.0f} samples/s -> {out}"
        )


@app.command("labels-gt")
def labels_gt_command(
    runs: list[Path] = typer.Argument(..., help="recorded run folders (each with gt/)"),
    out: Path = typer.Option(..., "--out", "-o", help="dataset folder to write"),
    dx: float | None = typer.Option(None, "--dx", help="fixed path distance, metres"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace a dataset in --out"),
) -> None:
    """Labels from the runs' ground truth (true steering, true dy to the run's own path, command
    from the route), any weather: the oracle's data. Same layout as 'slamsteer labels'."""
    from slamsteer.labels.config import LabelConfig
    from slamsteer.labels.gt_dataset import build_gt_dataset

    cfg = LabelConfig() if dx is None else LabelConfig(dx_m=dx)
    report = build_gt_dataset(runs, out, cfg, overwrite=overwrite)
    typer.echo(
        f"{report['frames_labelled']} of {report['frames_total']} frames of {len(runs)} runs "
        f"labelled from ground truth (weathers: {', '.join(report['weathers'])}) -> {out}"
    )
