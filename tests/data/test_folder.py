"""The sequence folder format: a fake tree in the real layout, written here with imageio and plain
text (independently of ``folder.save``), loaded back; save/load round trips; and every malformed
input giving an error that names the file and line."""

from __future__ import annotations

import re
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mipstereo.data import Calibration, GyroStream, LazyFrames, Poses, Sequence, disparity_png, folder
from mipstereo.motion import relative_rotations

N, H, W = 4, 6, 8
TIMES = [0.0, 0.1, 0.25, 0.3]
CALIB_TEXT = "fx: 100.5\nfy: 100.5\ncx: 3.5\ncy: 2.5\nbaseline_m: 0.12\nwidth: 8\nheight: 6\n"


def write_tree(root: Path, rng: np.random.Generator, *, imu: bool = True, poses: bool = True) -> dict:
    """A valid folder written by hand; returns the ground truth it holds."""
    root.mkdir()
    (root / "calib.yaml").write_text(CALIB_TEXT)
    truth = {
        "left": rng.integers(0, 256, (N, H, W, 3), dtype=np.uint8),
        "right": rng.integers(0, 256, (N, H, W, 3), dtype=np.uint8),
        "code": rng.integers(0, 65536, (N, H, W), dtype=np.uint16),
    }
    truth["code"][:, 0, 0] = 0
    rows = ["index,timestamp_s,left,right,disparity"]
    for name in ("left", "right", "disparity"):
        (root / name).mkdir()
    for i in range(N):
        iio.imwrite(root / f"left/{i:06d}.png", truth["left"][i])
        iio.imwrite(root / f"right/{i:06d}.png", truth["right"][i])
        iio.imwrite(root / f"disparity/{i:06d}.png", truth["code"][i])
        rows.append(f"{i},{TIMES[i]},left/{i:06d}.png,right/{i:06d}.png,disparity/{i:06d}.png")
    (root / "frames.csv").write_text("\n".join(rows) + "\n")
    if imu:
        t = np.arange(0.0, 0.31, 0.01)
        omega = rng.normal(size=(len(t), 3))
        truth["imu"] = (t, omega)
        lines = ["timestamp_s,wx,wy,wz"] + [",".join(repr(float(v)) for v in (t[k], *omega[k]))
                                            for k in range(len(t))]
        (root / "imu.csv").write_text("\n".join(lines) + "\n")
    if poses:
        p = rng.normal(size=(N, 3))
        r = Rotation.from_rotvec(np.cumsum(rng.normal(scale=0.2, size=(N, 3)), axis=0))
        q = r.as_quat()[:, [3, 0, 1, 2]] * np.array([[1], [-1], [1], [1]])  # one sign flip
        truth["poses"] = (p, r.as_matrix())
        lines = ["timestamp_s,tx,ty,tz,qw,qx,qy,qz"] + [
            ",".join(repr(float(v)) for v in (TIMES[i], *p[i], *q[i])) for i in range(N)]
        (root / "poses.csv").write_text("\n".join(lines) + "\n")
    return truth


def replace_line(file: Path, line: int, text: str) -> None:
    lines = file.read_text().splitlines()
    lines[line - 1] = text
    file.write_text("\n".join(lines) + "\n")


def test_load_hand_built_folder(tmp_path, rng):
    truth = write_tree(tmp_path / "office", rng)
    seq = folder.load(tmp_path / "office")
    assert seq.name == "office" and len(seq) == N
    assert isinstance(seq.left, LazyFrames)
    np.testing.assert_array_equal(np.asarray(seq.left), truth["left"])
    np.testing.assert_array_equal(np.asarray(seq.right), truth["right"])
    disparity = np.asarray(seq.disparity)
    np.testing.assert_array_equal(disparity, truth["code"] / 256.0)
    assert np.all(disparity[:, 0, 0] == 0)
    np.testing.assert_array_equal(seq.times, TIMES)
    assert seq.calib == Calibration(fx=100.5, fy=100.5, cx=3.5, cy=2.5, baseline_m=0.12, width=8, height=6)
    np.testing.assert_array_equal(seq.gyro.t, truth["imu"][0])
    np.testing.assert_array_equal(seq.gyro.omega, truth["imu"][1])
    np.testing.assert_array_equal(seq.poses.p, truth["poses"][0])
    np.testing.assert_allclose(seq.poses.R, truth["poses"][1], atol=1e-14)


def make_sequence(rng, n: int = N) -> Sequence:
    calib = Calibration(fx=120.25, fy=119.75, cx=3.9, cy=2.6, baseline_m=0.0537, width=W, height=H)
    times = np.cumsum(rng.uniform(0.05, 0.15, n)) + 1e4 / 3  # not exactly representable in decimal
    t_imu = np.arange(times[0] - 0.004, times[-1] + 0.005, 0.005)
    return Sequence(
        left=rng.integers(0, 256, (n, H, W, 3), dtype=np.uint8),
        right=rng.integers(0, 256, (n, H, W, 3), dtype=np.uint8),
        times=times,
        calib=calib,
        disparity=rng.integers(0, 65536, (n, H, W)).astype(np.float32) / 256,  # exact at 1/256
        gyro=GyroStream(t_imu, rng.normal(size=(len(t_imu), 3))),
        poses=Poses(rng.normal(size=(n, 3)), Rotation.random(n, random_state=2).as_matrix()),
        extras={"occlusion": rng.random((n, H, W)) > 0.7, "note": "not a mask, not saved"},
    )


def test_round_trip_gives_identical_arrays(tmp_path, rng):
    seq = make_sequence(rng)
    out = folder.save(seq, tmp_path / "trip")
    back = folder.load(out)
    assert back.name == "trip"
    np.testing.assert_array_equal(np.asarray(back.left), seq.left)
    np.testing.assert_array_equal(np.asarray(back.right), seq.right)
    np.testing.assert_array_equal(np.asarray(back.disparity), seq.disparity)
    np.testing.assert_array_equal(back.times, seq.times)
    assert back.calib == seq.calib
    np.testing.assert_array_equal(back.gyro.t, seq.gyro.t)
    np.testing.assert_array_equal(back.gyro.omega, seq.gyro.omega)
    np.testing.assert_array_equal(back.poses.p, seq.poses.p)
    np.testing.assert_allclose(back.poses.R, seq.poses.R, atol=1e-15)  # through a quaternion
    np.testing.assert_array_equal(np.asarray(back.extras["occlusion"]), seq.extras["occlusion"])
    assert "note" not in back.extras
    # the files themselves follow the documented encodings (read with imageio, not the loader)
    np.testing.assert_array_equal(iio.imread(out / "disparity/000001.png"), np.round(seq.disparity[1] * 256))
    np.testing.assert_array_equal(iio.imread(out / "left/000002.png"), seq.left[2])
    header = (out / "frames.csv").read_text().splitlines()[0]
    assert header == "index,timestamp_s,left,right,disparity,occlusion"


def test_disparity_encoding_rules():
    d = np.array([[np.nan, -1.0, 0.0, 1e-4], [np.inf, 1.5 / 256, 300.0, 255.99609375]])
    code = disparity_png.encode_disparity(d)
    assert code.dtype == np.uint16
    np.testing.assert_array_equal(code, [[0, 0, 0, 1], [0, 2, 65535, 65535]])


def test_a_tiny_disparity_encodes_the_same_in_synth_and_infer(tmp_path):
    """Ground truth saved by folder.save and estimates written by infer go through one codec: a tiny valid
    disparity (1e-4 px) is code 1 in both files, read back with imageio, not with the codec."""
    d = np.full((4, 6), 1e-4)
    d[0, 0], d[0, 1] = 0.0, 3.0
    seq = Sequence(left=np.zeros((1, 4, 6, 3), np.uint8), right=np.zeros((1, 4, 6, 3), np.uint8),
                   times=np.zeros(1), calib=Calibration(fx=10.0, fy=10.0, cx=3.0, cy=2.0, baseline_m=0.1,
                                                        width=6, height=4), disparity=d[None])
    folder.save(seq, tmp_path / "seq")
    disparity_png.write_disparity_png(tmp_path / "infer.png", d)
    expected = np.full((4, 6), 1, np.uint16)
    expected[0, 0], expected[0, 1] = 0, 768
    for file in (tmp_path / "seq" / "disparity" / "000000.png", tmp_path / "infer.png"):
        np.testing.assert_array_equal(iio.imread(file), expected)


def test_save_refuses_non_empty_folder_and_overwrites_on_request(tmp_path, rng):
    seq = make_sequence(rng)
    target = tmp_path / "seq"
    target.mkdir()
    (target / "keep.txt").write_text("x")
    with pytest.raises(FileExistsError, match=r"seq is not empty; pass overwrite=True"):
        folder.save(seq, target)
    assert (target / "keep.txt").exists()
    folder.save(seq, target, overwrite=True)
    assert not (target / "keep.txt").exists() and (target / "frames.csv").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq"]  # no temporary siblings left
    (tmp_path / "empty").mkdir()
    folder.save(seq, tmp_path / "empty")  # an existing empty folder is fine
    (tmp_path / "file").write_text("x")
    with pytest.raises(FileExistsError, match=r"file exists and is not a folder"):
        folder.save(seq, tmp_path / "file")


def test_failed_save_leaves_no_folder(tmp_path, rng):
    seq = make_sequence(rng)

    def load(i: int) -> np.ndarray:
        if i == 2:
            raise RuntimeError("camera unplugged")
        return np.zeros((H, W, 3), np.uint8)

    broken = Sequence(LazyFrames(load, N, (H, W, 3), np.uint8), seq.right, seq.times, seq.calib)
    with pytest.raises(RuntimeError, match="camera unplugged"):
        folder.save(broken, tmp_path / "seq")
    assert list(tmp_path.iterdir()) == []
    folder.save(seq, tmp_path / "old")
    with pytest.raises(RuntimeError):
        folder.save(broken, tmp_path / "old", overwrite=True)
    np.testing.assert_array_equal(np.asarray(folder.load(tmp_path / "old").left), seq.left)  # untouched


def test_save_over_the_folder_it_was_loaded_from(tmp_path, rng):
    seq = make_sequence(rng)
    folder.save(seq, tmp_path / "seq")
    loaded = folder.load(tmp_path / "seq")
    folder.save(loaded[1:3], tmp_path / "seq", overwrite=True)
    again = folder.load(tmp_path / "seq")
    np.testing.assert_array_equal(np.asarray(again.left), seq.left[1:3])


def test_save_rejects_images_that_are_not_uint8_rgb(tmp_path, rng):
    seq = make_sequence(rng)
    seq.left = seq.left.astype(np.float32)
    with pytest.raises(ValueError, match=r"left image 0 is float32 \(6, 8, 3\), expected uint8"):
        folder.save(seq, tmp_path / "seq")


def test_poses_only_folder_yields_gyro_that_integrates_back(tmp_path, rng):
    truth = write_tree(tmp_path / "seq", rng, imu=False)
    seq = folder.load(tmp_path / "seq")
    np.testing.assert_array_equal(seq.gyro.t, TIMES)
    R = truth["poses"][1]
    rel = relative_rotations(seq.gyro.t, seq.gyro.omega, seq.times)
    error = Rotation.from_matrix((R[:-1].transpose(0, 2, 1) @ R[1:]).transpose(0, 2, 1) @ rel).magnitude()
    assert error.max() < 1e-9


def test_poses_only_with_repeated_frame_time(tmp_path, rng):
    write_tree(tmp_path / "seq", rng, imu=False)
    for file in ("frames.csv", "poses.csv"):  # frame 2 at the same time as frame 1
        text = (tmp_path / "seq" / file).read_text()
        text = text.replace("\n2,0.25,", "\n2,0.1,").replace("\n0.25,", "\n0.1,")
        (tmp_path / "seq" / file).write_text(text)
    with pytest.raises(ValueError, match=r"poses.csv: frames 1 and 2 share timestamp 0.1 s but have"):
        folder.load(tmp_path / "seq")


def test_empty_disparity_cell_means_no_ground_truth_and_grey_images_become_rgb(tmp_path, rng):
    truth = write_tree(tmp_path / "seq", rng)
    replace_line(tmp_path / "seq/frames.csv", 3, "1,0.1,left/000001.png,right/000001.png,")
    iio.imwrite(tmp_path / "seq/right/000003.png", truth["right"][3, :, :, 0])
    seq = folder.load(tmp_path / "seq")
    np.testing.assert_array_equal(seq.disparity[1], np.zeros((H, W), np.float32))
    np.testing.assert_array_equal(seq.right[3], np.repeat(truth["right"][3, :, :, :1], 3, axis=2))


def corrupt(root: Path, case: str) -> None:
    """Apply one documented kind of damage to a valid folder."""
    if case == "missing image":
        (root / "left/000002.png").unlink()
    elif case == "missing disparity":
        (root / "disparity/000001.png").unlink()
    elif case == "bad timestamp":
        replace_line(root / "frames.csv", 3, "1,abc,left/000001.png,right/000001.png,disparity/000001.png")
    elif case == "nan timestamp":
        replace_line(root / "frames.csv", 3, "1,nan,left/000001.png,right/000001.png,disparity/000001.png")
    elif case == "decreasing timestamps":
        replace_line(root / "frames.csv", 4, "2,0.05,left/000002.png,right/000002.png,disparity/000002.png")
    elif case == "bad index":
        replace_line(root / "frames.csv", 2, "x,0.0,left/000000.png,right/000000.png,disparity/000000.png")
    elif case == "short row":
        replace_line(root / "frames.csv", 5, "3,0.3,left/000003.png")
    elif case == "bad header":
        replace_line(root / "frames.csv", 1, "index,time,left,right")
    elif case == "image size":
        iio.imwrite(root / "left/000000.png", np.zeros((H, W + 1, 3), np.uint8))
    elif case == "disparity dtype":
        iio.imwrite(root / "disparity/000000.png", np.zeros((H, W), np.uint8))
    elif case == "not a png":
        (root / "right/000000.png").write_text("hello")
    elif case == "calib key":
        (root / "calib.yaml").write_text(CALIB_TEXT.replace("baseline_m: 0.12\n", ""))
    elif case == "calib value":
        (root / "calib.yaml").write_text(CALIB_TEXT.replace("width: 8", "width: 8.5"))
    elif case == "calib yaml":
        (root / "calib.yaml").write_text("fx: [1, 2\n")
    elif case == "calib missing":
        (root / "calib.yaml").unlink()
    elif case == "frames missing":
        (root / "frames.csv").unlink()
    elif case == "imu number":
        replace_line(root / "imu.csv", 3, "0.01,0.5,x,0.1")
    elif case == "imu nan":
        replace_line(root / "imu.csv", 4, "0.02,0.5,nan,0.1")
    elif case == "imu fields":
        replace_line(root / "imu.csv", 3, "0.01,0.5")
    elif case == "imu header":
        replace_line(root / "imu.csv", 1, "t,wx,wy,wz")
    elif case == "imu order":
        replace_line(root / "imu.csv", 5, "0.0,0.5,0.2,0.1")
    elif case == "pose count":
        lines = (root / "poses.csv").read_text().splitlines()
        (root / "poses.csv").write_text("\n".join(lines[:-1]) + "\n")
    elif case == "pose time":
        text = (root / "poses.csv").read_text().splitlines()
        text[2] = "0.11" + text[2][3:]
        (root / "poses.csv").write_text("\n".join(text) + "\n")
    elif case == "pose quaternion":
        text = (root / "poses.csv").read_text().splitlines()
        text[3] = ",".join(text[3].split(",")[:4] + ["2", "0", "0", "0"])
        (root / "poses.csv").write_text("\n".join(text) + "\n")
    else:
        raise AssertionError(case)


BAD_INPUTS = [
    ("missing disparity", FileNotFoundError, r"disparity missing: .*/000001.png \(frames.csv line 3\)"),
    ("bad timestamp", ValueError, r"frames.csv line 3: bad timestamp 'abc'"),
    ("nan timestamp", ValueError, r"frames.csv line 3: bad timestamp 'nan'"),
    ("decreasing timestamps", ValueError, r"frames.csv line 4: timestamp 0.05 s is before 0.1 s on line 3"),
    ("bad index", ValueError, r"frames.csv line 2: bad index 'x'"),
    ("short row", ValueError, r"frames.csv line 5: 3 fields, expected 5"),
    ("bad header", ValueError, r"frames.csv line 1: header 'index,time,left,right' must start with"),
    ("image size", ValueError, r"left image .*left/000000.png \(frames.csv line 2\) is 6x9 \(HxW\) "
                               r"but calib.yaml says 6x8"),
    ("disparity dtype", ValueError, r"disparity .*/000000.png \(frames.csv line 2\) is uint8 .*uint16"),
    ("not a png", ValueError, r"right image .*right/000000.png \(frames.csv line 2\) cannot be decoded"),
    ("calib key", ValueError, r"calib.yaml: missing key 'baseline_m'"),
    ("calib value", ValueError, r"calib.yaml: width = 8.5 is not an integer"),
    ("calib yaml", ValueError, r"calib.yaml: not valid YAML"),
    ("calib missing", FileNotFoundError, r"calibration missing: .*calib.yaml"),
    ("frames missing", FileNotFoundError, r"frame table missing: .*frames.csv"),
    ("imu number", ValueError, r"imu.csv line 3: wy = 'x' is not a finite number"),
    ("imu nan", ValueError, r"imu.csv line 4: wy = 'nan' is not a finite number"),
    ("imu fields", ValueError, r"imu.csv line 3: 2 fields, expected 4"),
    ("imu header", ValueError, r"imu.csv line 1: header 't,wx,wy,wz', expected "
                               r"timestamp_s,wx,wy,wz\[,ax,ay,az\]"),
    ("imu order", ValueError, r"imu.csv line 5: timestamp 0.0 s is not after 0.02 s on line 4"),
    ("pose count", ValueError, r"poses.csv: 3 poses for 4 frames"),
    ("pose time", ValueError, r"poses.csv line 3: timestamp 0.11 s does not match frame 1 at 0.1 s "
                              r"\(frames.csv line 3\)"),
    ("pose quaternion", ValueError, r"poses.csv line 4: quaternion .* has norm 2, expected a unit"),
]


@pytest.mark.parametrize(("case", "error", "message"), BAD_INPUTS, ids=[case for case, _, _ in BAD_INPUTS])
def test_bad_folder_gives_error_naming_file_and_line(tmp_path, rng, case, error, message):
    write_tree(tmp_path / "seq", rng)
    corrupt(tmp_path / "seq", case)
    with pytest.raises(error, match=message):
        folder.load(tmp_path / "seq")


def test_a_frame_whose_image_is_missing_is_skipped_with_one_warning(tmp_path, rng):
    write_tree(tmp_path / "seq", rng)
    corrupt(tmp_path / "seq", "missing image")  # left/000002.png, frames.csv line 4
    (tmp_path / "seq/right/000003.png").unlink()
    with pytest.warns(UserWarning) as caught:
        seq = folder.load(tmp_path / "seq")
    assert len(caught) == 1
    assert re.search(r"frames.csv: 2 listed frames have a missing left or right image and are skipped "
                     r"\(first on line 4\)", str(caught[0].message))
    assert list(seq.times) == [0.0, 0.1]
    if seq.poses is not None:
        assert len(seq.poses) == 2


def test_all_images_missing_is_still_an_error_naming_the_first(tmp_path, rng):
    write_tree(tmp_path / "seq", rng)
    for png in (tmp_path / "seq/left").glob("*.png"):
        png.unlink()
    with pytest.raises(FileNotFoundError, match=r"left image missing: .*seq/left/000000.png \(frames.csv line 2\)"):
        folder.load(tmp_path / "seq")


def test_bad_later_frame_is_reported_when_read(tmp_path, rng):
    write_tree(tmp_path / "seq", rng)
    iio.imwrite(tmp_path / "seq/right/000002.png", np.zeros((H + 1, W, 3), np.uint8))
    iio.imwrite(tmp_path / "seq/disparity/000003.png", np.zeros((H, W, 3), np.uint8))
    seq = folder.load(tmp_path / "seq")
    with pytest.raises(ValueError, match=r"right image .*right/000002.png \(frames.csv line 4\) is 7x8"):
        seq.right[2]
    with pytest.raises(ValueError, match=r"disparity .*disparity/000003.png \(frames.csv line 5\) is uint8"):
        seq.disparity[3]
    (tmp_path / "seq/left/000001.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"left image missing: .*/000001.png \(frames.csv line 3\)"):
        seq.left[1]


def test_missing_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"sequence folder not found: .*nowhere"):
        folder.load(tmp_path / "nowhere")


def test_imu_with_accelerometer_columns_loads_gyro(tmp_path, rng):
    truth = write_tree(tmp_path / "seq", rng)
    t, omega = truth["imu"]
    rows = np.column_stack([t, omega, np.tile([0.1, 9.8, 0.0], (len(t), 1))])
    lines = ["timestamp_s,wx,wy,wz,ax,ay,az"] + [",".join(repr(float(v)) for v in row) for row in rows]
    (tmp_path / "seq/imu.csv").write_text("\n".join(lines) + "\n")
    seq = folder.load(tmp_path / "seq")
    np.testing.assert_array_equal(seq.gyro.omega, omega)


def test_bad_frames_round_trip_as_a_frames_csv_column(tmp_path, rng):
    """The renderer's faulty-frame mask survives save/load (save used to drop it)."""
    seq = make_sequence(rng)
    bad = np.array([False, True, False, True])
    seq.extras["bad_frames"] = bad
    out = folder.save(seq, tmp_path / "faulty")
    lines = (out / "frames.csv").read_text().splitlines()
    assert lines[0].endswith(",bad_frame") and [line.rsplit(",", 1)[1] for line in lines[1:]] == ["0", "1", "0", "1"]
    back = folder.load(out)
    np.testing.assert_array_equal(back.extras["bad_frames"], bad)
    assert back.extras["bad_frames"].dtype == np.bool_
    np.testing.assert_array_equal(np.asarray(back.extras["occlusion"]), seq.extras["occlusion"])
    replace_line(out / "frames.csv", 3, lines[2].rsplit(",", 1)[0] + ",yes")
    with pytest.raises(ValueError, match=r"frames.csv line 3: bad_frame is 'yes', expected 0 or 1"):
        folder.load(out)
