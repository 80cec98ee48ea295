"""The bag loader on bags written by rosbags' own writers (tests/data/bag_fixtures.py).

References: the folder loader on the same synthetic sequence saved with ``folder.save`` (images,
calibration, gyro, disparity); OpenCV's own ``initUndistortRectifyMap`` + ``remap`` from the
CameraInfo values for raw images; ``euroc.load`` on the fake mav0 tree a EuRoC-style bag was made
from; and the rotation written into /tf_static for the gyro extrinsic.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from bag_fixtures import T0_NS, BagSpec, encode_frame, relabel_encoding, write_bag, write_euroc_bag
from fake_trees import make_euroc
from scipy.spatial.transform import Rotation

from mipstereo.data import euroc, folder, rosbag, synthetic


@pytest.fixture(scope="module")
def seq():
    return synthetic.render("handheld", 6, size=(32, 48), seed=0)


@pytest.fixture(scope="module")
def from_folder(seq, tmp_path_factory):
    return folder.load(folder.save(seq, tmp_path_factory.mktemp("folder") / "seq"))


def _bag_path(tmp_path, kind):
    return tmp_path / {"ros1": "run.bag", "mcap-file": "run.mcap"}.get(kind, "run")


@pytest.mark.parametrize("kind", ["ros1", "mcap", "sqlite3", "mcap-file"])
def test_bag_loads_like_the_folder_loader_on_the_same_sequence(tmp_path, seq, from_folder, kind):
    loaded = rosbag.load(write_bag(_bag_path(tmp_path, kind), seq, BagSpec(kind=kind)))
    assert np.array_equal(np.asarray(loaded.left), np.asarray(from_folder.left))
    assert np.array_equal(np.asarray(loaded.right), np.asarray(from_folder.right))
    # float32 in the bag, 1/256 px steps in the folder format
    gt = np.asarray(seq.disparity, dtype=np.float32)
    assert np.array_equal(np.asarray(loaded.disparity), np.where(gt > 0, gt, 0))
    np.testing.assert_allclose(np.asarray(loaded.disparity), np.asarray(from_folder.disparity), atol=1 / 512 + 1e-6)
    assert loaded.calib == from_folder.calib
    np.testing.assert_allclose(loaded.times, from_folder.times, atol=1e-9)
    np.testing.assert_allclose(loaded.gyro.t, from_folder.gyro.t, atol=1e-9)
    np.testing.assert_allclose(loaded.gyro.omega, from_folder.gyro.omega, rtol=1e-12, atol=1e-12)
    assert loaded.extras["timestamps_ns"][0] == T0_NS
    assert loaded.extras["unpaired"] == {"left": 0, "right": 0}


def _smooth(seq):
    """Images without single-pixel detail, so demosaicing can restore them up to a small error."""
    return np.stack([cv2.GaussianBlur(np.asarray(f), (7, 7), 2.0) for f in seq.left])


@pytest.mark.parametrize("encoding", ["bgr8", "mono8", "mono16", "png", "bayer_rggb8", "jpeg"])
def test_image_encodings_decode_to_the_written_pixels(tmp_path, seq, encoding):
    images = _smooth(seq) if encoding in ("bayer_rggb8", "jpeg") else np.asarray(seq.left)
    path = write_bag(tmp_path / "run", seq, BagSpec(encoding=encoding, step_padding=3 if encoding == "mono8" else 0),
                     images=(images, images))
    got = np.asarray(rosbag.load(path).left)
    if encoding in ("mono8", "mono16"):
        expected = np.repeat(images[..., :1], 3, axis=3)
    else:
        expected = images
    if encoding in ("bayer_rggb8", "jpeg"):
        inner = (slice(None), slice(2, -2), slice(2, -2))
        assert np.abs(got[inner].astype(int) - expected[inner]).mean() < 4.0
    else:
        assert np.array_equal(got, expected)


def test_raw_images_with_camera_info_are_rectified_as_opencv_does(tmp_path, seq):
    h, w = seq.size
    K = np.array([[40.0, 0, 23.0], [0, 41.0, 16.0], [0, 0, 1]])
    D = np.array([-0.28, 0.07, 2e-4, 1e-4, 0.0])
    R1 = Rotation.from_euler("xyz", [0.01, -0.02, 0.005]).as_matrix()
    R2 = Rotation.from_euler("xyz", [0.012, -0.015, 0.0]).as_matrix()
    P1 = np.array([[38.0, 0, 24.0, 0], [0, 38.0, 15.5, 0], [0, 0, 1, 0]])
    P2 = P1.copy()
    P2[0, 3] = -38.0 * 0.11
    raw = ((K, D, R1, P1), (K, D * 0.9, R2, P2))
    path = write_bag(tmp_path / "run.bag", seq, BagSpec(kind="ros1", raw=raw))
    loaded = rosbag.load(path)
    assert (loaded.calib.fx, loaded.calib.fy, loaded.calib.cx, loaded.calib.cy) == (38.0, 38.0, 24.0, 15.5)
    assert loaded.calib.baseline_m == pytest.approx(0.11, rel=1e-12)
    for frames, (Kc, Dc, Rc, Pc) in ((loaded.left, raw[0]), (loaded.right, raw[1])):
        source = seq.left if frames is loaded.left else seq.right
        map_x, map_y = cv2.initUndistortRectifyMap(Kc, Dc, Rc, Pc, (w, h), cv2.CV_32FC1)
        expected = cv2.remap(np.asarray(source[2]), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        assert np.array_equal(frames[2], expected)
    # the gyro is turned by the rectifying rotation of the left camera
    np.testing.assert_allclose(loaded.gyro.omega, seq.gyro.crop(0, seq.times[-1]).omega @ R1.T, atol=1e-12)


def test_gyro_extrinsic_comes_from_tf_static(tmp_path, seq):
    R_imu_cam = Rotation.from_euler("zyx", [90, 0, -90], degrees=True).as_matrix()
    path = write_bag(tmp_path / "run", seq, BagSpec(imu_from_camera=R_imu_cam))
    loaded = rosbag.load(path)
    assert "/tf_static" in loaded.extras["gyro_extrinsic"]
    np.testing.assert_allclose(loaded.gyro.omega, seq.gyro.crop(0, seq.times[-1]).omega, atol=1e-9)


def test_gyro_extrinsic_given_by_the_caller_wins(tmp_path, seq):
    R_imu_cam = Rotation.from_euler("x", 30, degrees=True).as_matrix()
    path = write_bag(tmp_path / "run", seq, BagSpec(imu_from_camera=R_imu_cam))
    lines = []
    loaded = rosbag.load(path, imu_to_camera=np.eye(3), report=lines.append)
    assert "given" in loaded.extras["gyro_extrinsic"]
    assert any("gyro rotated" in line and "given" in line for line in lines)
    np.testing.assert_allclose(loaded.gyro.omega, seq.gyro.crop(0, seq.times[-1]).omega @ R_imu_cam.T, atol=1e-9)


def test_pairs_by_header_stamp_within_tolerance_and_counts_the_unpaired(tmp_path, seq):
    # right stamps 2 ms late; log times 3 ms after the stamps: times must come from the left stamps
    path = write_bag(tmp_path / "run", seq, BagSpec(right_offset_ns=2_000_000))
    loaded = rosbag.load(path)
    np.testing.assert_allclose(loaded.times, seq.times, atol=1e-9)
    assert len(loaded) == len(seq)
    # a tolerance below 2 ms pairs nothing
    with pytest.raises(ValueError, match=r"no left/right pair within 1 ms.*tolerance"):
        rosbag.load(path, pair_tolerance_s=1e-3)


def test_euroc_style_bag_with_calib_folder_matches_the_euroc_loader(tmp_path, rng):
    fake = make_euroc(tmp_path, rng, groundtruth=False)
    bag = write_euroc_bag(tmp_path / "MH_01_easy.bag", fake)
    lines = []
    loaded = rosbag.load(bag, calib=fake.mav0, report=lines.append)
    reference = euroc.load(fake.mav0)
    assert loaded.extras["topics"].left == "/cam0/image_raw" and loaded.extras["topics"].imu == "/imu0"
    assert loaded.extras["unpaired"] == {"left": 0, "right": 1}  # cam1's extra frame
    assert any("dropped 0 unpaired left and 1 unpaired right" in line for line in lines)
    assert loaded.calib == reference.calib
    assert np.array_equal(np.asarray(loaded.left), np.asarray(reference.left))
    assert np.array_equal(np.asarray(loaded.right), np.asarray(reference.right))
    np.testing.assert_allclose(loaded.times, reference.times, atol=1e-12)
    np.testing.assert_allclose(loaded.gyro.t, reference.gyro.t, atol=1e-12)
    np.testing.assert_allclose(loaded.gyro.omega, reference.gyro.omega, atol=1e-12)


def test_discovery_picks_the_pair_imu_and_camera_info_by_type_and_name():
    T = rosbag.TopicInfo
    topics = [T("/cam0/image_raw", rosbag.IMAGE_TYPE, 10), T("/cam1/image_raw", rosbag.IMAGE_TYPE, 10),
              T("/cam0/camera_info", rosbag.CAMERA_INFO_TYPE, 10), T("/cam1/camera_info", rosbag.CAMERA_INFO_TYPE, 10),
              T("/debug/image", rosbag.IMAGE_TYPE, 3), T("/imu0", rosbag.IMU_TYPE, 100),
              T("/mag", "sensor_msgs/msg/MagneticField", 100)]
    picked = rosbag.discover(topics)
    assert picked == rosbag.BagTopics("/cam0/image_raw", "/cam1/image_raw", "/imu0", "/cam0/camera_info",
                                      "/cam1/camera_info", None)
    assert rosbag.discover(topics, rosbag.BagTopics(left="/cam1/image_raw", right="/cam0/image_raw")).left \
        == "/cam1/image_raw"


def test_frames_are_read_lazily(tmp_path, seq, monkeypatch):
    path = write_bag(tmp_path / "run", seq, BagSpec())
    decoded = []
    real = rosbag.decode_image
    monkeypatch.setattr(rosbag, "decode_image", lambda m, where: decoded.append(where) or real(m, where))
    loaded = rosbag.load(path)
    assert len(decoded) == 1  # frame 0, checked at load
    loaded.right[4]
    assert decoded[-1].endswith("/stereo/right/image_raw frame 4") and len(decoded) == 2


def test_unsupported_encoding_names_the_supported_ones(tmp_path, seq):
    path = relabel_encoding(write_bag(tmp_path / "run", seq, BagSpec(encoding="bgr8")), tmp_path / "yuv", "yuv422")
    with pytest.raises(ValueError, match=r"left/image_raw frame 0: image encoding 'yuv422' is not supported "
                                         r"\(expected one of mono8.*bayer_rggb8"):
        rosbag.load(path)


def test_a_bag_that_breaks_part_way_is_read_up_to_the_break(tmp_path, seq, monkeypatch):
    from rosbags.highlevel import AnyReader

    path = write_bag(tmp_path / "run", seq, BagSpec(imu=False, disparity=False))
    real = AnyReader.messages
    calls = []

    def breaking(self, connections=(), start=None, stop=None):
        calls.append(start)
        for k, item in enumerate(real(self, connections, start, stop)):
            if start is None and k == 16:  # the index pass: 4 messages per frame, 4 frames read
                raise EOFError("unexpected end of chunk")
            yield item

    monkeypatch.setattr(AnyReader, "messages", breaking)
    lines = []
    loaded = rosbag.load(path, report=lines.append)
    assert len(loaded) == 4
    assert any("stops being readable after 16 messages" in line and "unexpected end of chunk" in line
               for line in lines)
    assert np.array_equal(loaded.left[3], seq.left[3])


def test_a_truncated_bag_is_a_one_line_error_with_the_repair_command(tmp_path, seq):
    path = write_bag(tmp_path / "run.bag", seq, BagSpec(kind="ros1"))
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"run.bag: cannot open the bag, it is truncated or damaged .*rosbag reindex"):
        rosbag.load(path)


def test_encode_frame_fixture_matches_opencv_bayer_layout():
    """The fixture's RGGB mosaic must be what OpenCV calls BayerBG (so the loader test means something)."""
    rgb = np.zeros((4, 4, 3), np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 200, 100, 50
    data, _ = encode_frame(rgb, "bayer_rggb8")
    restored = cv2.cvtColor(data.reshape(4, 4), cv2.COLOR_BayerBG2RGB)
    assert np.array_equal(restored[1:3, 1:3], rgb[1:3, 1:3])
