"""The shared Sequence type: slicing (gyro cropping, lazy frames, poses, extras) and its checks."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mipstereo.data import Calibration, GyroStream, LazyFrames, Poses, Sequence, sequence
from mipstereo.motion import relative_rotations

N, H, W = 10, 4, 5
CALIB = Calibration(fx=50.0, fy=50.0, cx=2.0, cy=1.5, baseline_m=0.1, width=W, height=H)


def make_sequence(rng, on_samples: bool = False, loads=None) -> Sequence:
    t_imu = np.arange(-0.02, N * 0.1 + 0.02, 0.005)  # 200 Hz, covering every frame
    times = t_imu[4::20][:N] if on_samples else np.arange(N) * 0.1 + 0.0123
    images = rng.integers(0, 256, (N, H, W, 3), dtype=np.uint8)

    def load(i: int) -> np.ndarray:
        if loads is not None:
            loads.append(i)
        return images[i]

    return Sequence(
        left=LazyFrames(load, N, (H, W, 3), np.uint8),
        right=images.copy(),
        times=times,
        calib=CALIB,
        disparity=rng.random((N, H, W)).astype(np.float32),
        gyro=GyroStream(t_imu, rng.normal(size=(len(t_imu), 3))),
        poses=Poses(rng.normal(size=(N, 3)), Rotation.random(N, random_state=0).as_matrix()),
        extras={"occlusion": rng.random((N, H, W)) > 0.5, "scene": "room"},
    )


@pytest.mark.parametrize(("a", "b"), [(3, 7), (0, 10), (4, 5), (9, 10)])
def test_slice_crops_gyro_to_what_integration_needs(rng, a, b):
    seq = make_sequence(rng)
    sub = seq[a:b]
    t = sub.gyro.t
    assert t[0] <= sub.times[0] < t[1] and t[-2] < sub.times[-1] <= t[-1]  # one sample either side
    full = relative_rotations(seq.gyro.t, seq.gyro.omega, seq.times)[a:b - 1]
    np.testing.assert_allclose(relative_rotations(sub.gyro.t, sub.gyro.omega, sub.times), full, atol=1e-14)
    kept = (seq.gyro.t >= t[0]) & (seq.gyro.t <= t[-1])
    np.testing.assert_array_equal(sub.gyro.omega, seq.gyro.omega[kept])


def test_slice_with_frames_on_gyro_sample_times(rng):
    seq = make_sequence(rng, on_samples=True)
    sub = seq[2:5]
    assert sub.gyro.t[0] == sub.times[0] and sub.gyro.t[-1] == sub.times[-1]
    full = relative_rotations(seq.gyro.t, seq.gyro.omega, seq.times)[2:4]
    np.testing.assert_allclose(relative_rotations(sub.gyro.t, sub.gyro.omega, sub.times), full, atol=1e-14)


def test_slice_keeps_frames_lazy_and_slices_everything_per_frame(rng):
    loads: list[int] = []
    seq = make_sequence(rng, loads=loads)
    sub = seq[2:8:2]
    assert loads == [] and isinstance(sub.left, LazyFrames) and len(sub) == 3
    np.testing.assert_array_equal(sub.left[1], seq.right[4])
    assert loads == [4]
    np.testing.assert_array_equal(np.asarray(sub.left), seq.right[2:8:2])
    np.testing.assert_array_equal(sub.times, seq.times[2:8:2])
    np.testing.assert_array_equal(sub.disparity, seq.disparity[2:8:2])
    np.testing.assert_array_equal(sub.poses.R, seq.poses.R[2:8:2])
    np.testing.assert_array_equal(sub.extras["occlusion"], seq.extras["occlusion"][2:8:2])
    assert sub.extras["scene"] == "room" and sub.calib == seq.calib and sub.size == (H, W)


def test_empty_slice(rng):
    sub = make_sequence(rng)[5:5]
    assert len(sub) == 0 and sub.left.shape == (0, H, W, 3)


def test_integer_index_is_refused(rng):
    with pytest.raises(TypeError, match=r"index a Sequence with a slice"):
        make_sequence(rng)[3]


def test_checks(rng):
    seq = make_sequence(rng)
    with pytest.raises(ValueError, match=r"times must not decrease: frame 2 at 0.05 s comes after frame 1"):
        Sequence(seq.right, seq.right, [0.0, 0.1, 0.05, *np.arange(3, N) * 0.1], CALIB)
    with pytest.raises(ValueError, match=r"left images have shape \(10, 4, 6, 3\), expected \(10, 4, 5, 3\)"):
        Sequence(np.zeros((N, H, W + 1, 3), np.uint8), seq.right, seq.times, CALIB)
    with pytest.raises(ValueError, match=r"9 poses for 10 frames"):
        Sequence(seq.right, seq.right, seq.times, CALIB, poses=seq.poses[:9])
    with pytest.raises(ValueError, match=r"times contain NaN or inf"):
        Sequence(seq.right, seq.right, np.full(N, np.nan), CALIB)
    with pytest.raises(ValueError, match=r"calibration baseline_m must be a positive finite number"):
        Calibration(fx=1.0, fy=1.0, cx=0.0, cy=0.0, baseline_m=0.0, width=2, height=2)


def test_lazy_frames_report_a_frame_of_the_wrong_shape():
    frames = LazyFrames(lambda i: np.zeros((2, 2)), 3, (2, 3), np.float32)
    with pytest.raises(ValueError, match=r"frame 1 has shape \(2, 2\), expected \(2, 3\)"):
        frames[1]


@pytest.mark.parametrize(("t", "message"), [
    ([0.2, 0.3, 0.5], r"imu\.csv: samples cover 0\.200\.\.0\.500 s but the frames span 0\.000\.\.0\.400 s"),
    ([0.0, 0.2], r"imu\.csv: samples cover 0\.000\.\.0\.200 s"),
    ([], r"imu\.csv: samples cover nothing"),
])
def test_a_stream_that_stops_short_of_the_frames_names_its_file(t, message):
    frames = np.arange(5) * 0.1
    sequence.check_stream_covers(np.array([-0.05, 0.45]), frames, "imu.csv")  # within one frame: fine
    with pytest.raises(ValueError, match=message):
        sequence.check_stream_covers(np.array(t), frames, "imu.csv")
