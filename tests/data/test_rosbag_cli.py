"""Bags through the command line: bag-info, convert, infer --bag-out (read back with rosbags), and
every bad input of issue 13 as a one-line error with exit code 2 and no traceback."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from bag_fixtures import T0_NS, BagSpec, relabel_encoding, write_bag
from rosbags.highlevel import AnyReader

from mipstereo import models
from mipstereo.bag_writer import DEPTH_TOPIC, DISPARITY_TOPIC, TRUST_TOPIC, VARIANCE_TOPIC
from mipstereo.cli import main
from mipstereo.data import folder, rosbag, synthetic
from mipstereo.fusion import DEFAULT_FUSION, SequenceEstimator
from mipstereo.fusion.trust import image_trust
from mipstereo.infer import read_disparity_png


@pytest.fixture(scope="module")
def seq():
    return synthetic.render("handheld", 5, size=(32, 64), seed=3)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    model = models.build("dispnetc", width=0.0625, max_displacement=8)
    path = tmp_path_factory.mktemp("model") / "tiny.pt"
    models.save_checkpoint(path, model, priors={}, metadata={})
    return path


def _one_line_error(capsys, code: int) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert "Traceback" not in "\n".join(err)
    errors = [line for line in err if "error:" in line]
    assert len(errors) == 1, err
    return errors[0]


def test_bag_info_lists_topics_with_counts_and_the_discovered_pair(tmp_path, seq, capsys):
    path = write_bag(tmp_path / "run.bag", seq, BagSpec(kind="ros1"))
    assert main(["bag-info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "/stereo/left/image_raw" in out and "sensor_msgs/msg/Image" in out
    assert any(line.split()[:1] == ["/imu0"] and line.split()[-1] == str(len(seq.gyro)) for line in out.splitlines())
    assert "discovery picks: left /stereo/left/image_raw, right /stereo/right/image_raw, imu /imu0" in out


def test_convert_writes_the_folder_format_that_loads_like_the_bag(tmp_path, seq):
    path = write_bag(tmp_path / "run.mcap", seq, BagSpec(kind="mcap-file"))
    out = tmp_path / "converted"
    assert main(["convert", f"{path}?imu=none", "--out", str(out)]) == 0
    converted, from_bag = folder.load(out), rosbag.load(path, imu="")
    assert converted.gyro is None
    assert np.array_equal(np.asarray(converted.left), np.asarray(from_bag.left))
    assert converted.calib == from_bag.calib
    np.testing.assert_allclose(converted.times, from_bag.times, atol=1e-12)


@pytest.mark.parametrize("suffix", [".mcap", ".bag"])
def test_infer_bag_out_reads_back_with_rosbags(tmp_path, seq, checkpoint, suffix):
    path = write_bag(tmp_path / "run", seq, BagSpec())
    out, bag_out = tmp_path / "out", tmp_path / f"fused{suffix}"
    assert main(["infer", str(path), "--model", str(checkpoint), "--prior", "gyro", "--mode", "filter",
                 "--out", str(out), "--bag-out", str(bag_out), "--no-video", "--no-previews"]) == 0
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left behind
    loaded = rosbag.load(path)
    expected = SequenceEstimator(models.load(checkpoint), prior="gyro", mode="filter",
                                 fusion=DEFAULT_FUSION).run(loaded)
    stamps = T0_NS + np.round(seq.times * 1e9).astype(np.int64)
    got: dict[str, list] = {DISPARITY_TOPIC: [], DEPTH_TOPIC: [], VARIANCE_TOPIC: []}
    with AnyReader([bag_out]) as reader:
        assert TRUST_TOPIC not in {c.topic for c in reader.connections}  # noise robust: no trust maps
        for connection, time_ns, raw in reader.messages():
            got[connection.topic].append((time_ns, reader.deserialize(raw, connection.msgtype)))
    assert {k: len(v) for k, v in got.items()} == {k: len(seq) for k in got}
    calib = loaded.calib
    for i, ((t_d, disp), (t_z, depth), (t_v, var)) in enumerate(zip(*got.values(), strict=True)):
        assert t_d == t_z == t_v == stamps[i]
        assert disp.header.stamp.sec * 10**9 + disp.header.stamp.nanosec == stamps[i]
        d = disp.image.data.view("<f4").reshape(disp.image.height, disp.image.width)
        png = read_disparity_png(out / "disparity" / f"{i:06d}.png")
        valid = d > disp.min_disparity  # the writer marks invalid pixels -1, below min_disparity = 0
        assert np.all(d[~valid] == -1) and np.all(png[~valid] == 0)
        # the PNG's 1/256 px grid: nearest code, and a valid disparity below 1/512 px keeps code 1
        coded = valid & (d >= 1 / 512)
        assert np.abs(d[coded] - png[coded]).max() <= 1 / 512 + 1e-6
        assert np.all(png[valid & ~coded] == 1 / 256)
        assert disp.f == pytest.approx(calib.fx) and getattr(disp, "T", getattr(disp, "t", None)) \
            == pytest.approx(calib.baseline_m)
        z = depth.data.view("<f4").reshape(depth.height, depth.width)
        assert depth.encoding == "32FC1"
        np.testing.assert_allclose(z[valid], calib.fx * calib.baseline_m / d[valid], rtol=1e-6)
        assert np.all(np.isnan(z[~valid]))
        assert var.data == pytest.approx(float(expected.variance[i]), rel=1e-5)


@pytest.mark.parametrize(("suffix", "mode"), [(".mcap", "filter"), (".bag", "smoother")])
def test_infer_bag_out_carries_the_trust_map_of_a_per_pixel_noise_model(tmp_path, seq, checkpoint, suffix, mode):
    path = write_bag(tmp_path / "run", seq, BagSpec())
    out, bag_out = tmp_path / "out", tmp_path / f"fused{suffix}"
    assert main(["infer", str(path), "--model", str(checkpoint), "--prior", "gyro", "--mode", mode, "--noise", "pixel",
                 "--out", str(out), "--bag-out", str(bag_out), "--no-video", "--no-previews"]) == 0
    loaded = rosbag.load(path)
    estimator = SequenceEstimator(models.load(checkpoint), prior="gyro", mode=mode, noise="pixel")
    expected = image_trust(estimator.run(loaded).level_trust, estimator.available_levels, loaded.size)
    assert expected.min() < 0.9  # some pixel took a jump
    got: dict[str, list] = {DISPARITY_TOPIC: [], TRUST_TOPIC: []}
    with AnyReader([bag_out]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types[TRUST_TOPIC] == "sensor_msgs/msg/Image"
        for connection, time_ns, raw in reader.messages():
            if connection.topic in got:
                got[connection.topic].append((time_ns, reader.deserialize(raw, connection.msgtype)))
    assert [len(v) for v in got.values()] == [len(seq)] * 2
    for i, ((t_d, disp), (t_t, trust)) in enumerate(zip(*got.values(), strict=True)):
        assert t_t == t_d
        assert (trust.header.stamp.sec, trust.header.stamp.nanosec, trust.header.frame_id) == (
            disp.header.stamp.sec, disp.header.stamp.nanosec, disp.header.frame_id)
        assert (trust.encoding, trust.is_bigendian, trust.height, trust.width, trust.step) == (
            "32FC1", 0, *loaded.size, 4 * loaded.size[1])
        np.testing.assert_allclose(trust.data.view("<f4").reshape(loaded.size), expected[i], rtol=0, atol=1e-6)


def test_bag_writer_names_a_missing_or_unexpected_trust_map(tmp_path, seq):
    from mipstereo.bag_writer import BagWriter

    d = np.ones(seq.size, np.float32)
    with pytest.raises(ValueError, match="frame 0: a trust map is needed"), BagWriter(
            tmp_path / "a.mcap", seq.calib, trust=True) as bag:
        bag.write(0, d, 0.0)
    with pytest.raises(ValueError, match="given, but the bag was opened without trust=True"), BagWriter(
            tmp_path / "b.mcap", seq.calib) as bag:
        bag.write(0, d, 0.0, np.ones_like(d))
    with pytest.raises(ValueError, match=r"trust is \(3, 3\), expected the disparity's"), BagWriter(
            tmp_path / "c.mcap", seq.calib, trust=True) as bag:
        bag.write(0, d, 0.0, np.ones((3, 3)))
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # a failed bag leaves nothing


def test_missing_topic_lists_the_candidates(tmp_path, seq, capsys):
    path = write_bag(tmp_path / "run", seq, BagSpec())
    line = _one_line_error(capsys, main(["convert", f"{path}?left=/cam0/image_raw", "--out", str(tmp_path / "o")]))
    assert "left image topic /cam0/image_raw is not in the bag" in line
    assert "/stereo/left/image_raw (Image, 5)" in line and "/stereo/right/image_raw (Image, 5)" in line
    assert not (tmp_path / "o").exists()


def test_unknown_bag_option_is_named(tmp_path, seq, capsys):
    path = write_bag(tmp_path / "run", seq, BagSpec())
    line = _one_line_error(capsys, main(["convert", f"{path}?lfet=/x", "--out", str(tmp_path / "o")]))
    assert "unknown bag option lfet" in line and "left" in line


def test_no_imu_gyro_prior_names_the_fallback(tmp_path, seq, checkpoint, capsys):
    path = write_bag(tmp_path / "run", seq, BagSpec(imu=False))
    code = main(["infer", str(path), "--model", str(checkpoint), "--prior", "gyro", "--out", str(tmp_path / "o"),
                 "--no-video"])
    line = _one_line_error(capsys, code)
    assert "needs a gyroscope stream" in line and "prior 'time'" in line


def test_stamps_that_never_pair(tmp_path, seq, capsys):
    path = write_bag(tmp_path / "run", seq, BagSpec(right_offset_ns=40_000_000))  # 40 ms off at 10 Hz
    line = _one_line_error(capsys, main(["convert", str(path), "--out", str(tmp_path / "o")]))
    assert "no left/right pair within 25 ms" in line and "header stamps" in line


def test_unsupported_encoding(tmp_path, seq, capsys):
    path = relabel_encoding(write_bag(tmp_path / "run", seq, BagSpec()), tmp_path / "yuv", "yuv422")
    line = _one_line_error(capsys, main(["convert", str(path), "--out", str(tmp_path / "o")]))
    assert "encoding 'yuv422' is not supported" in line


def test_truncated_bag(tmp_path, seq, capsys):
    path = write_bag(tmp_path / "run.mcap", seq, BagSpec(kind="mcap-file"))
    path.write_bytes(path.read_bytes()[: path.stat().st_size * 2 // 3])
    line = _one_line_error(capsys, main(["convert", str(path), "--out", str(tmp_path / "o")]))
    assert "run.mcap: cannot open the bag, it is truncated or damaged" in line and "mcap recover" in line


def test_no_camera_info_asks_for_calib(tmp_path, seq, capsys):
    path = write_bag(tmp_path / "run", seq, BagSpec(camera_info=False))
    line = _one_line_error(capsys, main(["convert", str(path), "--out", str(tmp_path / "o")]))
    assert "no sensor_msgs/CameraInfo for the left and right camera" in line and "calib=DIR" in line
    # and a calib.yaml of the rectified pair fixes it
    (tmp_path / "calib.yaml").write_text("".join(f"{k}: {v}\n" for k, v in seq.calib.to_dict().items()))
    assert main(["convert", f"{path}?calib={tmp_path / 'calib.yaml'}", "--out", str(tmp_path / "o")]) == 0
    assert folder.load(tmp_path / "o").calib == seq.calib


def test_a_folder_holding_a_ros2_bag_is_resolved_and_options_need_a_bag(tmp_path, seq):
    from mipstereo.sources import resolve_sources

    (tmp_path / "recordings").mkdir()
    write_bag(tmp_path / "recordings" / "run_a", seq, BagSpec())
    sources = resolve_sources([str(tmp_path / "recordings")])
    assert [name for name, _ in sources] == ["run_a"]
    assert len(sources[0][1]()) == len(seq)
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match=r"notes.txt is not a bag .*only bags take \?options"):
        resolve_sources([f"{tmp_path / 'notes.txt'}?left=/a"])
    with pytest.raises(ValueError, match=r"tolerance='-1' must be a positive number of seconds"):
        resolve_sources([f"{tmp_path / 'recordings' / 'run_a'}?tolerance=-1"])
