"""Self-supervised stereo losses: what a network can learn from a rectified pair without ground truth.

- **Photometric loss** (Monodepth, Godard et al. 2017, eq. 2): the right image warped into the left
  view by the predicted disparity is compared with the left image,
  ``rho = alpha (1 - SSIM) / 2 + (1 - alpha) |I_l - I_r~|`` with ``alpha = 0.85``, averaged over RGB.
  SSIM is the one of :mod:`mipstereo.metrics` (3x3 mean windows, population (co)variances,
  C1 = 0.01², C2 = 0.03² on [0, 1] images, i.e. the paper's constants), computed here per colour
  channel and differentiably; the warp is the metrics' warp (x_src = x - d, bilinear).
- **Occlusion mask** (left-right check): a left pixel counts only where the warp stays inside the
  right image and the right view's disparity, sampled at x - d, agrees with d within
  ``max(1 px, 5 % of d)``. The right view's disparity comes from the same network by the flipped-pair
  trick (mirror both images and swap them: the mirrored right image is a left view).
- **Edge-aware smoothness** (Monodepth2): ``mean |dx d*| exp(-|dx I|) + |dy d*| exp(-|dy I|)`` of the
  mean-normalised disparity ``d* = d / mean(d)`` (so the term does not push disparities to 0), with
  image gradients averaged over RGB.

All functions take batches: images [B, 3, H, W] RGB in [0, 1], disparity [B, H, W] px.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from mipstereo.metrics import SSIM_C1, SSIM_C2, box_mean3, warp_to_left

__all__ = ["SSIM_WEIGHT", "flipped_right_disparity", "left_right_consistent", "photometric_error",
           "smoothness_loss", "ssim_map", "warp_right"]

SSIM_WEIGHT = 0.85  # Monodepth's alpha: SSIM dominates, L1 keeps colour and brightness honest
LR_ABS_THRESHOLD_PX = 1.0  # left-right check: disagreement above max(1 px, 5 % of d) = occluded/mismatched
LR_REL_THRESHOLD = 0.05
_C1 = SSIM_C1 / 255.0**2  # the metric's constants on 0..255 images, for images in [0, 1]
_C2 = SSIM_C2 / 255.0**2


def ssim_map(x: Tensor, y: Tensor) -> Tensor:
    """SSIM per pixel of 3x3 mean windows with population (co)variances: [..., H, W] -> [..., H - 2, W - 2].

    The definition of :func:`mipstereo.metrics.photometric_ssim` (constants for images in [0, 1]),
    written without in-place updates of saved tensors so that autograd can run through it.
    Output (i, j) belongs to input pixel (i + 1, j + 1).
    """
    mx, my = box_mean3(x), box_mean3(y)
    var_x = box_mean3(x * x) - mx * mx
    var_y = box_mean3(y * y) - my * my
    cov = box_mean3(x * y) - mx * my
    return ((2 * mx * my + _C1) * (2 * cov + _C2)) / ((mx * mx + my * my + _C1) * (var_x + var_y + _C2))


def warp_right(right: Tensor, disparity: Tensor) -> tuple[Tensor, Tensor]:
    """Right images [B, C, H, W] sampled at (x - d, y): (warped [B, C, H, W], inside [B, H, W] bool).

    Differentiable in both inputs; ``inside`` is False where x - d leaves the image.
    """
    warped, valid = warp_to_left(right, disparity)
    return warped, valid > 0


def photometric_error(left: Tensor, right: Tensor, disparity: Tensor,
                      alpha: float = SSIM_WEIGHT) -> tuple[Tensor, Tensor]:
    """Per-pixel Monodepth error of the warped right image: (error [B, H-2, W-2], inside [B, H-2, W-2]).

    ``inside``: all 9 pixels of the SSIM window were sampled inside the right image. The border row
    and column, where no full window exists, are dropped, as in the metric.
    """
    warped, inside = warp_right(right, disparity)
    ssim = ssim_map(left, warped).mean(dim=1)
    l1 = (left - warped).abs().mean(dim=1)[:, 1:-1, 1:-1]
    window_inside = -torch.nn.functional.max_pool2d(-inside[:, None].float(), 3, stride=1)[:, 0] > 0.5
    return alpha * (1 - ssim) / 2 + (1 - alpha) * l1, window_inside


def flipped_right_disparity(network: Callable[[Tensor, Tensor], Tensor], left: Tensor, right: Tensor) -> Tensor:
    """The right view's disparity [B, H, W] px from a left-view network: mirror both images, swap, mirror back.

    ``network(left, right) -> [B, H, W]`` takes images of the given size (pad inside it if needed).
    """
    return network(right.flip(-1), left.flip(-1)).flip(-1)


def left_right_consistent(disparity_left: Tensor, disparity_right: Tensor) -> Tensor:
    """bool [B, H, W]: the right view's disparity at x - d agrees with d (see module doc)."""
    sampled, inside = warp_right(disparity_right[:, None], disparity_left)
    tolerance = torch.clamp(LR_REL_THRESHOLD * disparity_left.abs(), min=LR_ABS_THRESHOLD_PX)
    return inside & ((sampled[:, 0] - disparity_left).abs() <= tolerance)


def smoothness_loss(disparity: Tensor, image: Tensor) -> Tensor:
    """Edge-aware smoothness of disparity [B, H, W] px given images [B, 3, H, W]: one value per sample [B]."""
    d = disparity / disparity.mean(dim=(-2, -1), keepdim=True).abs().clamp_min(1e-3)
    dx, dy = (d[..., :, 1:] - d[..., :, :-1]).abs(), (d[..., 1:, :] - d[..., :-1, :]).abs()
    ix = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(dim=1)
    iy = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(dim=1)
    return (dx * torch.exp(-ix)).mean(dim=(-2, -1)) + (dy * torch.exp(-iy)).mean(dim=(-2, -1))
