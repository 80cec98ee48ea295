"""The one disparity PNG codec of the project: KITTI's uint16 convention.

code = round(disparity_px * 256) in a single-channel uint16 PNG, 0 = invalid. Disparities are
clipped to [0, 65535 / 256] = [0, 255.996] px; NaN, inf and values <= 0 are stored as 0; valid
values below 1/512 px (which would round to 0) are kept valid as code 1 (1/256 px). Ground truth
written by ``mipstereo synth`` and disparity written by ``mipstereo infer`` both use it, so a
disparity encodes the same everywhere.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

__all__ = ["DISPARITY_SCALE", "MAX_DISPARITY_PX", "decode_disparity", "encode_disparity",
           "read_disparity_png", "write_disparity_png"]

DISPARITY_SCALE = 256.0  # codes per pixel of disparity (KITTI devkit)
MAX_DISPARITY_PX = 65535 / DISPARITY_SCALE


def encode_disparity(disparity_px: np.ndarray) -> np.ndarray:
    """uint16 code [H, W] of a disparity map [H, W] px (rules in the module docstring)."""
    d = np.asarray(disparity_px, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d > 0)
    code = np.round(np.clip(np.where(valid, d, 0.0), 0.0, MAX_DISPARITY_PX) * DISPARITY_SCALE)
    return np.where(valid, np.maximum(code, 1), 0).astype(np.uint16)


def decode_disparity(code: np.ndarray, where: str) -> np.ndarray:
    """Disparity [H, W] float32 px (0 = invalid) from a uint16 code [H, W]; ``where`` names the file in errors."""
    if code.dtype != np.uint16 or code.ndim != 2:
        raise ValueError(f"{where} is {code.dtype} with shape {code.shape}; expected a single-channel "
                         f"uint16 PNG (disparity_px * 256, 0 = invalid)")
    return code.astype(np.float32) / np.float32(DISPARITY_SCALE)


def write_disparity_png(path: Path, disparity_px: np.ndarray) -> None:
    """Write ``encode_disparity(disparity_px)`` to ``path`` atomically (a crash leaves no half PNG)."""
    from mipstereo.atomic import atomic_write_image

    atomic_write_image(path, encode_disparity(disparity_px), (cv2.IMWRITE_PNG_COMPRESSION, 1))


def read_disparity_png(path: Path) -> np.ndarray:
    """Disparity [H, W] float32 px from a disparity PNG (0 = invalid)."""
    code = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if code is None:
        raise (FileNotFoundError if not Path(path).is_file() else ValueError)(f"cannot read disparity PNG: {path}")
    return decode_disparity(code, str(path))
