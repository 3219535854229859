"""(b) The number of training trajectories k (``vo_k``: the reference run and k - 1 others
picked by seed) and the camera changed at test time (the paper's figure 6): yaw and pitch in
degrees, lateral y in metres, one axis at a time, town1 CloudyNoon.

Camera changes move the left camera on the car at test time only
(:func:`slamsteer.drive.observe.camera_mount`; yaw positive left, pitch positive down, y
positive left).
"""

from __future__ import annotations

from eval.studies import common

STUDY = "b_trajectories_camera"
#: (axis, value) of each camera position; ("none", 0) is the training mount.
CAMERAS = (
    ("none", 0.0),
    ("yaw", -10.0),
    ("yaw", -5.0),
    ("yaw", 5.0),
    ("yaw", 10.0),
    ("pitch", -5.0),
    ("pitch", 5.0),
    ("y", -0.5),
    ("y", 0.5),
)
QUICK_CAMERAS = (("none", 0.0), ("yaw", 5.0), ("y", 0.5))
FIELDS = {"yaw": "camera_yaw_deg", "pitch": "camera_pitch_deg", "y": "camera_y_m"}


def ks(ctx: common.Context) -> list[int]:
    """k = 1 .. min(10, runs); quick: 1 and the largest; less those the settings' ``ks``
    leave out."""
    top = ctx.max_k()
    every = sorted({1, top}) if ctx.settings.quick else list(range(1, top + 1))
    return ctx.settings.only_ks(every)


def cameras(settings: common.Settings):
    return QUICK_CAMERAS if settings.quick else CAMERAS


def camera_config(settings: common.Settings, axis: str, value: float, **kw):
    extra = {} if axis == "none" else {FIELDS[axis]: value}
    return common.drive_config(settings, **extra, **kw)


def offline_online(ctx: common.Context) -> list[dict]:
    """(h)'s pairs of (b): each k model's validation MAE and its in-lane ratio (no camera
    change)."""
    rows = []
    for k in ks(ctx):
        cell = ctx.model("vo_k", STUDY, k=k)
        drive = ctx.drive(STUDY, f"vo_k{k}", cell["checkpoint"], common.drive_config(ctx.settings))
        rows.append(
            {
                "study": "b",
                "model": f"vo_k{k}",
                "checkpoint": cell["checkpoint"],
                "checkpoint_sha256": cell["checkpoint_sha256"],
                "val_mae_dy_m": cell["val_mae_dy_m"],
                "val_std_dy_m": cell["val_std_dy_m"],
                "in_lane": drive["in_lane"],
            }
        )
    return rows


def run(ctx: common.Context) -> dict:
    settings = ctx.settings
    if ctx.data.get("town1", "labels") is None:
        return common.skipped(STUDY, "needs town1's labels", ctx.results)
    grid: dict[int, dict[str, dict]] = {}
    models = {}
    for k in ks(ctx):
        cell = ctx.model("vo_k", STUDY, k=k)
        models[k] = cell
        grid[k] = {}
        for axis, value in cameras(settings):
            drive = ctx.drive(
                STUDY, f"vo_k{k}", cell["checkpoint"], camera_config(settings, axis, value)
            )
            grid[k][f"{axis}={value:g}"] = drive
    road = ctx.recorded_road("town1")  # the episodes on the road the training drives covered
    doc = {
        "study": STUDY,
        "quick": settings.quick,
        "episodes_per_cell": settings.episodes,
        "runs_available": ctx.max_k(),
        "only_ks": None if settings.ks is None else list(settings.ks),
        "k": {
            str(k): {
                "val_mae_dy_m": models[k]["val_mae_dy_m"],
                "in_lane": {cam: c["in_lane"] for cam, c in grid[k].items()},
                "pooled_over_cameras": common.pooled_in_lane(list(grid[k].values())),
                "change_from_training_mount": {
                    cam: common.paired_change(c, grid[k]["none=0"])
                    for cam, c in grid[k].items()
                    if cam != "none=0"
                },
                "by_road": common.split_by_road(grid[k]["none=0"], road),
            }
            for k in grid
        },
        "on_road_episodes": len(road),
    }
    common.write_result(STUDY, doc, ctx.results)
    plt, save = common.figure(ctx.results, STUDY)
    axes_used = [a for a in ("yaw", "pitch", "y") if any(c[0] == a for c in cameras(settings))]
    fig, axs = plt.subplots(1, len(axes_used), figsize=(4 * len(axes_used), 3.5), squeeze=False)
    for ax, axis in zip(axs[0], axes_used):
        values = sorted({0.0} | {v for a, v in cameras(settings) if a == axis})
        for k in grid:
            cells = [grid[k]["none=0" if v == 0 else f"{axis}={v:g}"]["in_lane"] for v in values]
            common.errorbar(ax, values, cells, marker="o", label=f"k={k}")
        ax.set_xlabel({"yaw": "camera yaw (deg, + left)", "pitch": "camera pitch (deg, + down)",
                       "y": "camera y (m, + left)"}[axis])  # fmt: skip
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("in-lane ratio")
    axs[0][0].legend(fontsize=7)
    fig.suptitle("(b) k training trajectories, camera changed at test time (town1, CloudyNoon)")
    save(fig)
    return doc
