"""Input validation shared by the dense and state-space paths: errors that name the bad value and index."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor


def check_latents(y: Any, name: str = "y") -> Tensor:
    """y: latent codes [N, D], floating point, finite, N >= 1."""
    if not isinstance(y, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor [N, D], got {type(y).__name__}")
    if y.ndim != 2:
        raise ValueError(f"{name} must have shape [N, D] (frames x latent dims), got {tuple(y.shape)}")
    if not y.is_floating_point():
        raise ValueError(f"{name} must be floating point, got {y.dtype}")
    if y.shape[0] < 1 or y.shape[1] < 1:
        raise ValueError(f"{name} must have at least one frame and one dimension, got {tuple(y.shape)}")
    bad = first_nonfinite(y.detach())
    if bad is not None:
        frame, dim = bad
        raise ValueError(f"{name} must be finite, got {float(y[frame, dim])} at frame {frame}, dim {dim}")
    return y


def sum_of_squares_is_finite(x: Tensor) -> bool:
    """A one-pass screen for NaN/inf: they make Σx² non-finite (so can overflow, so a False needs a second
    look). torch.dot is used because it is several times faster than a reduction on this box."""
    flat = x.reshape(-1)
    return math.isfinite(float(torch.dot(flat, flat)))


def first_nonfinite(y: Tensor) -> tuple[int, int] | None:
    """(frame, dim) of the first NaN/inf in y [N, D], or None; row blocks keep the screen's memory small."""
    rows = max(1, (1 << 22) // max(1, y.shape[1]))
    for start in range(0, y.shape[0], rows):
        block = y[start : start + rows]
        if sum_of_squares_is_finite(block):
            continue
        bad = torch.nonzero(~torch.isfinite(block))
        if bad.numel():
            return start + int(bad[0, 0]), int(bad[0, 1])
    return None


def check_inputs(inputs: Any, n: int, columns: int, device: torch.device, name: str = "inputs") -> Tensor:
    """inputs: the GP's monotone input per frame, [N] (columns == 1) or [N, columns]; returned as float64.

    float64 because timestamps such as Unix seconds lose their sub-frame part in float32.
    """
    if isinstance(inputs, Tensor):
        x = inputs.detach().to(device=device, dtype=torch.float64)
    else:
        try:
            x = torch.as_tensor(np.asarray(inputs, dtype=np.float64), device=device)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be numbers, got {inputs!r}") from None
    expected = "[N]" if columns == 1 else f"[N, {columns}]"
    if (columns == 1 and x.ndim != 1) or (columns > 1 and (x.ndim != 2 or x.shape[1] != columns)):
        raise ValueError(f"{name} must have shape {expected} for this kernel, got {tuple(x.shape)}")
    if x.shape[0] != n:
        raise ValueError(f"{name} has {x.shape[0]} entries but y has {n} frames")
    x2 = x.reshape(n, columns)
    finite = torch.isfinite(x2)
    if not bool(finite.all()):
        frame, column = (int(v) for v in torch.nonzero(~finite)[0])
        value = float(x2[frame, column])
        raise ValueError(f"{name} must be finite, got {value} at index {_where(frame, column, columns)}")
    if n > 1:
        step = x2[1:] - x2[:-1]
        if bool((step < 0).any()):
            frame, column = (int(v) for v in torch.nonzero(step < 0)[0])
            raise ValueError(
                f"{name} must be non-decreasing, but index {_where(frame + 1, column, columns)} is "
                f"{float(x2[frame + 1, column])} after {float(x2[frame, column])}"
            )
    return x


def _where(frame: int, column: int, columns: int) -> str:
    return f"{frame}" if columns == 1 else f"{frame} (column {column})"


def check_noise_var(noise_var: Any, device: torch.device) -> Tensor:
    """noise_var: σ² > 0 as a float or 0-dim tensor; returned as a float64 0-dim tensor (gradient kept)."""
    if isinstance(noise_var, Tensor):
        if noise_var.numel() != 1:
            raise ValueError(f"noise_var must be a scalar, got a tensor of shape {tuple(noise_var.shape)}")
        value = float(noise_var.detach().reshape(()))
        out = noise_var.reshape(()).to(device=device, dtype=torch.float64)
    else:
        try:
            value = float(noise_var)
        except (TypeError, ValueError):
            raise ValueError(f"noise_var must be a positive finite number, got {noise_var!r}") from None
        out = torch.tensor(value, dtype=torch.float64, device=device)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"noise_var must be a positive finite number, got {value!r}")
    return out


def check_noise_vars(noise_var: Any, n: int, device: torch.device) -> Tensor:
    """σ² > 0 as a float or 0-dim tensor (returned 0-dim), or one variance per frame [n] (returned [n]),
    float64 on ``device`` with the gradient kept."""
    if isinstance(noise_var, Tensor) and noise_var.ndim == 1 and noise_var.numel() > 1:
        if noise_var.shape[0] != n:
            raise ValueError(f"per-frame noise_var has {noise_var.shape[0]} entries for {n} frames")
        if not bool(torch.isfinite(noise_var).all()) or bool((noise_var <= 0).any()):
            raise ValueError("per-frame noise_var must be finite and > 0")
        return noise_var.to(device=device, dtype=torch.float64)
    return check_noise_var(noise_var, device)
