"""KITTI raw + depth loader on fake trees in the real layout, cross-checked against pykitti.

pykitti (a test-only dependency) parses the same tree independently: its ``timestamps`` are the
OXTS timestamps (truncated to microseconds), ``oxts[i].packet`` the packets, ``calib.K_cam2`` and
``calib.b_rgb`` the rectified colour-pair intrinsics and baseline, ``oxts[i].T_w_imu`` the poses.
"""

from __future__ import annotations

import re
from datetime import datetime

import cv2
import numpy as np
import pykitti
import pytest
from fake_trees import (
    KITTI_R_IMU_TO_VELO,
    KITTI_R_RECT_00,
    KITTI_R_VELO_TO_CAM,
    kitti_timestamp,
    make_kitti_drive,
)

from mipstereo.data import kitti


@pytest.fixture
def fake(tmp_path, rng):
    return make_kitti_drive(tmp_path, rng)


def _pykitti(fake) -> pykitti.raw:
    return pykitti.raw(str(fake.raw_root), fake.date, fake.drive)


def test_fake_drive_crosses_midnight(fake):
    """The fixture itself: the drive must straddle a date change for the timestamp tests to mean much."""
    first, last = kitti_timestamp(fake.image_ns[0]), kitti_timestamp(fake.image_ns[-1])
    assert first.startswith("2011-09-26 23:59:59") and last.startswith("2011-09-27 00:00:00")


def test_calibration_matches_pykitti(fake):
    seq = kitti.load(fake.drive_dir)
    ref = _pykitti(fake).calib
    K = ref.K_cam2
    assert (seq.calib.fx, seq.calib.fy, seq.calib.cx, seq.calib.cy) == pytest.approx(
        (K[0, 0], K[1, 1], K[0, 2], K[1, 2]), rel=1e-12)
    # pykitti measures the distance between the camera centres after inverting slightly non-orthonormal
    # 7-digit rotations, which moves the baseline by ~1e-8 relative.
    assert seq.calib.baseline_m == pytest.approx(ref.b_rgb, rel=1e-6)
    assert (seq.calib.width, seq.calib.height) == (40, 24)
    np.testing.assert_allclose(seq.extras["kitti_calibration"].T_cam2_imu, ref.T_cam2_imu, atol=1e-12)


def test_timestamps_match_written_values_and_pykitti(fake):
    seq = kitti.load(fake.drive_dir, oxts="sync")
    np.testing.assert_allclose(seq.times, (fake.image_ns - fake.image_ns[0]) / 1e9, rtol=0, atol=1e-12)
    # Sub-millisecond steps survive the float64 conversion (seconds are small numbers after the shift).
    assert np.all(np.diff(seq.times) > 0.1)
    # The 10 Hz gyro is on the OXTS clock; pykitti reads the same file (to the microsecond).
    ref = _pykitti(fake).timestamps
    ref_s = np.array([(t - ref[0]).total_seconds() for t in ref])
    np.testing.assert_allclose(seq.gyro.t - seq.gyro.t[0], ref_s, rtol=0, atol=2e-6)
    first_image = datetime.strptime(kitti_timestamp(fake.image_ns[0])[:26], "%Y-%m-%d %H:%M:%S.%f")
    assert seq.gyro.t[0] == pytest.approx((ref[0] - first_image).total_seconds(), abs=2e-6)


def test_oxts_rates_match_pykitti_packets_rotated_into_cam2(fake):
    seq = kitti.load(fake.drive_dir, oxts="sync")
    ref = _pykitti(fake)
    omega_imu = np.array([[o.packet.wx, o.packet.wy, o.packet.wz] for o in ref.oxts])
    np.testing.assert_allclose(omega_imu, fake.packets[:, 17:20], rtol=1e-11)
    expected = omega_imu @ ref.calib.T_cam2_imu[:3, :3].T
    np.testing.assert_allclose(seq.gyro.omega, expected, rtol=0, atol=1e-12)


def test_gyro_rotation_is_rect_velo_imu_chain(fake):
    """omega_cam2 = R_rect_00 R_velo_to_cam R_imu_to_velo omega_imu, from the written calibration."""
    seq = kitti.load(fake.drive_dir, oxts="sync")
    R = KITTI_R_RECT_00 @ KITTI_R_VELO_TO_CAM @ KITTI_R_IMU_TO_VELO
    np.testing.assert_allclose(seq.gyro.omega, fake.packets[:, 17:20] @ R.T, atol=1e-12)
    # Physically: IMU forward (x) is camera forward (+z), IMU left (y) camera -x, IMU up (z) camera -y.
    np.testing.assert_allclose(R, [[0, -1, 0], [0, 0, -1], [1, 0, 0]], atol=0.03)


def test_poses_match_pykitti_oxts_poses(fake):
    seq = kitti.load(fake.drive_dir)
    ref = _pykitti(fake)
    T_imu_cam2 = np.linalg.inv(ref.calib.T_cam2_imu)
    for k, oxts in enumerate(ref.oxts):
        T = oxts.T_w_imu @ T_imu_cam2
        np.testing.assert_allclose(seq.poses.R[k], T[:3, :3], atol=1e-12)
        np.testing.assert_allclose(seq.poses.p[k], T[:3, 3], atol=1e-9)


def test_images_are_lazy_unpadded_rgb_matching_pykitti(fake):
    seq = kitti.load(fake.drive_dir)
    ref = _pykitti(fake)
    assert seq.left.shape == (8, 24, 40, 3) and seq.left.dtype == np.uint8
    for k in (0, 5):
        np.testing.assert_array_equal(seq.left[k], np.asarray(ref.get_cam2(k)))
        np.testing.assert_array_equal(seq.right[k], np.asarray(ref.get_cam3(k)))
    np.testing.assert_array_equal(np.asarray(seq.left), fake.left)


def test_gt_disparity_is_fx_baseline_over_depth_on_gt_frames_only(fake):
    seq = kitti.load(fake.drive_dir, fake.depth_dir)
    ref = _pykitti(fake).calib
    assert list(seq.extras["frame_index"]) == sorted(fake.depth_png) == [2, 3, 4, 5]
    np.testing.assert_allclose(seq.times, (fake.image_ns[2:6] - fake.image_ns[0]) / 1e9, atol=1e-12)
    assert len(seq.poses) == 4
    for k, frame in enumerate(sorted(fake.depth_png)):
        png = fake.depth_png[frame].astype(np.float64)
        expected = np.zeros_like(png)
        valid = png > 0
        expected[valid] = ref.K_cam2[0, 0] * ref.b_rgb / (png[valid] / 256.0)
        got = seq.disparity[k]
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got > 0, valid)
        np.testing.assert_allclose(got, expected, rtol=1e-6)
    np.testing.assert_array_equal(seq.left[0], fake.left[2])
    # The gyro is cropped to the kept frames (plus one sample either side).
    assert seq.gyro.t[0] <= seq.times[0] and seq.gyro.t[-1] >= seq.times[-1]
    assert len(seq.gyro) <= 6


def test_keeping_all_frames_marks_missing_gt_invalid(fake):
    seq = kitti.load(fake.drive_dir, fake.depth_dir, restrict_to_gt=False)
    assert len(seq) == 8
    for k in (0, 1, 6, 7):
        assert not np.any(seq.disparity[k])
    assert np.any(seq.disparity[3])


def test_unsynced_100hz_oxts_is_used_when_present(tmp_path, rng):
    fake = make_kitti_drive(tmp_path, rng, extract=True)
    seq = kitti.load(fake.drive_dir, oxts="auto")
    keep = np.r_[True, np.diff(fake.extract_ns) > 0]  # the repeated timestamp's packet is dropped
    t_all = (fake.extract_ns[keep] - fake.image_ns[0]) / 1e9
    lo = np.searchsorted(t_all, seq.times[0], side="right") - 1
    hi = np.searchsorted(t_all, seq.times[-1], side="left") + 1
    np.testing.assert_allclose(seq.gyro.t, t_all[lo:hi], atol=1e-12)
    R = KITTI_R_RECT_00 @ KITTI_R_VELO_TO_CAM @ KITTI_R_IMU_TO_VELO
    np.testing.assert_allclose(seq.gyro.omega, fake.extract_packets[keep][lo:hi, 17:20] @ R.T, atol=1e-12)
    assert np.median(np.diff(seq.gyro.t)) == pytest.approx(0.01, abs=1e-3)
    synced = kitti.load(fake.drive_dir, oxts="sync")
    assert np.median(np.diff(synced.gyro.t)) == pytest.approx(0.1035, abs=2e-3)


def test_requesting_the_100hz_stream_without_it_names_the_folder(fake):
    with pytest.raises(FileNotFoundError, match=re.escape(f"{fake.date}_drive_{fake.drive}_extract")):
        kitti.load(fake.drive_dir, oxts="extract")


# ---------------------------------------------------------------------------------------------------
# The paper's validation split


def test_paper_val_split_lists_13_drives_and_splits_two(tmp_path):
    for name in kitti.PAPER_VAL_DRIVES:
        (tmp_path / "depth" / "val" / name).mkdir(parents=True)
    segments = kitti.paper_val_split(tmp_path / "raw", tmp_path / "depth")
    assert len(kitti.PAPER_VAL_DRIVES) == 13 and len(segments) == 15
    by_name = {s.name: s for s in segments}
    # As AaltoVision/movement-induced-prior psmnet/eval_kitti.py: gts[:396], gts[396:]; gts[:413], gts[413:].
    assert by_name["2011_09_26_drive_0036_sync_part1"].gt_slice == slice(0, 396)
    assert by_name["2011_09_26_drive_0036_sync_part2"].gt_slice == slice(396, None)
    assert by_name["2011_10_03_drive_0047_sync_part1"].gt_slice == slice(0, 413)
    assert by_name["2011_10_03_drive_0047_sync_part2"].gt_slice == slice(413, None)
    seg = by_name["2011_09_28_drive_0037_sync"]
    assert seg.gt_slice == slice(None)
    assert seg.drive_dir == tmp_path / "raw" / "2011_09_28" / "2011_09_28_drive_0037_sync"
    assert seg.depth_dir == tmp_path / "depth" / "val" / "2011_09_28_drive_0037_sync"


def test_paper_val_split_segments_load_their_gt_frames(tmp_path, rng, monkeypatch):
    fake = make_kitti_drive(tmp_path, rng, drive="0036", depth_skip=1)  # GT on frames 1..6
    missing = make_kitti_drive(tmp_path, rng, drive="0002", depth_skip=1)
    for sub in ("image_02", "image_03"):
        for png in (missing.drive_dir / sub / "data").glob("*.png"):
            png.unlink()
    monkeypatch.setitem(kitti.PAPER_VAL_SPLITS, fake.drive_dir.name, 2)
    segments = kitti.paper_val_split(tmp_path, tmp_path / "data_depth_annotated")
    assert [s.name for s in segments] == ["2011_09_26_drive_0002_sync", "2011_09_26_drive_0036_sync_part1",
                                          "2011_09_26_drive_0036_sync_part2"]
    with pytest.raises(FileNotFoundError, match="image_02"):  # a broken drive fails only when loaded
        segments[0].load()
    first, second = segments[1].load(), segments[2].load()
    assert first.name.endswith("_part1") and second.name.endswith("_part2")
    assert list(first.extras["frame_index"]) == [1, 2]
    assert list(second.extras["frame_index"]) == [3, 4, 5, 6]
    np.testing.assert_array_equal(second.left[0], fake.left[3])
    assert second.gyro.t[0] <= second.times[0] < first.times[-1] + 0.2


def test_paper_val_split_without_val_folder_names_it(tmp_path):
    with pytest.raises(FileNotFoundError, match=re.escape(str(tmp_path / "depth" / "val"))):
        kitti.paper_val_split(tmp_path, tmp_path / "depth")


# ---------------------------------------------------------------------------------------------------
# Damaged trees: each error names the file (and line)


def _rewrite_line(path, line_no, text):
    lines = path.read_text().splitlines()
    lines[line_no - 1] = text
    path.write_text("\n".join(lines) + "\n")


def test_truncated_oxts_line_names_file_and_line(fake):
    packet = fake.drive_dir / "oxts" / "data" / "0000000003.txt"
    packet.write_text(" ".join(packet.read_text().split()[:20]) + "\n")
    with pytest.raises(ValueError, match=re.escape(f"{packet} line 1: expected 30") + ".*got 20"):
        kitti.load(fake.drive_dir)


def test_non_numeric_oxts_field_names_the_field(fake):
    packet = fake.drive_dir / "oxts" / "data" / "0000000001.txt"
    fields = packet.read_text().split()
    fields[18] = "nan?"
    packet.write_text(" ".join(fields) + "\n")
    with pytest.raises(ValueError, match=re.escape(f"{packet} line 1: OXTS field 19 (wy)")):
        kitti.load(fake.drive_dir)


@pytest.mark.parametrize("key", ["P_rect_02", "P_rect_03", "R_rect_00"])
def test_missing_calibration_key_names_file_and_key(fake, key):
    path = fake.raw_root / fake.date / "calib_cam_to_cam.txt"
    path.write_text("".join(line + "\n" for line in path.read_text().splitlines()
                            if not line.startswith(key + ":")))
    with pytest.raises(ValueError, match=re.escape(f"{path}: missing calibration key '{key}'")):
        kitti.load(fake.drive_dir)


def test_short_calibration_entry_names_line(fake):
    path = fake.raw_root / fake.date / "calib_imu_to_velo.txt"
    _rewrite_line(path, 3, "T: -8.086759e-01 3.195559e-01")
    with pytest.raises(ValueError, match=re.escape(f"{path} line 3: calibration key 'T' has 2 numbers")):
        kitti.load(fake.drive_dir)


def test_missing_calibration_file_is_named(fake):
    path = fake.raw_root / fake.date / "calib_velo_to_cam.txt"
    path.unlink()
    with pytest.raises(FileNotFoundError, match=re.escape(str(path))):
        kitti.load(fake.drive_dir)


@pytest.mark.parametrize("folder", ["image_02", "oxts"])
def test_timestamps_going_backwards_name_file_and_line(fake, folder):
    path = fake.drive_dir / folder / "timestamps.txt"
    lines = path.read_text().splitlines()
    _rewrite_line(path, 5, lines[2])  # line 5 now repeats line 3: earlier than line 4
    with pytest.raises(ValueError, match=re.escape(f"{path} line 5: timestamp") + ".*must increase"):
        kitti.load(fake.drive_dir)


def test_malformed_timestamp_names_file_and_line(fake):
    path = fake.drive_dir / "image_02" / "timestamps.txt"
    _rewrite_line(path, 2, "2011-09-26 25:00:00.000000000")
    with pytest.raises(ValueError, match=re.escape(f"{path} line 2: expected a timestamp like")):
        kitti.load(fake.drive_dir)


def test_fewer_oxts_packets_than_images(fake):
    (fake.drive_dir / "oxts" / "data" / "0000000007.txt").unlink()
    with pytest.raises(ValueError, match=re.escape(str(fake.drive_dir / "oxts" / "data")) +
                       r": fewer OXTS packets \(7\) than images \(8\)"):
        kitti.load(fake.drive_dir)


def test_fewer_oxts_timestamps_than_images(fake):
    path = fake.drive_dir / "oxts" / "timestamps.txt"
    path.write_text("".join(line + "\n" for line in path.read_text().splitlines()[:6]))
    with pytest.raises(ValueError, match=re.escape(f"{path}: 6 timestamps, fewer than the 8 images")):
        kitti.load(fake.drive_dir)


def test_depth_png_of_wrong_size_is_named(fake):
    path = fake.depth_dir / "proj_depth" / "groundtruth" / "image_02" / "0000000004.png"
    cv2.imwrite(str(path), np.full((20, 30), 5000, np.uint16))
    with pytest.raises(ValueError, match=re.escape(f"depth annotation {path} is 30x20, expected 40x24")):
        kitti.load(fake.drive_dir, fake.depth_dir)


def test_depth_png_of_wrong_dtype_is_named(fake):
    path = fake.depth_dir / "proj_depth" / "groundtruth" / "image_02" / "0000000003.png"
    cv2.imwrite(str(path), np.full((24, 40), 50, np.uint8))
    with pytest.raises(ValueError, match=re.escape(f"depth annotation {path} has PIL mode 'L'") + ".*16-bit"):
        kitti.load(fake.drive_dir, fake.depth_dir)


def test_depth_png_without_matching_image_is_named(fake):
    path = fake.depth_dir / "proj_depth" / "groundtruth" / "image_02" / "0000000042.png"
    cv2.imwrite(str(path), np.full((24, 40), 5000, np.uint16))
    with pytest.raises(ValueError, match=re.escape(f"{path} has no matching left image 0000000042.png")):
        kitti.load(fake.drive_dir, fake.depth_dir)


@pytest.mark.parametrize("sub", ["image_02", "image_03"])
def test_missing_image_dirs_are_named(fake, sub):
    folder = fake.drive_dir / sub / "data"
    for png in folder.glob("*.png"):
        png.unlink()
    folder.rmdir()
    with pytest.raises(FileNotFoundError, match=re.escape(f"folder missing: {folder}")):
        kitti.load(fake.drive_dir)


def test_a_frame_missing_from_either_camera_is_skipped_with_one_warning(fake):
    (fake.drive_dir / "image_03" / "data" / "0000000006.png").unlink()
    (fake.drive_dir / "image_02" / "data" / "0000000003.png").unlink()
    with pytest.warns(UserWarning) as caught:
        seq = kitti.load(fake.drive_dir)
    assert len(caught) == 1
    message = str(caught[0].message)
    assert "2 frames have only one of their two images and are skipped" in message
    assert f"1 missing from {fake.drive_dir / 'image_03' / 'data'} (first frame 0000000006)" in message
    assert f"1 missing from {fake.drive_dir / 'image_02' / 'data'} (first frame 0000000003)" in message
    assert list(seq.extras["frame_index"]) == [0, 1, 2, 4, 5, 7]
    np.testing.assert_allclose(seq.times, (fake.image_ns[[0, 1, 2, 4, 5, 7]] - fake.image_ns[0]) / 1e9)


def test_image_of_wrong_size_is_named_when_read(fake):
    path = fake.drive_dir / "image_03" / "data" / "0000000002.png"
    cv2.imwrite(str(path), np.zeros((10, 12, 3), np.uint8))
    seq = kitti.load(fake.drive_dir)
    with pytest.raises(ValueError, match=re.escape(f"image {path} is 12x10, expected 40x24")):
        seq.right[2]


def test_unsynced_log_with_missing_timestamps_names_file(tmp_path, rng):
    fake = make_kitti_drive(tmp_path, rng, extract=True)
    path = fake.drive_dir.parent / f"{fake.date}_drive_{fake.drive}_extract" / "oxts" / "timestamps.txt"
    path.write_text("".join(line + "\n" for line in path.read_text().splitlines()[:-3]))
    with pytest.raises(ValueError, match=re.escape(str(path)) + ".*oxts='sync'"):
        kitti.load(fake.drive_dir)
    assert len(kitti.load(fake.drive_dir, oxts="sync").gyro) == 8
