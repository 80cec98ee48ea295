"""Gyroscope integration on SO(3) and its inverse, orientations to angular rates.

Conventions (used throughout mipstereo):

* ``R`` is the camera-to-world rotation: a direction ``v_c`` in camera coordinates is
  ``R @ v_c`` in the world. ``omega`` [M, 3] rad/s is the angular rate measured in the camera
  (body) frame, as a gyroscope rigidly attached to the left camera reports it.
* Zero-order hold: sample k's rate holds on [t_k, t_{k+1}). Between two instants the
  orientation therefore advances by an exact product of exponentials, body-frame rates composing
  on the right::

      R(t + dt) = R(t) · Exp(omega_k dt),     Exp(w) = expm([w]x) = Rotation.from_rotvec(w)

  Frame times that fall between samples split the interval they fall in, so no time is lost or
  double counted.

The paper (Sec. "Movement-induced priors", eq. ``fullgyrodist``) writes the same motion as
``R(t) = exp(-[omega]x t) R(0)``, left-multiplied: its ``R`` is the world-to-camera rotation,
our ``R.T``. Transposing our update gives ``R.T(t + dt) = Exp(-omega dt) R.T(t)``, which is the
paper's form. The paper also pairs omega_k with the interval *ending* at t_k
(Δt_k = t_k - t_{k-1}); we hold each sample forward, which is what a gyroscope that reports the
rate at the start of its sampling window means. The rotation distance of eq. ``rot-dist``,
``d_rot = sqrt(tr(I - R_i^T R_j))``, depends only on the angle θ of the relative rotation
(tr(I - R_i^T R_j) = tr(I - R_i R_j^T) = 2 - 2 cos θ), so it is the same in either convention.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from mipstereo.motion import _checks
from mipstereo.motion.quaternions import (
    _unit_quaternions,
    identity_quaternions,
    prefix_products,
)

__all__ = [
    "integrate_gyro",
    "relative_rotations",
    "cumulative_rotation_distance",
    "angular_velocity_from_quaternions",
    "angular_velocity_from_rotations",
]


def integrate_gyro(t_imu: np.ndarray, omega: np.ndarray, t_frames: np.ndarray,
                   R0: np.ndarray | None = None) -> np.ndarray:
    """Camera-to-world orientation at each frame time from a gyroscope stream.

    Args:
        t_imu: gyro timestamps [M] s, strictly increasing, any rate (10-1000 Hz and beyond).
        omega: angular rates [M, 3] rad/s in the camera frame, held constant from each sample
            to the next (zero-order hold).
        t_frames: frame times [N] s, non-decreasing (repeated times allowed), inside
            [t_imu[0], t_imu[-1]].
        R0: orientation [3, 3] at ``t_frames[0]``; identity if None.

    Returns:
        R [N, 3, 3] with R[0] = R0 and R[i] = R[i-1] · (product of Exp(omega_k dt) over the
        pieces of [t_frames[i-1], t_frames[i]]).
    """
    t_frames = _checks.times("t_frames", t_frames, strict=False)
    rel = _relative_quaternions(t_imu, omega, t_frames)
    start = identity_quaternions(1)
    if R0 is not None:
        R0 = np.asarray(R0, dtype=np.float64)
        if R0.shape != (3, 3):
            raise ValueError(f"R0 must be a rotation matrix [3, 3], got shape {R0.shape}")
        start = Rotation.from_matrix(_checks.rotations("R0", R0[None])).as_quat()[:, [3, 0, 1, 2]]
    if len(t_frames) == 0:
        return np.zeros((0, 3, 3))
    absolute = prefix_products(np.concatenate([start, rel]))
    return Rotation.from_quat(absolute[:, [1, 2, 3, 0]]).as_matrix()


def relative_rotations(t_imu: np.ndarray, omega: np.ndarray, t_frames: np.ndarray) -> np.ndarray:
    """Rotations R_{i-1}^T R_i [N-1, 3, 3] between consecutive frames (camera frame at i-1).

    Arguments as in :func:`integrate_gyro`; independent of the initial orientation.
    """
    rel = _relative_quaternions(t_imu, omega, _checks.times("t_frames", t_frames, strict=False))
    if len(rel) == 0:
        return np.zeros((0, 3, 3))
    return Rotation.from_quat(rel[:, [1, 2, 3, 0]]).as_matrix()


def cumulative_rotation_distance(t_imu: np.ndarray, omega: np.ndarray, t_frames: np.ndarray) -> np.ndarray:
    """Markovian gyro path distance s [N] (rad-like, dimensionless) of eq. ``gyrokernel``.

    s_0 = 0 and s_i = Σ_{j=1..i} d_gyro(t_{j-1}, t_j), with d_gyro of eq. ``fullgyrodist``, i.e.
    eq. ``rot-dist`` ``sqrt(tr(I - R_{j-1}^T R_j))`` on the integrated relative rotation.
    Evaluated as 2 sin(θ/2) = 2 |Im q| of the relative rotation's unit quaternion q, which equals
    the trace form exactly (tr(I - R) = 2 - 2 cos θ = 4 sin²(θ/2)) but keeps full relative precision
    for small rotations, where the trace form loses half the digits to cancellation.
    Arguments as in :func:`integrate_gyro`.
    """
    t_frames = _checks.times("t_frames", t_frames, strict=False)
    rel = _relative_quaternions(t_imu, omega, t_frames)
    if len(t_frames) == 0:
        return np.zeros(0)
    step = 2.0 * np.linalg.norm(rel[:, 1:], axis=1)
    return np.concatenate([[0.0], np.cumsum(step)])


def angular_velocity_from_quaternions(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Body-frame angular rates [N, 3] rad/s from camera-to-world orientations q [N, 4] (w, x, y, z).

    The supplementary ("Conversion of orientations to angular rates") writes
    omega = Im[2 q* ⊙ q̇] and evaluates q̇ by finite differences. We use the exact zero-order-hold
    rate of each interval instead, omega_k = Log(R_k^T R_{k+1}) / (t_{k+1} - t_k), which is the
    limit of that formula and makes :func:`integrate_gyro` reproduce the orientations exactly at
    the given times. Sign flips (q and -q) are harmless: each relative rotation is taken the short
    way round, so every interval must turn by less than π (sample fast enough).

    Args:
        t: timestamps [N] s, strictly increasing.
        q: unit quaternions [N, 4] (w, x, y, z), normalised here (norm must be within 1e-3 of 1).

    Returns:
        omega [N, 3] rad/s; sample k holds on [t_k, t_{k+1}). The last sample has no interval of
        its own and repeats the previous rate (so a consumer that holds or interpolates it sees
        no artificial stop); with N = 1 the rate is zero.
    """
    q = _unit_quaternions("q", q)
    return angular_velocity_from_rotations(t, Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix())


def angular_velocity_from_rotations(t: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Body-frame angular rates [N, 3] rad/s from camera-to-world rotations R [N, 3, 3].

    Same as :func:`angular_velocity_from_quaternions`, for rotation matrices.
    """
    t = _checks.times("t", t, strict=True)
    R = _checks.rotations("R", R)
    if len(R) != len(t):
        raise ValueError(f"{len(t)} timestamps but {len(R)} rotations")
    if len(t) < 2:
        return np.zeros((len(t), 3))
    r = Rotation.from_matrix(R)
    rates = (r[:-1].inv() * r[1:]).as_rotvec() / np.diff(t)[:, None]
    return np.concatenate([rates, rates[-1:]])


def _relative_quaternions(t_imu: np.ndarray, omega: np.ndarray, t_frames: np.ndarray) -> np.ndarray:
    """Relative rotations [N-1, 4] (w, x, y, z) between consecutive (validated) frame times."""
    t_imu = _checks.times("t_imu", t_imu, strict=True)
    omega = _checks.vectors("omega", omega, len(t_imu), "angular rates in rad/s")
    n = len(t_frames)
    if n == 0:
        return np.zeros((0, 4))
    if len(t_imu) == 0 or t_frames[0] < t_imu[0] or t_frames[-1] > t_imu[-1]:
        span = f"[{float(t_imu[0])!r}, {float(t_imu[-1])!r}] s" if len(t_imu) else "nothing (no samples)"
        raise ValueError(f"the gyro stream covers {span} but the frames span "
                         f"[{float(t_frames[0])!r}, {float(t_frames[-1])!r}] s; it must start at or "
                         f"before the first frame and end at or after the last")
    # Every boundary where either the rate or the frame changes: each piece has one constant rate
    # and belongs to exactly one frame pair.
    inside = t_imu[(t_imu > t_frames[0]) & (t_imu < t_frames[-1])]
    bounds = np.union1d(inside, t_frames)
    starts = bounds[:-1]
    rate = omega[np.searchsorted(t_imu, starts, side="right") - 1]
    pair = np.searchsorted(t_frames, starts, side="right") - 1
    step = Rotation.from_rotvec(rate * np.diff(bounds)[:, None]).as_quat()[:, [3, 0, 1, 2]]
    running = prefix_products(step, pair)
    rel = identity_quaternions(n - 1)
    if len(starts):
        last = np.flatnonzero(np.append(pair[1:] != pair[:-1], True))
        rel[pair[last]] = running[last]
    return rel
