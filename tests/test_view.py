"""``slamsteer view``: small synthetic outputs of every kind logged into a .rrd and read back with
rerun's own reader (entity paths, rows per frame); a path of no kind is one line listing them."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from test_labels import circle, to_map, write_run

from slamsteer.geometry import invert
from slamsteer.view import KINDS, Logger, detect_kind, open_logger
from slamsteer.view.config import ViewConfig

REPO = Path(__file__).resolve().parents[1]
FRAMES = 30
KF_EVERY = 5
CONFIG = ViewConfig(max_images=10, drive_images=3, relocalization_every=4, label_arrows_every=5)


def read_back(rrd: Path) -> dict[str, dict[str, int]]:
    """entity -> {'static': rows, '<timeline>': rows} of a recording, by rerun's RrdReader."""
    import rerun as rr

    rows: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    for chunk in rr.chunk.RrdReader(rrd).stream():
        e = chunk.entity_path
        if chunk.is_static:
            rows[e]["static"] += chunk.num_rows
        for t in chunk.timeline_names:
            rows[e][t] += chunk.num_rows
    return rows


def column_values(rrd: Path, entity: str, needle: str) -> list:
    """The values of the first column whose name holds ``needle`` at ``entity``, all chunks."""
    import rerun as rr

    out = []
    for chunk in rr.chunk.RrdReader(rrd).stream():
        if chunk.entity_path != entity:
            continue
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if needle in name:
                out += batch.column(name).to_pylist()
                break
    return out


def _keyframes(world_from_cam: np.ndarray, calib, rng, first_landmark: int = 0):
    """Keyframes every KF_EVERY frames with 20 landmarks each in front of the camera; returns
    (keyframes, edges, landmarks_world (M, 3))."""
    from slamsteer.vo.types import Keyframe, OdometryEdge

    kfs, lms = [], []
    for k, i in enumerate(range(0, len(world_from_cam), KF_EVERY)):
        pc = np.c_[rng.uniform(-2, 2, 20), rng.uniform(-1, 1, 20), rng.uniform(5, 15, 20)]
        uv = np.c_[
            calib.fx * pc[:, 0] / pc[:, 2] + calib.cx, calib.fy * pc[:, 1] / pc[:, 2] + calib.cy
        ]
        pose = world_from_cam[i]
        lms.append(pc @ pose[:3, :3].T + pose[:3, 3])
        ids = first_landmark + 20 * k + np.arange(20)
        kfs.append(
            Keyframe(
                k,
                i,
                i / 30.0,
                pose.copy(),
                uv.astype(np.float32),
                rng.integers(0, 256, (20, 32), dtype=np.uint8),
                pc,
                ids.astype(np.int64),
            )
        )
    edges = [
        OdometryEdge(a.id, b.id, invert(a.world_from_cam) @ b.world_from_cam, np.eye(6) * 1e-4)
        for a, b in zip(kfs, kfs[1:])
    ]
    return kfs, edges, np.concatenate(lms)


def _run_map(name, run_dir, map_from_cam, status, calib, rng):
    from slamsteer.mapping.store import RunMap

    kfs, edges, lms = _keyframes(map_from_cam, calib, rng)
    n = len(map_from_cam)
    frame_kf = np.minimum(np.arange(n) // KF_EVERY, len(kfs) - 1)
    return RunMap(
        name=name,
        path=run_dir,
        timestamps=np.arange(n) / 30.0,
        world_from_cam=map_from_cam,
        vo_world_from_cam=map_from_cam.copy(),
        status=np.array(status),
        inliers=rng.integers(50, 200, n),
        frame_keyframe=frame_kf,
        kf_from_cam=np.stack(
            [invert(kfs[k].world_from_cam) @ p for k, p in zip(frame_kf, map_from_cam)]
        ),
        image_names=[f"image_2/{i:06d}.png" for i in range(n)],
        keyframes=kfs,
        edges=edges,
        landmarks_world=lms,
        landmark_descriptors=rng.integers(0, 256, (len(lms), 32), dtype=np.uint8),
        layout="run",
    )


def _write_mesh(path: Path) -> None:
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh()
    mesh.vertices = o3d.utility.Vector3dVector(
        np.array([[0, 0, 5], [1, 0, 5], [0, 1, 5], [1, 1, 5.0]])
    )
    mesh.triangles = o3d.utility.Vector3iVector(np.array([[0, 1, 2], [1, 3, 2]]))
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.full((4, 3), 0.5))
    path.parent.mkdir(parents=True)
    assert o3d.io.write_triangle_mesh(str(path), mesh)


@pytest.fixture(scope="module")
def outputs(tmp_path_factory) -> dict[str, Path]:
    """A run, a two-run map (one loop, the second run relocalized, a dense mesh), its labels
    dataset, a training output and a two-episode drive output, all small."""
    from slamsteer.io.sequence import open_sequence
    from slamsteer.labels.config import LabelConfig
    from slamsteer.labels.dataset import build_dataset
    from slamsteer.mapping.store import Map, MapLoop, save_map

    root = tmp_path_factory.mktemp("view")
    rng = np.random.default_rng(0)
    arc = np.arange(FRAMES) * 0.5
    gt_a = circle(20.0, arc)
    gt_b = circle(20.3, arc)
    run_a = write_run(root / "rec" / "run_a", gt_a, np.full(FRAMES, 0.1), "CloudyNoon")
    run_b = write_run(root / "rec" / "run_b", gt_b, np.full(FRAMES, 0.1), "CloudyNoon")
    calib = open_sequence(run_a).calib
    status_a = ["tracked"] * FRAMES
    status_a[12] = "lost"
    status_b = ["relocalized"] * FRAMES
    status_b[5:8] = ["interpolated"] * 3
    runs = {
        "run_a": _run_map("run_a", run_a, to_map(gt_a, gt_a[0]), status_a, calib, rng),
        "run_b": _run_map("run_b", run_b, to_map(gt_b, gt_a[0]), status_b, calib, rng),
    }
    ka = runs["run_a"].keyframes
    loop = MapLoop(
        "run_a",
        ka[0].id,
        "run_a",
        ka[-1].id,
        invert(ka[0].world_from_cam) @ ka[-1].world_from_cam,
        np.eye(6) * 1e-4,
        inliers=40,
        matches=60,
        score=0.5,
    )
    m = Map(calib=calib, runs=runs, reference_run="run_a", base_run="run_a", loops=[loop])
    map_dir = save_map(m, root / "map")
    _write_mesh(map_dir / "dense" / "mesh.ply")
    cfg = LabelConfig(dx_m=2.0, smooth_m=0.0, report_dx_m=[2.0], smoother="gaussian")
    dataset = root / "ds"
    build_dataset(map_dir, dataset, cfg, progress=False)
    train = root / "train"
    train.mkdir()
    lines = [
        {"epoch": e, "train_loss": 1.0 / e, "val_mae": 0.5 / e, "samples_per_s": 100.0}
        for e in range(1, 4)
    ]
    (train / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    (train / "config.yaml").write_text("epochs: 3\n")
    (train / "best.pt").write_bytes(b"not read by the view")
    from slamsteer.drive import DriveConfig, load_controller, make_episodes, run_episodes
    from slamsteer.drive.output import write_outputs
    from slamsteer.sim.town import load_town

    town = load_town("town1")
    dcfg = DriveConfig(episodes=2)
    result = run_episodes(load_controller("zero"), make_episodes(town, dcfg), dcfg, town)
    drive = root / "zero"
    write_outputs(drive, "zero", dcfg, town, result, 1.0)
    law = root / "label-law"
    result = run_episodes(load_controller("label-law"), make_episodes(town, dcfg), dcfg, town)
    write_outputs(law, "label-law", dcfg, town, result, 1.0)
    return {
        "root": root,
        "run": run_a,
        "map": map_dir,
        "labels": dataset,
        "training": train,
        "drive": drive,
        "label_law": law,
        "gt_a0": gt_a[0],
    }


def _record(tmp_path: Path, kind: str, path: Path) -> Path:
    rrd = tmp_path / f"{kind}.rrd"
    with open_logger(save=rrd, config=CONFIG) as logger:
        assert logger.log_path(path) == kind
    assert rrd.is_file() and not list(tmp_path.glob(".*tmp*"))
    return rrd


def test_the_kinds_are_detected(outputs):
    for kind in KINDS:
        assert detect_kind(outputs[kind]) == kind


def test_run(outputs, tmp_path):
    rows = read_back(_record(tmp_path, "run", outputs["run"]))
    base = "/world/runs/run_a"
    assert rows[f"{base}/cam"]["frame"] == FRAMES and rows[f"{base}/cam"]["time"] == FRAMES
    for side in ("left", "right"):
        assert rows[f"{base}/cam/{side}"]["static"] >= 1  # the pinhole
        assert rows[f"{base}/cam/{side}"]["frame"] == math.ceil(FRAMES / 3)  # every 3rd of 30
    assert rows[f"{base}/path"]["static"] == 1
    for plot in ("speed_mps", "steering_deg", "lateral_offset_m"):
        assert rows[f"/plots/runs/run_a/{plot}"]["frame"] == FRAMES
    assert rows["/world"]["static"] == 1


def test_map(outputs, tmp_path):
    rrd = _record(tmp_path, "map", outputs["map"])
    rows = read_back(rrd)
    for run in ("run_a", "run_b"):
        base = f"/world/map/{run}"
        assert rows[f"{base}/cam"]["frame"] == FRAMES
        for entity in ("trajectory", "trajectory_vo", "keyframes", "landmarks"):
            assert rows[f"{base}/{entity}"]["static"] == 1, (run, entity)
        assert rows[f"/plots/map/{run}/inliers"]["frame"] == FRAMES
        kfs = math.ceil(FRAMES / KF_EVERY)
        assert rows[f"/plots/map/{run}/reprojection_px"]["frame"] == kfs
        assert rows[f"{base}/cam/left"]["frame"] == kfs  # 6 keyframes, all under max_images
        assert rows[f"{base}/cam/left/features"]["frame"] == kfs
    # tracked, lost, tracked / relocalized, interpolated, relocalized
    assert rows["/state/map/run_a/tracking"]["frame"] == 3
    assert rows["/state/map/run_b/tracking"]["frame"] == 3
    for entity in ("loops", "relocalizations", "dense/mesh"):
        assert rows[f"/world/map/{entity}"]["static"] == 1, entity
    # the landmarks are projected exactly, so the median reprojection error is ~0
    errors = column_values(rrd, "/plots/map/run_a/reprojection_px", "Scalars")
    assert len(errors) == 6 and max(np.ravel(errors)) < 1e-6
    # the map frame sits at run_a's first ground-truth camera in the simulator world
    t = column_values(rrd, "/world/map", "translation")
    assert np.allclose(np.ravel(t[0]), outputs["gt_a0"][:3, 3], atol=1e-5)


def test_labels(outputs, tmp_path):
    import pyarrow.parquet as pq

    rrd = _record(tmp_path, "labels", outputs["labels"])
    rows = read_back(rrd)
    table = pq.read_table(outputs["labels"] / "labels.parquet").to_pandas()
    for run in ("run_a", "run_b"):
        n = int((table["run"] == run).sum())
        assert n > 10
        for series in ("dy_m/vo", "dy_m/gt", "steering_deg/vo", "steering_deg/gt"):
            assert rows[f"/plots/labels/{run}/{series}"]["frame"] == n, (run, series)
        assert rows[f"/world/map/labels/{run}/target"]["frame"] == n
        assert rows[f"/world/map/labels/{run}/targets"]["static"] == 1
        assert rows[f"/images/labels/{run}"]["frame"] == math.ceil(n / math.ceil(n / 10))
        assert rows[f"/state/labels/{run}/command"]["frame"] >= 1
    # on the reference run, unsmoothed, an arrow's tip is the path point dx ahead
    origins = column_values(rrd, "/world/map/labels/run_a/target", "origins")
    vectors = column_values(rrd, "/world/map/labels/run_a/target", "vectors")
    ref = table[table["run"] == "run_a"].sort_values("frame")
    poses = to_map(circle(20.0, np.arange(FRAMES) * 0.5), circle(20.0, np.zeros(1))[0])
    centres = poses[:, :3, 3]
    s = np.r_[0, np.cumsum(np.linalg.norm(np.diff(centres, axis=0), axis=1))]
    for j in (0, len(ref) // 2, len(ref) - 1):
        frame, dx = int(ref["frame"].iloc[j]), float(ref["dx"].iloc[j])
        tip = np.ravel(origins[j]) + np.ravel(vectors[j])
        ahead = [np.interp(s[frame] + 2.0, s, centres[:, a]) for a in range(3)]
        assert np.allclose(tip, ahead, atol=0.02), (frame, dx, tip, ahead)


def test_training(outputs, tmp_path):
    rows = read_back(_record(tmp_path, "training", outputs["training"]))
    assert rows["/plots/train/train/loss/train_loss"]["epoch"] == 3
    assert rows["/plots/train/train/val/val_mae"]["epoch"] == 3
    assert rows["/plots/train/train/speed/samples_per_s"]["epoch"] == 3
    assert rows["/info/train/train/config"]["static"] == 1


def test_drive(outputs, tmp_path):
    import pyarrow.parquet as pq

    rows = read_back(_record(tmp_path, "drive", outputs["drive"]))
    table = pq.read_table(outputs["drive"] / "episodes.parquet").to_pandas()
    assert rows["/world/town/lanes"]["static"] == 1
    names = table["episode_name"].unique()
    assert len(names) == 2
    for name in names:
        ep = name.replace(":", "_")
        steps = int((table["episode_name"] == name).sum())
        base = f"/world/drive/zero/{ep}"
        assert rows[f"{base}/car"]["frame"] == steps
        assert rows[f"{base}/car/box"]["frame"] == steps
        assert rows[f"{base}/path"]["static"] == 1
        assert rows[f"/plots/drive/zero/{ep}/dy_m/predicted"]["frame"] == steps - 1  # NaN last
        assert rows[f"/plots/drive/zero/{ep}/dy_m/true"]["frame"] == steps
        assert rows[f"/images/drive/zero/{ep}"]["frame"] == 3
        assert rows[f"/state/drive/zero/{ep}/lane"]["frame"] >= 1


def test_drive_true_dy_is_the_label_law_on_the_logged_poses(outputs, tmp_path):
    """Driven by the label-law reference itself, its logged dy is the true dy at every step."""
    import pyarrow.parquet as pq

    rrd = _record(tmp_path, "drive", outputs["label_law"])
    table = pq.read_table(outputs["label_law"] / "episodes.parquet").to_pandas()
    for name, rows in table.groupby("episode_name"):
        ep = f"/plots/drive/label-law/{name.replace(':', '_')}/dy_m"
        predicted = np.ravel(column_values(rrd, f"{ep}/predicted", "Scalars"))
        true = np.ravel(column_values(rrd, f"{ep}/true", "Scalars"))
        assert len(predicted) == len(rows) - 1 and len(true) == len(rows)
        assert np.abs(true[:-1] - predicted).max() < 1e-9, name


def test_cli_writes_one_recording_with_a_blueprint(outputs, tmp_path):
    import rerun as rr

    rrd = tmp_path / "all.rrd"
    cmd = [sys.executable, "-m", "slamsteer.cli", "view", str(outputs["run"]), str(outputs["map"])]
    out = subprocess.run(
        cmd + ["--save", str(rrd), "--set", "max_images=5"],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert out.returncode == 0, out.stderr
    assert "recording:" in out.stderr and "map map: 2 runs" in out.stderr
    rows = read_back(rrd)
    assert rows["/world/runs/run_a/cam"]["frame"] == FRAMES
    assert rows["/world/map/run_b/cam"]["frame"] == FRAMES
    assert rr.chunk.RrdReader(rrd).blueprints()


@pytest.mark.parametrize("what", ["folder", "file", "missing"])
def test_a_path_of_no_kind_is_one_line_listing_the_kinds(tmp_path, what):
    path = tmp_path / "notes"
    if what == "folder":
        path.mkdir()
        (path / "readme.txt").write_text("hello")
    elif what == "file":
        path.write_text("hello")
    rrd = tmp_path / "x.rrd"
    out = subprocess.run(
        [sys.executable, "-m", "slamsteer.cli", "view", str(path), "--save", str(rrd)],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert out.returncode == 1
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    for kind in KINDS:
        assert f"{kind} (" in lines[0]
    assert not rrd.exists()


def test_the_default_logger_does_nothing_and_needs_no_rerun():
    code = (
        "import sys\nfrom slamsteer.view import Logger\nlg = Logger()\n"
        "lg.log_map('nowhere'); lg.log_run('nowhere'); lg.close()\n"
        "print(lg.enabled, any(m.split('.')[0] == 'rerun' for m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert out.stdout.strip() == "False False", out.stderr
    assert not Logger().enabled


def test_exactly_one_sink_is_asked_for(outputs, tmp_path):
    base = [sys.executable, "-m", "slamsteer.cli", "view", str(outputs["training"])]
    for extra in ([], ["--save", str(tmp_path / "a.rrd"), "--spawn"]):
        out = subprocess.run(base + extra, capture_output=True, text=True, cwd=REPO)
        assert out.returncode == 1 and len(out.stderr.strip().splitlines()) == 1, out.stderr
        assert "exactly one of --save FILE.rrd, --spawn, --connect ADDR" in out.stderr
    assert not (tmp_path / "a.rrd").exists()


def test_map_landmarks_are_capped_keeping_the_coloured_ones(outputs, tmp_path):
    rrd = tmp_path / "capped.rrd"
    # every 2nd of the 6 keyframes logged: 60 of 120 landmarks a run coloured (120 of the map),
    # which leaves room for 60 others in the map-wide cap of 180: every 2nd, 30 a run
    with open_logger(save=rrd, config=ViewConfig(max_images=3, max_landmarks=180)) as logger:
        logger.log_map(outputs["map"])
    for run in ("run_a", "run_b"):
        coloured = column_values(rrd, f"/world/map/{run}/landmarks", "positions")
        others = column_values(rrd, f"/world/map/{run}/landmarks_uncoloured", "positions")
        assert (len(coloured[0]), len(others[0])) == (60, 30), run
    assert any("120 of the 120 the logged keyframes see" in n for n in logger.logged[0]["notes"])
