"""``slamsteer metrics GT EST``: KITTI devkit, ATE, RPE and drift of two trajectory files."""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path

import typer

from slamsteer.cli.app import app


class Align(StrEnum):
    se3 = "se3"
    sim3 = "sim3"
    none = "none"


class DeltaUnit(StrEnum):
    frames = "frames"
    m = "m"


def _fmt(value: object, digits: int = 4) -> str:
    if value is None:
        return "-"
    value = float(value)  # type: ignore[arg-type]
    return "nan" if value != value else f"{value:.{digits}f}"


@app.command("metrics")
def metrics_command(
    gt: Path = typer.Argument(
        ..., help="Ground-truth trajectory (KITTI 12 numbers a line, or TUM 't x y z qx qy qz qw')."
    ),
    est: Path = typer.Argument(
        ..., help="Estimated trajectory, KITTI or TUM (told apart by column count)."
    ),
    align: Align = typer.Option(
        Align.se3,
        "--align",
        help="Alignment of EST to GT for ATE: Umeyama SE(3), Sim(3) (with scale), or none.",
    ),
    segments: str = typer.Option(
        "auto",
        "--segments",
        help="KITTI devkit segment lengths in metres: '100,200,...', 'kitti' (100..800), 'short' "
        "(5..50), or 'auto' (kitti if the GT path exceeds 100 m, else short).",
    ),
    step: int = typer.Option(
        10, "--step", min=1, help="Devkit: a segment starts every STEP frames (10 in the devkit)."
    ),
    rpe_delta: float = typer.Option(1.0, "--rpe-delta", help="RPE pair distance, in --rpe-unit."),
    rpe_unit: DeltaUnit = typer.Option(
        DeltaUnit.frames, "--rpe-unit", help="Unit of --rpe-delta: frames or m (path metres)."
    ),
    max_time_diff: float = typer.Option(
        0.01,
        "--max-time-diff",
        help="TUM association: largest time difference (s) of a matched pair.",
    ),
    json_out: Path | None = typer.Option(
        None, "--json", help="Also write all metrics to this JSON file (atomically)."
    ),
) -> None:
    """Compare an estimated trajectory with the ground truth.

    Prints KITTI devkit t_rel (%) and r_rel (deg/100 m), ATE RMSE after alignment (m, deg),
    RPE (m, deg per pair) and the final drift (% of the GT path length). Two TUM files are
    associated by timestamp; otherwise both must have one pose per frame.
    """
    from rich.console import Console
    from rich.table import Table

    from slamsteer.errors import UserError
    from slamsteer.io.atomic import write_json
    from slamsteer.metrics import load_pose_pair, parse_segments, trajectory_metrics

    if rpe_unit is DeltaUnit.frames and (rpe_delta < 1 or rpe_delta != int(rpe_delta)):
        raise UserError(
            f"--rpe-delta {rpe_delta:g}: must be a positive whole number of frames with --rpe-unit "
            "frames"
        )
    if rpe_delta <= 0:
        raise UserError(f"--rpe-delta {rpe_delta:g}: must be positive")
    if json_out is not None and json_out.is_dir():
        raise UserError(
            f"--json {json_out}: is a folder; give a file name such as {json_out / 'metrics.json'}"
        )
    seg = segments if segments.strip().lower() == "auto" else parse_segments(segments)
    pair = load_pose_pair(gt, est, max_time_diff)
    if align is not Align.none and len(pair.gt) < 3:
        raise UserError(
            f"{gt} and {est}: {len(pair.gt)} associated poses; --align {align.value} needs at "
            "least 3"
        )
    try:
        result = trajectory_metrics(
            pair.gt,
            pair.est,
            align.value,
            seg,
            step,
            int(rpe_delta) if rpe_unit is DeltaUnit.frames else rpe_delta,
            rpe_unit.value,
        )
    except ValueError as exc:
        raise UserError(f"{gt} and {est}: {exc}") from None
    result["files"] = {
        "gt": str(gt),
        "est": str(est),
        "gt_poses": pair.gt_count,
        "est_poses": pair.est_count,
        "associated": len(pair.gt),
    }

    kitti, ate_res, rpe_res, drift = result["kitti"], result["ate"], result["rpe"], result["drift"]
    table = Table(
        title=f"{est.name} vs {gt.name}: {len(pair.gt)} poses, GT path "
        f"{result['path_length_m']:.2f} m"
    )
    table.add_column("metric")
    table.add_column("value", justify="right")
    table.add_column("unit")
    lengths = ",".join(f"{v:g}" for v in kitti["lengths_m"])
    table.add_row(
        f"t_rel (devkit, {kitti['num_segments']} segments of {lengths} m)",
        _fmt(kitti["t_rel_pct"]),
        "%",
    )
    table.add_row("r_rel (devkit)", _fmt(kitti["r_rel_deg_per_100m"]), "deg/100 m")
    table.add_row(f"ATE RMSE ({align.value})", _fmt(ate_res.get("rmse_m")), "m")
    if "rot_deg" in ate_res:
        table.add_row(f"ATE rotation RMSE ({align.value})", _fmt(ate_res["rot_deg"]["rmse"]), "deg")
        if align is Align.sim3:
            table.add_row("Sim(3) scale", _fmt(ate_res["alignment"]["scale"], 6), "")
    delta = f"{rpe_res['delta']:g} {rpe_res['unit']}"
    table.add_row(
        f"RPE translation RMSE (delta {delta}, {rpe_res['num_pairs']} pairs)",
        _fmt(rpe_res["trans_m"]["rmse"]),
        "m",
    )
    table.add_row(f"RPE rotation RMSE (delta {delta})", _fmt(rpe_res["rot_deg"]["rmse"]), "deg")
    table.add_row("final drift (start-aligned end-point error)", _fmt(drift["trans_m"]), "m")
    table.add_row("final drift / GT path length", _fmt(drift["trans_pct"]), "%")
    table.add_row("final rotation drift", _fmt(drift["rot_deg"]), "deg")
    Console().print(table)
    if json_out is not None:
        write_json(json_out, result)
        Console(stderr=True).print(f"wrote {json_out}")
