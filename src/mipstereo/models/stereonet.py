"""A StereoNet-style cost-volume network (Khamis et al., ECCV 2018) sized for a CPU.

Where DispNetC regresses disparity from a correlation volume through a 2-D encoder--decoder, this
network keeps the geometry explicit: a cost is computed for every candidate disparity and the
answer is the softmax-weighted mean of the candidates (soft argmin), so that what it learns is
*how well two patches match*, not what a scene looks like. Networks built this way transfer from
synthetic to real images far better than DispNetC (see e.g. Zhang et al., *Domain-invariant Stereo
Matching Networks*, ECCV 2020, Table 1).

Encoder:

- a siamese feature tower on both images (shared weights): three stride-2 convolutions to 1/8
  resolution (5x5 with 16 channels, then 3x3 with 32; StereoNet: three 5x5), four 3x3 residual
  blocks by default (StereoNet: six; see ``depth``), a 3x3 convolution (``32 * width`` channels);
- a *group-wise cosine* cost volume (GwcNet's group correlation, Guo et al. CVPR 2019, with each
  group's features normalised to unit length so that a cost is a cosine in [-1, 1] whatever the
  image's contrast): ``c[g, d, y, x] = cos(f_L^g(y, x), f_R^g(y, x - d))`` for d = 0 .. D - 1,
  D = ``maxdisp / 8``, 0 where x - d leaves the image;
- four 3x3x3 convolutions by default (:class:`DisparityConv`, 8 channels) aggregate it to one matching score
  per disparity: the *latent* ``cost`` ``[B, D, H/8, W/8]`` (disparity as channels), the code the
  GP prior fuses;
- two small guide-feature maps of the left image, ``guide4`` (1/4) and ``guide2`` (1/2), which
  the refinement reads (fusable levels too).

Decoder: the soft argmin of ``cost`` gives disparity at 1/8; StereoNet's hierarchical refinement
then upsamples it to 1/4 and 1/2, each time adding a residual predicted from the upsampled
disparity and the guide features (and, with ``fine_radius`` r > 0, at 1/4 a second, narrow cost
volume: the group-wise cosine of the left and right tower features at 1/4, the right ones sampled at
the upsampled disparity plus -r .. r quarter-resolution pixels, :func:`fine_cost_volume`, on a 1x1
projection of them to 16 channels in 4 groups) by dilated residual blocks (by default dilations 1, 2, 4, 1 at
1/4 and 1, 2 at 1/2, 16 and 8 channels; StereoNet's 1, 2, 4, 8, 1, 1 at 32 channels cost a CPU 4x more); the
output is the 1/2 map upsampled x2 bilinearly. Every disparity is kept in pixels of the input
resolution (positive for x_right = x_left - d), not clamped.

Conventions (ours where the paper is silent or differs): leaky ReLU 0.2 after every convolution but
the last of each head, no batch norm (frames must not interact; StereoNet's batch norm is dropped),
ImageNet normalisation of the input, the group-wise cosine volume instead of StereoNet's feature
difference (8x fewer channels for the 3D convolutions, and contrast-invariant).

Training: ``decode(..., multiscale=True)`` returns the full-resolution output, the 1/4 refined map
and the 1/8 soft argmin, all in px of the input, with loss weights
:data:`STEREONET_MULTISCALE_WEIGHTS`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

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

__all__ = ["DEFAULT_DEPTH", "STEREONET_MULTISCALE_WEIGHTS", "DisparityConv", "StereoNet", "checked_depth",
           "depth_problem", "fine_cost_volume", "group_cosine_cost_volume", "soft_argmin"]

# Loss weight of each multiscale output (full resolution, 1/4 refined, 1/8 soft argmin); StereoNet sums
# the loss of every stage, the finest weighted most here.
STEREONET_MULTISCALE_WEIGHTS = (0.5, 0.3, 0.2)
_STRIDE = 8  # the cost volume's resolution: 1/8
# dilations of the refinement's residual blocks at 1/4 and 1/2 (StereoNet: 1, 2, 4, 8, 1, 1 at each;
# fewer here, a CPU's budget)
_REFINE_DILATIONS = {4: (1, 2, 4, 1), 2: (1, 2)}
# the default depth of each stage (see StereoNet's ``depth``), the least and the most each may have
DEFAULT_DEPTH = {"tower": 4, "aggregation": 4, "refine4": len(_REFINE_DILATIONS[4]),
                 "refine2": len(_REFINE_DILATIONS[2])}
_MIN_DEPTH = {"tower": 0, "aggregation": 2, "refine4": 0, "refine2": 0}
_MAX_DEPTH = {"refine4": DEFAULT_DEPTH["refine4"], "refine2": DEFAULT_DEPTH["refine2"]}  # one block per dilation
_LEAK = 0.2
_FINE_CHANNELS, _FINE_GROUPS = 16, 4  # the fine cost volume's features (a projection of the tower's 32) and groups


def group_cosine_cost_volume(left: Tensor, right: Tensor, levels: int, groups: int) -> Tensor:
    """Group-wise cosine cost: features [B, C, h, w] -> [B, levels, G, h, w] (disparity-major).

    ``out[b, d, g, y, x]`` is the cosine of the g-th group of C / G channels of ``left`` at (y, x)
    and of ``right`` at (y, x - d); 0 where x - d < 0. In memory it is [B, levels, h, w, G], groups
    innermost, the layout :class:`DisparityConv` reads.
    """
    batch, channels, height, width = _feature_pair_shape(left, right, groups, "cost volume")

    def unit_groups(features: Tensor) -> Tensor:  # [B, h, w, G, C/G], each group of unit length
        grouped = features.permute(0, 2, 3, 1).reshape(batch, height, width, groups, channels // groups)
        return F.normalize(grouped, dim=-1)

    left_unit, right_unit = unit_groups(left), unit_groups(right)
    # built channels-innermost [B, D, h, w, G] (what DisparityConv reads without a copy), returned as
    # a [B, D, G, h, w] view of it
    volume = left.new_zeros(batch, levels, height, width, groups)
    for d in range(min(levels, width)):  # a disparity wider than the map has nothing to compare: 0
        volume[:, d, :, d:] = (left_unit[:, :, d:] * right_unit[:, :, : width - d]).sum(-1)
    return volume.permute(0, 1, 4, 2, 3)


def fine_cost_volume(left: Tensor, right: Tensor, disparity: Tensor, radius: int, groups: int) -> Tensor:
    """Group-wise cosine cost around a disparity: features [B, C, h, w] -> [B, G (2r + 1), h, w].

    ``out[b, g (2r + 1) + r + k, y, x]`` compares the g-th group of C / G channels of ``left`` at
    (y, x) with that of ``right`` at (y, x - disparity[b, 0, y, x] - k), for k = -r .. r:
    ``disparity`` [B, 1, h, w] is in pixels of the feature maps. At integer positions it is the
    cosine of the two groups; between them, the linear interpolation of the cosines at the two
    neighbouring columns (each group of ``right`` is normalised, then sampled bilinearly), a column
    outside the map counting 0 (so the cost fades to 0 within a pixel of the border). Computed in
    float32 at least (a bf16 grid would misplace columns beyond 256); returned in ``left``'s dtype.
    """
    batch, channels, height, width = _feature_pair_shape(left, right, groups, "fine cost volume")
    if disparity.shape != (batch, 1, height, width):
        raise ValueError(f"fine cost volume expects a disparity [B, 1, h, w] = {(batch, 1, height, width)}, "
                         f"got {tuple(disparity.shape)}")
    dtype = left.dtype
    left, right, disparity = (t.to(torch.promote_types(dtype, torch.float32)) for t in (left, right, disparity))
    per_group = channels // groups
    left_unit = _unit(left.reshape(batch, groups, per_group, 1, height, width), dim=2)
    right_unit = _unit(right.reshape(batch, groups, per_group, height, width), dim=2).reshape(right.shape)
    offsets = torch.arange(-radius, radius + 1, device=left.device, dtype=left.dtype).view(1, -1, 1, 1)
    x = torch.arange(width, device=left.device, dtype=left.dtype).view(1, 1, 1, width)
    y = torch.arange(height, device=left.device, dtype=left.dtype).view(1, 1, height, 1)
    sample_x = x - disparity - offsets  # [B, 2r + 1, h, w] px
    # grid_sample's coordinates (align_corners=False: pixel j's centre is (2j + 1) / size - 1), the
    # 2r + 1 offsets stacked along the height so that one call samples them all
    grid = torch.stack([(2 * sample_x + 1) / width - 1, ((2 * y + 1) / height - 1).expand_as(sample_x)], dim=-1)
    sampled = F.grid_sample(right_unit, grid.reshape(batch, -1, width, 2), mode="bilinear", padding_mode="zeros",
                            align_corners=False)  # [B, C, (2r + 1) h, w]
    sampled = sampled.reshape(batch, groups, per_group, 2 * radius + 1, height, width)
    return (left_unit * sampled).sum(2).reshape(batch, groups * (2 * radius + 1), height, width).to(dtype)


def _feature_pair_shape(left: Tensor, right: Tensor, groups: int, volume: str) -> tuple[int, int, int, int]:
    """[B, C, h, w] of two feature maps of one shape whose C splits into ``groups``; else ValueError."""
    if left.shape != right.shape or left.dim() != 4:
        raise ValueError(f"{volume} expects two feature maps [B, C, h, w] of one shape, got "
                         f"{tuple(left.shape)} and {tuple(right.shape)}")
    if left.shape[1] % groups:
        raise ValueError(f"{volume}: {left.shape[1]} channels do not split into {groups} groups")
    return tuple(left.shape)


def _unit(x: Tensor, dim: int, eps: float = 1e-12) -> Tensor:
    """``F.normalize(x, dim=dim, eps=eps)``, as x / sqrt(max(sum of squares, eps²)): on a CPU ~50x faster
    than it when ``dim`` is not the innermost one."""
    return x * (x * x).sum(dim, keepdim=True).clamp_min(eps * eps).rsqrt()


class DisparityConv(nn.Module):
    """A 3x3x3 convolution of a disparity-major volume [B, D, C, h, w] -> [B, D, C', h, w].

    Exactly ``nn.Conv3d(C, C', 3, padding=1)`` on the volume ``[B, C, D, h, w]``, computed as one 2-D
    convolution of every disparity slice whose ``3 C'`` outputs are the kernel's three disparity
    taps, then ``out[d] = tap0[d - 1] + tap1[d] + tap2[d + 1]`` (zero beyond the range): a CPU runs
    2-D convolutions ~8x faster than 3-D ones, and three taps as outputs ~1.5x faster than three
    neighbours stacked as inputs. ``weight`` is the Conv3d layout ``[C', C, 3, 3, 3]`` (kernel axes
    disparity, y, x).
    """

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, 3, 3, 3))
        self.bias = nn.Parameter(torch.zeros(out_channels))

    def forward(self, volume: Tensor) -> Tensor:
        batch, levels, channels, height, width = volume.shape
        out_channels = self.weight.shape[0]
        # every slice as an image, channels innermost in memory ([B, D, h, w, C]: a free view of what
        # group_cosine_cost_volume and this layer return), the layout a CPU's convolutions at these
        # few channels run ~2x faster on
        images = volume.permute(0, 1, 3, 4, 2).reshape(batch * levels, height, width, channels).permute(0, 3, 1, 2)
        taps = self.weight.permute(2, 0, 1, 3, 4).reshape(3 * out_channels, channels, 3, 3)  # [3C', C, 3, 3]
        y = F.conv2d(images, taps, padding=1).permute(0, 2, 3, 1).reshape(batch, levels, height, width, 3, out_channels)
        out = y[..., 1, :] + self.bias  # a new tensor: the in-place sums below leave y for autograd
        out[:, 1:] += y[:, :-1, ..., 0, :]  # tap 0 reads slice d - 1
        out[:, :-1] += y[:, 1:, ..., 2, :]  # tap 2 reads slice d + 1
        return out.permute(0, 1, 4, 2, 3)


def soft_argmin(scores: Tensor) -> Tensor:
    """Matching scores [B, D, h, w] (higher = better) -> expected disparity index [B, 1, h, w]."""
    return disparity_regression(F.softmax(scores, dim=1)).unsqueeze(1)


def _conv(in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1,
          dilation: int = 1) -> nn.Sequential:
    padding = dilation * (kernel_size - 1) // 2
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, kernel_size, stride, padding, dilation),
        nn.LeakyReLU(_LEAK, inplace=True),
    )


class _ResidualBlock(nn.Module):
    """x + conv(leaky(conv(x))), then leaky ReLU; 3x3 with the given dilation."""

    def __init__(self, channels: int, dilation: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=dilation, dilation=dilation)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=dilation, dilation=dilation)

    def forward(self, x: Tensor) -> Tensor:
        y = self.conv2(F.leaky_relu(self.conv1(x), _LEAK))
        return F.leaky_relu(x + y, _LEAK)


class _Refinement(nn.Module):
    """StereoNet's refinement: (disparity [B, 1, h, w] px, guide maps [B, c_i, h, w]) -> refined disparity px."""

    def __init__(self, guide_channels: int, channels: int, scale: float, dilations: tuple[int, ...]):
        super().__init__()
        self.scale = scale  # px of the input that map to an input value of 1
        self.head = _conv(1 + guide_channels, channels)
        self.blocks = nn.Sequential(*[_ResidualBlock(channels, d) for d in dilations])
        self.out = nn.Conv2d(channels, 1, 3, padding=1)

    def forward(self, disparity: Tensor, *guides: Tensor) -> Tensor:
        """guides: the guide features, then any further inputs (a fine cost volume); their channels sum to c."""
        # channels-last, as the tower: these 8-16-channel (dilated) convolutions run ~3x faster on it
        x = torch.cat([disparity / self.scale, *guides], dim=1).contiguous(memory_format=torch.channels_last)
        return disparity + self.scale * self.out(self.blocks(self.head(x)))


@dataclass
class StereoNetOptions(ArchitectureOptions):
    """``[model]`` options of ``mipstereo train`` for ``name = "stereonet"``."""

    maxdisp: int = 192  # disparity range in px at full resolution: 24 cost levels at 1/8, as PSMNet's range
    width: float = 0.0  # channel multiplier; 0 = 1.0, the size its tests and bundled models were measured at
    groups: int = 8  # channel groups of the cosine cost volume: GwcNet's choice for 32 feature channels
    fine_radius: int = 0  # r > 0 adds the narrow 1/4 cost volume (2r + 1 candidates); 0 = StereoNet's refinement
    # tower blocks, aggregation layers and refinement blocks per stage, e.g. {tower = 2, aggregation = 3};
    # {} = DEFAULT_DEPTH; a shallower one can start from a deeper init (mipstereo.training.growth)
    depth: dict[str, int] = field(default_factory=dict)

    def check(self) -> None:
        if self.width < 0:
            raise ValueError(f"width must be > 0, or 0 for the architecture's default, got {self.width}")
        if self.fine_radius < 0:
            raise ValueError(f"fine_radius must be >= 0, got {self.fine_radius}")
        problem = depth_problem(self.depth)
        if problem:
            stage, message = problem
            raise ValueError(f"depth.{stage} {message}" if stage else f"depth has {message}")

    def resolved(self) -> StereoNetOptions:
        return StereoNetOptions(self.maxdisp, self.width or 1.0, self.groups, self.fine_radius,
                                checked_depth(self.depth))

    def build_kwargs(self) -> dict[str, Any]:
        """As the base, but ``depth`` as given (the network merges it into DEFAULT_DEPTH itself)."""
        return {**super().build_kwargs(), "depth": dict(self.depth)}


@register_model("stereonet", options=StereoNetOptions, loss="l1")  # L1, as DispNetC (StereoNet: robust L1)
class StereoNet(nn.Module):
    """The cost-volume network with the fusable-network protocol (:mod:`mipstereo.models.protocol`).

    maxdisp: disparity range 0 .. maxdisp - 8 px at full resolution; a positive multiple of 8
        (the cost volume has maxdisp / 8 levels at 1/8 resolution).
    width: channel multiplier of the feature tower (32 channels at 1.0; its first layer 16), the
        aggregation (8), the refinement at 1/4 (16) and at 1/2 (8, also the guides'), each at least 8.
    groups: channel groups of the cosine cost volume; must divide the feature channels.
    fine_radius: r > 0 gives the refinement at 1/4 a second, narrow cost volume
        (:func:`fine_cost_volume`, 2r + 1 candidates 4 input px apart around the upsampled disparity,
        from a 1x1 projection ``match4`` of the tower's 1/4 features, which ``encode`` then also
        returns as ``left4`` and ``right4``); 0, StereoNet's refinement, reads the left image only.
    depth: ``{"tower": n, "aggregation": n, "refine4": n, "refine2": n}``, any subset: the tower's
        residual blocks (default 4, at least 0), the aggregation's 3x3x3 layers (4, at least 2: the
        first reads the groups, the last gives the score), and the refinements' residual blocks (the
        first n of the dilations 1, 2, 4, 1 at 1/4 and of 1, 2 at 1/2; at least 0). A shallower network
        is faster; :func:`mipstereo.training.growth.shallower_state` starts one from a deeper one's
        weights.
    """

    name = "stereonet"
    size_multiple = _STRIDE
    multiscale_weights = STEREONET_MULTISCALE_WEIGHTS
    # the tensors fusion may fuse, latent first, with their stride in input pixels
    fusion_levels = {"cost": 8, "guide4": 4, "guide2": 2}
    disparity_levels = ("cost",)  # its channels: the D = maxdisp / 8 disparity hypotheses, 8 px apart
    # features[:tower_stem] are the three strided convolutions; the residual blocks and a convolution follow
    tower_stem = 3

    def __init__(self, maxdisp: int = 192, width: float = 1.0, groups: int = 8, fine_radius: int = 0,
                 depth: Mapping[str, int] | None = None):
        super().__init__()
        if isinstance(maxdisp, bool) or int(maxdisp) != maxdisp or maxdisp < _STRIDE or maxdisp % _STRIDE:
            raise ValueError(f"stereonet: maxdisp must be a positive multiple of {_STRIDE}, got {maxdisp!r}")
        first, features, aggregation, refine4, refine2 = (
            scale_channels(n, width) for n in (16, 32, 8, 16, 8)
        )
        if isinstance(groups, bool) or int(groups) != groups or groups < 1 or features % groups:
            raise ValueError(
                f"stereonet: groups must be a positive divisor of the {features} feature channels, got {groups!r}"
            )
        if isinstance(fine_radius, bool) or int(fine_radius) != fine_radius or fine_radius < 0:
            raise ValueError(f"stereonet: fine_radius must be a non-negative integer, got {fine_radius!r}")
        self.depth = checked_depth(depth)
        self.config = {"maxdisp": int(maxdisp), "width": float(width), "groups": int(groups)}
        if fine_radius:  # only when used: the checkpoints written before it existed load unchanged
            self.config["fine_radius"] = int(fine_radius)
        if self.depth != DEFAULT_DEPTH:  # likewise
            self.config["depth"] = dict(self.depth)
        self.fine_radius = int(fine_radius)
        self.maxdisp = int(maxdisp)  # the training loss ignores ground truth at or beyond it
        self.levels = self.maxdisp // _STRIDE
        self.groups = int(groups)
        self.features = nn.Sequential(
            _conv(3, first, 5, 2),
            _conv(first, features, 3, 2),
            _conv(features, features, 3, 2),
            *[_ResidualBlock(features) for _ in range(self.depth["tower"])],
            nn.Conv2d(features, features, 3, padding=1),
        )
        self.aggregation = nn.ModuleList([
            DisparityConv(self.groups, aggregation),
            *[DisparityConv(aggregation, aggregation) for _ in range(self.depth["aggregation"] - 2)],
            DisparityConv(aggregation, 1),
        ])
        self.guide_channels = refine2
        self.guide2 = nn.Sequential(_conv(3, refine2, 3, 2), _conv(refine2, refine2))
        self.guide4 = nn.Sequential(_conv(refine2, refine2, 3, 2), _conv(refine2, refine2))
        self.fine_groups = _FINE_GROUPS
        self.fine_channels = self.fine_groups * (2 * self.fine_radius + 1) if self.fine_radius else 0
        if self.fine_radius:
            self.match4 = nn.Conv2d(features, _FINE_CHANNELS, 1)
        self.refine4 = _Refinement(refine2 + self.fine_channels, refine4, float(maxdisp) / 4,
                                   _REFINE_DILATIONS[4][: self.depth["refine4"]])
        self.refine2 = _Refinement(refine2, refine2, float(maxdisp) / 4, _REFINE_DILATIONS[2][: self.depth["refine2"]])
        self._init_weights()

    def _init_weights(self) -> None:
        for module in self.modules():
            if isinstance(module, nn.Conv2d | DisparityConv):
                nn.init.kaiming_normal_(module.weight, a=_LEAK, nonlinearity="leaky_relu")
                nn.init.zeros_(module.bias)
        for refinement in (self.refine4, self.refine2):  # start as plain upsampling
            nn.init.zeros_(refinement.out.weight)
        if self.fine_channels:  # the fine cost's weights start at zero: see mipstereo.training.growth
            nn.init.zeros_(self.refine4.head[0].weight[:, -self.fine_channels:])

    def encode(self, left: Tensor, right: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """Images [B, 3, H, W] in [0, 1] -> latent ``cost`` [B, maxdisp/8, H/8, W/8] and the guides.

        skips: ``guide4`` [B, c, H/4, W/4] and ``guide2`` [B, c, H/2, W/2] of the left image; with
        ``fine_radius`` > 0 also the matching features at 1/4, ``left4`` and ``right4`` [B, 16, H/4, W/4].
        """
        check_stereo_pair(left, right, self.size_multiple, self.name)
        batch = left.shape[0]
        normalized = self.prepare(left, right)
        # one pass: shared weights, no batch statistics; the first two layers give the 1/4 features
        quarter = self.features[:2](normalized)
        features = self.features[2:](quarter)
        volume = group_cosine_cost_volume(features[:batch], features[batch:], self.levels, self.groups)
        cost = self.aggregate(volume).contiguous()
        guide2 = self.guide2(normalized[:batch])
        guide4 = self.guide4(guide2)
        skips = {"guide4": guide4.contiguous(), "guide2": guide2.contiguous()}
        if self.fine_radius:
            match = self.match4(quarter)
            skips["left4"], skips["right4"] = match[:batch].contiguous(), match[batch:].contiguous()
        return cost, skips

    @staticmethod
    def prepare(left: Tensor, right: Tensor) -> Tensor:
        """Both views [B, 3, H, W] in [0, 1] -> one ImageNet-normalised batch [2B, 3, H, W], channels-last
        in memory (the CPU's convolutions at these few channels run ~1.7x faster on it)."""
        return imagenet_normalize(torch.cat([left, right], dim=0)).contiguous(memory_format=torch.channels_last)

    def aggregate(self, volume: Tensor) -> Tensor:
        """Cost volume [B, D, G, h, w] -> one matching score per disparity [B, D, h, w] (the latent)."""
        for layer in self.aggregation[:-1]:
            volume = F.leaky_relu(layer(volume), _LEAK)
        return self.aggregation[-1](volume)[:, :, 0]

    def decode(
        self, latent: Tensor, skips: Mapping[str, Tensor], multiscale: bool = False
    ) -> Tensor | list[Tensor]:
        """Latent [B, D, h, w] and guides -> disparity [B, 8h, 8w] px (``[full, 1/4, 1/8]`` if ``multiscale``)."""
        guide4, guide2 = self._check_decoder_inputs(latent, skips)
        coarse = _STRIDE * soft_argmin(latent)  # [B, 1, H/8, W/8], px of the input
        upsampled = _upsample(coarse, guide4.shape[-2:])
        inputs4 = [guide4]
        if self.fine_radius:  # sampled where the coarse estimate points; no gradient through the sampling position
            inputs4.append(fine_cost_volume(skips["left4"], skips["right4"], upsampled.detach() / 4,
                                            self.fine_radius, self.fine_groups))
        quarter = self.refine4(upsampled, *inputs4)
        half = self.refine2(_upsample(quarter, guide2.shape[-2:]), guide2)
        disparity = _upsample(half, (2 * half.shape[-2], 2 * half.shape[-1]))[:, 0]
        if not multiscale:
            return disparity
        return [disparity, quarter[:, 0], coarse[:, 0]]

    def forward(self, left: Tensor, right: Tensor) -> Tensor:
        """Disparity [B, H, W] in px of the left image; ``decode(*encode(left, right))``."""
        return self.decode(*self.encode(left, right))

    def _check_decoder_inputs(self, latent: Tensor, skips: Mapping[str, Tensor]) -> tuple[Tensor, Tensor]:
        if not isinstance(latent, Tensor) or latent.dim() != 4 or latent.shape[1] != self.levels:
            got = tuple(latent.shape) if isinstance(latent, Tensor) else type(latent).__name__
            raise ValueError(f"stereonet.decode: expected latent cost [B, {self.levels}, h, w], got {got}")
        batch, _, height, width = latent.shape
        expected = {
            "guide4": (batch, self.guide_channels, 2 * height, 2 * width),
            "guide2": (batch, self.guide_channels, 4 * height, 4 * width),
        }
        if self.fine_radius:
            expected["left4"] = expected["right4"] = (batch, _FINE_CHANNELS, 2 * height, 2 * width)
        check_skips(skips, expected, self.name)
        return skips["guide4"], skips["guide2"]


def depth_problem(depth: Mapping[str, int]) -> tuple[str, str] | None:
    """What is wrong with a StereoNet ``depth``: (stage, message), stage "" for unknown stages; None if fine."""
    unknown = sorted(set(depth) - set(DEFAULT_DEPTH))
    if unknown:
        return "", f"unknown depth stage(s) {unknown}; stages: {', '.join(DEFAULT_DEPTH)}"
    for stage, n in depth.items():
        most = _MAX_DEPTH.get(stage)
        if isinstance(n, bool) or not isinstance(n, int) or n < _MIN_DEPTH[stage] or (most is not None and n > most):
            bound = f"{_MIN_DEPTH[stage]} .. {most}" if most is not None else f">= {_MIN_DEPTH[stage]}"
            return stage, f"must be an integer {bound}, got {n!r}"
    return None


def checked_depth(depth: Mapping[str, int] | None) -> dict[str, int]:
    """``depth`` merged into :data:`DEFAULT_DEPTH`; ValueError naming a stage that is unknown or out of range."""
    depth = dict(depth or {})
    problem = depth_problem(depth)
    if problem:
        stage, message = problem
        raise ValueError(f"stereonet: depth[{stage!r}] {message}" if stage else f"stereonet: {message}")
    return {**DEFAULT_DEPTH, **depth}


def _upsample(disparity: Tensor, size: tuple[int, int] | torch.Size) -> Tensor:
    """Disparity [B, 1, h, w] px of the input -> [B, 1, *size], bilinear (values unchanged)."""
    return F.interpolate(disparity, size=tuple(size), mode="bilinear", align_corners=False)
