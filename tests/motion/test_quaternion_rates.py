"""Orientation -> angular rate conversion (supplementary "Conversion of orientations to angular rates")
and the quaternion helpers, checked against scipy Rotation and the supplementary's formula."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mipstereo.motion import (
    angular_velocity_from_quaternions,
    angular_velocity_from_rotations,
    integrate_gyro,
    quaternions_to_rotations,
    rotations_to_quaternions,
)
from mipstereo.motion.quaternions import prefix_products, quaternion_multiply


def wxyz(r: Rotation) -> np.ndarray:
    return r.as_quat()[..., [3, 0, 1, 2]]


def smooth_trajectory(rng, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Irregular times and a wandering orientation (quaternions w, x, y, z) with random sign flips."""
    t = np.cumsum(rng.uniform(0.02, 0.15, n))
    steps = Rotation.from_rotvec(rng.normal(scale=0.3, size=(n, 3)))
    r = Rotation.random(random_state=3)
    rotations = []
    for k in range(n):
        r = r * steps[k]
        rotations.append(r.as_matrix())
    q = wxyz(Rotation.from_matrix(np.array(rotations)))
    return t, q * rng.choice([-1.0, 1.0], size=(n, 1))


def test_rates_integrate_back_to_the_quaternions(rng):
    t, q = smooth_trajectory(rng, 40)
    omega = angular_velocity_from_quaternions(t, q)
    R_true = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    R = integrate_gyro(t, omega, t, R0=R_true[0])
    angle_error = Rotation.from_matrix(R_true.transpose(0, 2, 1) @ R).magnitude()
    assert angle_error.max() < 1e-9
    # and at frame times between the quaternion samples, ZOH means a constant-rate interpolation
    t_mid = 0.5 * (t[:-1] + t[1:])
    R_mid = integrate_gyro(t, omega, np.concatenate([[t[0]], t_mid]), R0=R_true[0])[1:]
    half = Rotation.from_matrix(R_true[:-1].transpose(0, 2, 1) @ R_true[1:]).as_rotvec() / 2
    np.testing.assert_allclose(R_mid, R_true[:-1] @ Rotation.from_rotvec(half).as_matrix(), atol=1e-10)


def test_constant_rate_recovered_exactly():
    omega = np.array([0.2, -0.9, 1.3])
    t = np.array([0.0, 0.1, 0.35, 0.4, 1.0])
    q = wxyz(Rotation.from_rotvec(t[:, None] * omega))
    np.testing.assert_allclose(angular_velocity_from_quaternions(t, q), np.tile(omega, (5, 1)), atol=1e-12)


def test_matches_supplementary_formula_for_small_steps(rng):
    # omega = Im[2 q* ⊙ q̇], with q̇ by a forward difference and the product written out here.
    t, q = smooth_trajectory(rng, 5)
    dt = 1e-6
    omega = rng.normal(size=3)
    q0 = q[0]
    q1 = wxyz(Rotation.from_quat(q0[[1, 2, 3, 0]]) * Rotation.from_rotvec(omega * dt))
    q1 = q1 if np.dot(q0, q1) > 0 else -q1
    w, x, y, z = q0
    conj_left = np.array([[w, x, y, z], [-x, w, z, -y], [-y, -z, w, x], [-z, y, -x, w]])  # q0* ⊙ (.)
    supplementary = (2.0 * conj_left @ ((q1 - q0) / dt))[1:]
    ours = angular_velocity_from_quaternions(np.array([0.0, dt]), np.stack([q0, q1]))[0]
    np.testing.assert_allclose(ours, omega, rtol=1e-6)
    np.testing.assert_allclose(supplementary, omega, rtol=1e-5, atol=1e-5)


def test_last_sample_repeats_previous_rate_and_single_sample_is_zero(rng):
    t, q = smooth_trajectory(rng, 6)
    omega = angular_velocity_from_quaternions(t, q)
    np.testing.assert_array_equal(omega[-1], omega[-2])
    np.testing.assert_array_equal(angular_velocity_from_quaternions(t[:1], q[:1]), np.zeros((1, 3)))


def test_rotation_matrix_variant_agrees(rng):
    t, q = smooth_trajectory(rng, 10)
    R = quaternions_to_rotations(q)
    np.testing.assert_allclose(angular_velocity_from_rotations(t, R), angular_velocity_from_quaternions(t, q))


def test_quaternion_conversions_match_scipy(rng):
    r = Rotation.random(20, random_state=5)
    np.testing.assert_allclose(quaternions_to_rotations(wxyz(r)), r.as_matrix(), atol=1e-15)
    np.testing.assert_allclose(quaternions_to_rotations(-wxyz(r)), r.as_matrix(), atol=1e-15)
    q = rotations_to_quaternions(r.as_matrix())
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.abs(np.sum(q * wxyz(r), axis=1)), 1.0, atol=1e-12)


def test_hamilton_product_and_prefix_scan_match_rotation_composition(rng):
    a, b = Rotation.random(7, random_state=1), Rotation.random(7, random_state=2)
    np.testing.assert_allclose(Rotation.from_quat(quaternion_multiply(wxyz(a), wxyz(b))[:, [1, 2, 3, 0]])
                               .as_matrix(), (a * b).as_matrix(), atol=1e-14)
    steps = Rotation.random(37, random_state=3)
    segments = np.repeat([0, 1, 2, 3], [5, 1, 20, 11])
    scanned = Rotation.from_quat(prefix_products(wxyz(steps), segments)[:, [1, 2, 3, 0]]).as_matrix()
    for k in range(37):
        start = int(np.searchsorted(segments, segments[k]))
        expected = Rotation.identity()
        for j in range(start, k + 1):
            expected = expected * steps[j]
        np.testing.assert_allclose(scanned[k], expected.as_matrix(), atol=1e-13)


@pytest.mark.parametrize(
    ("t", "q", "message"),
    [
        ([0.0, 0.1], [[1, 0, 0, 0], [0.5, 0, 0, 0]], r"q\[1\] = \[0.5, 0.0, 0.0, 0.0\] is not a unit"),
        ([0.0, 0.1], [[1, 0, 0, 0], [np.nan, 0, 0, 0]], r"q\[1\] .* is not a unit quaternion"),
        ([0.0, 0.1], [[1, 0, 0], [1, 0, 0]], r"q must be quaternions \[N, 4\]"),
        ([0.0, 0.0], [[1, 0, 0, 0], [1, 0, 0, 0]], r"t must be strictly increasing: index 1 at 0.0 s"),
        ([0.0, 0.1, 0.2], [[1, 0, 0, 0], [1, 0, 0, 0]], r"3 timestamps but 2 rotations"),
    ],
)
def test_bad_input_raises_clear_errors(t, q, message):
    with pytest.raises(ValueError, match=message):
        angular_velocity_from_quaternions(np.asarray(t), np.asarray(q, dtype=float))


def test_non_rotation_matrix_is_rejected():
    with pytest.raises(ValueError, match=r"R\[1\] is not a rotation matrix"):
        angular_velocity_from_rotations(np.array([0.0, 1.0]), np.stack([np.eye(3), 2 * np.eye(3)]))
