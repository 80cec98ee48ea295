"""Rotation and pose distances between frames (eqs. ``rot-dist`` and ``pose-distance``).

Both trace forms are Euclidean distances in disguise, because for rotations
``||R_i - R_j||_F^2 = 2 tr(I - R_i^T R_j)``:

* d_rot(i, j)  = sqrt(tr(I - R_i^T R_j))                      = ||R_i - R_j||_F / sqrt(2)
* d_pose(i, j) = sqrt(||p_i - p_j||^2 + 2/3 tr(I - R_i^T R_j)) = ||(p_i, R_i/√3) - (p_j, R_j/√3)||

so they are computed as distances between flattened feature vectors (``scipy.spatial.distance``).
That avoids the cancellation of the trace form (which loses half the digits for nearby frames
and can go slightly negative) and costs O(N^2) memory for the result only.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.distance import cdist

from mipstereo.motion import _checks

__all__ = ["rotation_distance_matrix", "pose_distance_matrix", "cumulative_pose_distance"]


def rotation_distance_matrix(R: np.ndarray) -> np.ndarray:
    """Full cross rotation distance [N, N] of eq. ``rot-dist`` (the paper's Fig. 2b).

    Args:
        R: rotations [N, 3, 3] (camera to world, or world to camera: the distance is the same).

    Returns:
        D [N, N], D_ij = sqrt(tr(I - R_i^T R_j)) = 2 sin(θ_ij / 2), θ_ij the relative angle;
        symmetric, zero diagonal, in [0, 2].
    """
    R = _checks.rotations("R", R)
    features = R.reshape(len(R), 9) / np.sqrt(2.0)
    return cdist(features, features)


def pose_distance_matrix(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Full cross pose distance [N, N] of eq. ``pose-distance`` (Hou et al.'s pose kernel).

    Args:
        p: camera positions [N, 3] m.
        R: camera rotations [N, 3, 3].

    Returns:
        D [N, N], D_ij = sqrt(||p_i - p_j||^2 + 2/3 tr(I - R_i^T R_j)), mixing metres with the
        dimensionless rotation term exactly as the paper does.
    """
    features = _pose_features(p, R)
    return cdist(features, features)


def cumulative_pose_distance(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Markovian pose path distance s [N]: s_0 = 0, s_i = Σ_{j=1..i} d_pose(j-1, j).

    The pose analogue of :func:`mipstereo.motion.cumulative_rotation_distance`: a monotone input
    for a Matérn kernel on |s_i - s_j| (eq. ``gyrokernel`` with d_pose in place of d_gyro), which
    keeps linear-time inference. Arguments as in :func:`pose_distance_matrix`.
    """
    features = _pose_features(p, R)
    step = np.linalg.norm(np.diff(features, axis=0), axis=1)
    return np.concatenate([np.zeros(min(len(features), 1)), np.cumsum(step)])


def _pose_features(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    R = _checks.rotations("R", R)
    p = _checks.vectors("p", p, len(R), "positions in m")
    return np.concatenate([p, R.reshape(len(R), 9) / np.sqrt(3.0)], axis=1)
