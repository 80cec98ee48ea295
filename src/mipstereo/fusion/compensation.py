"""Motion compensation: move a fused level's state from one frame's pixel grid into the next.

A camera that only rotates by R = R_{t-1}ᵀ R_t maps the ray through pixel x_t of frame t to pixel
x_{t-1} ~ K R K⁻¹ x_t of frame t-1 (the infinite homography; exact for points at infinity and for
pure rotation). For a level of stride s the same map holds with the level's intrinsics K_s, whose
pixel (i, j) is centred on image pixel ((j + ½)s − ½, (i + ½)s − ½).

:func:`rotation_grid` gives, for every pixel of the target grid, where to sample the source grid
(``grid_sample`` coordinates) and whether that point lies inside the source image; :func:`warp`
samples bilinearly. What the engine does with them is written down in docs/fusion.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["LevelWarps", "level_intrinsics", "level_warps", "rotation_grid", "warp"]


@dataclass
class LevelWarps:
    """Per-frame warps of one level for motion compensation.

    forward[t]: (grid [1, h, w, 2], inside [h, w]) sampling frame t-1's grid at frame t's pixels
    (t = 1..N-1; index 0 unused). backward[t]: sampling frame t+1's grid at frame t's pixels
    (t = 0..N-2), for the smoother.
    """

    forward: list[tuple[Tensor, Tensor] | None]
    backward: list[tuple[Tensor, Tensor] | None]


def level_intrinsics(K: np.ndarray, stride: int) -> np.ndarray:
    """Intrinsics [3, 3] of a feature map of stride ``stride`` px over an image with intrinsics ``K``."""
    s = float(stride)
    K_s = np.array(K, dtype=np.float64, copy=True)
    K_s[0, 0] /= s
    K_s[1, 1] /= s
    K_s[0, 2] = (K[0, 2] + 0.5) / s - 0.5
    K_s[1, 2] = (K[1, 2] + 0.5) / s - 0.5
    return K_s


def rotation_grid(R: np.ndarray, K_s: np.ndarray, height: int, width: int, device: torch.device,
                  dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """Where each pixel of the target grid samples the source grid, for a camera rotation.

    Args:
        R: rotation [3, 3] from the target camera to the source camera (R_srcᵀ R_tgt for
            camera-to-world orientations): a target ray r maps to the source ray R r.
        K_s: the level's intrinsics [3, 3]; height, width: the level's size in pixels.

    Returns:
        grid [1, h, w, 2] in ``grid_sample`` coordinates (align_corners=False) and inside [h, w] bool:
        the sample point lies within the source image (the area of its pixels, [-½, w-½] x [-½, h-½]).
    """
    H = K_s @ np.asarray(R, dtype=np.float64) @ np.linalg.inv(K_s)
    ys, xs = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    points = H @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = points[0] / points[2], points[1] / points[2]
    ahead = points[2] > 0
    # inside the source image's extent: pixel centres 0..w-1 cover [-0.5, w - 0.5]
    inside = ahead & (u >= -0.5) & (u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5)
    u, v = np.where(ahead, u, -10.0), np.where(ahead, v, -10.0)
    grid = np.stack([(2.0 * u + 1.0) / width - 1.0, (2.0 * v + 1.0) / height - 1.0], axis=-1)
    grid = torch.as_tensor(grid.reshape(1, height, width, 2), device=device, dtype=dtype)
    return grid, torch.as_tensor(inside.reshape(height, width), device=device)


def warp(field: Tensor, grid: Tensor) -> Tensor:
    """Sample ``field`` [..., h, w] bilinearly at ``grid`` [1, h', w', 2] -> [..., h', w'].

    Points within half a pixel outside the outermost pixel centres take the edge value (border
    padding); points further out are outside the view and masked by the caller.
    """
    lead = field.shape[:-2]
    flat = field.reshape(1, -1, *field.shape[-2:])
    out = F.grid_sample(flat, grid.to(flat.dtype), mode="bilinear", padding_mode="border", align_corners=False)
    return out.reshape(*lead, *out.shape[-2:])


def level_warps(rotations: np.ndarray, K: np.ndarray, stride: int, height: int, width: int,
                device: torch.device, dtype: torch.dtype) -> LevelWarps:
    """The warps of a level of ``stride`` px and size (height, width) over a sequence whose
    consecutive frames are related by ``rotations`` R_{t-1}ᵀ R_t [N-1, 3, 3]; ``K``: the image's
    intrinsics [3, 3]. A rotation that is exactly the identity gives no warp (None)."""
    K_s = level_intrinsics(K, stride)

    def grid(R: np.ndarray) -> tuple[Tensor, Tensor] | None:
        if np.array_equal(R, np.eye(3)):
            return None
        return rotation_grid(R, K_s, height, width, device, dtype)

    rotations = np.asarray(rotations, dtype=np.float64)
    return LevelWarps([None, *(grid(R) for R in rotations)], [*(grid(R.T) for R in rotations), None])
