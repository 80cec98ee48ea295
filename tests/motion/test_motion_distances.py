"""Distance matrices of eqs. rot-dist and pose-distance against the equations evaluated literally."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mipstereo.motion import cumulative_pose_distance, pose_distance_matrix, rotation_distance_matrix


def trace_distance(Ri: np.ndarray, Rj: np.ndarray) -> float:
    return float(np.sqrt(max(np.trace(np.eye(3) - Ri.T @ Rj), 0.0)))


def test_rotation_distance_matrix_equals_trace_formula_and_angle(rng):
    R = Rotation.random(15, random_state=4).as_matrix()
    D = rotation_distance_matrix(R)
    expected = np.array([[trace_distance(a, b) for b in R] for a in R])
    np.testing.assert_allclose(D, expected, atol=1e-7)  # the trace form itself is only good to ~1e-8
    theta = np.array([[Rotation.from_matrix(a.T @ b).magnitude() for b in R] for a in R])
    np.testing.assert_allclose(D, 2.0 * np.sin(theta / 2.0), atol=1e-14)
    np.testing.assert_array_equal(np.diag(D), 0.0)
    np.testing.assert_array_equal(D, D.T)


def test_rotation_distance_is_the_same_in_the_papers_world_to_camera_convention(rng):
    R = Rotation.random(8, random_state=6).as_matrix()
    np.testing.assert_allclose(rotation_distance_matrix(R), rotation_distance_matrix(R.transpose(0, 2, 1)),
                               atol=1e-14)


def test_small_rotation_distance_keeps_full_precision():
    # At 1e-9 rad the trace form rounds to 0; the Frobenius form still gives 2 sin(θ/2) ≈ θ.
    R = Rotation.from_rotvec([[0.0, 0.0, 0.0], [1e-9, 0.0, 0.0]]).as_matrix()
    np.testing.assert_allclose(rotation_distance_matrix(R)[0, 1], 1e-9, rtol=1e-6)


def test_pose_distance_matrix_equals_equation(rng):
    R = Rotation.random(12, random_state=7).as_matrix()
    p = rng.normal(scale=3.0, size=(12, 3))
    D = pose_distance_matrix(p, R)
    expected = np.array([[np.sqrt(np.sum((p[i] - p[j]) ** 2)
                                  + 2.0 / 3.0 * max(np.trace(np.eye(3) - R[i].T @ R[j]), 0.0))
                          for j in range(12)] for i in range(12)])
    np.testing.assert_allclose(D, expected, atol=1e-7)  # trace-form rounding: sqrt(eps) on the diagonal


def test_cumulative_pose_distance_sums_consecutive_equation(rng):
    R = Rotation.random(9, random_state=8).as_matrix()
    p = rng.normal(size=(9, 3))
    steps = [np.sqrt(np.sum((p[i - 1] - p[i]) ** 2) + 2.0 / 3.0 * np.trace(np.eye(3) - R[i - 1].T @ R[i]))
             for i in range(1, 9)]
    np.testing.assert_allclose(cumulative_pose_distance(p, R), np.concatenate([[0.0], np.cumsum(steps)]),
                               atol=1e-8)
    np.testing.assert_array_equal(cumulative_pose_distance(p[:1], R[:1]), [0.0])
    assert cumulative_pose_distance(p[:0], R[:0]).shape == (0,)


def test_distances_reject_bad_input():
    with pytest.raises(ValueError, match=r"R\[1\] is not a rotation matrix"):
        rotation_distance_matrix(np.stack([np.eye(3), np.diag([1.0, 1.0, -1.0])]))
    with pytest.raises(ValueError, match=r"R must be rotation matrices \[N, 3, 3\]"):
        rotation_distance_matrix(np.eye(3))
    with pytest.raises(ValueError, match=r"p has 1 rows but there are 2 timestamps"):
        pose_distance_matrix(np.zeros((1, 3)), np.stack([np.eye(3)] * 2))
    with pytest.raises(ValueError, match=r"p contains NaN or inf at index 0"):
        cumulative_pose_distance(np.full((1, 3), np.nan), np.eye(3)[None])
