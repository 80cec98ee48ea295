"""Input validation shared by the motion functions: errors name the argument, index and value."""

from __future__ import annotations

import numpy as np

# Orthonormality tolerance for rotation matrices: loose enough for matrices read from text files
# (9 significant digits), tight enough to catch a transposed or non-rotation input.
ROTATION_TOLERANCE = 1e-6


def times(name: str, t: np.ndarray, *, strict: bool) -> np.ndarray:
    """Timestamps [M] s as float64, finite and increasing (strictly when ``strict``)."""
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array of timestamps [M] s, got shape {t.shape}")
    bad = ~np.isfinite(t)
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(f"{name} contains a non-finite timestamp at index {k}: {float(t[k])}")
    if t.shape[0] > 1:
        step = np.diff(t)
        wrong = step <= 0 if strict else step < 0
        if wrong.any():
            k = int(np.argmax(wrong)) + 1
            need = "strictly increasing" if strict else "non-decreasing"
            raise ValueError(f"{name} must be {need}: index {k} at {float(t[k])!r} s follows "
                             f"index {k - 1} at {float(t[k - 1])!r} s")
    return t


def vectors(name: str, x: np.ndarray, n: int, what: str) -> np.ndarray:
    """Finite float64 array [n, 3]; ``what`` describes a row for error messages."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"{name} must have shape [M, 3] ({what}), got {x.shape}")
    if x.shape[0] != n:
        raise ValueError(f"{name} has {x.shape[0]} rows but there are {n} timestamps")
    bad = ~np.isfinite(x).all(axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(f"{name} contains NaN or inf at index {k}: {x[k].tolist()}")
    return x


def rotations(name: str, R: np.ndarray) -> np.ndarray:
    """Rotation matrices [N, 3, 3] as float64, checked orthonormal with determinant +1."""
    R = np.asarray(R, dtype=np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise ValueError(f"{name} must be rotation matrices [N, 3, 3], got shape {R.shape}")
    if not np.isfinite(R).all():
        k = int(np.argmax(~np.isfinite(R).reshape(len(R), -1).all(axis=1)))
        raise ValueError(f"{name} contains NaN or inf in matrix {k}")
    error = np.abs(R.transpose(0, 2, 1) @ R - np.eye(3)).max(axis=(1, 2)) if len(R) else np.zeros(0)
    det = np.linalg.det(R) if len(R) else np.zeros(0)
    bad = (error > ROTATION_TOLERANCE) | (det < 0)
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(f"{name}[{k}] is not a rotation matrix (|R^T R - I| = {error[k]:.2e}, "
                         f"det = {det[k]:.6f}; expected orthonormal with det +1)")
    return R
