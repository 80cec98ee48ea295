"""Unit quaternions (scalar first: w, x, y, z) and fast batched composition.

SciPy's :class:`~scipy.spatial.transform.Rotation` does every conversion here; the one thing
written by hand is the Hamilton product, because ``Rotation.__mul__`` costs about 14x more than
these few vectorised multiply-adds on large batches (SciPy 1.17, 10^6 products: 1.2 s vs 0.09 s),
and :func:`prefix_products` calls it log2(K) times.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from mipstereo.motion import _checks

__all__ = [
    "quaternion_multiply",
    "prefix_products",
    "quaternions_to_rotations",
    "rotations_to_quaternions",
]

# A quaternion whose norm is further than this from 1 is rejected rather than normalised: it is
# more likely a wrong column order or a corrupt row than rounding in a text file.
NORM_TOLERANCE = 1e-3

_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def quaternion_multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product p ⊙ q of quaternions [..., 4] (w, x, y, z); as rotations, R(p) @ R(q)."""
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack([
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    ], axis=-1)


def prefix_products(q: np.ndarray, segments: np.ndarray | None = None) -> np.ndarray:
    """Inclusive running products q_s ⊙ q_{s+1} ⊙ ... ⊙ q_k of quaternions q [K, 4].

    With ``segments`` [K] (non-decreasing labels), the product restarts wherever the label changes,
    so entry k is the product over its own segment up to k. A Hillis–Steele scan: ceil(log2 L)
    vectorised passes, L the longest segment, instead of K sequential compositions; each entry is
    a product of at most log2 L partial products, so rounding does not grow with K.
    """
    out = np.array(q, dtype=np.float64, copy=True)
    k = out.shape[0]
    longest = k if segments is None or k == 0 else int(np.max(np.unique(segments, return_counts=True)[1]))
    offset = 1
    while offset < longest:
        combined = quaternion_multiply(out[:-offset], out[offset:])
        if segments is not None:
            same = (segments[:-offset] == segments[offset:])[:, None]
            combined = np.where(same, combined, out[offset:])
        out[offset:] = combined
        offset *= 2
    return out / np.linalg.norm(out, axis=-1, keepdims=True) if k else out


def quaternions_to_rotations(q: np.ndarray) -> np.ndarray:
    """Rotation matrices [N, 3, 3] from unit quaternions q [N, 4] (w, x, y, z).

    Rows are normalised; a row whose norm differs from 1 by more than 1e-3 raises ValueError.
    """
    return Rotation.from_quat(_unit_quaternions("q", q)[:, [1, 2, 3, 0]]).as_matrix()


def rotations_to_quaternions(R: np.ndarray) -> np.ndarray:
    """Unit quaternions [N, 4] (w, x, y, z, with w >= 0) from rotation matrices R [N, 3, 3]."""
    R = _checks.rotations("R", R)
    if len(R) == 0:
        return np.zeros((0, 4))
    q = Rotation.from_matrix(R).as_quat()[:, [3, 0, 1, 2]]
    return np.where(q[:, :1] < 0, -q, q)


def _unit_quaternions(name: str, q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 4:
        raise ValueError(f"{name} must be quaternions [N, 4] (w, x, y, z), got shape {q.shape}")
    norm = np.linalg.norm(q, axis=1)
    bad = ~np.isfinite(norm) | (np.abs(norm - 1.0) > NORM_TOLERANCE)
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(f"{name}[{k}] = {q[k].tolist()} is not a unit quaternion (norm {norm[k]:.6g}); "
                         f"expected (w, x, y, z) with norm 1")
    return q / norm[:, None]


def identity_quaternions(n: int) -> np.ndarray:
    """n identity quaternions [n, 4]."""
    return np.tile(_IDENTITY, (n, 1))
