"""The network stage runner's parts: the levels a network offers, its encoder outputs per frame, batches.

Shapes: a batch of images is uint8 [B, H, W, 3] (:func:`images_to_tensor` -> RGB [B, 3, H, W] in
[0, 1]); the encoder gives latents [B, ...] and skips, a tree (a tensor, a tuple/list or a dict of
tensors) whose leaves have batch dim B. A whole sequence's outputs are kept per frame in a
:class:`FrameStore`: latents [N, D], skips per frame with batch 1 (:func:`split_skips` /
:func:`stack_skips`).
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch

from mipstereo.models.protocol import fusion_levels_of

__all__ = ["EncodedSequence", "FrameStore", "eval_mode", "images_to_tensor", "network_levels", "skips_to_device",
           "split_skips", "stack_skips"]


def network_levels(model: torch.nn.Module) -> dict[str, int | None]:
    """The levels a network lets fusion fuse, latent first -> stride in input px (None: not spatial):
    :func:`mipstereo.models.protocol.fusion_levels_of` (a network that declares none offers its latent)."""
    return fusion_levels_of(model)


@contextlib.contextmanager
def eval_mode(model: torch.nn.Module) -> Iterator[None]:
    """Eval mode for the block; the caller's mode (e.g. training) is restored afterwards."""
    was_training = model.training
    model.eval()
    try:
        yield
    finally:
        model.train(was_training)


class FrameStore:
    """Per-frame latents [N, D] and skips, in RAM or spilled to a temporary folder on disk.

    Latents go into one [N, D] tensor (memory-mapped when spilling, so the GP reads and writes it
    without loading it); skips are written one file per frame and read back with
    ``weights_only=True``.
    """

    def __init__(self, n: int, d: int, dtype: torch.dtype, spill_dir: str | None):
        self.n, self.d = n, d
        self._tmp = tempfile.TemporaryDirectory(prefix="mipstereo-spill-", dir=spill_dir) if spill_dir else None
        self.latents = self.allocate((n, d), dtype, torch.device("cpu"))
        self._skips: list = [None] * n

    def allocate(self, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device) -> torch.Tensor:
        if self._tmp is None or device.type != "cpu":
            return torch.empty(shape, dtype=dtype, device=device)
        fd, path = tempfile.mkstemp(suffix=".bin", dir=self._tmp.name)
        os.close(fd)
        numel = math.prod(shape)
        return torch.from_file(path, shared=True, size=numel, dtype=dtype).view(shape)

    def put_skips(self, i: int, skips) -> None:
        if self._tmp is None:
            self._skips[i] = skips
        else:
            path = os.path.join(self._tmp.name, f"skips-{i:07d}.pt")
            torch.save(skips, path)
            self._skips[i] = path

    def get_skips(self, i: int):
        item = self._skips[i]
        return torch.load(item, weights_only=True) if isinstance(item, str) else item

    def close(self) -> None:
        if self._tmp is not None:
            self._tmp.cleanup()


def stack_skips(per_frame: list):
    """Batch a list of per-frame skips (tensors, tuples/lists or dicts of tensors with batch 1)."""
    first = per_frame[0]
    if isinstance(first, torch.Tensor):
        return torch.cat(per_frame, dim=0)
    if isinstance(first, dict):
        return {k: stack_skips([s[k] for s in per_frame]) for k in first}
    return type(first)(stack_skips([s[j] for s in per_frame]) for j in range(len(first)))


def split_skips(skips, b: int) -> list:
    """Split a batch's skips (leaves with batch ``b``) into ``b`` per-frame skips (leaves with batch 1)."""
    if isinstance(skips, torch.Tensor):
        return [skips[j:j + 1] for j in range(b)]
    if isinstance(skips, dict):
        parts = {k: split_skips(v, b) for k, v in skips.items()}
        return [{k: parts[k][j] for k in skips} for j in range(b)]
    parts = [split_skips(v, b) for v in skips]
    return [type(skips)(p[j] for p in parts) for j in range(b)]


def skips_to_device(skips, device: torch.device, non_blocking: bool = False):
    """The same skip tree (tensors, tuples/lists or dicts of tensors, any shapes) with its tensors on ``device``."""
    if isinstance(skips, torch.Tensor):
        return skips.to(device, non_blocking=non_blocking)
    if isinstance(skips, dict):
        return {k: skips_to_device(v, device, non_blocking) for k, v in skips.items()}
    return type(skips)(skips_to_device(v, device, non_blocking) for v in skips)


def images_to_tensor(frames: np.ndarray, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """uint8 [B, H, W, 3] -> RGB in [0, 1], [B, 3, H, W]."""
    x = torch.from_numpy(np.ascontiguousarray(frames)).to(device)
    return x.permute(0, 3, 1, 2).to(dtype).div_(255.0)


@dataclass
class EncodedSequence:
    """Encoder outputs of a whole sequence: latents [N, D] and skips (RAM or disk), and the padding."""

    store: FrameStore
    latent_shape: tuple[int, ...]
    pad: object
    encoder_seconds: float

    def close(self) -> None:
        self.store.close()
