"""PSMNet, stacked-hourglass variant (Chang & Chen 2018), split for the prior as in the paper's figure.

The layers, their names and their order are those of the official code (JiaRenChang/PSMNet,
``models/stackhourglass.py`` and ``models/submodule.py``), so that at ``maxdisp=192, width=1`` the
``state_dict`` matches the official one key for key and shape for shape and the official
checkpoints load (``mipstereo.models.load("psmnet", checkpoint=...)``).

Pipeline: ``feature_extraction`` (ResNet-like CNN, SPP branches, ``lastconv``) on both images at
1/4 resolution; a concatenation cost volume ``[B, 64, maxdisp/4, H/4, W/4]``; ``dres0``,
``dres1`` (3D convolutions, residual); three hourglasses ``dres2``-``dres4``; classifiers
``classif1``-``classif3`` whose costs are summed cumulatively; each cost upsampled to
``[maxdisp, H, W]`` trilinearly and regressed by soft-argmax.

Split (supplementary Sec. "Modified architecture of PSMNet"): the prior acts on the first
hourglass only.

- ``encode`` = feature extraction, cost volume, dres0, dres1 and the first hourglass up to its
  bottleneck: latent = its conv4 output ``[B, 64, maxdisp/16, H/16, W/16]`` (64 x width ch);
  skips = ``cost0`` (dres0 + dres1 output, ``[B, 32, maxdisp/4, H/4, W/4]``) and ``pre1`` (the first
  hourglass's conv2 output after ReLU, ``[B, 64, maxdisp/8, H/8, W/8]``), which the official code
  adds back in the first hourglass and passes on to the later ones.
- ``decode`` = the rest: conv5/conv6 of the first hourglass, hourglasses 2 and 3, classifiers,
  regression. ``forward`` is literally ``decode(*encode(.))``, so with no prior the output is
  the official model's.

Faithfulness notes:

- the official data loaders normalise RGB in [0, 1] with the ImageNet mean/std; we do it inside;
- the official weights were trained with PyTorch 0.4.0, whose bilinear/trilinear upsampling
  behaved as ``align_corners=True`` (the official README's note for PyTorch >= 0.4.1), so both the
  SPP branches and the cost volumes are upsampled with ``align_corners=True``;
- the official code feeds ``pre1`` (not ``pre2``) to the third hourglass; kept;
- test mode returns only the last output; ``decode(..., multiscale=True)`` returns
  ``[pred3, pred2, pred1]`` (final first) with the official loss weights 1.0, 0.7, 0.5;
- the SPP average pools (64, 32, 16, 8 px at 1/4 resolution) need images of at least 256 x 256 px;
  ``spp_pool_sizes`` makes them smaller for tiny test images (the state_dict is unchanged).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mipstereo.models.blocks import (
    check_skips,
    check_stereo_pair,
    disparity_regression,
    imagenet_normalize,
    scale_channels,
)
from mipstereo.models.registry import ArchitectureOptions, register_model

__all__ = ["PSMNET_MULTISCALE_WEIGHTS", "PSMNet", "concat_cost_volume", "disparity_regression"]

# Loss weights of [pred3, pred2, pred1] in the official main.py / finetune.py.
PSMNET_MULTISCALE_WEIGHTS = (1.0, 0.7, 0.5)


def concat_cost_volume(reference: Tensor, target: Tensor, levels: int) -> Tensor:
    """Concatenation cost volume of PSMNet: [B, C, H, W] x 2 -> [B, 2C, levels, H, W].

    Level i holds ``reference[..., x]`` and ``target[..., x - i]`` stacked on channels for x >= i and
    zeros for x < i (as the official loop). Built without a loop over levels: the target is
    left-padded and read through an unfolded (strided) view, the reference masked.
    """
    if reference.shape != target.shape or reference.dim() != 4:
        raise ValueError(
            f"concat_cost_volume expects two feature maps [B, C, H, W] of one shape, got "
            f"{tuple(reference.shape)} and {tuple(target.shape)}"
        )
    if levels < 1:
        raise ValueError(f"concat_cost_volume: levels must be >= 1, got {levels}")
    width = reference.shape[-1]
    # windows[..., x, k] = padded[..., x + k] = target[..., x + k - (levels - 1)];
    # level i is k = levels - 1 - i
    windows = F.pad(target, (levels - 1, 0)).unfold(3, levels, 1).flip(-1)  # [B, C, H, W, levels]
    shifted = windows.permute(0, 1, 4, 2, 3)
    x = torch.arange(width, device=reference.device)
    valid = (x[None, :] >= torch.arange(levels, device=reference.device)[:, None]).to(reference.dtype)
    masked = reference.unsqueeze(2) * valid[:, None, :]  # [B, C, levels, H, W]
    return torch.cat([masked, shifted], dim=1).contiguous()


def convbn(
    in_planes: int, out_planes: int, kernel_size: int, stride: int, pad: int, dilation: int
) -> nn.Sequential:
    """Conv2d without bias + BatchNorm2d (official ``convbn``; padding = dilation when dilated)."""
    padding = dilation if dilation > 1 else pad
    return nn.Sequential(
        nn.Conv2d(in_planes, out_planes, kernel_size, stride, padding=padding, dilation=dilation, bias=False),
        nn.BatchNorm2d(out_planes),
    )


def convbn_3d(in_planes: int, out_planes: int, kernel_size: int, stride: int, pad: int) -> nn.Sequential:
    """Conv3d without bias + BatchNorm3d (official ``convbn_3d``)."""
    return nn.Sequential(
        nn.Conv3d(in_planes, out_planes, kernel_size, stride, padding=pad, bias=False),
        nn.BatchNorm3d(out_planes),
    )


class BasicBlock(nn.Module):
    """Residual block of the feature CNN; as the official one, no ReLU after the addition."""

    def __init__(
        self, inplanes: int, planes: int, stride: int, downsample: nn.Module | None, pad: int, dilation: int
    ):
        super().__init__()
        self.conv1 = nn.Sequential(convbn(inplanes, planes, 3, stride, pad, dilation), nn.ReLU(inplace=True))
        self.conv2 = convbn(planes, planes, 3, 1, pad, dilation)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        out = self.conv2(self.conv1(x))
        shortcut = x if self.downsample is None else self.downsample(x)
        return out + shortcut


class FeatureExtraction(nn.Module):
    """Siamese feature CNN with spatial pyramid pooling: images [B, 3, H, W] -> [B, c32, H/4, W/4]."""

    def __init__(self, c32: int, c64: int, c128: int, spp_pool_sizes: Sequence[int]):
        super().__init__()
        self.spp_pool_sizes = tuple(int(s) for s in spp_pool_sizes)
        self.inplanes = c32
        self.firstconv = nn.Sequential(
            convbn(3, c32, 3, 2, 1, 1),
            nn.ReLU(inplace=True),
            convbn(c32, c32, 3, 1, 1, 1),
            nn.ReLU(inplace=True),
            convbn(c32, c32, 3, 1, 1, 1),
            nn.ReLU(inplace=True),
        )
        self.layer1 = self._make_layer(c32, 3, 1, 1, 1)
        self.layer2 = self._make_layer(c64, 16, 2, 1, 1)
        self.layer3 = self._make_layer(c128, 3, 1, 1, 1)
        self.layer4 = self._make_layer(c128, 3, 1, 1, 2)
        # branch1 pools the coarsest (64 px), branch4 the finest (8 px), as the official code
        for index, size in enumerate(self.spp_pool_sizes, start=1):
            branch = nn.Sequential(
                nn.AvgPool2d((size, size), stride=(size, size)),
                convbn(c128, c32, 1, 1, 0, 1),
                nn.ReLU(inplace=True),
            )
            self.add_module(f"branch{index}", branch)
        self.lastconv = nn.Sequential(
            convbn(c64 + c128 + 4 * c32, c128, 3, 1, 1, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(c128, c32, kernel_size=1, padding=0, stride=1, bias=False),
        )

    def _make_layer(self, planes: int, blocks: int, stride: int, pad: int, dilation: int) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != planes:
            downsample = nn.Sequential(
                nn.Conv2d(self.inplanes, planes, kernel_size=1, stride=stride, bias=False),
                nn.BatchNorm2d(planes),
            )
        layers = [BasicBlock(self.inplanes, planes, stride, downsample, pad, dilation)]
        self.inplanes = planes
        layers += [BasicBlock(planes, planes, 1, None, pad, dilation) for _ in range(1, blocks)]
        return nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        output = self.layer1(self.firstconv(x))
        output_raw = self.layer2(output)
        output_skip = self.layer4(self.layer3(output_raw))
        size = output_skip.shape[-2:]
        if min(size) < max(self.spp_pool_sizes):
            raise ValueError(
                f"psmnet: the SPP pooling of {max(self.spp_pool_sizes)} px at 1/4 resolution needs images of "
                f"at least {4 * max(self.spp_pool_sizes)} px in height and width, "
                f"got {4 * size[0]}x{4 * size[1]}; "
                "use larger images or smaller spp_pool_sizes"
            )
        branches = [
            F.interpolate(getattr(self, f"branch{i}")(output_skip), size, mode="bilinear", align_corners=True)
            for i in (4, 3, 2, 1)
        ]
        return self.lastconv(torch.cat([output_raw, output_skip, *branches], dim=1))


class Hourglass(nn.Module):
    """One 3D encoder-decoder of the stacked hourglass, split at its bottleneck (conv4 output).

    ``forward(x, presqu, postsqu) -> (out, pre, post)`` is the official ``hourglass.forward``,
    computed as :meth:`encode` then :meth:`decode`.
    """

    def __init__(self, inplanes: int):
        super().__init__()
        c = 2 * inplanes
        self.conv1 = nn.Sequential(convbn_3d(inplanes, c, 3, 2, 1), nn.ReLU(inplace=True))
        self.conv2 = convbn_3d(c, c, 3, 1, 1)
        self.conv3 = nn.Sequential(convbn_3d(c, c, 3, 2, 1), nn.ReLU(inplace=True))
        self.conv4 = nn.Sequential(convbn_3d(c, c, 3, 1, 1), nn.ReLU(inplace=True))
        self.conv5 = nn.Sequential(
            nn.ConvTranspose3d(c, c, 3, padding=1, output_padding=1, stride=2, bias=False), nn.BatchNorm3d(c)
        )
        self.conv6 = nn.Sequential(
            nn.ConvTranspose3d(c, inplanes, 3, padding=1, output_padding=1, stride=2, bias=False),
            nn.BatchNorm3d(inplanes),
        )

    def encode(self, x: Tensor, postsqu: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """x [B, C, D, H, W] -> (bottleneck [B, 2C, D/4, H/4, W/4], pre [B, 2C, D/2, H/2, W/2])."""
        pre = self.conv2(self.conv1(x))
        pre = F.relu(pre if postsqu is None else pre + postsqu)
        return self.conv4(self.conv3(pre)), pre

    def decode(self, bottleneck: Tensor, pre: Tensor, presqu: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Bottleneck and skip -> (out [B, C, D, H, W], post [B, 2C, D/2, H/2, W/2])."""
        post = F.relu(self.conv5(bottleneck) + (pre if presqu is None else presqu))
        return self.conv6(post), post

    def forward(
        self, x: Tensor, presqu: Tensor | None, postsqu: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor]:
        bottleneck, pre = self.encode(x, postsqu)
        out, post = self.decode(bottleneck, pre, presqu)
        return out, pre, post


def _classifier(channels: int) -> nn.Sequential:
    return nn.Sequential(
        convbn_3d(channels, channels, 3, 1, 1),
        nn.ReLU(inplace=True),
        nn.Conv3d(channels, 1, kernel_size=3, padding=1, stride=1, bias=False),
    )


@dataclass
class PSMNetOptions(ArchitectureOptions):
    """``[model]`` options of ``mipstereo train`` for ``name = "psmnet"``."""

    maxdisp: int = 192  # disparity range in px at full resolution: the official value
    width: float = 0.0  # channel multiplier; 0 = 1.0, the official size (the weights of the releases fit it)
    spp_pool_sizes: list[int] = field(default_factory=lambda: [64, 32, 16, 8])  # the official SPP pools

    def check(self) -> None:
        if self.width < 0:
            raise ValueError(f"width must be > 0, or 0 for the architecture's default, got {self.width}")

    def resolved(self) -> PSMNetOptions:
        return PSMNetOptions(self.maxdisp, self.width or 1.0, list(self.spp_pool_sizes))


# smooth L1: the official training code's loss
@register_model("psmnet", options=PSMNetOptions, loss="smooth_l1")
class PSMNet(nn.Module):
    """PSMNet (stacked hourglass) with the fusable-network protocol (:mod:`mipstereo.models.protocol`).

    maxdisp: disparity range 0..maxdisp-1 px at full resolution; a multiple of 16 (the cost volume
        has maxdisp/4 levels, halved twice in each hourglass). The official models use 192; the
        weights do not depend on it.
    width: channel multiplier (1.0 = official; 32/64/128-channel layers scaled, at least 8).
    spp_pool_sizes: SPP average-pool sizes in px at 1/4 resolution, coarsest first (official
        64, 32, 16, 8); the smallest image side must be at least 4x the largest.
    """

    name = "psmnet"
    size_multiple = 16
    multiscale_weights = PSMNET_MULTISCALE_WEIGHTS
    # the tensors fusion may fuse, latent first (the first hourglass's encoder output, then its skips),
    # with their stride in input pixels; the disparity axis of the cost volumes is fused as channels
    fusion_levels = {"latent": 16, "pre1": 8, "cost0": 4}

    def __init__(
        self, maxdisp: int = 192, width: float = 1.0, spp_pool_sizes: Sequence[int] = (64, 32, 16, 8)
    ):
        super().__init__()
        if isinstance(maxdisp, bool) or int(maxdisp) != maxdisp or maxdisp < 16 or maxdisp % 16:
            raise ValueError(f"psmnet: maxdisp must be a positive multiple of 16, got {maxdisp!r}")
        pools = [int(s) for s in spp_pool_sizes]
        if len(pools) != 4 or min(pools) < 1:
            raise ValueError(
                f"psmnet: spp_pool_sizes must be four positive pool sizes, got {spp_pool_sizes!r}"
            )
        self.maxdisp = int(maxdisp)
        self.config = {"maxdisp": self.maxdisp, "width": float(width), "spp_pool_sizes": pools}
        c32, c64, c128 = (scale_channels(n, width) for n in (32, 64, 128))
        self.feature_extraction = FeatureExtraction(c32, c64, c128, pools)
        self.dres0 = nn.Sequential(
            convbn_3d(2 * c32, c32, 3, 1, 1),
            nn.ReLU(inplace=True),
            convbn_3d(c32, c32, 3, 1, 1),
            nn.ReLU(inplace=True),
        )
        self.dres1 = nn.Sequential(
            convbn_3d(c32, c32, 3, 1, 1), nn.ReLU(inplace=True), convbn_3d(c32, c32, 3, 1, 1)
        )
        self.dres2 = Hourglass(c32)
        self.dres3 = Hourglass(c32)
        self.dres4 = Hourglass(c32)
        self.classif1 = _classifier(c32)
        self.classif2 = _classifier(c32)
        self.classif3 = _classifier(c32)
        self.latent_channels = 2 * c32
        self._init_weights()

    def _init_weights(self) -> None:
        # The official initialisation: He-normal with fan-out for (non-transposed) convolutions.
        for module in self.modules():
            if isinstance(module, nn.Conv2d | nn.Conv3d):
                fan_out = math.prod(module.kernel_size) * module.out_channels
                module.weight.data.normal_(0.0, math.sqrt(2.0 / fan_out))
            elif isinstance(module, nn.BatchNorm2d | nn.BatchNorm3d):
                module.weight.data.fill_(1.0)
                module.bias.data.zero_()

    def encode(self, left: Tensor, right: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """Images [B, 3, H, W] in [0, 1] -> latent [B, 64w, maxdisp/16, H/16, W/16] and skips.

        skips: ``cost0`` [B, 32w, maxdisp/4, H/4, W/4], ``pre1`` [B, 64w, maxdisp/8, H/8, W/8].
        """
        check_stereo_pair(left, right, self.size_multiple, self.name)
        # two passes, as the official model: in training mode BatchNorm statistics stay per image side
        reference = self.feature_extraction(imagenet_normalize(left))
        target = self.feature_extraction(imagenet_normalize(right))
        cost = concat_cost_volume(reference, target, self.maxdisp // 4)
        cost0 = self.dres0(cost)
        cost0 = self.dres1(cost0) + cost0
        latent, pre1 = self.dres2.encode(cost0)
        return latent, {"cost0": cost0, "pre1": pre1}

    def decode(
        self, latent: Tensor, skips: Mapping[str, Tensor], multiscale: bool = False
    ) -> Tensor | list[Tensor]:
        """Latent and skips -> disparity [B, H, W] in px (``[pred3, pred2, pred1]`` if ``multiscale``)."""
        cost0, pre1 = self._check_decoder_inputs(latent, skips)
        out1, post1 = self.dres2.decode(latent, pre1)
        out1 = out1 + cost0
        out2, _, post2 = self.dres3(out1, pre1, post1)
        out2 = out2 + cost0
        out3, _, _ = self.dres4(out2, pre1, post2)
        out3 = out3 + cost0
        cost1 = self.classif1(out1)
        cost2 = self.classif2(out2) + cost1
        cost3 = self.classif3(out3) + cost2
        image_size = (4 * cost0.shape[-2], 4 * cost0.shape[-1])
        disparity = self._regress(cost3, image_size)
        if not multiscale:
            return disparity
        return [disparity, self._regress(cost2, image_size), self._regress(cost1, image_size)]

    def forward(self, left: Tensor, right: Tensor) -> Tensor:
        """Disparity [B, H, W] in px of the left image; ``decode(*encode(left, right))``."""
        return self.decode(*self.encode(left, right))

    def _regress(self, cost: Tensor, image_size: tuple[int, int]) -> Tensor:
        """Cost [B, 1, maxdisp/4, H/4, W/4] -> disparity [B, H, W] px by soft argmax over maxdisp levels."""
        upsampled = F.interpolate(cost, [self.maxdisp, *image_size], mode="trilinear", align_corners=True)
        return disparity_regression(F.softmax(upsampled[:, 0], dim=1))

    def _check_decoder_inputs(self, latent: Tensor, skips: Mapping[str, Tensor]) -> tuple[Tensor, Tensor]:
        c = self.latent_channels
        if not isinstance(latent, Tensor) or latent.dim() != 5 or latent.shape[1] != c:
            got = tuple(latent.shape) if isinstance(latent, Tensor) else type(latent).__name__
            raise ValueError(f"psmnet.decode: expected latent [B, {c}, maxdisp/16, H/16, W/16], got {got}")
        batch, _, depth, height, width = latent.shape
        if depth * 16 != self.maxdisp:
            raise ValueError(
                f"psmnet.decode: latent has {depth} disparity levels, "
                f"expected maxdisp/16 = {self.maxdisp // 16}"
            )
        expected = {
            "cost0": (batch, c // 2, 4 * depth, 4 * height, 4 * width),
            "pre1": (batch, c, 2 * depth, 2 * height, 2 * width),
        }
        check_skips(skips, expected, self.name)
        return skips["cost0"], skips["pre1"]
