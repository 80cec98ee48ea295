"""RAFT-Stereo (Lipson, Teed & Deng, 3DV 2021), state_dict-compatible with the official checkpoints.

Written from the paper and the published layout (``tests/data/raft_stereo_state_dicts.tsv``: every
key and shape of the official standard and realtime models, princeton-vl/RAFT-Stereo): module
names, shapes and the order of concatenations are the official ones, so the released files load
(``mipstereo.models.load("raft-stereo", checkpoint="raftstereo-middlebury.pth")``).

Pipeline, at ``f = 2**n_downsample`` (4 standard, 8 realtime):

- ``fnet``: a residual feature encoder (instance norm) on both images -> 256-channel maps at 1/f;
  the realtime model has none (``shared_backbone``): the context encoder runs on both images and a
  small head ``conv2`` makes the matching features from its 1/f trunk.
- ``cnet``: the context encoder (batch or instance norm) on the left image, with two heads per GRU
  level (1/f, 2/f, 4/f): a hidden-state head (``tanh`` -> the initial GRU state) and a context head
  (``relu`` -> ``context_zqr_convs`` -> the constant z, r, q biases of that level's GRU).
- a 1-D correlation pyramid along x (:mod:`mipstereo.models.raft_corr`), looked up at the current
  estimate.
- ``update_block``: ``n_gru_layers`` ConvGRUs (``gru08``/``gru16``/``gru32`` are the official
  names of the levels at 1/f, 2/f, 4/f), coupled by pooling down and bilinear interpolation up; the
  finest one also reads the motion features (correlation + current flow). A flow head predicts an
  update of the x flow, a mask head the weights of the convex upsampling to full resolution.
  ``slow_fast_gru`` runs the coarse GRUs once or twice more per iteration before the finest one.

Split for fusion (the protocol of :mod:`mipstereo.models.protocol`), at level ``i`` of stride
``f * 2**i``:

- ``encode`` = both encoders, everything before the iterations. latent = ``context0``, the finest
  level's context features after their ReLU ``[B, 128, H/f, W/f]`` (what every iteration's GRU reads,
  fixed over the iterations). skips: ``context1``, ``context2`` (coarser levels' context), ``hidden0``
  ... (the initial GRU states, ``tanh`` of the hidden heads, per level), ``fmap_left``,
  ``fmap_right`` (the 256-channel matching features the correlation volume is built from; not
  fusion levels).
- ``decode`` = the context convolutions, the correlation volume, ``iters`` iterations and convex
  upsampling. With no prior ``forward`` is the official test-mode forward, negated: disparity in px.

Faithfulness notes:

- input RGB in [0, 1] is mapped to ``2 x - 1`` (the official ``2 (x / 255) - 1`` of [0, 255] input);
- the official loop detaches the coordinates every iteration (no gradient through the estimate
  that indexes the volume) and zeroes the y component of each update; kept;
- ``hidden_dims`` are per level, finest first; the official code indexes them inconsistently
  between levels and so only works with equal dims, which every release uses;
- the official ``ResidualBlock`` registers its shortcut norm twice (``norm3`` and
  ``downsample.1``), so both keys are in the state_dict; kept;
- official instance norms have no affine parameters: the ``iraftstereo_rvc`` file (instance
  context norm) has no ``cnet.*norm*`` keys, which is how ``load`` tells it apart.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mipstereo.models.blocks import check_stereo_pair, scale_channels
from mipstereo.models.raft_corr import CORRELATION_IMPLEMENTATIONS, Correlation1D, convex_upsample, correlation_pyramid
from mipstereo.models.registry import ArchitectureOptions, register_model

__all__ = [
    "RAFT_STEREO_GAMMA",
    "RAFTStereo",
    "RAFTStereoOptions",
    "RAFTStereoRealtimeOptions",
    "build_raft_stereo",
    "build_raft_stereo_realtime",
    "raft_stereo_config_from_state_dict",
    "raft_stereo_variant_of",
]

RAFT_STEREO_GAMMA = 0.9  # the sequence loss's decay per iteration (RAFT, RAFT-Stereo)
_NORMS = ("batch", "instance", "none")
_FEATURE_CHANNELS = 256  # channels of the matching features
_MOTION_CHANNELS = 128  # output of the motion encoder: 126 learned + the 2 flow channels


def _norm(kind: str, channels: int) -> nn.Module:
    """The official norm choices: BatchNorm2d, InstanceNorm2d without affine parameters, or none."""
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "instance":
        return nn.InstanceNorm2d(channels)
    return nn.Sequential()


class ResidualBlock(nn.Module):
    """conv3x3 -> norm -> ReLU -> conv3x3 -> norm -> ReLU, plus the (projected) input, then ReLU.

    A 1x1 projection + norm (``downsample``, its norm also registered as ``norm3``) when the stride
    or the channel count changes. [B, C_in, H, W] -> [B, C_out, H/stride, W/stride].
    """

    def __init__(self, in_channels: int, out_channels: int, norm: str, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, padding=1, stride=stride)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=1)
        self.relu = nn.ReLU(inplace=True)
        self.norm1 = _norm(norm, out_channels)
        self.norm2 = _norm(norm, out_channels)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_channels != out_channels:
            self.norm3 = _norm(norm, out_channels)
            self.downsample = nn.Sequential(nn.Conv2d(in_channels, out_channels, 1, stride=stride), self.norm3)

    def forward(self, x: Tensor) -> Tensor:
        y = self.relu(self.norm1(self.conv1(x)))
        y = self.relu(self.norm2(self.conv2(y)))
        shortcut = x if self.downsample is None else self.downsample(x)
        return self.relu(shortcut + y)


def _stage(in_channels: int, out_channels: int, norm: str, stride: int) -> nn.Sequential:
    """Two residual blocks, the first one strided."""
    return nn.Sequential(
        ResidualBlock(in_channels, out_channels, norm, stride), ResidualBlock(out_channels, out_channels, norm, 1)
    )


def _trunk_strides(n_downsample: int) -> tuple[int, int, int]:
    """Strides of conv1, layer2, layer3 (the official rule): the trunk's output is at 1/2**n_downsample."""
    return 1 + (n_downsample > 2), 1 + (n_downsample > 1), 1 + (n_downsample > 0)


def encoder_channels(width: float) -> tuple[int, int, int, int]:
    """Channels of the encoders' stages (64, 96, 128 at ``width`` 1, the official) and of the matching
    features (256), each scaled by ``width`` and at least 8."""
    return tuple(scale_channels(n, width) for n in (64, 96, 128, _FEATURE_CHANNELS))


def _init_encoder(module: nn.Module) -> None:
    """The official initialisation of the encoders: He-normal (fan-out) convolutions, unit norms."""
    for layer in module.modules():
        if isinstance(layer, nn.Conv2d):
            nn.init.kaiming_normal_(layer.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(layer, nn.BatchNorm2d | nn.InstanceNorm2d) and layer.weight is not None:
            nn.init.ones_(layer.weight)
            nn.init.zeros_(layer.bias)


def _add_trunk(encoder: nn.Module, n_downsample: int, norm: str, width: float) -> tuple[int, int]:
    """The residual trunk both encoders start with, as the official layout names it (``norm1``, ``conv1``,
    ``layer1``-``layer3``, registered in this order): RGB -> 1/f. Returns (its channels, the feature
    encoder's output channels)."""
    stride1, stride2, stride3 = _trunk_strides(n_downsample)
    c1, c2, c3, out_channels = encoder_channels(width)
    encoder.norm1 = _norm(norm, c1)
    encoder.conv1 = nn.Conv2d(3, c1, 7, stride=stride1, padding=3)
    encoder.relu1 = nn.ReLU(inplace=True)
    encoder.layer1 = _stage(c1, c1, norm, 1)
    encoder.layer2 = _stage(c1, c2, norm, stride2)
    encoder.layer3 = _stage(c2, c3, norm, stride3)
    return c3, out_channels


class FeatureEncoder(nn.Module):
    """The matching-feature encoder (``fnet``): RGB [B, 3, H, W] -> [B, 256 w, H/f, W/f], instance norm.

    width: channel multiplier of every layer (:func:`encoder_channels`; 1 = official).
    """

    def __init__(self, n_downsample: int, norm: str = "instance", width: float = 1.0):
        super().__init__()
        c3, out_channels = _add_trunk(self, n_downsample, norm, width)
        self.conv2 = nn.Conv2d(c3, out_channels, 1)
        _init_encoder(self)

    def forward(self, x: Tensor) -> Tensor:
        x = self.relu1(self.norm1(self.conv1(x)))
        return self.conv2(self.layer3(self.layer2(self.layer1(x))))


class ContextEncoder(nn.Module):
    """The context encoder (``cnet``): a residual trunk to 1/f and two stages more (2/f, 4/f).

    At each of the three levels one head per output group (the hidden-state and the context
    groups): at 1/f and 2/f a residual block + conv3x3 (``outputs08``, ``outputs16``), at 4/f a conv3x3
    (``outputs32``). ``forward`` returns the heads of the first ``levels`` levels and the trunk.
    width: channel multiplier of the trunk and the heads' blocks (:func:`encoder_channels`; 1 = official).
    """

    def __init__(self, head_channels: Sequence[Sequence[int]], norm: str, n_downsample: int, width: float = 1.0):
        super().__init__()
        c3, _ = _add_trunk(self, n_downsample, norm, width)
        self.layer4 = _stage(c3, c3, norm, 2)
        self.layer5 = _stage(c3, c3, norm, 2)
        self.outputs08 = nn.ModuleList(
            nn.Sequential(ResidualBlock(c3, c3, norm, 1), nn.Conv2d(c3, dims[0], 3, padding=1))
            for dims in head_channels
        )
        self.outputs16 = nn.ModuleList(
            nn.Sequential(ResidualBlock(c3, c3, norm, 1), nn.Conv2d(c3, dims[1], 3, padding=1))
            for dims in head_channels
        )
        self.outputs32 = nn.ModuleList(nn.Conv2d(c3, dims[2], 3, padding=1) for dims in head_channels)
        _init_encoder(self)

    def trunk(self, x: Tensor) -> Tensor:
        """RGB [B, 3, H, W] -> the 1/f trunk [B, 128 w, H/f, W/f]."""
        x = self.relu1(self.norm1(self.conv1(x)))
        return self.layer3(self.layer2(self.layer1(x)))

    def heads(self, trunk: Tensor, levels: int) -> list[list[Tensor]]:
        """Per level (finest first, ``levels`` of them) the outputs of every head group."""
        outputs = [[head(trunk) for head in self.outputs08]]
        coarse = trunk
        for stage, heads in ((self.layer4, self.outputs16), (self.layer5, self.outputs32))[: levels - 1]:
            coarse = stage(coarse)
            outputs.append([head(coarse) for head in heads])
        return outputs


class ConvGRU(nn.Module):
    """A convolutional GRU whose gates also get constant context biases cz, cr, cq.

    h: [B, C_h, H, W]; inputs concatenated on channels -> [B, C_in, H, W]; returns the new h.
    """

    def __init__(self, hidden: int, inputs: int):
        super().__init__()
        self.convz = nn.Conv2d(hidden + inputs, hidden, 3, padding=1)
        self.convr = nn.Conv2d(hidden + inputs, hidden, 3, padding=1)
        self.convq = nn.Conv2d(hidden + inputs, hidden, 3, padding=1)

    def forward(self, h: Tensor, context: Sequence[Tensor], *inputs: Tensor) -> Tensor:
        cz, cr, cq = context
        x = torch.cat(inputs, dim=1)
        hx = torch.cat([h, x], dim=1)
        z = torch.sigmoid(self.convz(hx) + cz)
        r = torch.sigmoid(self.convr(hx) + cr)
        q = torch.tanh(self.convq(torch.cat([r * h, x], dim=1)) + cq)
        return (1 - z) * h + z * q


class MotionEncoder(nn.Module):
    """Correlation [B, levels(2r+1), H, W] and flow [B, 2, H, W] -> motion features [B, 128, H, W].

    126 learned channels followed by the flow itself.
    """

    def __init__(self, corr_channels: int):
        super().__init__()
        self.convc1 = nn.Conv2d(corr_channels, 64, 1)
        self.convc2 = nn.Conv2d(64, 64, 3, padding=1)
        self.convf1 = nn.Conv2d(2, 64, 7, padding=3)
        self.convf2 = nn.Conv2d(64, 64, 3, padding=1)
        self.conv = nn.Conv2d(128, _MOTION_CHANNELS - 2, 3, padding=1)

    def forward(self, flow: Tensor, corr: Tensor) -> Tensor:
        corr_features = F.relu(self.convc2(F.relu(self.convc1(corr))))
        flow_features = F.relu(self.convf2(F.relu(self.convf1(flow))))
        features = F.relu(self.conv(torch.cat([corr_features, flow_features], dim=1)))
        return torch.cat([features, flow], dim=1)


class FlowHead(nn.Module):
    """Hidden state [B, C, H, W] -> flow update [B, 2, H, W] (coarse px)."""

    def __init__(self, hidden: int, channels: int = 256):
        super().__init__()
        self.conv1 = nn.Conv2d(hidden, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, 2, 3, padding=1)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, h: Tensor) -> Tensor:
        return self.conv2(self.relu(self.conv1(h)))


def _pool2x(x: Tensor) -> Tensor:
    return F.avg_pool2d(x, 3, stride=2, padding=1)


def _resize_to(x: Tensor, like: Tensor) -> Tensor:
    return F.interpolate(x, like.shape[2:], mode="bilinear", align_corners=True)


class MultiLevelUpdate(nn.Module):
    """The update block: GRUs at three levels (always built, ``n_gru_layers`` used), motion encoder, heads.

    Level ``i`` (finest first) has hidden size ``hidden_dims[i]``; it reads the pooled finer state
    and the interpolated coarser one; the finest also reads the motion features.
    """

    def __init__(self, hidden_dims: Sequence[int], n_gru_layers: int, corr_channels: int, factor: int):
        super().__init__()
        h0, h1, h2 = hidden_dims
        self.n_gru_layers = n_gru_layers
        self.encoder = MotionEncoder(corr_channels)
        self.gru08 = ConvGRU(h0, _MOTION_CHANNELS + h1 * (n_gru_layers > 1))
        self.gru16 = ConvGRU(h1, h0 + h2 * (n_gru_layers == 3))
        self.gru32 = ConvGRU(h2, h1)
        self.flow_head = FlowHead(h0)
        self.mask = nn.Sequential(
            nn.Conv2d(h0, 256, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(256, factor * factor * 9, 1)
        )

    def update_coarse(self, hidden: list[Tensor], context: list[list[Tensor]], level2: bool, level1: bool) -> None:
        """Step the GRUs of levels 2 and/or 1 (in place in ``hidden``)."""
        if level2:
            hidden[2] = self.gru32(hidden[2], context[2], _pool2x(hidden[1]))
        if level1:
            coarser = [_resize_to(hidden[2], hidden[1])] if self.n_gru_layers > 2 else []
            hidden[1] = self.gru16(hidden[1], context[1], _pool2x(hidden[0]), *coarser)

    def update_fine(self, hidden: list[Tensor], context: list[list[Tensor]], corr: Tensor, flow: Tensor) -> None:
        """Step the finest GRU from the motion features (in place in ``hidden``)."""
        motion = self.encoder(flow, corr)
        coarser = [_resize_to(hidden[1], hidden[0])] if self.n_gru_layers > 1 else []
        hidden[0] = self.gru08(hidden[0], context[0], motion, *coarser)

    def heads(self, h: Tensor, with_mask: bool = True) -> tuple[Tensor, Tensor | None]:
        """Finest hidden state -> (flow update [B, 2, h, w], upsampling mask logits [B, 9 f^2, h, w]).

        with_mask=False skips the mask (None): an iteration whose estimate is not upsampled needs none,
        and the mask head costs about as much as the flow head.
        """
        return self.flow_head(h), (0.25 * self.mask(h) if with_mask else None)


class RAFTStereo(nn.Module):
    """RAFT-Stereo split for the prior (module docstring); the defaults are the standard release.

    hidden_dims: GRU hidden sizes per level, finest first (all three levels are built; fewer than
    three sizes repeat the last, so ``[64, 64]`` is a two-level model's). n_gru_layers: levels
    used (1-3). n_downsample: the correlation and finest GRU at 1/2**n_downsample. corr_levels,
    corr_radius: the correlation pyramid. context_norm: "batch", "instance" or "none".
    shared_backbone: matching features from the context encoder's trunk (realtime) instead of a
    separate feature encoder. slow_fast_gru: coarse GRUs updated more often. iters: iterations of
    ``decode`` in eval mode unless told otherwise (an attribute, ``model.iters = 12`` changes it).
    ``corr_implementation`` (an attribute, not saved): ``"auto"`` (default: the full correlation volume
    while it fits 1 GiB, else the memory-light lookup), ``"volume"`` or ``"on-the-fly"``
    (:mod:`mipstereo.models.raft_corr`).
    train_iters: iterations of ``decode`` in training mode (RAFT-Stereo trains with fewer than it
    tests: 22 and 32); None = ``iters``. encoder_width: channel multiplier of both encoders (and of the
    256 matching features), 1 = official; below it a CPU can train the network.
    """

    name = "raft-stereo"

    def __init__(
        self,
        hidden_dims: Sequence[int] = (128, 128, 128),
        n_gru_layers: int = 3,
        n_downsample: int = 2,
        corr_levels: int = 4,
        corr_radius: int = 4,
        context_norm: str = "batch",
        shared_backbone: bool = False,
        slow_fast_gru: bool = False,
        iters: int = 32,
        train_iters: int | None = None,
        encoder_width: float = 1.0,
    ):
        super().__init__()
        dims = [int(d) for d in hidden_dims]
        dims = dims + dims[-1:] * (3 - len(dims)) if 0 < len(dims) < 3 else dims
        _check_options(dims, n_gru_layers, n_downsample, corr_levels, corr_radius, context_norm, iters)
        if train_iters is not None and (isinstance(train_iters, bool) or int(train_iters) < 1):
            raise ValueError(f"raft-stereo: train_iters must be >= 1 (or None = iters), got {train_iters!r}")
        if not encoder_width > 0:
            raise ValueError(f"raft-stereo: encoder_width must be > 0, got {encoder_width!r}")
        self.config: dict[str, Any] = {
            "hidden_dims": dims, "n_gru_layers": int(n_gru_layers), "n_downsample": int(n_downsample),
            "corr_levels": int(corr_levels), "corr_radius": int(corr_radius), "context_norm": context_norm,
            "shared_backbone": bool(shared_backbone), "slow_fast_gru": bool(slow_fast_gru), "iters": int(iters),
        }
        # only when used: the official layouts' configs (and their checkpoints) stay as they were
        if train_iters is not None:
            self.config["train_iters"] = int(train_iters)
        if float(encoder_width) != 1.0:
            self.config["encoder_width"] = float(encoder_width)
        self.train_iters = int(train_iters) if train_iters is not None else None
        channels = encoder_channels(float(encoder_width))
        self.feature_channels = channels[3]
        self.n_gru_layers = int(n_gru_layers)
        self.factor = 2 ** int(n_downsample)
        self.corr_levels, self.corr_radius = int(corr_levels), int(corr_radius)
        self.shared_backbone, self.slow_fast_gru = bool(shared_backbone), bool(slow_fast_gru)
        self.iters = int(iters)
        self.corr_implementation = "auto"
        self.size_multiple = max(32, self.factor * 2 ** (self.n_gru_layers - 1))
        self.warm_start_stride = self.factor  # decode takes iters= and init_disparity= [B, H/f, W/f] (protocol)
        self.hidden_dims = dims
        self.fusion_levels = {
            **{f"context{i}": self.factor * 2**i for i in range(self.n_gru_layers)},
            **{f"hidden{i}": self.factor * 2**i for i in range(self.n_gru_layers)},
        }

        self.cnet = ContextEncoder([dims, dims], context_norm, int(n_downsample), float(encoder_width))
        self.update_block = MultiLevelUpdate(dims, self.n_gru_layers, self.corr_levels * (2 * corr_radius + 1),
                                             self.factor)
        self.context_zqr_convs = nn.ModuleList(
            nn.Conv2d(dims[i], 3 * dims[i], 3, padding=1) for i in range(self.n_gru_layers)
        )
        if self.shared_backbone:
            self.conv2 = nn.Sequential(
                ResidualBlock(channels[2], channels[2], "instance", 1),
                nn.Conv2d(channels[2], self.feature_channels, 3, padding=1),
            )
        else:
            self.fnet = FeatureEncoder(int(n_downsample), width=float(encoder_width))

    @property
    def corr_implementation(self) -> str:
        """The correlation lookup: ``"auto"``, ``"volume"`` or ``"on-the-fly"`` (:mod:`mipstereo.models.raft_corr`)."""
        return self._corr_implementation

    @corr_implementation.setter
    def corr_implementation(self, value: str) -> None:
        if value not in CORRELATION_IMPLEMENTATIONS:
            raise ValueError(f"{self.name}: unknown correlation implementation {value!r}; expected one of "
                             f"{', '.join(CORRELATION_IMPLEMENTATIONS)}")
        self._corr_implementation = value

    @property
    def default_iters(self) -> int:
        """Iterations of ``decode`` without ``iters=``: ``train_iters`` in training mode (if set), else ``iters``."""
        return self.train_iters if self.training and self.train_iters is not None else self.iters

    @property
    def multiscale_weights(self) -> tuple[float, ...]:
        """Loss weights of the ``multiscale=True`` outputs (final first): ``0.9**k`` for k iterations back
        (RAFT's sequence loss), one per iteration of :attr:`default_iters`."""
        return tuple(RAFT_STEREO_GAMMA**k for k in range(self.default_iters))

    # -- protocol -------------------------------------------------------------------------------

    def encode(self, left: Tensor, right: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """Images [B, 3, H, W] in [0, 1] -> latent ``context0`` [B, 128, H/f, W/f] and skips.

        skips: ``context{i}``, i >= 1, and ``hidden{i}``, [B, hidden_dims[i], H/(f 2^i), W/(f 2^i)] for
        every used level i; ``fmap_left``, ``fmap_right`` [B, 256, H/f, W/f].
        """
        check_stereo_pair(left, right, self.size_multiple, self.name)
        left, right = 2 * left - 1, 2 * right - 1
        if self.shared_backbone:
            # one pass over both images, as the official model (BatchNorm in training sees both)
            trunk = self.cnet.trunk(torch.cat([left, right], dim=0))
            fmap_left, fmap_right = self.conv2(trunk).chunk(2, dim=0)
            levels = self.cnet.heads(trunk[: left.shape[0]], self.n_gru_layers)
        else:
            levels = self.cnet.heads(self.cnet.trunk(left), self.n_gru_layers)
            fmap_left, fmap_right = self.fnet(torch.cat([left, right], dim=0)).chunk(2, dim=0)
        skips = {f"hidden{i}": torch.tanh(heads[0]) for i, heads in enumerate(levels)}
        skips.update({f"context{i}": torch.relu(heads[1]) for i, heads in enumerate(levels)})
        skips.update(fmap_left=fmap_left, fmap_right=fmap_right)
        return skips.pop("context0"), skips

    def decode(
        self,
        latent: Tensor,
        skips: Mapping[str, Tensor],
        multiscale: bool = False,
        iters: int | None = None,
        init_disparity: Tensor | None = None,
        return_state: bool = False,
    ) -> Tensor | list[Tensor] | tuple[Tensor | list[Tensor], dict[str, Tensor]]:
        """Latent and skips -> disparity [B, H, W] in px of the input, H = f * latent height.

        iters: iterations (default :attr:`default_iters`). init_disparity: a warm start [B, H/f, W/f] in
        *input* px (positive, as the output), e.g. the previous frame's estimate downsampled; may
        also come as ``skips["init_disparity"]`` (not both); default 0 everywhere, as the official.
        multiscale: every iteration's upsampled estimate, the final one first (``multiscale_weights``).
        return_state: also return the decoder's final state (the protocol's warm start): ``"disparity"``
        [B, H/f, W/f], the last estimate before upsampling in input px, and ``"hidden{i}"``, each level's
        final GRU state (shaped as the skip it started from).
        """
        iters = self.default_iters if iters is None else int(iters)
        if iters < 1:
            raise ValueError(f"{self.name}.decode: iters must be >= 1, got {iters}")
        context, hidden, corr = self._decoder_inputs(latent, skips)
        init_disparity = self._init_disparity(init_disparity, skips, hidden[0])
        base = torch.arange(hidden[0].shape[-1], device=latent.device, dtype=corr.dtype)
        flow = torch.zeros_like(hidden[0][:, :1], dtype=base.dtype)  # x flow [B, 1, h, w], coarse px
        if init_disparity is not None:
            flow = flow - init_disparity.to(flow.dtype)[:, None] / self.factor
        outputs: list[Tensor] = []
        for iteration in range(iters):
            upsampled = multiscale or iteration == iters - 1
            flow, mask = self._iterate(hidden, context, corr, flow.detach(), base, with_mask=upsampled)
            if upsampled:
                outputs.append(-convex_upsample(flow, mask.to(flow.dtype), self.factor)[:, 0])
        result = outputs[::-1] if multiscale else outputs[-1]
        if not return_state:
            return result
        state = {"disparity": -self.factor * flow[:, 0], **{f"hidden{i}": h for i, h in enumerate(hidden)}}
        return result, state

    def forward(self, left: Tensor, right: Tensor) -> Tensor:
        """Disparity [B, H, W] in px of the left image; ``decode(*encode(left, right))``."""
        return self.decode(*self.encode(left, right))

    # -- decoder parts --------------------------------------------------------------------------

    def _iterate(
        self, hidden: list[Tensor], context: list[list[Tensor]], corr: Correlation1D, flow: Tensor,
        base: Tensor, with_mask: bool = True,
    ) -> tuple[Tensor, Tensor | None]:
        """One RAFT iteration: flow [B, 1, h, w] -> (updated flow, upsampling mask or None without
        ``with_mask``); ``hidden`` updated in place."""
        correlation = corr(base + flow[:, 0]).to(hidden[0].dtype)
        flow_xy = torch.cat([flow, torch.zeros_like(flow)], dim=1).to(hidden[0].dtype)
        block = self.update_block
        if self.slow_fast_gru and self.n_gru_layers == 3:
            block.update_coarse(hidden, context, level2=True, level1=False)
        if self.slow_fast_gru and self.n_gru_layers >= 2:
            block.update_coarse(hidden, context, level2=self.n_gru_layers == 3, level1=True)
        block.update_coarse(hidden, context, level2=self.n_gru_layers == 3, level1=self.n_gru_layers >= 2)
        block.update_fine(hidden, context, correlation, flow_xy)
        delta, mask = block.heads(hidden[0], with_mask)
        return flow + delta[:, :1].to(flow.dtype), mask  # the y update is dropped (zeroed in the official)

    def _decoder_inputs(
        self, latent: Tensor, skips: Mapping[str, Tensor]
    ) -> tuple[list[list[Tensor]], list[Tensor], Correlation1D]:
        """Checked skips -> (per-level z/r/q context biases, initial hidden states, correlation pyramid)."""
        batch, _, height, width = _check_map(latent, "latent", self.hidden_dims[0], self.name)
        expected = {"context0": latent}
        for i in range(self.n_gru_layers):
            size = (batch, self.hidden_dims[i], height // 2**i, width // 2**i)
            keys = [f"hidden{i}"] + ([f"context{i}"] if i else [])
            for key in keys:
                expected[key] = _checked_skip(skips, key, size, self.name)
        for key in ("fmap_left", "fmap_right"):
            _checked_skip(skips, key, (batch, self.feature_channels, height, width), self.name)
        context = [
            list(conv(expected[f"context{i}"]).chunk(3, dim=1)) for i, conv in enumerate(self.context_zqr_convs)
        ]
        hidden = [expected[f"hidden{i}"] for i in range(self.n_gru_layers)]
        corr = correlation_pyramid(skips["fmap_left"], skips["fmap_right"], self.corr_levels, self.corr_radius,
                                   self.corr_implementation)
        return context, hidden, corr

    def _init_disparity(self, given: Tensor | None, skips: Mapping[str, Tensor], finest: Tensor) -> Tensor | None:
        in_skips = skips.get("init_disparity") if isinstance(skips, Mapping) else None
        if given is not None and in_skips is not None:
            raise ValueError(f"{self.name}.decode: init_disparity given both as keyword and in skips")
        init = given if given is not None else in_skips
        shape = (finest.shape[0], *finest.shape[2:])
        if init is not None and tuple(init.shape) != shape:
            raise ValueError(f"{self.name}.decode: init_disparity must be [B, H/{self.factor}, W/{self.factor}] "
                             f"= {shape} (input px), got {tuple(init.shape)}")
        return init


def _check_map(x: Tensor, key: str, channels: int, network: str) -> tuple[int, int, int, int]:
    if not isinstance(x, Tensor) or x.dim() != 4 or x.shape[1] != channels:
        got = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
        raise ValueError(f"{network}.decode: expected {key} [B, {channels}, h, w], got {got}")
    return tuple(x.shape)


def _checked_skip(skips: Mapping[str, Tensor], key: str, shape: tuple[int, ...], network: str) -> Tensor:
    skip = skips.get(key) if isinstance(skips, Mapping) else None
    if not isinstance(skip, Tensor) or tuple(skip.shape) != tuple(shape):
        got = tuple(skip.shape) if isinstance(skip, Tensor) else "nothing"
        raise ValueError(f"{network}.decode: expected skip {key!r} of shape {tuple(shape)}, got {got}")
    return skip


def _check_options(
    dims: list[int], n_gru_layers: int, n_downsample: int, corr_levels: int, corr_radius: int, context_norm: str,
    iters: int,
) -> None:
    if len(dims) != 3 or min(dims) < 1:
        raise ValueError(f"raft-stereo: hidden_dims must be three positive sizes (finest first), got {dims}")
    if n_gru_layers not in (1, 2, 3):
        raise ValueError(f"raft-stereo: n_gru_layers must be 1, 2 or 3, got {n_gru_layers!r}")
    if n_downsample not in (0, 1, 2, 3):
        raise ValueError(f"raft-stereo: n_downsample must be 0-3, got {n_downsample!r}")
    if corr_levels < 1 or corr_radius < 0:
        raise ValueError(f"raft-stereo: corr_levels >= 1 and corr_radius >= 0, got {corr_levels}, {corr_radius}")
    if context_norm not in _NORMS:
        raise ValueError(f"raft-stereo: context_norm must be one of {', '.join(_NORMS)}, got {context_norm!r}")
    if iters < 1:
        raise ValueError(f"raft-stereo: iters must be >= 1, got {iters!r}")


# -- registration ----------------------------------------------------------------------------------

REALTIME_OPTIONS: dict[str, Any] = {
    "shared_backbone": True, "n_downsample": 3, "n_gru_layers": 2, "slow_fast_gru": True, "iters": 7,
}


def raft_stereo_config_from_state_dict(state_dict: Mapping[str, Tensor]) -> dict[str, Any]:
    """Options an official file's keys pin down (``module.`` stripped): the context norm.

    Official instance norms have no parameters or buffers, so a file without ``cnet.norm1.weight``
    (iraftstereo_rvc) was trained with ``context_norm="instance"``.
    """
    return {"context_norm": "batch" if "cnet.norm1.weight" in state_dict else "instance"}


def raft_stereo_variant_of(state_dict: Mapping[str, Tensor]) -> str:
    """The registry name whose layout an official file has: the realtime one has ``conv2`` (shared backbone)."""
    return "raft-stereo-realtime" if "conv2.1.weight" in state_dict else "raft-stereo"


@dataclass
class RAFTStereoOptions(ArchitectureOptions):
    """``[model]`` options of ``mipstereo train`` for ``name = "raft-stereo"`` (defaults: the standard release).

    ``iters`` is what the trained model runs at test time (stored in its checkpoint), ``train_iters``
    what the training loss unrolls.
    """

    hidden_dims: list[int] = field(default_factory=lambda: [128, 128, 128])  # the release's GRU sizes, finest first
    n_gru_layers: int = 3  # GRU levels at 1/f, 2/f, 4/f: the standard release
    n_downsample: int = 2  # correlation and finest GRU at 1/4: the standard release (3 = 1/8, realtime)
    corr_levels: int = 4  # correlation pyramid levels: the release's
    corr_radius: int = 4  # lookup radius per level, coarse px: the release's
    # "batch" as the releases (whose training froze it); "instance" or "none": frames do not interact
    context_norm: str = "batch"
    shared_backbone: bool = False  # True: matching features from the context trunk (realtime), one encoder less
    slow_fast_gru: bool = False  # coarse GRUs stepped more often: the realtime release's trick
    iters: int = 32  # test-time iterations: the paper's evaluation setting
    train_iters: int = 22  # iterations unrolled in training: RAFT-Stereo's 22 (fewer than at test time)
    encoder_width: float = 1.0  # channel multiplier of both encoders; 1 = the release's (its weights fit)

    def check(self) -> None:
        if not 1 <= len(self.hidden_dims) <= 3:
            raise ValueError(f"hidden_dims must list 1-3 sizes (finest first), got {self.hidden_dims}")
        if self.train_iters < 1:
            raise ValueError(f"train_iters must be >= 1, got {self.train_iters}")
        try:
            _check_options(list(self.hidden_dims) + self.hidden_dims[-1:] * (3 - len(self.hidden_dims)),
                           self.n_gru_layers, self.n_downsample, self.corr_levels, self.corr_radius,
                           self.context_norm, self.iters)
        except ValueError as error:
            raise ValueError(str(error).removeprefix("raft-stereo: ")) from None
        if not self.encoder_width > 0:
            raise ValueError(f"encoder_width must be > 0, got {self.encoder_width}")


@dataclass
class RAFTStereoRealtimeOptions(RAFTStereoOptions):
    """``[model]`` options for ``name = "raft-stereo-realtime"`` (defaults: the realtime release)."""

    n_gru_layers: int = 2  # two GRU levels (1/8, 1/16): the realtime release
    n_downsample: int = 3  # correlation and finest GRU at 1/8: the realtime release
    shared_backbone: bool = True  # no separate matching encoder: the realtime release
    slow_fast_gru: bool = True  # the realtime release
    iters: int = 7  # the realtime release's test iterations
    train_iters: int = 7  # as many as at test time: unrolling more costs a CPU step time linearly


# L1 on every iteration's estimate with weights 0.9**k (multiscale_weights): RAFT's sequence loss
@register_model("raft-stereo", options=RAFTStereoOptions, loss="l1",
                config_from_weights=raft_stereo_config_from_state_dict, variant_of_weights=raft_stereo_variant_of)
def build_raft_stereo(**config: Any) -> RAFTStereo:
    """The standard release (raftstereo-sceneflow/-middlebury/-eth3d; iraftstereo_rvc with
    ``context_norm="instance"``); ``config`` overrides :class:`RAFTStereo`'s options."""
    return RAFTStereo(**config)


@register_model("raft-stereo-realtime", options=RAFTStereoRealtimeOptions, loss="l1",
                config_from_weights=raft_stereo_config_from_state_dict, variant_of_weights=raft_stereo_variant_of)
def build_raft_stereo_realtime(**config: Any) -> RAFTStereo:
    """The realtime release (raftstereo-realtime): shared backbone, 1/8, two GRU levels, slow-fast, 7 iterations."""
    model = RAFTStereo(**{**REALTIME_OPTIONS, **config})
    model.name = "raft-stereo-realtime"
    return model
