"""integrate_gyro / relative_rotations / cumulative_rotation_distance against independent references.

References: scipy Rotation.from_rotvec and scipy.linalg.expm of the skew matrix for constant rates,
a step-by-step Python loop of Rotation compositions (the oracle) for random trajectories, and
eq. ``fullgyrodist`` evaluated literally with expm in the paper's convention.
"""

from __future__ import annotations

import bisect

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from mipstereo.motion import cumulative_rotation_distance, integrate_gyro, relative_rotations


def skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def oracle_orientations(t_imu, omega, t_frames, R0=None) -> np.ndarray:
    """Walk forward event by event (gyro samples and frame times), composing one Rotation at a time."""
    r = Rotation.identity() if R0 is None else Rotation.from_matrix(R0)
    now = t_frames[0]
    out = [r.as_matrix()]
    for target in t_frames[1:]:
        while now < target:
            k = bisect.bisect_right(list(t_imu), now) - 1
            next_sample = t_imu[k + 1] if k + 1 < len(t_imu) else np.inf
            end = min(next_sample, target)
            r = r * Rotation.from_rotvec(omega[k] * (end - now))
            now = end
        out.append(r.as_matrix())
    return np.array(out)


def random_stream(rng, rate_hz: float, duration_s: float):
    t = np.arange(0.0, duration_s, 1.0 / rate_hz) + 0.3
    omega = np.cumsum(rng.normal(scale=0.3, size=(len(t), 3)), axis=0) + rng.normal(size=3)
    return t, omega


def test_constant_rate_equals_rotvec_and_expm(rng):
    omega = np.array([0.4, -1.1, 0.7])
    t_imu = np.linspace(0.0, 2.0, 201)
    t_frames = np.array([0.0, 0.013, 0.5, 0.505, 1.2345, 2.0])
    R0 = Rotation.from_rotvec([0.3, 0.2, -0.5]).as_matrix()
    R = integrate_gyro(t_imu, np.tile(omega, (201, 1)), t_frames, R0=R0)
    for i, t in enumerate(t_frames):
        dt = t - t_frames[0]
        np.testing.assert_allclose(R[i], R0 @ Rotation.from_rotvec(omega * dt).as_matrix(), atol=1e-13)
        np.testing.assert_allclose(R[i], R0 @ expm(skew(omega) * dt), atol=1e-13)


@pytest.mark.parametrize("rate_hz", [10.0, 200.0, 1000.0])
def test_random_trajectory_frames_between_samples_matches_loop_oracle(rng, rate_hz):
    t_imu, omega = random_stream(rng, rate_hz, 1.5)
    t_frames = np.sort(rng.uniform(t_imu[0], t_imu[-1], 9))
    t_frames[0] = t_imu[0] + 0.37 / rate_hz  # strictly between two samples
    R0 = Rotation.random(random_state=1).as_matrix()
    expected = oracle_orientations(t_imu, omega, t_frames, R0)
    np.testing.assert_allclose(integrate_gyro(t_imu, omega, t_frames, R0=R0), expected, atol=1e-12)
    rel = relative_rotations(t_imu, omega, t_frames)
    np.testing.assert_allclose(rel, expected[:-1].transpose(0, 2, 1) @ expected[1:], atol=1e-12)


def test_frames_on_sample_times_and_at_stream_end(rng):
    t_imu, omega = random_stream(rng, 200.0, 0.5)
    t_frames = t_imu[[0, 3, 4, 50, len(t_imu) - 1]]
    np.testing.assert_allclose(integrate_gyro(t_imu, omega, t_frames),
                               oracle_orientations(t_imu, omega, t_frames), atol=1e-12)


def test_body_rates_compose_on_the_right():
    # 90° about camera x, then 90° about camera z; right-composition gives Rx @ Rz, not Rz @ Rx.
    t_imu = np.array([0.0, 1.0, 2.0])
    omega = np.array([[np.pi / 2, 0, 0], [0, 0, np.pi / 2], [0, 0, 0]])
    R = integrate_gyro(t_imu, omega, np.array([0.0, 2.0]))
    Rx = Rotation.from_euler("x", 90, degrees=True).as_matrix()
    Rz = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    np.testing.assert_allclose(R[1], Rx @ Rz, atol=1e-14)
    assert not np.allclose(Rx @ Rz, Rz @ Rx)


def test_paper_convention_is_our_transpose_and_fullgyrodist_matches(rng):
    # Eq. fullgyrodist, literally: world-to-camera, left-multiplied exp(-[w]x dt), rate w_k held
    # forward from t_k (our zero-order hold); frames on sample times so the product is the paper's.
    t_imu, omega = random_stream(rng, 100.0, 1.0)
    idx = np.array([0, 7, 20, 21, 60, 99])
    R = integrate_gyro(t_imu, omega, t_imu[idx])
    s = cumulative_rotation_distance(t_imu, omega, t_imu[idx])
    M = np.eye(3)
    paper = [M]
    d_gyro = []
    for a, b in zip(idx[:-1], idx[1:], strict=True):
        product = np.eye(3)
        for k in range(a, b):
            product = expm(-skew(omega[k]) * (t_imu[k + 1] - t_imu[k])) @ product
        M = product @ M
        paper.append(M)
        d_gyro.append(np.sqrt(max(np.trace(np.eye(3) - product), 0.0)))
    np.testing.assert_allclose(R.transpose(0, 2, 1), np.array(paper), atol=1e-12)
    np.testing.assert_allclose(s, np.concatenate([[0.0], np.cumsum(d_gyro)]), rtol=1e-9, atol=1e-12)


def test_cumulative_distance_equals_rotation_angle_form(rng):
    t_imu, omega = random_stream(rng, 200.0, 2.0)
    t_frames = np.sort(rng.uniform(t_imu[0], t_imu[-1], 12))
    R = oracle_orientations(t_imu, omega, t_frames)
    theta = Rotation.from_matrix(R[:-1].transpose(0, 2, 1) @ R[1:]).magnitude()
    trace = np.trace(R[:-1].transpose(0, 2, 1) @ R[1:], axis1=1, axis2=2)
    step_trace = np.sqrt(np.clip(3.0 - trace, 0.0, None))
    s = cumulative_rotation_distance(t_imu, omega, t_frames)
    np.testing.assert_allclose(np.diff(s), 2.0 * np.sin(theta / 2.0), rtol=1e-10)
    np.testing.assert_allclose(np.diff(s), np.sqrt(2.0 * (1.0 - np.cos(theta))), rtol=1e-7)
    np.testing.assert_allclose(np.diff(s), step_trace, rtol=1e-6)
    assert s[0] == 0.0 and np.all(np.diff(s) >= 0)


def test_duplicate_frame_times_and_single_frame(rng):
    t_imu, omega = random_stream(rng, 200.0, 1.0)
    t_frames = np.array([0.4, 0.4, 0.61, 0.61, 0.61, 0.9])
    R = integrate_gyro(t_imu, omega, t_frames)
    np.testing.assert_allclose(R, oracle_orientations(t_imu, omega, t_frames), atol=1e-12)
    np.testing.assert_array_equal(R[0], R[1])
    s = cumulative_rotation_distance(t_imu, omega, t_frames)
    assert s[1] == 0.0 and s[3] == s[2] and s[4] == s[2] and s[5] > s[4]
    R0 = Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix()
    np.testing.assert_allclose(integrate_gyro(t_imu, omega, [0.5], R0=R0), R0[None], atol=1e-15)
    np.testing.assert_array_equal(cumulative_rotation_distance(t_imu, omega, [0.5]), [0.0])
    assert relative_rotations(t_imu, omega, [0.5]).shape == (0, 3, 3)


def test_rate_changes_exactly_at_a_frame_time():
    t_imu = np.array([0.0, 1.0, 2.0])
    omega = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -3.0], [0.0, 0.0, 0.0]])
    R = integrate_gyro(t_imu, omega, np.array([0.5, 1.0, 1.5]))
    angles = Rotation.from_matrix(R).as_rotvec()[:, 2]
    np.testing.assert_allclose(angles, [0.0, 0.5, 0.5 - 1.5], atol=1e-14)


T3, Z3, Z4 = [0.0, 0.1, 0.2], np.zeros((3, 3)), np.zeros((4, 3))


@pytest.mark.parametrize(
    ("t_imu", "omega", "t_frames", "message"),
    [
        ([0.0, 0.1, 0.1, 0.3], Z4, [0.0, 0.2], r"t_imu must be strictly increasing: index 2 at 0.1"),
        ([0.0, 0.2, 0.1, 0.3], Z4, [0.0, 0.2], r"index 2 at 0.1 s follows index 1 at 0.2 s"),
        (T3, [[0, 0, 0], [0, np.nan, 0], [0, 0, 0]], [0.0, 0.2], r"omega contains NaN or inf at index 1"),
        (T3, [[0, 0, 0], [0, np.inf, 0], [0, 0, 0]], [0.0, 0.2], r"NaN or inf at index 1"),
        ([0.0, 0.1, 0.2], np.zeros((2, 3)), [0.0, 0.2], r"omega has 2 rows but there are 3 timestamps"),
        ([0.0, 0.1, 0.2], np.zeros((3, 2)), [0.0, 0.2], r"omega must have shape \[M, 3\]"),
        ([[0.0, 0.1, 0.2]], np.zeros((3, 3)), [0.0, 0.2], r"t_imu must be a 1-D array"),
        (T3, Z3, [0.0, 0.25], r"covers \[0.0, 0.2\] s but the frames span \[0.0, 0.25\] s"),
        ([0.1, 0.2, 0.3], Z3, [0.05, 0.2], r"covers \[0.1, 0.3\] s but the frames span \[0.05, 0.2\]"),
        ([], np.zeros((0, 3)), [0.0], r"covers nothing"),
        (T3, Z3, [0.1, 0.05], r"t_frames must be non-decreasing: index 1 at 0.05"),
        (T3, Z3, [0.1, np.nan], r"t_frames contains a non-finite timestamp at index 1"),
    ],
)
def test_bad_input_raises_clear_errors(t_imu, omega, t_frames, message):
    for function in (integrate_gyro, relative_rotations, cumulative_rotation_distance):
        with pytest.raises(ValueError, match=message):
            function(np.asarray(t_imu, dtype=float), np.asarray(omega, dtype=float), np.asarray(t_frames))


def test_bad_initial_orientation():
    t = np.array([0.0, 1.0])
    with pytest.raises(ValueError, match=r"R0\[0\] is not a rotation matrix"):
        integrate_gyro(t, np.zeros((2, 3)), t, R0=np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match=r"R0 must be a rotation matrix \[3, 3\]"):
        integrate_gyro(t, np.zeros((2, 3)), t, R0=np.eye(4))
