"""Quality of the labels against ground truth (analysis only) and the choice of dx.

Metrics (all measured, none assumed):

- ``dy`` from the map's poses vs ``gt_dy``, the same label computed from the runs' ground-truth
  poses with the same reference run: MAE (m), RMSE, correlation;
- steering ``atan(alpha dy)`` vs the simulator's true steering (``gt/vehicle.csv``): sign agreement
  on frames turning by more than ``turn_deg`` (2 deg), MAE (deg) on the reference run, where the
  label and the true steering describe the same path (other runs' labels point back to the
  reference, by design not to their own path); and every run labelled against its own path
  ("own path") vs its true steering, the check of the label geometry on every run;
- the command distribution.
"""

from __future__ import annotations

import numpy as np

#: Frames whose true steering exceeds this (deg) count for the sign agreement.
TURN_DEG = 2.0
TARGET_DY_MAE_M = 0.01
TARGET_SIGN_AGREEMENT = 0.98
#: Dots drawn per scatter panel of the report plot (a fixed random subset beyond that).
MAX_POINTS = 3000


def _f(x: float | np.floating | None) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def label_metrics(
    dy: np.ndarray,
    gt_dy: np.ndarray,
    steering_rad: np.ndarray,
    gt_steering_rad: np.ndarray,
    turn_deg: float = TURN_DEG,
) -> dict:
    """Agreement of labels with ground truth; ``gt_*`` (M,) with NaN where unknown."""
    dy, gt_dy = np.asarray(dy, float), np.asarray(gt_dy, float)
    steering_rad, gt_steering_rad = (
        np.asarray(steering_rad, float),
        np.asarray(gt_steering_rad, float),
    )
    out: dict = {"frames": len(dy)}
    m = np.isfinite(gt_dy)
    out["frames_with_gt_dy"] = int(m.sum())
    if m.any():
        err = dy[m] - gt_dy[m]
        out["dy_mae_m"] = _f(np.abs(err).mean())
        out["dy_rmse_m"] = _f(np.sqrt((err**2).mean()))
        out["dy_max_abs_err_m"] = _f(np.abs(err).max())
        ok = m.sum() >= 3 and dy[m].std() > 0 and gt_dy[m].std() > 0
        out["dy_correlation"] = _f(np.corrcoef(dy[m], gt_dy[m])[0, 1]) if ok else None
    s = np.isfinite(gt_steering_rad)
    out["frames_with_gt_steering"] = int(s.sum())
    if s.any():
        turning = s & (np.abs(np.nan_to_num(gt_steering_rad)) > np.radians(turn_deg))
        out["frames_turning"] = int(turning.sum())
        out["sign_agreement_turning"] = (
            _f(np.mean(np.sign(steering_rad[turning]) == np.sign(gt_steering_rad[turning])))
            if turning.any()
            else None
        )
        out["steering_mae_deg"] = _f(
            np.degrees(np.abs(steering_rad[s] - gt_steering_rad[s]).mean())
        )
    return out


def command_counts(command: np.ndarray) -> dict[str, int]:
    names, counts = np.unique(np.asarray(command, dtype=object).astype(str), return_counts=True)
    return {str(n): int(c) for n, c in zip(names, counts)}


def choose_dx(sweep: list[dict], min_lookahead_m: float) -> dict:
    """The dx of a sweep with the smallest steering MAE vs the true steering on the reference run
    among the dx values that pass two checks; the reason in words.

    - own-path sign agreement: every run labelled against its own path agrees in sign with the
      steering its driver used on >= TARGET_SIGN_AGREEMENT of turning frames (the label geometry);
    - lookahead: a label pulls a run that is ``e`` to the side of the reference back with
      ``delta ~ L e / dx^2``, the command of pure pursuit with lookahead ``sqrt(2) dx``; that must
      be at least ``min_lookahead_m`` (shorter lookaheads make a follower oscillate).
    """
    scored = [r for r in sweep if r.get("reference_steering_mae_deg") is not None]
    if not scored:
        return {"dx_m": None, "reason": "no ground-truth steering: the sweep cannot rank dx values"}
    passing = [
        r
        for r in scored
        if (r.get("own_path_sign_agreement_turning") or 0.0) >= TARGET_SIGN_AGREEMENT
        and np.sqrt(2.0) * r["dx_m"] >= min_lookahead_m - 1e-9
    ]
    pool = passing or scored
    best = min(pool, key=lambda r: r["reference_steering_mae_deg"])
    reason = (
        f"dx = {best['dx_m']:g} m has the smallest steering error on the reference run "
        f"({best['reference_steering_mae_deg']:.3f} deg MAE vs the simulator's steering)"
        + (
            " among the dx values whose own-path sign agreement on turning frames is >= "
            f"{TARGET_SIGN_AGREEMENT:.0%} and whose implied pure-pursuit lookahead sqrt(2) dx is "
            f">= {min_lookahead_m:g} m"
            if passing
            else " (no dx passed the sign and lookahead checks)"
        )
        + "; a shorter dx follows the driven curvature more closely but pulls other runs back to "
        "the reference harder (alpha = L/dx^2) and amplifies pose noise, a longer one averages the "
        "curve over 2 dx and loses 2 dx of every run"
    )
    return {"dx_m": best["dx_m"], "reason": reason}


def plot_report(path, rows: dict, sweep: list[dict]) -> None:
    """A 2x2 PNG: dy vs gt_dy, steering vs true steering, command counts, dx sweep."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from slamsteer.io.atomic import atomic_open

    n = len(rows["run"])
    sub = np.zeros(n, dtype=bool)  # at most MAX_POINTS dots per panel (drawing dominates otherwise)
    sub[np.random.default_rng(0).permutation(n)[:MAX_POINTS]] = True
    fig = Figure(figsize=(11, 9))  # no pyplot: headless, no global state, fast import
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2)
    runs = np.asarray(rows["run"], dtype=object)
    gt_dy = np.asarray(rows["gt_dy"], float)
    gt_st = np.asarray(rows["gt_steering_rad"], float)
    ax = axes[0, 0]
    for name in sorted(set(runs)):
        m = (runs == name) & np.isfinite(gt_dy) & sub
        if m.any():
            ax.plot(gt_dy[m], rows["dy"][m], ".", ms=2, label=name)
    ax.set_xlabel("dy from GT poses (m)")
    ax.set_ylabel("dy from map poses (m)")
    ax.set_title("lateral offset label: map vs GT")
    lim = (
        np.nanmax(np.abs(np.concatenate([rows["dy"], np.nan_to_num(gt_dy)]))) if len(runs) else 1.0
    )
    ax.plot([-lim, lim], [-lim, lim], "k--", lw=0.8)
    if len(set(runs)) <= 10:
        ax.legend(fontsize=7, markerscale=3)
    ax = axes[0, 1]
    is_ref = np.asarray(rows["is_reference"], dtype=bool)
    for mask, colour, label in (
        (~is_ref, "tab:blue", "other runs"),
        (is_ref, "tab:red", "reference run"),
    ):
        m = np.isfinite(gt_st) & sub & mask
        if m.any():
            ax.plot(
                np.degrees(gt_st[m]),
                np.degrees(rows["steering_rad"][m]),
                ".",
                ms=2,
                color=colour,
                label=label,
            )
    ax.legend(fontsize=7, markerscale=3)
    ax.set_xlabel("simulator steering (deg)")
    ax.set_ylabel("label steering atan(alpha dy) (deg)")
    ax.set_title("steering label vs true steering")
    ax = axes[1, 0]
    counts = command_counts(rows["command"])
    ax.bar(list(counts), list(counts.values()))
    ax.set_title("command distribution")
    ax = axes[1, 1]
    pts = [(r["dx_m"], r.get("reference_steering_mae_deg"), r.get("dy_mae_m")) for r in sweep]
    pts = [p for p in pts if p[1] is not None]
    if pts:
        ax.plot(
            [p[0] for p in pts],
            [p[1] for p in pts],
            "o-",
            label="steering MAE, reference run (deg)",
        )
        ax.plot(
            [p[0] for p in pts], [100 * (p[2] or 0) for p in pts], "s-", label="dy MAE vs GT (cm)"
        )
        ax.legend(fontsize=8)
    ax.set_xlabel("dx (m)")
    ax.set_title("dx sweep")
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.07, top=0.95, wspace=0.25, hspace=0.3)
    with atomic_open(path, "wb") as handle:
        fig.savefig(handle, format="png", dpi=90)
