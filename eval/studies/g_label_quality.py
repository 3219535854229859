"""(g) Label quality against driving: the same network trained on labels whose map poses carry
controlled error, in-lane ratio against the labels' dy error, with intervals over seeds.

The error is added to a COPY of the map (the labels stage and its defaults are untouched):
:func:`perturbed_map` writes ``map.json`` (run paths made absolute) and every run's
``poses_kitti.txt`` and ``status.csv`` (what ``slamsteer labels`` reads, see
:mod:`slamsteer.labels.mapfolder`) into a new folder, the poses moved by
:func:`perturb_poses`. ``slamsteer labels`` then runs on the copy with the clean dataset's
own ``config.yaml`` (the same label settings), so only the poses differ. The images do not
depend on the poses: the copy's dataset takes each (run, frame)'s image from the clean dataset
(``images/<run>.npy``; its ``image`` column is left empty), which saves re-decoding the
recording (47 of the 50 s of /tmp/lap3's labels).

Error models (per run, seeded by the run's name and ``seed``; positions in the map's ground
plane of the labels stage, :func:`up_axis`):

- ``jitter_m``: white noise, an independent N(0, jitter_m^2) step in each horizontal axis of
  each frame's camera position (orientation unchanged);
- ``drift_pct``: a lateral drift whose rate is ``drift_pct`` % of the distance driven (the
  KITTI devkit's translational drift): the position moves ``e(s)`` to the left of the motion,
  ``e`` a triangle wave in the distance ``s`` along the run with slope ±drift_pct/100 and
  period ``drift_period_m`` (100 m, the devkit's shortest segment; random phase and sign per
  run), so its error grows by drift_pct % of the distance over 50 m and stays bounded (±
  drift_pct/100 x 25 m) as in a loop-closed map; the camera turns with the drifted path
  (yaw atan(de/ds) about the up axis).

A zero perturbation copies the pose files byte for byte.
"""

from __future__ import annotations

import json
import math
import shutil
import zlib
from pathlib import Path

import numpy as np

from eval.studies import common
from slamsteer.io.poses import read_kitti_poses, write_kitti_poses

STUDY = "g_label_quality"
DRIFT_PERIOD_M = 100.0


def up_axis(trajectories: list[np.ndarray]) -> np.ndarray:
    """Unit up vector (3,) of a map frame: the ground plane the labels stage estimates from the
    runs' ``map_from_cam`` poses (:func:`slamsteer.paths.estimate_ground_plane`)."""
    from slamsteer.paths import estimate_ground_plane

    return estimate_ground_plane(trajectories).up


def _rotation(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations by ``angle`` (N,) rad about the unit ``axis`` (Rodrigues)."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * k + (1 - c) * (k @ k)


def perturb_poses(
    world_from_cam: np.ndarray,
    up: np.ndarray,
    jitter_m: float = 0.0,
    drift_pct: float = 0.0,
    seed: int = 0,
    drift_period_m: float = DRIFT_PERIOD_M,
) -> np.ndarray:
    """(N, 4, 4) poses with the module docstring's error added (a copy; zero error returns the
    same values)."""
    poses = np.array(world_from_cam, np.float64, copy=True)
    if jitter_m == 0.0 and drift_pct == 0.0:
        return poses
    rng = np.random.default_rng(seed)
    t = poses[:, :3, 3]
    step = np.diff(t, axis=0, prepend=t[:1])
    flat = step - np.outer(step @ up, up)
    s = np.cumsum(np.linalg.norm(flat, axis=1))
    # motion direction (horizontal), its left normal (up x forward)
    fwd = np.gradient(t, axis=0)
    fwd -= np.outer(fwd @ up, up)
    fwd /= np.maximum(np.linalg.norm(fwd, axis=1, keepdims=True), 1e-9)
    left = np.cross(up, fwd)
    phase, sign = rng.uniform(0, drift_period_m), rng.choice([-1.0, 1.0])
    if drift_pct:
        u = np.mod(s + phase, drift_period_m) / drift_period_m  # in [0, 1)
        tri = drift_period_m * (np.abs(2.0 * u - 1.0) - 0.5) / 2.0  # slope +-1, mean 0
        slope = np.where(u < 0.5, -1.0, 1.0)
        e = sign * drift_pct / 100.0 * tri
        poses[:, :3, 3] += e[:, None] * left
        yaw = np.arctan(sign * drift_pct / 100.0 * slope)
        poses[:, :3, :3] = _rotation(up, yaw) @ poses[:, :3, :3]
    if jitter_m:
        a = np.cross(up, [1.0, 0.0, 0.0])
        a = a if np.linalg.norm(a) > 0.1 else np.cross(up, [0.0, 0.0, 1.0])
        a /= np.linalg.norm(a)
        b = np.cross(up, a)
        noise = rng.normal(0.0, jitter_m, (len(poses), 2))
        poses[:, :3, 3] += noise[:, :1] * a + noise[:, 1:] * b
    return poses


def perturbed_map(
    map_dir: Path, out_dir: Path, jitter_m: float = 0.0, drift_pct: float = 0.0, seed: int = 0
) -> Path:
    """Write the perturbed copy of ``map_dir`` (module docstring) to ``out_dir``; returns it."""
    map_dir, out_dir = Path(map_dir), Path(out_dir)
    manifest = json.loads((map_dir / "map.json").read_text())
    for entry in manifest["runs"]:
        p = Path(entry["path"])
        entry["path"] = str(p if p.is_absolute() else (map_dir / p).resolve())
    manifest["perturbation"] = {"jitter_m": jitter_m, "drift_pct": drift_pct, "seed": seed}
    names = [e["name"] for e in manifest["runs"]]
    poses = {n: read_kitti_poses(map_dir / "runs" / n / "poses_kitti.txt") for n in names}
    up = up_axis(list(poses.values()))
    for n in names:
        src, dst = map_dir / "runs" / n, out_dir / "runs" / n
        dst.mkdir(parents=True, exist_ok=True)
        if (src / "status.csv").is_file():
            shutil.copyfile(src / "status.csv", dst / "status.csv")
        if jitter_m == 0.0 and drift_pct == 0.0:
            shutil.copyfile(src / "poses_kitti.txt", dst / "poses_kitti.txt")
            continue
        run_seed = zlib.crc32(n.encode()) ^ seed
        write_kitti_poses(
            dst / "poses_kitti.txt", perturb_poses(poses[n], up, jitter_m, drift_pct, run_seed)
        )
    from slamsteer.io.atomic import write_json

    write_json(out_dir / "map.json", manifest)
    return out_dir


def labels_from(clean_labels: Path, map_copy: Path, out_dir: Path) -> dict:
    """``slamsteer labels`` on ``map_copy`` with the clean dataset's config, the images taken
    from the clean dataset by (run, frame). Returns the labels report's dy error."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from slamsteer.io.atomic import atomic_open
    from slamsteer.labels.config import LabelConfig
    from slamsteer.labels.dataset import build_dataset

    config = LabelConfig.load(clean_labels / "config.yaml")
    report = build_dataset(map_copy, out_dir, config, overwrite=True, images=False, progress=False)
    clean = pq.read_table(clean_labels / "labels.parquet", columns=["run", "frame", "image_index"])
    table = pq.read_table(out_dir / "labels.parquet")
    runs, frames = table.column("run").to_pylist(), np.asarray(table.column("frame"))
    c_runs = np.asarray(clean.column("run").to_pylist())
    c_frames, c_index = np.asarray(clean.column("frame")), np.asarray(clean.column("image_index"))
    (out_dir / "images").mkdir(exist_ok=True)
    keep = np.ones(len(runs), bool)
    runs_arr = np.asarray(runs)
    for run in sorted(set(runs)):
        stack = np.load(clean_labels / "images" / f"{run}.npy", mmap_mode="r")
        lookup = dict(zip(c_frames[c_runs == run].tolist(), c_index[c_runs == run].tolist()))
        rows = np.flatnonzero(runs_arr == run)
        idx = np.array([lookup.get(int(f), -1) for f in frames[rows]])
        keep[rows[idx < 0]] = False  # a frame the clean dataset did not label: no image
        with atomic_open(out_dir / "images" / f"{run}.npy", "wb") as handle:
            np.save(handle, np.asarray(stack[idx[idx >= 0]]))
    table = table.filter(pa.array(keep))
    image_index = np.zeros(len(table), np.int64)
    r = np.asarray(table.column("run").to_pylist())
    for run in set(r.tolist()):
        image_index[r == run] = np.arange(int((r == run).sum()))
    table = table.set_column(
        table.column_names.index("image_index"), "image_index", pa.array(image_index)
    )
    with atomic_open(out_dir / "labels.parquet", "wb") as handle:
        pq.write_table(table, handle)
    overall = report["overall"]
    return {
        "dy_mae_m": overall.get("dy_mae_m"),
        "dy_rmse_m": overall.get("dy_rmse_m"),
        "frames": int(len(table)),
        "dropped_without_image": int((~keep).sum()),
    }


#: The error levels: (name, jitter_m, drift_pct).
LEVELS = (
    ("clean", 0.0, 0.0),
    ("jitter 0.1 m", 0.1, 0.0),
    ("drift 0.5 %", 0.0, 0.5),
    ("drift 1 %", 0.0, 1.0),
    ("drift 2 %", 0.0, 2.0),
    ("drift 5 %", 0.0, 5.0),
)
QUICK_LEVELS = (("clean", 0.0, 0.0), ("drift 5 %", 0.0, 5.0))


def run(ctx: common.Context) -> dict:
    map_dir, clean = ctx.data.get("town1", "map"), ctx.data.get("town1", "labels")
    if map_dir is None or clean is None:
        return common.skipped(STUDY, "needs town1's map and labels", ctx.results)
    settings = ctx.settings
    levels = QUICK_LEVELS if settings.quick else LEVELS
    map_id = common.map_identity(map_dir)
    rows = []
    for name, jitter, drift in levels:
        params = {"jitter_m": jitter, "drift_pct": drift, "seed": 0}

        def work(folder: Path, jitter=jitter, drift=drift) -> dict:
            copy = perturbed_map(map_dir, folder / "map", jitter, drift, seed=0)
            out = labels_from(clean, copy, folder / "labels")
            shutil.rmtree(folder / "map")
            return {**out, "labels": str((folder / "labels").relative_to(ctx.cache.root))}

        labels = ctx.cache.cell(
            STUDY,
            {"labels": 1, **params},
            work,
            config={"clean_config": (clean / "config.yaml").read_text()},
            inputs={"map": map_id, "clean_labels": common.labels_identity(clean)},
        )
        labels_dir = ctx.cache.root / labels["labels"]
        seeds = []
        for seed in range(settings.seeds):
            cfg = common.train_config("vo_multi", labels_dir, settings, seed=seed)
            trained = common.train_cell(
                ctx.cache, common.MODELS, {"model": "vo_multi", "labels": name, "seed": seed}, cfg
            )
            drive = ctx.drive(
                STUDY,
                f"vo_multi[{name}]s{seed}",
                trained["checkpoint"],
                common.drive_config(settings, main=False),
            )
            seeds.append({"seed": seed, "val_mae_dy_m": trained["val_mae_dy_m"], "drive": drive})
        pooled = common.pooled_in_lane([s["drive"] for s in seeds])
        values = [s["drive"]["in_lane"]["value"] for s in seeds]
        rows.append(
            {
                "level": name,
                "jitter_m": jitter,
                "drift_pct": drift,
                "label_dy_mae_m": labels["dy_mae_m"],
                "frames": labels["frames"],
                "in_lane_pooled": pooled,
                "in_lane_per_seed": values,
                "seeds": [
                    {"seed": s["seed"], "val_mae_dy_m": s["val_mae_dy_m"],
                     "in_lane": s["drive"]["in_lane"]} for s in seeds
                ],
            }
        )  # fmt: skip
    doc = {
        "study": STUDY,
        "quick": settings.quick,
        "episodes_per_cell": settings.episodes,
        "seeds": settings.seeds,
        "drift_period_m": DRIFT_PERIOD_M,
        "rows": rows,
    }
    common.write_result(STUDY, doc, ctx.results)
    plt, save = common.figure(ctx.results, STUDY)
    fig, ax = plt.subplots(figsize=(6, 4))
    for r in rows:
        v = r["in_lane_pooled"]
        x = r["label_dy_mae_m"] or math.nan
        ax.errorbar(
            x, v["value"], yerr=[[v["value"] - v["low"]], [v["high"] - v["value"]]], fmt="o",
            capsize=3, label=r["level"],
        )  # fmt: skip
    ax.set_xlabel("label dy MAE against ground truth (m)")
    ax.set_ylabel("in-lane ratio (95 % interval, seeds pooled)")
    ax.set_title("(g) label quality against driving (town1, CloudyNoon)")
    ax.legend(fontsize=7)
    save(fig)
    return doc
