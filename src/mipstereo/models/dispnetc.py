"""DispNetC (Mayer et al. 2016) split into encoder and decoder as in the supplementary table.

Encoder: ``conv1`` (7x7, stride 2, 64 ch) and ``conv2`` (5x5, stride 2, 128 ch) run as a siamese
pair with shared weights on the left and right image; the 1-D correlation layer compares the two
``conv2`` maps at 1/4 resolution over horizontal displacements -d..d (D = 2d + 1 channels, d = 40
in the paper); ``redir`` (1x1, 64 ch) of the left ``conv2`` map is concatenated with it and
``conv3a`` ... ``conv6b`` contract to 1/64 resolution. ``conv6b``'s output is the latent code
(1024 ch x H/64 x W/64 at paper size), the code the GP prior fuses.

Decoder: at each scale s = 5..1, ``upconv{s}`` (4x4 transposed, stride 2) of the previous
features is concatenated with the previous prediction (bilinearly upsampled) and the encoder's
skip, then ``iconv{s}`` (3x3) and the prediction head ``pr{s}`` (3x3 -> 1 ch). ``pr6`` reads the
latent directly.

Two typos of the table are fixed so that the concatenations are consistent: ``conv6b``'s input
is conv6a's 1024 channels (the table says 512), and ``iconv5``'s input is upconv5 + pr6 + conv5b
= 512 + 1 + 512 = 1025 channels (the table says 1024), matching the other rows (iconv4: 769 =
256 + 1 + 512, ...).

Conventions (ours where the table is silent):

- every convolution and up-convolution except the ``pr`` heads is followed by LeakyReLU(0.1), as
  in DispNet/FlowNet; so is the correlation output, as in FlowNetC;
- the correlation is the mean over channels of the product of left and right features,
  ``c_k(y, x) = <f_L(y, x), f_R(y, x + k - d)> / C`` for channel k = 0..2d (the Caffe
  ``Correlation1D`` convention: channel d - disparity holds the match of a point with disparity
  ``disparity``), zero where x + k - d leaves the image;
- the ``pr`` heads predict disparity in pixels *of their own scale*; a prediction is passed to the
  next scale by bilinear x2 upsampling times 2 (parameter-free; the Caffe original used a learned
  4x4 deconvolution the table does not list). The output is ``pr1`` (1/2 resolution) upsampled
  x2 bilinearly and times 2, in pixels of the input; positive for x_right = x_left - d. It is not
  clamped, so that the training loss keeps its gradient everywhere;
- the input is normalised with the ImageNet mean and std;
- ``width`` scales every channel count (rounded, at least 8); ``width=1`` is the paper's network.

``correlation_skip`` (ours, off by default, so the paper's network and earlier checkpoints are
unchanged): the decoder also reads, at ``iconv2`` after ``conv2``, the *cosine* correlation of the
two ``conv2`` maps over the same displacements (features normalised to unit length per pixel, so
each channel is a cosine in [-1, 1] whatever the texture's contrast; the raw volume that ``conv3a``
reads is ~0.03 in size, too small for new zero-initialised weights to learn from in a fine-tune).
The contracting path blurs thin structures out of the matching evidence (a leaf at 40 px disparity
that the correlation's peak finds is gone at 1/64); this lets the decoder read the peak where it
refines. It is not a fusion level: the fused levels are the same, the volume is decoded per frame.

Training: ``decode(..., multiscale=True)`` returns the full-resolution output followed by pr2 ...
pr6 (1/4 ... 1/64 resolution), all in pixels of the input resolution, with loss weights
:data:`DISPNETC_MULTISCALE_WEIGHTS`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mipstereo.models.blocks import check_stereo_pair, imagenet_normalize, scale_channels
from mipstereo.models.registry import ArchitectureOptions, register_model

__all__ = ["DISPNETC_MULTISCALE_WEIGHTS", "DispNetC", "correlation1d"]

# Loss weight of each multiscale output (full resolution, pr2, ..., pr6). DispNet itself trains
# with a curriculum that moves weight from pr6 to pr1; a fixed schedule is simpler to reproduce and
# these are FlowNet2-PyTorch's MultiScale weights (0.32 halved per scale).
DISPNETC_MULTISCALE_WEIGHTS = (0.32, 0.16, 0.08, 0.04, 0.02, 0.01)

# decoder scale -> the encoder skip concatenated at that scale
_SKIP_OF_SCALE = {5: "conv5b", 4: "conv4b", 3: "conv3b", 2: "conv2", 1: "conv1"}
CORRELATION_SKIP = "corr"  # the extra skip of scale 2 when ``correlation_skip`` is on


def correlation1d(left: Tensor, right: Tensor, max_displacement: int) -> Tensor:
    """1-D correlation of feature maps along image rows (DispNetC's ``corr`` layer).

    left, right: features [B, C, H, W]. Returns [B, 2d + 1, H, W] with d = ``max_displacement``:
    channel k is ``mean_c left[:, c, y, x] * right[:, c, y, x + k - d]``, 0 outside the image.

    Computed as one batched matrix product per row (every x against every x' of the right map padded
    by d zeros each side) from which the 2d + 1 bands are read through one strided view: memory
    O(B H W (W + 2d)) instead of the O(B C H W (2d+1)) of broadcasting, no Python loop over
    displacements, and a backward pass that is a scatter into that product (``unfold`` and
    ``diagonal`` had one ~20x slower on a CPU, most of a training step).
    """
    if left.shape != right.shape or left.dim() != 4:
        raise ValueError(
            f"correlation1d expects two feature maps [B, C, H, W] of one shape, got "
            f"{tuple(left.shape)} and {tuple(right.shape)}"
        )
    d = int(max_displacement)
    if d < 0:
        raise ValueError(f"max_displacement must be >= 0, got {max_displacement!r}")
    batch, channels, height, width = left.shape
    # scores[b, y, x, j] = <left(y, x), right(y, j - d)> / C, zero where j - d leaves the image
    scores = torch.matmul((left / channels).permute(0, 2, 3, 1), F.pad(right, (d, d)).permute(0, 2, 1, 3))
    scores = scores.contiguous()  # a no-op: matmul's output
    # channel k at (y, x) is scores[b, y, x, x + k]: step x by a row and a column at once
    s_b, s_y, s_x, s_j = scores.stride()
    bands = scores.as_strided((batch, 2 * d + 1, height, width), (s_b, s_j, s_y, s_x + s_j))
    return bands.contiguous()


def _cosine_correlation(correlation: Tensor, left: Tensor, right: Tensor, max_displacement: int) -> Tensor:
    """The cosine volume [B, 2d + 1, H, W] from ``correlation1d(left, right, d)`` and the features [B, C, H, W].

    ``<f_L, f_R> / C`` times C over both norms (each at least 1e-12, as ``F.normalize``): the same
    volume as correlating unit-length features, without a second correlation (a seventh of a
    256x512 frame's time on a CPU).
    """
    d = max_displacement
    # (x * x).sum(1): 20x faster on a CPU than vector_norm's reduction over channels; clamped before the
    # square root, so that a zero feature vector has a finite gradient (sqrt's is infinite at 0)
    left_norm = (left * left).sum(1, keepdim=True).clamp_min(1e-24).sqrt()  # [B, 1, H, W]
    right_norm = (right * right).sum(1).clamp_min(1e-24).sqrt()  # [B, H, W]
    # shifted[b, k, y, x] = |f_R(y, x + k - d)|, 1 outside the image (where the correlation is 0)
    shifted = F.pad(right_norm, (d, d), value=1.0).unfold(2, 2 * d + 1, 1).permute(0, 3, 1, 2)
    return correlation * (left.shape[1] / left_norm) / shifted


def _conv(in_channels: int, out_channels: int, kernel_size: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, kernel_size, stride, padding=(kernel_size - 1) // 2),
        nn.LeakyReLU(0.1, inplace=True),
    )


def _upconv(in_channels: int, out_channels: int) -> nn.Sequential:
    return nn.Sequential(
        nn.ConvTranspose2d(in_channels, out_channels, 4, stride=2, padding=1),
        nn.LeakyReLU(0.1, inplace=True),
    )


def _upsample_disparity(disparity: Tensor) -> Tensor:
    """Disparity [B, 1, h, w] in px of its scale -> [B, 1, 2h, 2w] in px of the finer scale."""
    return 2.0 * F.interpolate(disparity, scale_factor=2, mode="bilinear", align_corners=False)


@dataclass
class DispNetCOptions(ArchitectureOptions):
    """``[model]`` options of ``mipstereo train`` for ``name = "dispnetc"``."""

    # channel multiplier; 0 = TRAINING_WIDTH: a quarter of the channels (2.8 M parameters) trains on a 2-core CPU
    width: float = 0.0
    max_displacement: int = 40  # correlation range at 1/4 res: 40 -> 160 px at full resolution (paper)
    correlation_skip: bool = False  # the decoder also reads the correlation at 1/4 res (ours; off as the paper)

    TRAINING_WIDTH = 0.25  # what width 0 builds (not a field: a constant of the recipe)

    def check(self) -> None:
        if self.width < 0:
            raise ValueError(f"width must be > 0, or 0 for the architecture's default, got {self.width}")

    def resolved(self) -> DispNetCOptions:
        return DispNetCOptions(self.width or self.TRAINING_WIDTH, self.max_displacement, self.correlation_skip)


@register_model("dispnetc", options=DispNetCOptions, loss="l1")  # L1: the DispNet paper's loss
class DispNetC(nn.Module):
    """DispNetC with the fusable-network protocol (see :mod:`mipstereo.models.protocol`).

    width: channel multiplier (1.0 = paper size; e.g. 0.25 trains on a CPU).
    max_displacement: d of the correlation layer in px at 1/4 resolution (D = 2d + 1 channels);
        the paper's 40 covers disparities up to 160 px at full resolution.
    correlation_skip: also feed the correlation volume to the decoder at 1/4 resolution (see the
        module docstring). ``config`` holds the key only when it is on, so that the configs of
        networks without it (and of their checkpoints) stay as they were.
    """

    name = "dispnetc"
    size_multiple = 64
    multiscale_weights = DISPNETC_MULTISCALE_WEIGHTS
    # the tensors fusion may fuse, latent first, with their stride in input pixels
    fusion_levels = {"conv6b": 64, "conv5b": 32, "conv4b": 16, "conv3b": 8, "conv2": 4, "conv1": 2}

    def __init__(self, width: float = 1.0, max_displacement: int = 40, correlation_skip: bool = False):
        super().__init__()
        if (
            isinstance(max_displacement, bool)
            or int(max_displacement) != max_displacement
            or max_displacement < 0
        ):
            raise ValueError(f"dispnetc: max_displacement must be an integer >= 0, got {max_displacement!r}")
        if not isinstance(correlation_skip, bool):
            raise ValueError(f"dispnetc: correlation_skip must be true or false, got {correlation_skip!r}")
        self.config = {"width": float(width), "max_displacement": int(max_displacement)}
        if correlation_skip:
            self.config["correlation_skip"] = True
        self.max_displacement = int(max_displacement)
        self.correlation_skip = correlation_skip

        def ch(n: int) -> int:
            return scale_channels(n, width)

        self.channels = {
            name: ch(n)
            for name, n in (
                ("conv1", 64),
                ("conv2", 128),
                ("conv3b", 256),
                ("conv4b", 512),
                ("conv5b", 512),
                ("conv6b", 1024),
            )
        }
        c = self.channels
        self.conv1 = _conv(3, c["conv1"], 7, 2)
        self.conv2 = _conv(c["conv1"], c["conv2"], 5, 2)
        self.redir = _conv(c["conv2"], ch(64), 1)
        self.conv3a = _conv(ch(64) + 2 * self.max_displacement + 1, c["conv3b"], 5, 2)
        self.conv3b = _conv(c["conv3b"], c["conv3b"], 3)
        self.conv4a = _conv(c["conv3b"], c["conv4b"], 3, 2)
        self.conv4b = _conv(c["conv4b"], c["conv4b"], 3)
        self.conv5a = _conv(c["conv4b"], c["conv5b"], 3, 2)
        self.conv5b = _conv(c["conv5b"], c["conv5b"], 3)
        self.conv6a = _conv(c["conv5b"], c["conv6b"], 3, 2)
        self.conv6b = _conv(c["conv6b"], c["conv6b"], 3)

        self.pr6 = nn.Conv2d(c["conv6b"], 1, 3, padding=1)
        previous = c["conv6b"]
        for scale, paper_channels in zip((5, 4, 3, 2, 1), (512, 256, 128, 64, 32), strict=True):
            out = ch(paper_channels)
            self.add_module(f"upconv{scale}", _upconv(previous, out))
            skip = c[_SKIP_OF_SCALE[scale]] + (self.correlation_channels if scale == 2 and correlation_skip else 0)
            self.add_module(f"iconv{scale}", _conv(out + 1 + skip, out, 3))
            self.add_module(f"pr{scale}", nn.Conv2d(out, 1, 3, padding=1))
            previous = out
        self._init_weights()

    @property
    def correlation_channels(self) -> int:
        """D = 2d + 1, the channels of the correlation volume."""
        return 2 * self.max_displacement + 1

    def _init_weights(self) -> None:
        # MSRA initialisation for leaky-ReLU networks, as FlowNet/DispNet.
        for module in self.modules():
            if isinstance(module, nn.Conv2d | nn.ConvTranspose2d):
                nn.init.kaiming_normal_(module.weight, a=0.1, nonlinearity="leaky_relu")
                nn.init.zeros_(module.bias)

    def encode(self, left: Tensor, right: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """Images [B, 3, H, W] in [0, 1] -> latent conv6b [B, C6, H/64, W/64] and the decoder's skips.

        skips: ``conv1`` [B, C1, H/2, W/2] and ``conv2`` [B, C2, H/4, W/4] of the left image,
        ``conv3b`` (1/8), ``conv4b`` (1/16), ``conv5b`` (1/32); with ``correlation_skip`` also
        ``corr`` [B, 2d + 1, H/4, W/4], the cosine correlation volume (0 outside the image).
        """
        check_stereo_pair(left, right, self.size_multiple, self.name)
        batch = left.shape[0]
        # one pass over both images: the siamese towers share weights and have no batch statistics
        pair = imagenet_normalize(torch.cat([left, right], dim=0))
        conv1 = self.conv1(pair)
        conv2 = self.conv2(conv1)
        conv2_left, conv2_right = conv2[:batch], conv2[batch:]
        correlation = correlation1d(conv2_left, conv2_right, self.max_displacement)
        x = torch.cat([self.redir(conv2_left), F.leaky_relu(correlation, 0.1)], dim=1)
        conv3b = self.conv3b(self.conv3a(x))
        conv4b = self.conv4b(self.conv4a(conv3b))
        conv5b = self.conv5b(self.conv5a(conv4b))
        latent = self.conv6b(self.conv6a(conv5b))
        skips = {
            "conv1": conv1[:batch],
            "conv2": conv2_left,
            "conv3b": conv3b,
            "conv4b": conv4b,
            "conv5b": conv5b,
        }
        if self.correlation_skip:
            skips[CORRELATION_SKIP] = _cosine_correlation(correlation, conv2_left, conv2_right, self.max_displacement)
        return latent, skips

    def decode(
        self, latent: Tensor, skips: Mapping[str, Tensor], multiscale: bool = False
    ) -> Tensor | list[Tensor]:
        """Latent [B, C6, h, w] and skips -> disparity [B, 64h, 64w] in px (list if ``multiscale``)."""
        self._check_decoder_inputs(latent, skips)
        predictions = [self.pr6(latent)]  # coarsest first, px of their own scale
        x = latent
        for scale in (5, 4, 3, 2, 1):
            x = getattr(self, f"upconv{scale}")(x)
            parts = [x, _upsample_disparity(predictions[-1]), skips[_SKIP_OF_SCALE[scale]]]
            if scale == 2 and self.correlation_skip:
                parts.append(skips[CORRELATION_SKIP])
            x = torch.cat(parts, dim=1)
            x = getattr(self, f"iconv{scale}")(x)
            predictions.append(getattr(self, f"pr{scale}")(x))
        disparity = _upsample_disparity(predictions[-1])[:, 0]
        if not multiscale:
            return disparity
        # predictions[i] is pr{6 - i} at 1/2^(6 - i) resolution; rescale to px of the input resolution
        coarse = [predictions[6 - scale][:, 0] * 2.0**scale for scale in (2, 3, 4, 5, 6)]
        return [disparity, *coarse]

    def forward(self, left: Tensor, right: Tensor) -> Tensor:
        """Disparity [B, H, W] in px of the left image; ``decode(*encode(left, right))``."""
        return self.decode(*self.encode(left, right))

    def _check_decoder_inputs(self, latent: Tensor, skips: Mapping[str, Tensor]) -> None:
        if not isinstance(latent, Tensor) or latent.dim() != 4 or latent.shape[1] != self.channels["conv6b"]:
            got = tuple(latent.shape) if isinstance(latent, Tensor) else type(latent).__name__
            raise ValueError(
                f"dispnetc.decode: expected latent [B, {self.channels['conv6b']}, h, w], got {got}"
            )
        batch, _, height, width = latent.shape
        expected_skips = {key: (self.channels[key], 2 ** (6 - scale)) for scale, key in _SKIP_OF_SCALE.items()}
        if self.correlation_skip:
            expected_skips[CORRELATION_SKIP] = (self.correlation_channels, 16)
        for key, (channels, factor) in expected_skips.items():
            expected = (batch, channels, height * factor, width * factor)
            skip = skips.get(key) if isinstance(skips, Mapping) else None
            if skip is None or tuple(skip.shape) != expected:
                got = tuple(skip.shape) if isinstance(skip, Tensor) else "nothing"
                raise ValueError(f"dispnetc.decode: expected skip {key!r} of shape {expected}, got {got}")
