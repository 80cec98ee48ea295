"""The fusable-network protocol: what a stereo network must offer so that the GP prior can fuse it.

The prior of the paper (Sec. ``gp``, eq. ``gp-regression``) acts on the *latent codes* of an
encoder--decoder network: each frame's encoder output is treated as a noisy observation of a
latent function of time, the GP posterior mean replaces it, and the decoder reads the fused code.
Any network that splits into an encoder and a decoder can therefore be fused. Such a network is
an ``nn.Module`` that provides:

``encode(left, right) -> (latent, skips)``
    ``left``, ``right``: float RGB images in [0, 1], ``[B, 3, H, W]``; H and W multiples of
    ``size_multiple`` (pad with :func:`pad_to_multiple`). The network normalises internally.
    ``latent``: a tensor ``[B, ...]``; fusion flattens it per frame to ``[B, D]``.
    ``skips``: ``dict[str, Tensor]`` of whatever else the decoder needs, each tensor batch-first
    (``[B, ...]``). A skip is fused only when ``fusion_levels`` declares it and the user asks for it.
    A wrong shape raises ``ValueError`` saying what was expected.

``decode(latent, skips, multiscale=False) -> disparity``
    ``disparity``: ``[B, H, W]`` in pixels of the input resolution, positive for a point that
    appears further left in the right image (x_right = x_left - d). With ``multiscale=True`` a
    list of disparity maps for the training loss instead, finest first; element 0 is exactly the
    ``multiscale=False`` output and every element is in pixels of the *input* resolution (compare
    with ground truth downsampled to that map's size, values not rescaled).

``forward(left, right) = decode(*encode(left, right))``
    literally so: the estimator relies on it for the "no prior" baseline.

Attributes:

``name: str``
    the registry name (``"dispnetc"``, ``"psmnet"``, or your own; see
    :func:`mipstereo.models.registry.register_model`).
``config: dict``
    the constructor keyword arguments, JSON-serialisable; ``type(model)(**model.config)``
    rebuilds the architecture, which is how checkpoints store it.
``size_multiple: int``
    H and W must be multiples of it; the caller pads (:func:`pad_to_multiple`,
    :func:`crop_padding`). Required: there is no default.
``multiscale_weights: tuple[float, ...]`` (optional; default: weight 1 for every output)
    loss weight of each ``multiscale=True`` output, same order (it may depend on the mode, as
    RAFT-Stereo's one per training iteration); :func:`multiscale_weights_of` applies the default.
``fusion_levels: dict[str, int | None]`` (optional; default: ``{"latent": None}``, the latent only)
    the tensors fusion may fuse, latent first and then keys of ``skips``, each with its stride in
    input pixels (for motion compensation; None: not spatial); see docs/fusion.md.
    :func:`fusion_levels_of` applies the default.
``disparity_levels: tuple[str, ...]`` (optional; default: none)
    the fusion levels whose channels are disparity hypotheses (a cost volume ``[B, D, h, w]``, channel
    c at a disparity proportional to c): full-motion compensation resamples their channels as a
    moving point's disparity changes. :func:`disparity_levels_of` applies the default.
``warm_start_stride: int`` (optional; default: none, no warm start)
    declares that ``decode`` also takes ``iters=`` (the iterations of an iterative decoder),
    ``init_disparity=`` (a warm start ``[B, H/s, W/s]`` in *input* px, s = this stride; None: the cold
    start) and ``return_state=True`` (then it returns ``(disparity, state)``: ``state["disparity"]``
    ``[B, H/s, W/s]`` input px, the estimate before upsampling, and under a skip's name the decoder's final
    recurrent state that started from that skip, shaped as it), as RAFT-Stereo's; the causal path then
    starts frame t's iterations from frame t - 1's moved by the camera (:mod:`mipstereo.fusion.warm_start`).
    :func:`warm_start_stride_of` reads it.
``maxdisp: int`` (optional; default: no limit)
    the training loss ignores ground truth at or beyond it (a cost volume's range);
    :func:`loss_max_disparity_of` applies the default.

In eval mode the batch elements must not interact (no batch statistics), so that frames can be
batched through the encoder and decoder. :func:`check_fusable` tests all of the above on random
input.

Wrapping your own network takes a page of code; for example a network whose encoder is
``self.features`` and whose decoder is ``self.head``::

    class MyNet(nn.Module):
        name, size_multiple = "mynet", 8

        def __init__(self, channels: int = 16):
            super().__init__()
            self.config = {"channels": channels}
            self.features = nn.Conv2d(6, channels, 3, stride=8, padding=1)
            self.head = nn.Conv2d(channels, 1, 3, padding=1)

        def encode(self, left, right):
            check_stereo_pair(left, right, self.size_multiple, self.name)
            return self.features(torch.cat([left, right], 1)), {}

        def decode(self, latent, skips, multiscale=False):
            coarse = self.head(latent)
            full = 8 * F.interpolate(coarse, scale_factor=8, mode="bilinear")[:, 0]
            return [full] if multiscale else full

        def forward(self, left, right):
            return self.decode(*self.encode(left, right))

    check_fusable(MyNet(), image_size=(32, 64))
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mipstereo.models.blocks import check_stereo_pair

__all__ = ["FusableStereoNetwork", "check_fusable", "check_stereo_pair", "crop_padding", "disparity_levels_of",
           "fusion_levels_of", "loss_max_disparity_of", "multiscale_weights_of", "pad_to_multiple",
           "warm_start_stride_of"]


@runtime_checkable
class FusableStereoNetwork(Protocol):
    """Typing view of the protocol described in the module docstring.

    ``isinstance`` checks the required members only; the optional attributes are declared for type
    checkers, and read through :func:`fusion_levels_of`, :func:`multiscale_weights_of` and
    :func:`loss_max_disparity_of`, which apply their documented defaults.
    """

    name: str
    config: dict[str, Any]
    size_multiple: int  # required, no default
    if TYPE_CHECKING:  # optional: not part of the runtime isinstance check
        fusion_levels: dict[str, int | None]  # default {"latent": None}: the latent only
        multiscale_weights: tuple[float, ...]  # default: 1.0 for every multiscale output
        maxdisp: int  # default: the loss keeps every ground-truth disparity
        disparity_levels: tuple[str, ...]  # default (): no level's channels are disparities
        warm_start_stride: int  # default: absent, decode takes no iters= / init_disparity=

    def encode(self, left: Tensor, right: Tensor) -> tuple[Tensor, dict[str, Tensor]]: ...

    def decode(
        self, latent: Tensor, skips: Mapping[str, Tensor], multiscale: bool = False
    ) -> Tensor | list[Tensor]: ...

    def __call__(self, left: Tensor, right: Tensor) -> Tensor: ...


def fusion_levels_of(model: nn.Module) -> dict[str, int | None]:
    """``model.fusion_levels`` (level -> stride in input px, latent first), or ``{"latent": None}`` if absent."""
    declared = getattr(model, "fusion_levels", None)
    if not declared:
        return {"latent": None}
    return {str(name): (None if stride is None else int(stride)) for name, stride in dict(declared).items()}


def disparity_levels_of(model: nn.Module) -> tuple[str, ...]:
    """``model.disparity_levels`` (fusion levels whose channels are disparity hypotheses), or () if absent."""
    return tuple(str(name) for name in getattr(model, "disparity_levels", ()))


def warm_start_stride_of(model: nn.Module) -> int | None:
    """``model.warm_start_stride`` (px: the stride of ``decode``'s ``init_disparity``), or None when the
    network declares no warm start (its ``decode`` takes no ``iters=`` / ``init_disparity=``)."""
    stride = getattr(model, "warm_start_stride", None)
    if stride is None:
        return None
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise TypeError(f"{getattr(model, 'name', type(model).__name__)}.warm_start_stride must be a positive int "
                        f"(px), got {stride!r}")
    return stride


def multiscale_weights_of(model: nn.Module, outputs: int) -> tuple[float, ...]:
    """Loss weights of ``model``'s ``outputs`` multiscale outputs: ``model.multiscale_weights``, or 1.0 each.

    ValueError if the model declares a different number of weights (for its current mode).
    """
    weights = getattr(model, "multiscale_weights", None)
    if weights is None:
        return (1.0,) * outputs
    weights = tuple(float(w) for w in weights)
    if len(weights) != outputs:
        raise ValueError(f"{getattr(model, 'name', type(model).__name__)}: {len(weights)} multiscale_weights "
                         f"for {outputs} multiscale outputs")
    return weights


def loss_max_disparity_of(model: nn.Module) -> float | None:
    """px: ground truth at or beyond it is left out of the training loss (``model.maxdisp``); None if absent."""
    maxdisp = getattr(model, "maxdisp", None)
    return None if maxdisp is None else float(maxdisp)


def pad_to_multiple(x: Tensor, multiple: int) -> tuple[Tensor, tuple[int, int]]:
    """Replicate-pad the bottom and right of ``x`` so that H and W are multiples of ``multiple``.

    x: images [B, C, H, W]. Returns the padded tensor [B, C, H + pad_bottom, W + pad_right] and
    ``pad = (pad_bottom, pad_right)`` in pixels, for :func:`crop_padding`. Padding on the right and
    bottom keeps pixel (0, 0) in place, so disparities need no shift.
    """
    if x.dim() != 4:
        raise ValueError(f"pad_to_multiple expects images [B, C, H, W], got shape {tuple(x.shape)}")
    if int(multiple) < 1:
        raise ValueError(f"pad_to_multiple: multiple must be a positive integer, got {multiple!r}")
    height, width = x.shape[-2:]
    pad_bottom = -height % multiple
    pad_right = -width % multiple
    if pad_bottom == 0 and pad_right == 0:
        return x, (0, 0)
    return F.pad(x, (0, pad_right, 0, pad_bottom), mode="replicate"), (pad_bottom, pad_right)


def crop_padding(disparity: Tensor, pad: tuple[int, int]) -> Tensor:
    """Undo :func:`pad_to_multiple` on a map [..., H + pad_bottom, W + pad_right] -> [..., H, W]."""
    pad_bottom, pad_right = (int(p) for p in pad)
    if (
        pad_bottom < 0
        or pad_right < 0
        or pad_bottom >= disparity.shape[-2]
        or pad_right >= disparity.shape[-1]
    ):
        raise ValueError(f"crop_padding: pad {pad} does not fit a map of shape {tuple(disparity.shape)}")
    return disparity[..., : disparity.shape[-2] - pad_bottom, : disparity.shape[-1] - pad_right]


def check_fusable(
    model: nn.Module,
    image_size: tuple[int, int] | None = None,
    batch_size: int = 2,
    atol: float = 1e-4,
) -> None:
    """Check that ``model`` follows the fusable-network protocol; raise TypeError/ValueError if not.

    Runs the model in eval mode (its mode is restored) on random images of ``image_size`` (H, W),
    default ``(2 * size_multiple, 4 * size_multiple)``, on the device and dtype of its parameters,
    and checks attributes, output shapes, ``forward == decode(encode(.))``, the multiscale list,
    that batch elements do not interact and that a mismatched pair raises ValueError. ``atol``
    bounds the round-off allowed between two runs (relative to the largest disparity when > 1 px).
    """
    _check_attributes(model)
    multiple = int(model.size_multiple)
    height, width = image_size if image_size is not None else (2 * multiple, 4 * multiple)
    if height % multiple or width % multiple:
        raise ValueError(f"check_fusable: image_size {(height, width)} is not a multiple of {multiple}")
    parameter = next(model.parameters(), None)
    device = parameter.device if parameter is not None else torch.device("cpu")
    dtype = parameter.dtype if parameter is not None and parameter.is_floating_point() else torch.float32
    generator = torch.Generator().manual_seed(0)
    left, right = (
        torch.rand(batch_size, 3, height, width, generator=generator).to(device, dtype) for _ in range(2)
    )
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            _check_outputs(model, left, right, atol)
    finally:
        model.train(was_training)


def _check_attributes(model: nn.Module) -> None:
    if not isinstance(model, nn.Module):
        raise TypeError(f"a fusable network must be an nn.Module, got {type(model).__name__}")
    for method in ("encode", "decode", "forward"):
        if not callable(getattr(model, method, None)):
            raise TypeError(f"{type(model).__name__} lacks the protocol method {method}()")
    name = getattr(model, "name", None)
    if not isinstance(name, str) or not name:
        raise TypeError(f"{type(model).__name__}.name must be a non-empty str, got {name!r}")
    multiple = getattr(model, "size_multiple", None)
    if not isinstance(multiple, int) or isinstance(multiple, bool) or multiple < 1:
        raise TypeError(f"{name}.size_multiple must be a positive int, got {multiple!r}")
    config = getattr(model, "config", None)
    if not isinstance(config, dict):
        raise TypeError(f"{name}.config must be a dict of constructor keyword arguments, got {config!r}")
    try:
        json.dumps(config)
    except TypeError as error:
        raise TypeError(f"{name}.config must be JSON-serialisable: {error}") from error


def _check_outputs(model: nn.Module, left: Tensor, right: Tensor, atol: float) -> None:
    name = model.name
    batch, _, height, width = left.shape
    latent, skips = model.encode(left, right)
    if not isinstance(latent, Tensor) or latent.dim() < 2 or latent.shape[0] != batch:
        raise ValueError(
            f"{name}.encode must return a latent tensor [B={batch}, ...], got {_describe(latent)}"
        )
    if not isinstance(skips, Mapping):
        raise TypeError(f"{name}.encode must return skips as a dict of tensors, got {type(skips).__name__}")
    for key, skip in skips.items():
        if not isinstance(skip, Tensor) or skip.dim() < 1 or skip.shape[0] != batch:
            raise ValueError(f"{name}: skip {key!r} must be a tensor [B={batch}, ...], got {_describe(skip)}")
    disparity = model.decode(latent, skips)
    if not isinstance(disparity, Tensor) or tuple(disparity.shape) != (batch, height, width):
        raise ValueError(
            f"{name}.decode must return disparity [{batch}, {height}, {width}], got {_describe(disparity)}"
        )
    if not _close(model(left, right), disparity, atol):
        raise ValueError(f"{name}: forward(left, right) differs from decode(*encode(left, right))")
    outputs = model.decode(latent, skips, multiscale=True)
    if not isinstance(outputs, list | tuple) or not outputs or not _close(outputs[0], disparity, atol):
        raise ValueError(
            f"{name}.decode(..., multiscale=True) must return a list whose element 0 is the disparity"
        )
    for index, output in enumerate(outputs):
        if not isinstance(output, Tensor) or output.dim() != 3 or output.shape[0] != batch:
            raise ValueError(f"{name}: multiscale output {index} must be [B, h, w], got {_describe(output)}")
    weights = getattr(model, "multiscale_weights", None)
    if weights is not None and len(weights) != len(outputs):
        raise ValueError(f"{name}: {len(weights)} multiscale_weights for {len(outputs)} multiscale outputs")
    _check_batch_independence(model, left, right, disparity, atol)
    _check_rejects_mismatched_pair(model, left, right)


def _check_batch_independence(
    model: nn.Module, left: Tensor, right: Tensor, disparity: Tensor, atol: float
) -> None:
    single = model.decode(*model.encode(left[-1:], right[-1:]))
    error = (single - disparity[-1:]).abs().max().item()
    if error > atol * max(1.0, disparity.abs().max().item()):
        raise ValueError(
            f"{model.name}: the last batch element changes by {error:.3g} px when run alone; "
            "batch elements must not interact in eval mode"
        )


def _check_rejects_mismatched_pair(model: nn.Module, left: Tensor, right: Tensor) -> None:
    right_wider = torch.cat([right, right[..., : model.size_multiple]], dim=-1)
    try:
        model.encode(left, right_wider)
    except ValueError:
        return
    raise ValueError(
        f"{model.name}.encode accepted left and right images of different sizes; raise ValueError"
    )


def _close(a: object, b: Tensor, atol: float) -> bool:
    # not torch.equal: GPU kernels (cuDNN autotuning) need not be bit-reproducible between calls
    if not isinstance(a, Tensor) or a.shape != b.shape:
        return False
    return (a - b).abs().max().item() <= atol * max(1.0, b.abs().max().item())


def _describe(value: object) -> str:
    if isinstance(value, Tensor):
        return f"tensor of shape {tuple(value.shape)}"
    return type(value).__name__
