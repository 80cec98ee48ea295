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

Plain PyTorch: runs on any device. Two implementations give the same lookup:

- :class:`CorrelationPyramid1D` builds the full volume once, ``B H W^2`` floats at the feature
  resolution (at 1/4 of a 512 x 1024 image: 128 * 256^2 floats = 33 MB a frame; at 1/4 of a
  2000 x 3000 Middlebury image 1.1 GB);
- :class:`CorrelationOnTheFly1D` (memory-light, the official "alt" idea) stores only the right
  features pooled along x (pooling the volume's last axis is pooling the right features, the dot
  product being linear) and computes the ``2 r + 2`` dot products a lookup needs at every call:
  ``B C H W`` floats at a time, at ``levels (2 r + 2) / W`` of the volume's products per call.

:func:`correlation_pyramid` picks one by the volume's size (``VOLUME_BUDGET_BYTES``).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["Correlation1D", "CorrelationPyramid1D", "CorrelationOnTheFly1D", "correlation_pyramid", "convex_upsample",
           "CORRELATION_IMPLEMENTATIONS", "VOLUME_BUDGET_BYTES"]

CORRELATION_IMPLEMENTATIONS = ("auto", "volume", "on-the-fly")
VOLUME_BUDGET_BYTES = 1 << 30  # "auto": the full volume up to 1 GiB (a 2000 x 3000 image at 1/4 is over)


def _check_features(left: Tensor, right: Tensor, levels: int, radius: int, what: str) -> None:
    if left.dim() != 4 or left.shape != right.shape:
        raise ValueError(
            f"{what} expects two feature maps [B, C, H, W] of one shape, got "
            f"{tuple(left.shape)} and {tuple(right.shape)}"
        )
    if levels < 1 or radius < 0:
        raise ValueError(f"{what}: levels must be >= 1 and radius >= 0, got {levels}, {radius}")


def _check_positions(match_x: Tensor, shape: tuple[int, int, int], what: str) -> None:
    if tuple(match_x.shape) != shape:
        raise ValueError(f"{what}: expected positions [B, H, W] = {shape}, got {tuple(match_x.shape)}")


def correlation_pyramid(left: Tensor, right: Tensor, levels: int = 4, radius: int = 4,
                        implementation: str = "auto") -> Correlation1D:
    """The lookup for ``left``, ``right`` [B, C, H, W]: ``"volume"``, ``"on-the-fly"``, or ``"auto"``
    (the volume if its ``B H W^2`` float32 values fit in :data:`VOLUME_BUDGET_BYTES`)."""
    if implementation not in CORRELATION_IMPLEMENTATIONS:
        raise ValueError(f"unknown correlation implementation {implementation!r}; expected one of "
                         f"{', '.join(CORRELATION_IMPLEMENTATIONS)}")
    batch, _, height, width = left.shape
    volume_bytes = 4 * batch * height * width * width
    if implementation == "on-the-fly" or (implementation == "auto" and volume_bytes > VOLUME_BUDGET_BYTES):
        return CorrelationOnTheFly1D(left, right, levels, radius)
    return CorrelationPyramid1D(left, right, levels, radius)


class CorrelationPyramid1D:
    """The correlation volume of two feature maps and its pooled levels, looked up by :meth:`__call__`.

    left, right: feature maps [B, C, H, W] of one shape (any float dtype; computed in at least
    float32, autocast or not, as the official). levels: pyramid levels (>= 1); radius: lookup
    radius r in columns of each level.
    """

    def __init__(self, left: Tensor, right: Tensor, levels: int = 4, radius: int = 4):
        _check_features(left, right, levels, radius, "CorrelationPyramid1D")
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

    @property
    def dtype(self) -> torch.dtype:
        """The lookup's dtype (at least float32)."""
        return self.pyramid[0].dtype

    def __call__(self, match_x: Tensor) -> Tensor:
        """Sample the pyramid around ``match_x`` [B, H, W] (right-image column, feature px).

        Returns [B, levels * (2 r + 1), H, W] in the volume's dtype.
        """
        batch, height, width = self.shape
        _check_positions(match_x, self.shape, "CorrelationPyramid1D")
        dtype = self.pyramid[0].dtype
        offsets = torch.arange(-self.radius, self.radius + 1, device=match_x.device, dtype=dtype)
        centre = match_x.to(dtype).reshape(-1, 1)
        samples = [
            _linear_lookup(level[:, 0], centre / 2**index + offsets)
            for index, level in enumerate(self.pyramid)
        ]
        stacked = torch.cat(samples, dim=1)  # [B*H*W, levels * (2r + 1)]
        return stacked.reshape(batch, height, width, -1).permute(0, 3, 1, 2).contiguous()


class CorrelationOnTheFly1D:
    """The lookup of :class:`CorrelationPyramid1D` without its volume (memory-light, module docstring).

    Same arguments and result. Keeps the left features and, per level, the right features pooled
    along x by ``2**l`` (an odd width dropping its last column, as the volume's pooling does), both
    channels-last; a call computes, per level, the dot products with the ``2 r + 2`` columns
    ``floor(c) + j`` around ``c = x_r / 2**l - r`` (the lookup's positions are ``c + k``, so they
    share one interpolation weight ``c - floor(c)``), a block of rows at a time so that no temporary
    exceeds ``chunk_bytes``.
    """

    def __init__(self, left: Tensor, right: Tensor, levels: int = 4, radius: int = 4,
                 chunk_bytes: int = 64 << 20):
        _check_features(left, right, levels, radius, "CorrelationOnTheFly1D")
        self.levels, self.radius = int(levels), int(radius)
        batch, channels, height, width = left.shape
        self.shape = (batch, height, width)
        self.scale = 1.0 / math.sqrt(channels)
        dtype = torch.promote_types(left.dtype, torch.float32)
        self.left = left.to(dtype).permute(0, 2, 3, 1).reshape(batch * height, width, channels).contiguous()
        pooled = right.to(dtype)
        self.right_levels = []  # per level [B * H * W_l, C] and W_l
        for level in range(self.levels):
            if level:
                pooled = F.avg_pool2d(pooled, (1, 2), stride=(1, 2))
            columns = pooled.shape[-1]
            self.right_levels.append((pooled.permute(0, 2, 3, 1).reshape(-1, channels).contiguous(), columns))
        element = torch.finfo(dtype).bits // 8
        self.rows_per_chunk = max(1, int(chunk_bytes) // max(1, width * channels * element))

    @property
    def channels(self) -> int:
        """Channels of a lookup: ``levels * (2 * radius + 1)``."""
        return self.levels * (2 * self.radius + 1)

    @property
    def dtype(self) -> torch.dtype:
        """The lookup's dtype (at least float32)."""
        return self.left.dtype

    def __call__(self, match_x: Tensor) -> Tensor:
        """Sample around ``match_x`` [B, H, W] (right-image column, feature px) -> [B, levels (2 r + 1), H, W]."""
        _check_positions(match_x, self.shape, "CorrelationOnTheFly1D")
        batch, height, width = self.shape
        match_x = match_x.to(self.dtype).reshape(batch * height, width)
        with torch.autocast(match_x.device.type, enabled=False):
            samples = [self._level(right, columns, match_x / 2**index - self.radius)
                       for index, (right, columns) in enumerate(self.right_levels)]
        stacked = torch.cat(samples, dim=1)  # [B * H, levels (2r + 1), W]
        return stacked.view(batch, height, -1, width).permute(0, 2, 1, 3).contiguous()

    def _level(self, right: Tensor, columns: int, start: Tensor) -> Tensor:
        """Correlations at ``start + k``, k = 0 .. 2r, of one level: start [B H, W] -> [B H, 2 r + 1, W]."""
        first = torch.floor(start)
        weight = (start - first)[:, None]
        first = first.long()
        dots = torch.empty(start.shape[0], 2 * self.radius + 2, start.shape[1], dtype=self.dtype, device=start.device)
        row_offset = torch.arange(start.shape[0], device=start.device)[:, None] * columns
        for rows in torch.arange(start.shape[0], device=start.device).split(self.rows_per_chunk):
            left = self.left[rows]
            for j in range(2 * self.radius + 2):
                index = first[rows] + j
                inside = (index >= 0) & (index < columns)
                gathered = right.index_select(0, (row_offset[rows] + index.clamp(0, max(columns - 1, 0))).reshape(-1))
                dot = torch.einsum("nwc,nwc->nw", left, gathered.view_as(left))
                dots[rows, j] = torch.where(inside, dot * self.scale, 0.0)
        return (1 - weight) * dots[:, :-1] + weight * dots[:, 1:]


Correlation1D = CorrelationPyramid1D | CorrelationOnTheFly1D  # either lookup: same call, same result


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
