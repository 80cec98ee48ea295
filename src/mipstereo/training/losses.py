"""Supervised disparity losses on valid ground-truth pixels, at every output scale of a network.

Valid pixels: ``gt > 0`` and finite (0 / NaN = no ground truth, the KITTI convention of
:func:`mipstereo.metrics.valid_mask`); for PSMNet also ``gt < maxdisp``, as its official training
masks disparities its cost volume cannot represent.

Ground truth at a coarser output scale (DispNetC's pr2..pr6 at 1/4..1/64) is the *area average
over valid pixels* of each f x f block (f = H / h, an integer): ``sum(valid * gt) / sum(valid)``,
valid where the block holds at least one valid pixel. Values stay in px of the input resolution,
as the protocol's multiscale outputs are. Averaging (rather than nearest sampling) keeps every GT
pixel's information and never lets a block take the value of one invalid or off-centre pixel; at
depth edges it blends foreground and background, as FlowNet's average-pooled targets do.

Loss of one sample: ``sum_s w_s * mean_{valid px at scale s} rho(pred_s - gt_s)`` with
``rho`` = L1 (DispNetC, its paper) or smooth L1 (PSMNet, its official code) and ``w_s`` =
``model.multiscale_weights``. A sample without valid pixels contributes 0. The batch loss is the
mean over samples, so that a global batch split over processes (each averaging its share; DDP
averaging gradients) gives the single-process gradient exactly.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["downsample_ground_truth", "multiscale_loss", "valid_ground_truth"]


def valid_ground_truth(gt: Tensor, max_disparity: float | None = None) -> Tensor:
    """bool [..., H, W]: ground truth present (> 0, finite) and below ``max_disparity`` if given."""
    valid = (gt > 0) & torch.isfinite(gt)
    if max_disparity is not None:
        valid &= gt < max_disparity
    return valid


def downsample_ground_truth(gt: Tensor, valid: Tensor, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """Area average over valid pixels: gt, valid [B, H, W] -> gt [B, h, w] px, valid [B, h, w] bool.

    H / h and W / w must be integers (the network's scales); values are not rescaled.
    """
    height, width = gt.shape[-2:]
    h, w = size
    if (h, w) == (height, width):
        return gt, valid
    if height % h or width % w:
        raise ValueError(f"output size {h}x{w} does not divide the ground truth's {height}x{width}")
    kernel = (height // h, width // w)
    weight = valid.to(gt.dtype).unsqueeze(1)
    values = torch.where(valid, gt, torch.zeros_like(gt)).unsqueeze(1)
    total = F.avg_pool2d(values, kernel, stride=kernel)[:, 0]
    count = F.avg_pool2d(weight, kernel, stride=kernel)[:, 0]
    coarse_valid = count > 0
    return torch.where(coarse_valid, total / count.clamp_min(1e-12), torch.zeros_like(total)), coarse_valid


def multiscale_loss(outputs: Sequence[Tensor], gt: Tensor, weights: Sequence[float], kind: str = "l1",
                    max_disparity: float | None = None) -> Tensor:
    """Per-sample loss [B] of multiscale outputs (each [B, h, w] px) against gt [B, H, W] px."""
    if len(outputs) != len(weights):
        raise ValueError(f"{len(outputs)} outputs but {len(weights)} multiscale weights")
    if kind not in ("l1", "smooth_l1"):
        raise ValueError(f"loss kind must be 'l1' or 'smooth_l1', got {kind!r}")
    valid = valid_ground_truth(gt, max_disparity)
    total = gt.new_zeros(gt.shape[0])
    for output, weight in zip(outputs, weights, strict=True):
        target, mask = downsample_ground_truth(gt, valid, tuple(output.shape[-2:]))
        error = output - target
        rho = error.abs() if kind == "l1" else F.smooth_l1_loss(output, target, reduction="none")
        count = mask.sum(dim=(-1, -2))
        per_sample = torch.where(mask, rho, torch.zeros_like(rho)).sum(dim=(-1, -2)) / count.clamp_min(1)
        total = total + weight * per_sample
    return total
