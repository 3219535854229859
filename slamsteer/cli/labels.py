"""``slamsteer labels``: steering labels from a map's poses (DESIGN.md sections 3 and 5)."""

from __future__ import annotations

from pathlib import Path

import typer

from slamsteer.cli.app import app, ray_option


@app.command("labels")
def labels_command(
    map_dir: Path = typer.Argument(
        ..., help="map folder from 'slamsteer build-map' (holds map.json)"
    ),
    out: Path = typer.Option(..., "--out", "-o", help="dataset folder to write"),
    dx: float | None = typer.Option(
        None, "--dx", help="fixed path distance of the paired poses, metres"
    ),
    alpha: float | None = typer.Option(
        None,
        "--alpha",
        help="delta = atan(alpha*dy), 1/m (default: wheelbase/dx^2; 2*wheelbase/dx^2 for --frame "
        "camera)",
    ),
    frame: str | None = typer.Option(
        None,
        "--frame",
        help="local frame: 'motion' (previous relative translation, the paper) or 'camera' "
        "(heading)",
    ),
    wheelbase: float | None = typer.Option(
        None,
        "--wheelbase",
        help="wheelbase L of the bicycle model, metres (default: the runs' meta.json, else 2.7)",
    ),
    reference: str | None = typer.Option(
        None,
        "--reference",
        help="reference run name, or 'auto' for the centermost run (default: map.json's)",
    ),
    config: Path | None = typer.Option(
        None, "--config", help="LabelConfig YAML; flags override its keys"
    ),
    no_images: bool = typer.Option(
        False, "--no-images", help="write labels and report only, no 128x128 images"
    ),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="replace an existing dataset in --out"
    ),
    ray: str | None = ray_option("Write each run's images"),
) -> None:
    """Label every frame of every run of a map: fixed-dx pairs, local frame, dy to the reference
    run, steering atan(alpha*dy), command; writes labels.parquet, images/, report.json/.png,
    config.yaml."""
    from slamsteer.fleet import label_images_fleet, make_executor
    from slamsteer.labels.config import LabelConfig
    from slamsteer.labels.dataset import build_dataset

    cfg = LabelConfig.load(config) if config else LabelConfig()
    updates = {
        k: v
        for k, v in {"dx_m": dx, "alpha": alpha, "frame": frame, "wheelbase_m": wheelbase}.items()
        if v is not None
    }
    cfg = LabelConfig.from_dict({**cfg.model_dump(), **updates}, source="command line")
    with make_executor(ray) as executor:
        report = build_dataset(
            map_dir,
            out,
            cfg,
            overwrite=overwrite,
            images=not no_images,
            reference=reference,
            images_writer=None if ray is None else label_images_fleet(executor),
        )
    o = report["overall"]
    if report.get("wheelbase_note"):
        typer.echo(f"note: {report['wheelbase_note']}")
    typer.echo(
        f"{report['frames_labelled']} of {report['frames_total']} frames labelled (reference run "
        f"{report['reference_run']}, dx {cfg.dx_m:g} m, alpha {report['alpha']:.4f} 1/m) -> {out}"
    )
    if o.get("dy_mae_m") is not None:
        typer.echo(
            f"dy vs GT: MAE {100 * o['dy_mae_m']:.2f} cm, correlation {o.get('dy_correlation')}"
        )
    r, own = report["reference_run_metrics"], report["own_path"]["overall"]
    if o.get("sign_agreement_turning") is not None:
        parts = [
            f"reference run {100 * r['sign_agreement_turning']:.1f} % of {r['frames_turning']}"
            if r.get("sign_agreement_turning") is not None
            else None,
            f"every run on its own path {100 * own['sign_agreement_turning']:.1f} % of "
            f"{own['frames_turning']}"
            if own.get("sign_agreement_turning") is not None
            else None,
            f"all labels {100 * o['sign_agreement_turning']:.1f} % of {o['frames_turning']} "
            "(other runs steer back to the reference)",
        ]
        typer.echo(
            "steering sign vs the true steering on turning frames: "
            + "; ".join(p for p in parts if p)
        )
    choice = report.get("dx_choice") or {}
    if choice.get("dx_m") is not None and choice["dx_m"] != cfg.dx_m:
        typer.echo(
            f"note: the report's dx sweep prefers dx = {choice['dx_m']:g} m (report.json dx_choice)"
        )
    typer.echo(f"commands: {report['commands']}")
