"""RAFT-Stereo's 1-D correlation pyramid along x, and its convex upsampling.

Correlation (RAFT-Stereo paper, Sec. 3.2): for every left-image pixel (y, x) and every right-image
column x' of the same row, the dot product of the two feature vectors over sqrt(C),

    corr[b, y, x, x'] = sum_c left[b, c, y, x] * right[b, c, y, x'] / sqrt(C),

is one full volume ``[B, H, W, W]``; the pyramid average-pools its last axis by 2, ``levels - 1``
times (an odd width drops its last column, as ``avg_pool`` does). A lookup at the current
estimate of the matching column ``x_r`` (feature pixels) reads, at every level ``l``, the
``2 r + 1`` positions ``x_r / 2**l + k``, k = -r .. r, by linear interpolation between the two
neighbouring columns, a column outside ``[0, W_l - 1]`` counting as 0. The result is
``[B, levels * (2 r + 1), H, W]``, level-major, offsets ascending.

Plain PyTorch: runs on any device. The full volume costs ``B H W^2`` floats at the feature
resolution (at 1/4 of a 512 x 1024 image: 128 * 256^2 floats = 33 MB per frame).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["CorrelationPyramid1D", "convex_upsample"]


class CorrelationPyramid1D:
    """The correlation volume of two feature maps and its pooled levels, looked up by :meth:`__call__`.

    left, right: feature maps [B, C, H, W] of one shape (any float dtype; computed in at least
    float32, autocast or not, as the official). levels: pyramid levels (>= 1); radius: lookup
    radius r in columns of each level.
    """

    def __init__(self, left: Tensor, right: Tensor, levels: int = 4, radius: int = 4):
        if left.dim() != 4 or left.shape != right.shape:
            raise ValueError(
                f"CorrelationPyramid1D expects two feature maps [B, C, H, W] of one shape, got "
                f"{tuple(left.shape)} and {tuple(right.shape)}"
            )
        if levels < 1 or radius < 0:
            raise ValueError(f"CorrelationPyramid1D: levels must be >= 1 and radius >= 0, got {levels}, {radius}")
        self.levels = int(levels)
        self.radius = int(radius)
        batch, channels, height, width = left.shape
        self.shape = (batch, height, width)
        dtype = torch.promote_types(left.dtype, torch.float32)
        with torch.autocast(left.device.type, enabled=False):  # in full precision under autocast too
            volume = torch.einsum("bcyx,bcyw->byxw", left.to(dtype), right.to(dtype)) / math.sqrt(channels)
        volume = volume.reshape(batch * height * width, 1, width)  # one row of right columns per left pixel
        self.pyramid = [volume]
        for _ in range(self.levels - 1):
            volume = F.avg_pool1d(volume, 2, stride=2)
            self.pyramid.append(volume)

    @property
    def channels(self) -> int:
        """Channels of a lookup: ``levels * (2 * radius + 1)``."""
        return self.levels * (2 * self.radius + 1)

    def __call__(self, match_x: Tensor) -> Tensor:
        """Sample the pyramid around ``match_x`` [B, H, W] (right-image column, feature px).

        Returns [B, levels * (2 r + 1), H, W] in the volume's dtype.
        """
        batch, height, width = self.shape
        if tuple(match_x.shape) != self.shape:
            raise ValueError(f"CorrelationPyramid1D: expected positions [B, H, W] = {self.shape}, "
                             f"got {tuple(match_x.shape)}")
        dtype = self.pyramid[0].dtype
        offsets = torch.arange(-self.radius, self.radius + 1, device=match_x.device, dtype=dtype)
        centre = match_x.to(dtype).reshape(-1, 1)
        samples = [
            _linear_lookup(level[:, 0], centre / 2**index + offsets)
            for index, level in enumerate(self.pyramid)
        ]
        stacked = torch.cat(samples, dim=1)  # [B*H*W, levels * (2r + 1)]
        return stacked.reshape(batch, height, width, -1).permute(0, 3, 1, 2).contiguous()


def _linear_lookup(rows: Tensor, positions: Tensor) -> Tensor:
    """rows [N, W] sampled at fractional ``positions`` [N, K] (columns); outside [0, W - 1] is 0."""
    width = rows.shape[1]
    left = torch.floor(positions)
    weight_right = positions - left
    left = left.long()
    right = left + 1

    def gathered(index: Tensor) -> Tensor:
        inside = (index >= 0) & (index < width)
        values = torch.gather(rows, 1, index.clamp(0, max(width - 1, 0)))
        return torch.where(inside, values, torch.zeros((), dtype=rows.dtype, device=rows.device))

    return (1 - weight_right) * gathered(left) + weight_right * gathered(right)


def convex_upsample(flow: Tensor, mask: Tensor, factor: int) -> Tensor:
    """RAFT's convex upsampling: each fine pixel a convex combination of its coarse 3x3 neighbourhood.

    flow: [B, D, h, w] in coarse pixels; mask: [B, 9 * factor**2, h, w] logits, ordered
    (neighbour, sub-row, sub-column), neighbours row-major over the 3x3 window (zero padding at the
    border). The weights are a softmax over the 9 neighbours; the values are multiplied by
    ``factor`` (coarse -> fine pixels). Returns [B, D, factor * h, factor * w].
    """
    batch, channels, height, width = flow.shape
    if mask.shape != (batch, 9 * factor * factor, height, width):
        raise ValueError(f"convex_upsample: mask must be [B, 9 * {factor}**2, h, w] = "
                         f"{(batch, 9 * factor * factor, height, width)}, got {tuple(mask.shape)}")
    weights = torch.softmax(mask.view(batch, 1, 9, factor, factor, height, width), dim=2)
    neighbours = F.unfold(factor * flow, kernel_size=3, padding=1).view(batch, channels, 9, 1, 1, height, width)
    fine = torch.sum(weights * neighbours, dim=2)  # [B, D, factor, factor, h, w]
    return fine.permute(0, 1, 4, 2, 5, 3).reshape(batch, channels, factor * height, factor * width)
