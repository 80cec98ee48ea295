"""EuRoC/ASL loader on fake mav0 trees with the real MH_01 calibration (scaled to tiny images).

References: known 3-D points projected through the *distorted* original cameras with
``cv2.projectPoints`` must land on one row in both rectified views with disparity fx*B/Z; the
gyro and pose transforms are recomputed in the test from the written T_BS matrices (and, where
the rectifying rotation is needed, from the test's own ``cv2.stereoRectify`` call), and checked
against geometry that needs no rectification at all (the rectified x axis is the baseline).
"""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest
from fake_trees import euroc_body_motion, make_euroc
from scipy.spatial.transform import Rotation

from mipstereo.data import euroc

_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)


def _points_cam0(rng: np.random.Generator, n: int, spread: float = 0.25) -> np.ndarray:
    """n points [n, 3] in the cam0 frame (m), in front of both cameras and inside their views."""
    z = rng.uniform(1.5, 6.0, n)
    return np.c_[rng.uniform(-spread, spread, (n, 2)) * z[:, None], z]


def _T_c1_c0(fake) -> np.ndarray:
    return np.linalg.inv(fake.cams[1].T_BS) @ fake.cams[0].T_BS


def _reference_rectification(fake):
    """The rectifying rotations and projections from the test's own cv2.stereoRectify call."""
    c0, c1 = fake.cams
    T = _T_c1_c0(fake)
    R1, R2, P1, P2, *_ = cv2.stereoRectify(c0.K, c0.D, c1.K, c1.D, c0.size, T[:3, :3].copy(),
                                           T[:3, 3:].copy(), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    return R1, R2, P1, P2


def _baseline_dir_body(fake) -> np.ndarray:
    """Unit vector from the cam0 centre to the cam1 centre, in body coordinates."""
    b = fake.cams[1].T_BS[:3, 3] - fake.cams[0].T_BS[:3, 3]
    return b / np.linalg.norm(b)


def test_rectification_maps_points_to_one_row_with_disparity_fx_b_over_z(tmp_path, rng):
    fake = make_euroc(tmp_path, rng)
    seq = euroc.load(fake.mav0)
    rect = seq.extras["rectification"]
    c0, c1 = fake.cams
    X0 = _points_cam0(rng, 20)
    T = _T_c1_c0(fake)
    X1 = X0 @ T[:3, :3].T + T[:3, 3]
    px0, _ = cv2.projectPoints(X0.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), c0.K, c0.D)
    px1, _ = cv2.projectPoints(X1.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), c1.K, c1.D)
    r0 = cv2.undistortPoints(px0, c0.K, c0.D, R=rect.R1, P=rect.P1, criteria=_CRITERIA).reshape(-1, 2)
    r1 = cv2.undistortPoints(px1, c1.K, c1.D, R=rect.R2, P=rect.P2, criteria=_CRITERIA).reshape(-1, 2)
    np.testing.assert_allclose(r0[:, 1], r1[:, 1], atol=1e-6)
    z_rect = (X0 @ rect.R1.T)[:, 2]
    np.testing.assert_allclose(r0[:, 0] - r1[:, 0], seq.calib.fx * seq.calib.baseline_m / z_rect, atol=1e-6)
    # The rectified baseline is the distance between the two camera centres.
    assert seq.calib.baseline_m == pytest.approx(np.linalg.norm(c1.T_BS[:3, 3] - c0.T_BS[:3, 3]), rel=1e-9)
    assert (seq.calib.fx, seq.calib.cx, seq.calib.cy) == (rect.P1[0, 0], rect.P1[0, 2], rect.P1[1, 2])


def _spot_centroid(image: np.ndarray, u: float, v: float, radius: int = 3) -> np.ndarray:
    """Intensity-weighted centre (u, v) of the spot near (u, v) in a gray image."""
    u0, v0 = int(round(u)), int(round(v))
    patch = image[v0 - radius:v0 + radius + 1, u0 - radius:u0 + radius + 1].astype(np.float64)
    patch = np.clip(patch - 10.0, 0, None)
    yy, xx = np.mgrid[-radius:radius + 1, -radius:radius + 1]
    return np.array([u0 + (patch * xx).sum() / patch.sum(), v0 + (patch * yy).sum() / patch.sum()])


def test_rectified_images_show_rendered_points_on_one_row(tmp_path, rng):
    """Spots rendered at known 3-D points in the distorted raw images end up, after the loader's
    remap, where the rectified projections put them: same row, disparity fx*B/Z."""
    # Five points near the centre and four near the corners, where the barrel distortion moves them most.
    X0 = np.array([[-0.3, -0.2, 2.0], [0.25, -0.15, 2.5], [0.0, 0.0, 3.0], [-0.2, 0.2, 4.0], [0.3, 0.25, 1.8],
                   [-0.9, -0.45, 2.0], [0.8, 0.4, 2.0], [-0.8, 0.42, 2.2], [0.85, -0.45, 2.1]])
    fake = make_euroc(tmp_path, rng, n_frames=2, size=(188, 120), points_cam0=X0, groundtruth=False)
    seq = euroc.load(fake.mav0)
    rect = seq.extras["rectification"]
    left, right = seq.left[0][..., 0], seq.right[0][..., 0]
    assert seq.left[0].shape == (120, 188, 3) and np.all(seq.left[0][..., 0] == seq.left[0][..., 2])
    Xr = X0 @ rect.R1.T  # rectified-left coordinates
    for X in Xr:
        expected_l = (rect.P1 @ np.r_[X, 1])[:2] / X[2]
        expected_r = (rect.P2 @ np.r_[X, 1])[:2] / X[2]
        got_l, got_r = _spot_centroid(left, *expected_l), _spot_centroid(right, *expected_r)
        # Spot centroids come out within 0.05 px; 30 % less distortion in the maps moves them by up to 1.3 px.
        np.testing.assert_allclose(got_l, expected_l, atol=0.1)
        np.testing.assert_allclose(got_r, expected_r, atol=0.1)
        assert got_l[1] == pytest.approx(got_r[1], abs=0.1)
        assert got_l[0] - got_r[0] == pytest.approx(seq.calib.fx * seq.calib.baseline_m / X[2], abs=0.15)


def test_gyro_is_rotated_into_the_rectified_left_frame(tmp_path, rng):
    fake = make_euroc(tmp_path, rng, groundtruth=False)
    seq = euroc.load(fake.mav0)
    R1, *_ = _reference_rectification(fake)
    t_imu = (fake.imu_ns - fake.frame_ns[0]) / 1e9
    k = np.searchsorted(t_imu, seq.gyro.t)
    np.testing.assert_allclose(t_imu[k], seq.gyro.t, atol=1e-12)
    expected = fake.imu_omega[k] @ (R1 @ fake.cams[0].T_BS[:3, :3].T).T  # imu0 T_BS is the identity
    np.testing.assert_allclose(seq.gyro.omega, expected, atol=1e-9)
    # Cropped to the frames, one sample either side.
    assert seq.gyro.t[0] <= 0 < seq.gyro.t[1] and seq.gyro.t[-2] < seq.times[-1] <= seq.gyro.t[-1]


def test_rotation_about_the_baseline_is_rectified_x(tmp_path, rng):
    """No rectification needed for the reference: the rectified x axis runs from cam0 to cam1."""
    fake = make_euroc(tmp_path, rng, groundtruth=False)
    b = _baseline_dir_body(fake)
    csv = fake.mav0 / "imu0" / "data.csv"
    lines = csv.read_text().splitlines()
    rows = [f"{ns},{float(0.3 * b[0])!r},{float(0.3 * b[1])!r},{float(0.3 * b[2])!r},9.81,0,0"
            for ns in fake.imu_ns]
    csv.write_text("\n".join([lines[0], *rows]) + "\n")
    seq = euroc.load(fake.mav0)
    np.testing.assert_allclose(seq.gyro.omega, np.tile([0.3, 0.0, 0.0], (len(seq.gyro), 1)), atol=1e-9)


def test_groundtruth_poses_are_interpolated_to_the_rectified_left_camera(tmp_path, rng):
    fake = make_euroc(tmp_path, rng)
    seq = euroc.load(fake.mav0)
    # The ground truth starts after frame 0, as in MH_01: that frame is cropped.
    np.testing.assert_array_equal(seq.extras["timestamps_ns"], fake.frame_ns[1:])
    np.testing.assert_allclose(seq.times, (fake.frame_ns[1:] - fake.frame_ns[1]) / 1e9, atol=0)
    # Frame times lie between ground-truth samples; the fake motion makes interpolation exact.
    p_B, q_B = euroc_body_motion((fake.frame_ns[1:] - fake.frame_ns[0]) / 1e9)
    R_WB = Rotation.from_quat(q_B[:, [1, 2, 3, 0]]).as_matrix()
    T_BS0 = fake.cams[0].T_BS
    np.testing.assert_allclose(seq.poses.p, p_B + R_WB @ T_BS0[:3, 3], atol=1e-7)
    # Rectified x axis (camera's first column in world) is the baseline direction.
    np.testing.assert_allclose(seq.poses.R[:, :, 0], R_WB @ _baseline_dir_body(fake), atol=1e-7)
    R1, *_ = _reference_rectification(fake)
    np.testing.assert_allclose(seq.poses.R, R_WB @ T_BS0[:3, :3] @ R1.T, atol=1e-7)


def test_frames_are_paired_by_timestamp(tmp_path, rng):
    fake = make_euroc(tmp_path, rng, groundtruth=False)  # cam1 has one frame more than cam0
    csv = fake.mav0 / "cam0" / "data.csv"
    lines = csv.read_text().splitlines()
    del lines[3]  # drop cam0's third frame
    csv.write_text("\n".join(lines) + "\n")
    seq = euroc.load(fake.mav0)
    np.testing.assert_array_equal(seq.extras["timestamps_ns"], np.delete(fake.frame_ns, 2))
    rect = seq.extras["rectification"]
    np.testing.assert_array_equal(seq.left[2][..., 0], rect.rectify(0, fake.images[0][3]))
    np.testing.assert_array_equal(seq.right[2][..., 0], rect.rectify(1, fake.images[1][3]))


def test_without_cropping_all_frames_are_kept_and_poses_need_full_cover(tmp_path, rng):
    fake = make_euroc(tmp_path, rng)
    seq = euroc.load(fake.mav0, crop_to_groundtruth=False)
    assert len(seq) == len(fake.frame_ns) and seq.poses is None
    covered = make_euroc(tmp_path / "b", rng, gt_starts_late=False)
    seq = euroc.load(covered.mav0, crop_to_groundtruth=False)
    assert len(seq) == len(covered.frame_ns) and len(seq.poses) == len(seq)


def test_imu_and_groundtruth_are_optional(tmp_path, rng):
    fake = make_euroc(tmp_path, rng, imu=False, groundtruth=False)
    seq = euroc.load(fake.mav0)
    assert seq.gyro is None and seq.poses is None and len(seq) == len(fake.frame_ns)


def test_opencv_matrix_tag_is_read(tmp_path, rng):
    fake = make_euroc(tmp_path, rng, groundtruth=False)
    path = fake.mav0 / "cam0" / "sensor.yaml"
    path.write_text(path.read_text().replace("T_BS:\n", "T_BS: !!opencv-matrix\n"))
    assert euroc.read_camera(path).T_BS == pytest.approx(fake.cams[0].T_BS)


# ---------------------------------------------------------------------------------------------------
# Damaged trees: each error names the file (and line)


@pytest.fixture
def fake(tmp_path, rng):
    return make_euroc(tmp_path, rng)


@pytest.mark.parametrize("key", ["intrinsics", "distortion_coefficients", "resolution", "T_BS",
                                 "camera_model"])
def test_missing_sensor_yaml_key_is_named(fake, key):
    path = fake.mav0 / "cam1" / "sensor.yaml"
    lines = path.read_text().splitlines()
    start = next(k for k, line in enumerate(lines) if line.startswith(key + ":"))
    end = start + 1
    while end < len(lines) and lines[end].startswith(" "):
        end += 1  # the indented block of T_BS
    path.write_text("\n".join(lines[:start] + lines[end:]) + "\n")
    with pytest.raises(ValueError, match=re.escape(f"{path}: missing key '{key}'")):
        euroc.load(fake.mav0)


def test_unsupported_distortion_model_is_named(fake):
    path = fake.mav0 / "cam0" / "sensor.yaml"
    path.write_text(path.read_text().replace("radial-tangential", "equidistant"))
    message = f"{path}: distortion_model 'equidistant' is not supported"
    with pytest.raises(ValueError, match=re.escape(message)):
        euroc.load(fake.mav0)


def test_short_intrinsics_are_named(fake):
    path = fake.mav0 / "cam0" / "sensor.yaml"
    text = path.read_text()
    start = text.index("intrinsics: [")
    end = text.index("]", start)
    path.write_text(text[:start] + "intrinsics: [1.0, 2.0, 3.0" + text[end:])
    with pytest.raises(ValueError, match=re.escape(f"{path}: intrinsics must hold 4 finite numbers")):
        euroc.load(fake.mav0)


def test_bad_csv_line_is_named(fake):
    path = fake.mav0 / "cam0" / "data.csv"
    lines = path.read_text().splitlines()
    lines[2] = "14036365798x3555456,1403636579813555456.png"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=re.escape(f"{path} line 3: timestamp '14036365798x3555456'")):
        euroc.load(fake.mav0)


def test_imu_row_with_missing_column_is_named(fake):
    path = fake.mav0 / "imu0" / "data.csv"
    lines = path.read_text().splitlines()
    lines[4] = lines[4].rsplit(",", 1)[0]
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=re.escape(f"{path} line 5: expected 7 comma-separated values")):
        euroc.load(fake.mav0)


@pytest.mark.parametrize("sensor", ["imu0", "cam1", "state_groundtruth_estimate0"])
def test_ns_timestamps_not_increasing_are_named(fake, sensor):
    path = fake.mav0 / sensor / "data.csv"
    lines = path.read_text().splitlines()
    lines[4] = lines[2]  # a repeat of an earlier row
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=re.escape(f"{path} line 5: timestamp") + ".*must increase"):
        euroc.load(fake.mav0)


def test_a_listed_image_missing_skips_its_frame_with_a_warning_naming_the_csv_line(fake):
    image = fake.mav0 / "cam1" / "data" / f"{fake.frame_ns[3]}.png"
    image.unlink()
    with pytest.warns(UserWarning, match=re.escape("1 listed images are missing") + ".*" +
                      re.escape(f"cam1/data.csv: 1, first {image.name} on line 5")):
        seq = euroc.load(fake.mav0)
    assert fake.frame_ns[3] not in seq.extras["timestamps_ns"]
    assert len(seq) == len(fake.frame_ns) - 1 - 1  # the frame before the ground truth starts is cut too


def test_image_of_wrong_size_is_named_when_read(fake):
    image = fake.mav0 / "cam0" / "data" / f"{fake.frame_ns[2]}.png"
    cv2.imwrite(str(image), np.zeros((10, 10), np.uint8))
    seq = euroc.load(fake.mav0)
    with pytest.raises(ValueError, match=re.escape(f"image {image} is 10x10, expected 48x32")):
        seq.left[1]


def test_imu_not_covering_the_frames_is_named(fake):
    path = fake.mav0 / "imu0" / "data.csv"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:12]) + "\n")
    with pytest.raises(ValueError, match=re.escape(str(path)) + ": samples cover"):
        euroc.load(fake.mav0)


def test_swapped_cameras_are_refused(fake):
    yaml0, yaml1 = (fake.mav0 / f"cam{k}" / "sensor.yaml" for k in (0, 1))
    text0, text1 = yaml0.read_text(), yaml1.read_text()
    yaml0.write_text(text1)
    yaml1.write_text(text0)
    with pytest.raises(ValueError, match=re.escape(f"{yaml1}: cam1 is not to the right of cam0")):
        euroc.load(fake.mav0)


def test_missing_sensor_yaml_is_named(fake):
    path = fake.mav0 / "cam1" / "sensor.yaml"
    path.unlink()
    with pytest.raises(FileNotFoundError, match=re.escape(str(path))):
        euroc.load(fake.mav0)
