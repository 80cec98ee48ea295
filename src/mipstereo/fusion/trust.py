"""Per-pixel trust maps at the image's resolution: what a user looks at (previews, Rerun, bags).

A per-pixel noise model (:attr:`mipstereo.fusion.Noise.per_pixel`) gives, per fused level and
frame, the trust in the prior 1/λ_t(p) in (0, 1] at the level's resolution
(``FusionResult.level_trust`` [N, h, w], ``StreamedFrame.trust`` [h, w]). :func:`image_trust`
turns them into one map per frame at the input image's size.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["image_trust"]


def image_trust(level_trust: Mapping[str, np.ndarray], strides: Mapping[str, int | None],
                size: tuple[int, int]) -> np.ndarray:
    """One trust map per frame at the image's resolution: the minimum over the levels, each upsampled.

    Why the minimum over levels rather than the finest level alone: every level takes its jumps from
    its own innovations and the decoder reads all fused levels, so a pixel where *any* level took the
    frame's observation over (a coarse level's jump covers a whole region the finest level may not
    flag) is a pixel whose output followed the frame rather than the prior. The minimum flags it;
    1 means every level kept the prior there. With one fused level it is that level's map.

    Stride: a level at stride s (in input px, the network's ``fusion_levels``) is a map [h, w] of the
    input padded at the bottom and right to the network's size multiple; its pixel (i, j) is centred
    on the image pixel (s i + (s - 1) / 2, s j + (s - 1) / 2). It is upsampled bilinearly by s
    (half-pixel centres, edge values held: ``cv2.resize(INTER_LINEAR)``'s convention), then the
    padding is cropped, as the network's disparity is. A non-spatial level (stride None) must be
    [1, 1]: one trust for the whole frame. Bilinear interpolation keeps the values in (0, 1].

    Args:
        level_trust: level name -> trust maps [..., h, w] (e.g. [N, h, w] or one frame's [h, w]),
            values in (0, 1]; at least one level.
        strides: level name -> stride in input px (``SequenceEstimator.available_levels``).
        size: the image's (H, W) px.
    Returns:
        float32 [..., H, W] in [0, 1] (the leading shape of the levels' maps).
    Raises:
        ValueError: no level, a level without a stride, leading shapes that differ, or a level whose
            map does not cover the image at its stride.
    """
    if not level_trust:
        raise ValueError("image_trust needs the trust maps of at least one level; this result has none (its "
                         "noise model gives no per-pixel trust)")
    height, width = (int(n) for n in size)
    out: np.ndarray | None = None
    for name, maps in level_trust.items():
        if name not in strides:
            raise ValueError(f"trust level {name!r} has no stride; known levels: {', '.join(strides) or 'none'}")
        upsampled = _upsampled(name, np.asarray(maps), strides[name], height, width)
        if out is not None and upsampled.shape != out.shape:
            raise ValueError(f"trust level {name!r} has maps {np.asarray(maps).shape[:-2]} frames deep, the "
                             f"others {out.shape[:-2]}; expected the same frames for every level")
        out = upsampled if out is None else np.minimum(out, upsampled)
    return np.clip(out, 0.0, 1.0)


def _upsampled(name: str, maps: np.ndarray, stride: int | None, height: int, width: int) -> np.ndarray:
    """One level's maps [..., h, w] -> float32 [..., H, W] (see :func:`image_trust`)."""
    if maps.ndim < 2:
        raise ValueError(f"trust level {name!r} must be maps [..., h, w], got shape {maps.shape}")
    lead, (h, w) = maps.shape[:-2], maps.shape[-2:]
    flat = torch.from_numpy(np.ascontiguousarray(maps, dtype=np.float32)).reshape(-1, 1, h, w)
    if stride is None:
        if (h, w) != (1, 1):
            raise ValueError(f"trust level {name!r} has no stride (not spatial) but maps of {h}x{w}; expected 1x1")
        return np.broadcast_to(flat.numpy().reshape(*lead, 1, 1), (*lead, height, width)).astype(np.float32)
    s = int(stride)
    if s < 1 or h * s < height or w * s < width:
        raise ValueError(f"trust level {name!r} at stride {stride} is {h}x{w}: it covers {h * s}x{w * s} px, "
                         f"not the {height}x{width} image")
    up = flat if s == 1 else F.interpolate(flat, size=(h * s, w * s), mode="bilinear", align_corners=False)
    return up[..., :height, :width].reshape(*lead, height, width).numpy()
