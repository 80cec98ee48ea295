"""Small pieces shared by the stereo networks: channel scaling, input checks, ImageNet normalisation,
the soft argmax over disparities."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "check_skips", "check_stereo_pair", "disparity_regression",
           "imagenet_normalize", "scale_channels"]

# torchvision's ImageNet statistics, which the official PSMNet data loaders apply to RGB in [0, 1].
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def scale_channels(channels: int, width: float, minimum: int = 8) -> int:
    """Channel count of a layer with ``channels`` at paper size, scaled by the ``width`` multiplier.

    Rounded to the nearest integer and at least ``minimum``; ``width=1`` reproduces the paper's
    layers exactly.
    """
    if not width > 0:
        raise ValueError(f"width multiplier must be positive, got {width!r}")
    return max(int(minimum), int(round(channels * width)))


def imagenet_normalize(images: Tensor) -> Tensor:
    """Normalise RGB in [0, 1], [B, 3, H, W], with the ImageNet mean and std (per channel)."""
    mean = torch.tensor(IMAGENET_MEAN, device=images.device, dtype=images.dtype).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=images.device, dtype=images.dtype).view(1, 3, 1, 1)
    return (images - mean) / std


def check_stereo_pair(left: Tensor, right: Tensor, size_multiple: int, network: str) -> None:
    """Raise ValueError unless left/right are float [B, 3, H, W] of one shape, H and W multiples.

    ``network`` names the caller in the message.
    """
    for side, image in (("left", left), ("right", right)):
        if not isinstance(image, Tensor):
            raise ValueError(
                f"{network}: {side} image must be a torch.Tensor [B, 3, H, W], got {type(image).__name__}"
            )
        if image.dim() != 4 or image.shape[1] != 3:
            raise ValueError(
                f"{network}: {side} image must be RGB [B, 3, H, W], got shape {tuple(image.shape)}"
            )
        if not image.is_floating_point():
            raise ValueError(f"{network}: {side} image must be float RGB in [0, 1], got dtype {image.dtype}")
    if left.shape != right.shape:
        raise ValueError(
            f"{network}: left and right images must have the same shape, "
            f"got {tuple(left.shape)} and {tuple(right.shape)}"
        )
    height, width = left.shape[-2:]
    if height % size_multiple or width % size_multiple or height == 0 or width == 0:
        raise ValueError(
            f"{network}: image height and width must be positive multiples of {size_multiple}, "
            f"got {height}x{width}; "
            "pad with mipstereo.models.pad_to_multiple"
        )


def check_skips(skips: Mapping[str, Tensor], expected: Mapping[str, tuple[int, ...]], network: str) -> None:
    """Raise ValueError unless ``skips`` holds every key of ``expected`` with exactly that shape.

    ``network`` names the caller's ``decode`` in the message.
    """
    for key, shape in expected.items():
        skip = skips.get(key) if isinstance(skips, Mapping) else None
        if skip is None or tuple(skip.shape) != tuple(shape):
            got = tuple(skip.shape) if isinstance(skip, Tensor) else "nothing"
            raise ValueError(f"{network}.decode: expected skip {key!r} of shape {tuple(shape)}, got {got}")


def disparity_regression(probability: Tensor) -> Tensor:
    """Soft argmax: probabilities [B, D, H, W] over disparities 0..D-1 px -> expected disparity [B, H, W]."""
    disparities = torch.arange(probability.shape[1], device=probability.device, dtype=probability.dtype)
    return torch.sum(probability * disparities.view(1, -1, 1, 1), dim=1)
