"""Ground truth reaches mapping and labels only for the analysis (DESIGN.md section 6).

Two rendered runs are mapped and labelled twice: as recorded, and after their ``gt/poses.txt``
was moved (a rigid shift and turn, plus a per-frame sway and yaw jitter) and their
``gt/vehicle.csv`` scrambled (rows shuffled, steering negated). The map's poses and statuses,
the reference choice and every label column a model trains on must be identical to the last
bit; only the ``gt_*`` columns and the metrics may change (and must, or the check saw nothing).
"""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from slamsteer.io.poses import read_kitti_poses, write_kitti_poses

GT_COLUMNS = ("gt_dy", "gt_steering_rad")


def _scramble_gt(run: Path, seed: int) -> None:
    rng = np.random.default_rng(seed)
    poses = read_kitti_poses(run / "gt" / "poses.txt")
    shift = np.eye(4)
    c, s = np.cos(0.5), np.sin(0.5)
    shift[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    shift[:3, 3] = [120.0, -40.0, 3.0]
    moved = shift @ poses
    n = len(poses)
    moved[:, :3, 3] += np.stack(
        [np.zeros(n), 0.4 * np.sin(np.arange(n) / 4.0), rng.normal(0, 0.05, n)], axis=1
    )
    for k in range(n):  # a yaw jitter of about 1 degree about the world's up
        a = rng.normal(0, np.radians(1.0))
        ca, sa = np.cos(a), np.sin(a)
        moved[k, :3, :3] = np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1]]) @ moved[k, :3, :3]
    write_kitti_poses(run / "gt" / "poses.txt", moved)
    tum = run / "gt" / "poses_tum.txt"
    if tum.exists():
        tum.unlink()  # a stale copy would be a second truth; readers must not need it

    with open(run / "gt" / "vehicle.csv", newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    order = rng.permutation(len(body))
    steer = header.index("steering_rad")
    scrambled = []
    for i, j in enumerate(order):
        row = list(body[j])
        row[0] = body[i][0]  # keep the frame column in order, everything else from another row
        row[steer] = repr(-float(row[steer]) + rng.normal(0, 0.05))
        scrambled.append(row)
    with open(run / "gt" / "vehicle.csv", "w", newline="") as f:
        csv.writer(f).writerows([header, *scrambled])


@pytest.fixture(scope="module")
def twice(tmp_path_factory) -> dict:
    from slamsteer.analysis import evaluate_map
    from slamsteer.labels.dataset import build_dataset
    from slamsteer.mapping.build import build_map
    from slamsteer.sim.record import RecordConfig, record

    root = tmp_path_factory.mktemp("gt_isolation")
    cfg = RecordConfig(town="town1", runs=2, seconds=3.0, fps=10.0, size=128, seed=0)
    record(cfg, root / "true", progress=False)
    shutil.copytree(root / "true", root / "moved")
    for k, run in enumerate(sorted((root / "moved").glob("run_*"))):
        _scramble_gt(run, seed=k)
    out = {}
    for name in ("true", "moved"):
        runs = sorted((root / name).glob("run_*"))
        build_map(runs, root / name / "map", progress=False)
        evaluate_map(root / name / "map")  # the metrics against ground truth (analysis)
        report = build_dataset(root / name / "map", root / name / "dataset", progress=False)
        out[name] = {"root": root / name, "report": report, "runs": runs}
    return out


def _labels(folder: Path):
    import pyarrow.parquet as pq

    return pq.read_table(folder / "dataset" / "labels.parquet").to_pandas()


def test_the_truth_was_really_moved(twice):
    for a, b in zip(twice["true"]["runs"], twice["moved"]["runs"]):
        pa = read_kitti_poses(a / "gt" / "poses.txt")
        pb = read_kitti_poses(b / "gt" / "poses.txt")
        assert np.linalg.norm(pa[:, :3, 3] - pb[:, :3, 3], axis=1).min() > 10.0
        assert (a / "gt" / "vehicle.csv").read_text() != (b / "gt" / "vehicle.csv").read_text()
        for side in ("image_2", "image_3"):  # what VO reads is the same
            names = sorted(p.name for p in (a / side).iterdir())
            assert names and all(
                (a / side / n).read_bytes() == (b / side / n).read_bytes() for n in names
            )


def test_map_poses_statuses_and_reference_do_not_see_the_truth(twice):
    a, b = twice["true"]["root"] / "map", twice["moved"]["root"] / "map"
    runs = sorted(p.name for p in (a / "runs").iterdir())
    assert runs == ["run_000", "run_001"] == sorted(p.name for p in (b / "runs").iterdir())
    for run in runs:
        for name in ("poses_kitti.txt", "poses_tum.txt", "status.csv"):
            assert (a / "runs" / run / name).read_bytes() == (
                b / "runs" / run / name
            ).read_bytes(), (run, name)
    for name in ("graph.g2o", "reference.json"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    ma, mb = json.loads((a / "map.json").read_text()), json.loads((b / "map.json").read_text())
    assert ma["reference_run"] == mb["reference_run"]
    # ... while the metrics, which are against the truth, did change
    assert (a / "metrics.json").read_text() != (b / "metrics.json").read_text()


def test_labels_do_not_see_the_truth_only_the_gt_columns_change(twice):
    la, lb = _labels(twice["true"]["root"]), _labels(twice["moved"]["root"])
    assert len(la) == len(lb) > 20 and list(la.columns) == list(lb.columns)
    assert set(GT_COLUMNS) <= set(la.columns)
    for col in la.columns:
        if col in GT_COLUMNS:
            continue
        if la[col].dtype.kind == "f":
            assert np.array_equal(la[col].to_numpy(), lb[col].to_numpy(), equal_nan=True), col
        else:
            assert la[col].tolist() == lb[col].tolist(), col
    for col in ("dy", "steering_rad", "command", "dx", "is_reference"):
        assert col in la.columns, col
    for col in GT_COLUMNS:  # the analysis columns follow the (moved) truth
        assert not np.allclose(la[col].to_numpy(float), lb[col].to_numpy(float)), col
    ra, rb = twice["true"]["report"], twice["moved"]["report"]
    assert ra["reference_run"] == rb["reference_run"]
    assert ra["commands"] == rb["commands"]
    # the images a network trains on are the same files
    ia = twice["true"]["root"] / "dataset" / "images"
    ib = twice["moved"]["root"] / "dataset" / "images"
    for name in sorted(p.name for p in ia.glob("*.npy")):
        assert (ia / name).read_bytes() == (ib / name).read_bytes(), name
