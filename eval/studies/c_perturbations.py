"""(c) Steering perturbations of increasing percentage added to the command, per k, averaged
over the camera positions of (b); (d) their mean and spread per k.

A perturbation of p % (``DriveConfig.perturb_pct``): the control steps are cut into bursts of
``perturb_burst_s``; each burst is perturbed with probability p/100 by ``perturb_deg`` of
random sign added to the controller's steering (seeded per episode; 0 % is no perturbation,
bit-identical to a drive without one). (c) pools the episodes of all camera positions of one
(k, p) into one in-lane ratio with its interval; (d) gives per k the mean over p > 0 of those
ratios and their spread (standard deviation over the camera positions, per p, averaged).
"""

from __future__ import annotations

import numpy as np

from eval.studies import common
from eval.studies.b_trajectories_camera import camera_config, ks

STUDY = "c_perturbations"
STUDY_D = "d_perturbation_spread"
PCTS = (0.0, 10.0, 20.0, 30.0, 40.0, 50.0)
QUICK_PCTS = (0.0, 30.0)
#: The camera positions (c) averages over: the training mount and one change per axis of (b)
#: (all nine of (b) would make (c) alone 450 drives of the full suite).
CAMERAS = (("none", 0.0), ("yaw", 5.0), ("pitch", 5.0), ("y", 0.5))
#: k values of (c) in the full suite (those the data has).
KS = (1, 2, 4, 6, 8, 10)


def run(ctx: common.Context) -> dict:
    settings = ctx.settings
    if ctx.data.get("town1", "labels") is None:
        return common.skipped(STUDY, "needs town1's labels", ctx.results)
    pcts = QUICK_PCTS if settings.quick else PCTS
    cams = (("none", 0.0),) if settings.quick else CAMERAS
    rows: dict[int, dict[float, dict]] = {}
    k_values = ks(ctx) if settings.quick else [k for k in ks(ctx) if k in KS]
    for k in k_values:
        cell = ctx.model("vo_k", STUDY, k=k)
        rows[k] = {}
        for pct in pcts:
            per_cam = [
                ctx.drive(
                    STUDY, f"vo_k{k}", cell["checkpoint"],
                    camera_config(settings, axis, value, main=False, perturb_pct=pct),
                )
                for axis, value in cams
            ]  # fmt: skip
            rows[k][pct] = {
                "pooled": common.pooled_in_lane(per_cam),
                "per_camera": {
                    f"{a}={v:g}": c["in_lane"]["value"] for (a, v), c in zip(cams, per_cam)
                },
            }
    doc = {
        "study": STUDY,
        "quick": settings.quick,
        "episodes_per_cell": settings.episodes,
        "only_ks": None if settings.ks is None else list(settings.ks),
        "cameras": [f"{a}={v:g}" for a, v in cams],
        "perturb": {
            "pct": list(pcts),
            "deg": common.drive_config(settings).perturb_deg,
            "burst_s": common.drive_config(settings).perturb_burst_s,
        },
        "k": {str(k): {f"{p:g}": r for p, r in rows[k].items()} for k in rows},
    }
    common.write_result(STUDY, doc, ctx.results)
    spread = {}
    for k, by_pct in rows.items():
        on = [p for p in by_pct if p > 0]
        means = [by_pct[p]["pooled"]["value"] for p in on]
        stds = [float(np.std(list(by_pct[p]["per_camera"].values()))) for p in on]
        spread[str(k)] = {
            "mean_in_lane_perturbed": float(np.mean(means)) if means else None,
            "spread_over_pct": float(np.std(means)) if means else None,
            "spread_over_cameras": float(np.mean(stds)) if stds else None,
            "unperturbed": by_pct[0.0]["pooled"] if 0.0 in by_pct else None,
        }
    doc_d = {"study": STUDY_D, "quick": settings.quick, "from": STUDY, "k": spread}
    common.write_result(STUDY_D, doc_d, ctx.results)

    plt, save = common.figure(ctx.results, STUDY)
    fig, ax = plt.subplots(figsize=(6, 4))
    for k, by_pct in rows.items():
        v = [by_pct[p]["pooled"] for p in pcts]
        ax.errorbar(
            list(pcts), [c["value"] for c in v],
            yerr=[[c["value"] - c["low"] for c in v], [c["high"] - c["value"] for c in v]],
            marker="o", capsize=2, label=f"k={k}",
        )  # fmt: skip
    ax.set_xlabel("perturbed share of the control steps (%)")
    ax.set_ylabel("in-lane ratio, camera positions pooled")
    ax.set_ylim(0, 1.05)
    ax.set_title("(c) steering perturbations (town1, CloudyNoon)")
    ax.legend(fontsize=7)
    save(fig)

    plt, save = common.figure(ctx.results, STUDY_D)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    kk = sorted(rows)
    m = [spread[str(k)]["mean_in_lane_perturbed"] for k in kk]
    s = [spread[str(k)]["spread_over_cameras"] for k in kk]
    if all(x is not None for x in m):
        ax.errorbar(kk, m, yerr=s, marker="o", capsize=3)
    ax.set_xlabel("training trajectories k")
    ax.set_ylabel("mean in-lane under perturbation (± spread over cameras)")
    ax.set_ylim(0, 1.05)
    ax.set_title("(d) perturbation robustness per k")
    save(fig)
    return {**doc, "d": doc_d}
