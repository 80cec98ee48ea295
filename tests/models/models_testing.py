"""Tiny network configurations and helpers shared by the model tests.

The sizes are the smallest that still exercise every layer: DispNetC needs multiples of 64, PSMNet
multiples of 16 and a 1/4-resolution map at least as large as its largest SPP pool, StereoNet
multiples of 8 and a 1/8-resolution map wider than its cost levels.
"""

from __future__ import annotations

import torch
from torch import nn

from mipstereo.models import DispNetC, PSMNet, StereoNet

DISPNETC_TINY = {"width": 0.125, "max_displacement": 4}
DISPNETC_SIZE = (64, 128)
PSMNET_TINY = {"maxdisp": 32, "width": 0.25, "spp_pool_sizes": [8, 4, 2, 1]}
PSMNET_SIZE = (32, 64)
STEREONET_TINY = {"maxdisp": 32, "width": 0.5, "groups": 4}
STEREONET_SIZE = (32, 64)


def tiny_dispnetc() -> DispNetC:
    torch.manual_seed(0)
    return DispNetC(**DISPNETC_TINY)


def tiny_psmnet() -> PSMNet:
    torch.manual_seed(0)
    return PSMNet(**PSMNET_TINY)


def tiny_stereonet() -> StereoNet:
    torch.manual_seed(0)
    return StereoNet(**STEREONET_TINY)


def randomise(model: nn.Module, seed: int = 1) -> nn.Module:
    """Give every parameter and BatchNorm buffer random values, so that a model whose weights were not
    loaded cannot match one whose weights were (fresh BatchNorm statistics are all 0 and 1)."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for key, value in model.state_dict().items():
            if key.endswith("num_batches_tracked"):
                value.fill_(7)
            elif key.endswith("running_var"):
                value.copy_(0.5 + torch.rand(value.shape, generator=generator))
            elif value.is_floating_point():
                value.copy_(value + 0.05 * torch.randn(value.shape, generator=generator))
    return model


def stereo_pair(size: tuple[int, int], batch: int = 2, seed: int = 0, device="cpu", dtype=torch.float32):
    generator = torch.Generator().manual_seed(seed)
    left = torch.rand(batch, 3, *size, generator=generator)
    # the right image is the left one shifted by 3 px (plus noise), so correlations are not flat
    right = torch.roll(left, -3, dims=-1) + 0.05 * torch.rand(batch, 3, *size, generator=generator)
    return left.to(device, dtype), right.clamp(0, 1).to(device, dtype)
