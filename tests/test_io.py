"""Readers of trajectories, calibrations and stereo sequences (``slamsteer/io``)."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slamsteer.errors import UserError
from slamsteer.io.calib import StereoCalib, read_calib, read_projection_pair
from slamsteer.io.poses import (
    read_kitti_poses,
    read_poses,
    read_tum_poses,
    write_kitti_poses,
    write_tum_poses,
)
from slamsteer.io.sequence import open_sequence


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.normal(0, 100.0, (n, 3))
    return poses


def one_line(err: pytest.ExceptionInfo) -> str:
    message = str(err.value)
    assert "\n" not in message
    return message


# ---------------------------------------------------------------------------------- poses


def test_kitti_round_trip_exact_to_printed_precision(tmp_path):
    poses = random_poses(20)
    write_kitti_poses(tmp_path / "a.txt", poses)
    back = read_kitti_poses(tmp_path / "a.txt")
    assert back.shape == (20, 4, 4) and back.dtype == np.float64
    np.testing.assert_allclose(back, poses, rtol=1e-9, atol=1e-12)  # 10 significant digits
    np.testing.assert_array_equal(back[:, 3], np.tile([0, 0, 0, 1.0], (20, 1)))
    write_kitti_poses(tmp_path / "b.txt", back)
    assert (tmp_path / "a.txt").read_text() == (tmp_path / "b.txt").read_text()
    times, again = read_poses(tmp_path / "a.txt")
    assert times is None and np.array_equal(again, back)


def test_tum_round_trip_exact_to_printed_precision(tmp_path):
    poses = random_poses(20, seed=1)
    poses[:, :3, 3] /= 100.0  # metres, printed with 9 decimals
    times = 1.6e9 + np.arange(20) * 0.1  # Unix time: 19 printed digits keep every float64 bit
    write_tum_poses(tmp_path / "a.txt", times, poses)
    back_times, back = read_tum_poses(tmp_path / "a.txt")
    np.testing.assert_allclose(back_times, times, rtol=0, atol=1e-6)
    np.testing.assert_allclose(back[:, :3, 3], poses[:, :3, 3], atol=1e-9)
    np.testing.assert_allclose(back[:, :3, :3], poses[:, :3, :3], atol=5e-9)
    write_tum_poses(tmp_path / "b.txt", back_times, back)
    assert (tmp_path / "a.txt").read_text() == (tmp_path / "b.txt").read_text()
    # A header comment (as evo and the TUM tools write) is skipped by the reader and the detector.
    (tmp_path / "c.txt").write_text(
        "# timestamp tx ty tz qx qy qz qw\n" + (tmp_path / "a.txt").read_text()
    )
    detected_times, detected = read_poses(tmp_path / "c.txt")
    np.testing.assert_array_equal(detected_times, back_times)
    np.testing.assert_array_equal(detected, back)


def test_tum_quaternion_order_is_xyzw_on_disk(tmp_path):
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    pose[:3, 3] = [1.0, 2.0, 3.0]
    write_tum_poses(tmp_path / "t.txt", np.array([0.5]), pose[None])
    values = [float(v) for v in (tmp_path / "t.txt").read_text().split()]
    s = np.sqrt(0.5)
    np.testing.assert_allclose(values, [0.5, 1, 2, 3, 0, 0, s, s], atol=1e-9)


def test_write_tum_rejects_count_mismatch(tmp_path):
    with pytest.raises(ValueError, match="times"):
        write_tum_poses(tmp_path / "t.txt", np.arange(3.0), random_poses(4))
    assert not (tmp_path / "t.txt").exists()


@pytest.mark.parametrize(
    "content,needle",
    [
        ("", "neither KITTI"),
        ("1 2 3 4 5 6\n", "neither KITTI"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n", "KITTI"),
        ("1 0 0 0 0 1 0 0 0 0 1 nan\n", "NaN"),
        ("0 0 0 0 0 0 0 1\n1 0 0 0 nan 0 0 1\n", "NaN"),
        ("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 0\n", "quaternion"),
        ("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 zero 1\n", "TUM"),
    ],
)
def test_read_poses_bad_files_name_the_file(tmp_path, content, needle):
    path = tmp_path / "traj.txt"
    path.write_text(content)
    with pytest.raises(UserError) as err:
        read_poses(path)
    assert str(path) in one_line(err) and needle in str(err.value)


def test_read_poses_missing_and_binary(tmp_path):
    with pytest.raises(UserError, match="no such trajectory file"):
        read_poses(tmp_path / "missing.txt")
    binary = tmp_path / "binary.txt"
    binary.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(UserError) as err:
        read_poses(binary)
    assert str(binary) in one_line(err)


# ---------------------------------------------------------------------------------- calibration

#: The projection matrices of KITTI odometry sequence 00 (P0/P1 grey, P2/P3 colour).
KITTI00 = {
    "P0": (
        "7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 "
        "0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 "
        "0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00"
    ),
    "P1": (
        "7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 "
        "0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 "
        "0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00"
    ),
    "P2": (
        "7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 4.538225000000e+01 "
        "0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 -1.130887000000e-01 "
        "0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.779761000000e-03"
    ),
    "P3": (
        "7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.372877000000e+02 "
        "0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 2.369057000000e+00 "
        "0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 4.915215000000e-03"
    ),
}
KITTI00_TR = (
    "Tr: 4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 "
    "-7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 "
    "9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01\n"
)
BASELINE_01 = 386.1448 / 718.856
BASELINE_23 = (45.38225 + 337.2877) / 718.856


def kitti_odometry_calib_text() -> str:
    return "".join(f"{k}: {v}\n" for k, v in KITTI00.items()) + KITTI00_TR


def kitti_raw_calib_text() -> str:
    """A calib_cam_to_cam.txt as KITTI raw ships it (unrectified K/D/R/T, then rectified P_rect)."""
    lines = ["calib_time: 09-Jan-2012 13:57:47", "corner_dist: 9.950000e-02"]
    for cam, key in enumerate(("P0", "P1", "P2", "P3")):
        lines += [
            f"S_0{cam}: 1.392000e+03 5.120000e+02",
            (
                f"K_0{cam}: 9.842439e+02 0.000000e+00 6.900000e+02 0.000000e+00 9.808141e+02 "
                "2.331966e+02 0.000000e+00 0.000000e+00 1.000000e+00"
            ),
            f"D_0{cam}: -3.728755e-01 2.037299e-01 2.219027e-03 1.383707e-03 -7.233722e-02",
            (
                f"R_0{cam}: 1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 "
                "0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00"
            ),
            f"T_0{cam}: 2.573699e-16 -1.059758e-16 1.614870e-16",
            f"S_rect_0{cam}: 1.242000e+03 3.750000e+02",
            (
                f"R_rect_0{cam}: 1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 "
                "0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00"
            ),
            f"P_rect_0{cam}: {KITTI00[key]}",
        ]
    return "\n".join(lines) + "\n"


def test_calib_unlabelled_shared(kitti_seq1):
    calib = read_calib(kitti_seq1 / "calib.txt", 1226, 370)
    assert calib.fx == pytest.approx(707.0912) and calib.fy == pytest.approx(707.0912)
    assert (calib.cx, calib.cy) == pytest.approx((601.8873, 183.1104))
    assert calib.baseline == pytest.approx(379.8145 / 707.0912, rel=1e-9)
    assert calib.baseline == pytest.approx(0.537, abs=5e-4)


def test_calib_labelled_picks_the_requested_pair(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text(kitti_odometry_calib_text())
    assert read_calib(path, 1241, 376, left=0).baseline == pytest.approx(BASELINE_01, rel=1e-9)
    assert read_calib(path, 1241, 376, left=2).baseline == pytest.approx(BASELINE_23, rel=1e-9)
    assert read_calib(path, 1241, 376).baseline == pytest.approx(
        BASELINE_23, rel=1e-9
    )  # prefers 2/3
    raw = tmp_path / "calib_cam_to_cam.txt"
    raw.write_text(kitti_raw_calib_text())
    left, right = read_projection_pair(raw, 0)
    assert (left[0, 3], right[0, 3]) == (0.0, -386.1448)


def test_calib_text_round_trip(tmp_path):
    calib = StereoCalib.from_intrinsics(256.0, 255.5, 255.5, 0.5, 512, 512)
    (tmp_path / "calib.txt").write_text(calib.to_kitti_text())
    back = read_calib(tmp_path / "calib.txt", 512, 512, left=2)
    assert back.same_camera(calib)
    np.testing.assert_array_equal(back.P_right, calib.P_right)


@pytest.mark.parametrize(
    "content,needle",
    [
        (None, "not found"),
        ("P0: 1 2 3\nP1: 1 2 3\n", "12"),
        ("P0: 7 0 6 0 0 7 1 0 0 0 1 x\nP1: 7 0 6 0 0 7 1 0 0 0 1 0\n", "not a number"),
        ("P2: " + KITTI00["P2"] + "\n", "no stereo pair"),
        ("P0: " + KITTI00["P1"] + "\nP1: " + KITTI00["P0"] + "\n", "swapped"),
        (
            "P0: "
            + KITTI00["P0"]
            + "\nP1: "
            + KITTI00["P1"].replace("7.188560000000e+02", "6.0e+02", 1)
            + "\n",
            "not rectified",
        ),
        (b"\xff\xfe\x00garbage\x00" * 10, "unreadable"),
    ],
)
def test_calib_errors_name_the_file(tmp_path, content, needle):
    path = tmp_path / "calib.txt"
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        path.write_text(content)
    with pytest.raises(UserError) as err:
        read_calib(path, 100, 100, left=0)
    assert str(path) in one_line(err) and needle in str(err.value)


# ---------------------------------------------------------------------------------- sequences


def test_shared_kitti_excerpt_opens(kitti_seq1):
    seq = open_sequence(kitti_seq1)
    assert seq.layout == "lr" and len(seq) == 51 and seq.name == "kitti_seq1"
    assert (seq.calib.width, seq.calib.height) == (1226, 370)
    assert seq.calib.fx == pytest.approx(707.0912)
    assert seq.calib.baseline == pytest.approx(0.537, abs=5e-4)
    assert seq.gt_world_from_cam is not None and seq.gt_world_from_cam.shape == (51, 4, 4)
    np.testing.assert_allclose(seq.gt_world_from_cam[0], np.eye(4), atol=1e-9)
    np.testing.assert_allclose(seq.timestamps, np.arange(51) / 10.0)  # no times.txt: 10 Hz
    frame = seq[50]
    assert frame.index == 50 and frame.timestamp == pytest.approx(5.0)
    assert frame.left.shape == (370, 1226) and frame.left.dtype == np.uint8
    assert frame.right.shape == (370, 1226)
    assert not np.array_equal(frame.left, frame.right)
    assert seq[-1].index == 50
    with pytest.raises(IndexError):
        seq[51]


def copy_frames(
    src: Path, dst: Path, count: int, start: int = 0, name: str = "{:06d}.png", color: bool = False
) -> None:
    dst.mkdir(parents=True, exist_ok=True)
    for k in range(count):
        image = cv2.imread(str(src / f"{start + k:06d}.png"), cv2.IMREAD_GRAYSCALE)
        if color:
            image = cv2.merge([image, image // 2, 255 - image])
        cv2.imwrite(str(dst / name.format(k)), image)


def make_lr(root: Path, kitti_seq1: Path, count: int = 3) -> Path:
    copy_frames(kitti_seq1 / "image_l", root / "image_l", count)
    copy_frames(kitti_seq1 / "image_r", root / "image_r", count)
    shutil.copy(kitti_seq1 / "calib.txt", root / "calib.txt")
    return root


def test_kitti_odometry_grey_layout(tmp_path, kitti_seq1):
    root = tmp_path / "sequences" / "00"
    copy_frames(kitti_seq1 / "image_l", root / "image_0", 4)
    copy_frames(kitti_seq1 / "image_r", root / "image_1", 4)
    (root / "calib.txt").write_text(kitti_odometry_calib_text())
    (root / "times.txt").write_text("0.000000e+00\n1.036224e-01\n2.072449e-01\n3.108673e-01\n")
    write_kitti_poses(root / "poses.txt", read_kitti_poses(kitti_seq1 / "poses.txt")[:4])
    seq = open_sequence(root)
    assert seq.layout == "kitti_odometry" and len(seq) == 4 and not seq.color
    assert seq.calib.baseline == pytest.approx(BASELINE_01, rel=1e-9)  # P0/P1, not P2/P3
    np.testing.assert_allclose(seq.timestamps, [0.0, 0.1036224, 0.2072449, 0.3108673])
    assert seq.gt_world_from_cam.shape == (4, 4, 4)
    frame = seq[3]
    assert frame.left.shape == (370, 1226) and frame.timestamp == pytest.approx(0.3108673)
    expected = cv2.imread(str(kitti_seq1 / "image_l" / "000003.png"), cv2.IMREAD_GRAYSCALE)
    np.testing.assert_array_equal(frame.left, expected)


def test_kitti_odometry_colour_layout(tmp_path, kitti_seq1):
    root = tmp_path / "01"
    copy_frames(kitti_seq1 / "image_l", root / "image_2", 2, color=True)
    copy_frames(kitti_seq1 / "image_r", root / "image_3", 2, color=True)
    (root / "calib.txt").write_text(kitti_odometry_calib_text())
    seq = open_sequence(root)
    assert seq.layout == "kitti_odometry" and seq.color and seq.gt_world_from_cam is None
    assert seq.calib.baseline == pytest.approx(BASELINE_23, rel=1e-9)
    frame = seq[1]
    assert frame.left.shape == (370, 1226, 3)
    grey = cv2.imread(str(kitti_seq1 / "image_l" / "000001.png"), cv2.IMREAD_GRAYSCALE)
    # Written by OpenCV as BGR = (grey, grey / 2, 255 - grey); read back as RGB.
    np.testing.assert_array_equal(frame.left[..., 0], 255 - grey)
    np.testing.assert_array_equal(frame.left[..., 2], grey)
    assert frame.gray()[0].shape == (370, 1226)


def test_kitti_raw_layout(tmp_path, kitti_seq1):
    date = tmp_path / "2011_09_26"
    drive = date / "2011_09_26_drive_0001_sync"
    copy_frames(kitti_seq1 / "image_l", drive / "image_00" / "data", 3, name="{:010d}.png")
    copy_frames(kitti_seq1 / "image_r", drive / "image_01" / "data", 3, name="{:010d}.png")
    (date / "calib_cam_to_cam.txt").write_text(kitti_raw_calib_text())
    (drive / "image_00" / "timestamps.txt").write_text(
        "2011-09-26 13:02:25.964389445\n"
        "2011-09-26 13:02:26.074347689\n"
        "2011-09-26 13:02:26.174262462\n"
    )
    seq = open_sequence(drive)
    assert seq.layout == "kitti_raw" and len(seq) == 3
    assert seq.calib.baseline == pytest.approx(BASELINE_01, rel=1e-9)
    assert seq.calib.fx == pytest.approx(718.856)
    np.testing.assert_allclose(seq.timestamps, [0.0, 0.109958, 0.209873], atol=2e-6)
    assert seq[2].left.shape == (370, 1226)
    # Calibration beside the drive wins over the one of the date folder.
    (drive / "calib_cam_to_cam.txt").write_text(
        kitti_raw_calib_text().replace("-3.861448000000e+02", "-3.6e+02")
    )
    assert open_sequence(drive).calib.baseline == pytest.approx(360 / 718.856, rel=1e-9)


def test_kitti_raw_bad_timestamps_and_missing_calib(tmp_path, kitti_seq1):
    drive = tmp_path / "drive"
    copy_frames(kitti_seq1 / "image_l", drive / "image_00" / "data", 2, name="{:010d}.png")
    copy_frames(kitti_seq1 / "image_r", drive / "image_01" / "data", 2, name="{:010d}.png")
    with pytest.raises(UserError) as err:
        open_sequence(drive)
    assert "calib_cam_to_cam.txt" in one_line(err)
    (drive / "calib_cam_to_cam.txt").write_text(kitti_raw_calib_text())
    stamps = drive / "image_00" / "timestamps.txt"
    stamps.write_text("2011-09-26 13:02:25.964389445\n")
    with pytest.raises(UserError) as err:
        open_sequence(drive)
    assert str(stamps) in one_line(err) and "1 timestamps for 2 frames" in str(err.value)
    stamps.write_text("2011-09-26 13:02:25.964389445\nyesterday noon\n")
    with pytest.raises(UserError) as err:
        open_sequence(drive)
    assert str(stamps) in one_line(err)


def test_one_frame_sequence(tmp_path, kitti_seq1):
    root = make_lr(tmp_path / "one", kitti_seq1, count=1)
    (root / "times.txt").write_text("12.5\n")
    write_kitti_poses(root / "poses.txt", np.eye(4)[None])
    seq = open_sequence(root)
    assert len(seq) == 1 and seq.timestamps.tolist() == [12.5]
    assert seq.gt_world_from_cam.shape == (1, 4, 4)
    assert [f.index for f in seq] == [0]


def test_missing_calibration_names_the_file(tmp_path, kitti_seq1):
    root = make_lr(tmp_path / "seq", kitti_seq1, count=2)
    (root / "calib.txt").unlink()
    with pytest.raises(UserError) as err:
        open_sequence(root)
    assert str(root / "calib.txt") in one_line(err)
    odo = tmp_path / "odo"
    copy_frames(kitti_seq1 / "image_l", odo / "image_0", 1)
    copy_frames(kitti_seq1 / "image_r", odo / "image_1", 1)
    with pytest.raises(UserError) as err:
        open_sequence(odo)
    assert str(odo / "calib.txt") in one_line(err)


def test_unreadable_calibration_names_the_file(tmp_path, kitti_seq1):
    root = make_lr(tmp_path / "seq", kitti_seq1, count=2)
    (root / "calib.txt").write_text("P0: this is not a calibration\n")
    with pytest.raises(UserError) as err:
        open_sequence(root)
    assert str(root / "calib.txt") in one_line(err)


def test_left_right_count_and_name_mismatch(tmp_path, kitti_seq1):
    root = make_lr(tmp_path / "seq", kitti_seq1, count=3)
    (root / "image_r" / "000002.png").unlink()
    with pytest.raises(UserError) as err:
        open_sequence(root)
    assert (
        "3 left images" in one_line(err)
        and "2 right" in str(err.value)
        and str(root) in str(err.value)
    )
    (root / "image_l" / "000002.png").rename(root / "image_l" / "000007.png")
    (root / "image_r" / "000001.png").rename(root / "image_r" / "000002.png")
    shutil.copy(root / "image_r" / "000002.png", root / "image_r" / "000001.png")
    with pytest.raises(UserError, match="names differ"):
        open_sequence(root)


def test_missing_right_folder(tmp_path, kitti_seq1):
    root = make_lr(tmp_path / "seq", kitti_seq1, count=2)
    shutil.rmtree(root / "image_r")
    with pytest.raises(UserError) as err:
        open_sequence(root)
    assert str(root / "image_r") in one_line(err)


def test_left_right_sizes_differ(tmp_path, kitti_seq1):
    root = make_lr(tmp_path / "seq", kitti_seq1, count=3)
    small = np.zeros((100, 200), np.uint8)
    cv2.imwrite(str(root / "image_r" / "000000.png"), small)
    with pytest.raises(UserError) as err:
        open_sequence(root)
    assert "1226x370" in one_line(err) and "200x100" in str(err.value)
    make_lr(root, kitti_seq1, count=3)
    cv2.imwrite(str(root / "image_r" / "000002.png"), small)  # a later frame: found when read
    seq = open_sequence(root)
    seq[1]
    with pytest.raises(UserError) as err:
        seq[2]
    assert str(root / "image_r" / "000002.png") in one_line(err) and "200x100" in str(err.value)


def test_unreadable_image_is_named(tmp_path, kitti_seq1):
    root = make_lr(tmp_path / "seq", kitti_seq1, count=3)
    bad = root / "image_l" / "000001.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n this is not really a png")
    seq = open_sequence(root)
    with pytest.raises(UserError) as err:
        seq[1]
    assert str(bad) in one_line(err)
    first = root / "image_r" / "000000.png"
    first.write_bytes(b"")
    with pytest.raises(UserError) as err:
        open_sequence(root)
    assert str(first) in one_line(err)


@pytest.mark.parametrize(
    "times,needle",
    [
        ("0.0\n0.1\n", "2 timestamps for 3 frames"),
        ("0.0\n0.1\n0.1\n", "strictly increasing"),
        ("0.0\nabc\n0.2\n", "not numbers"),
        ("0.0 1\n0.1 2\n0.2 3\n", "one number a line"),
    ],
)
def test_timestamp_problems_name_the_file(tmp_path, kitti_seq1, times, needle):
    root = make_lr(tmp_path / "seq", kitti_seq1, count=3)
    (root / "times.txt").write_text(times)
    with pytest.raises(UserError) as err:
        open_sequence(root)
    assert str(root / "times.txt") in one_line(err) and needle in str(err.value)


def test_gt_count_mismatch_names_the_file(tmp_path, kitti_seq1):
    root = make_lr(tmp_path / "seq", kitti_seq1, count=3)
    shutil.copy(kitti_seq1 / "poses.txt", root / "poses.txt")
    with pytest.raises(UserError) as err:
        open_sequence(root)
    assert str(root / "poses.txt") in one_line(err) and "51 poses for 3 frames" in str(err.value)


def test_not_a_sequence(tmp_path):
    with pytest.raises(UserError, match="not a folder"):
        open_sequence(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="no stereo layout"):
        open_sequence(tmp_path / "empty")
    with pytest.raises(UserError, match="unknown layout"):
        open_sequence(tmp_path / "empty", layout="bagfile")
    (tmp_path / "empty" / "image_l").mkdir()
    (tmp_path / "empty" / "image_r").mkdir()
    with pytest.raises(UserError) as err:
        open_sequence(tmp_path / "empty")
    assert "no images" in one_line(err)
