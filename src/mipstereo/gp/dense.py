"""Dense GP posterior by Cholesky (eq. ``gp-regression``): O(N³ + N²D), the reference for the state-space
path and the only path for a full cross-distance matrix such as the Hou et al. pose kernel.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from ._checks import check_latents, check_noise_vars
from .kernels import Kernel, Matern32, Product

__all__ = ["dense_posterior", "pairwise_distance"]


def pairwise_distance(inputs: Tensor) -> Tensor:
    """|x_i − x_j| per input column: inputs [N] -> [N, N]; inputs [N, C] -> [N, N, C]."""
    if inputs.ndim == 1:
        return (inputs[:, None] - inputs[None, :]).abs()
    return (inputs[:, None, :] - inputs[None, :, :]).abs()


def _noise_diagonal(noise_var: Any, n: int, y: Tensor) -> Tensor:
    """σ² as a float/0-dim tensor, or per frame [N] -> the [N] diagonal of the noise covariance."""
    return check_noise_vars(noise_var, n, y.device).to(y.dtype).expand(n)


def dense_posterior(
    y: Tensor, distance: Tensor, kernel: Kernel, noise_var: Any, causal: bool = False
) -> tuple[Tensor, Tensor]:
    """Posterior of the latent z given y = z + ε (eq. ``gp``), from a given distance matrix.

    Args:
        y: latent codes [N, D]; the computation runs in y's dtype and on its device.
        distance: [N, N] distances d(t_i, t_j) for a :class:`Matern32`, or [N, N, 2] for a :class:`Product`.
        kernel: the covariance function κ(d).
        noise_var: σ² > 0 (float or 0-dim tensor, differentiable), or one variance per frame [N]
            (heteroscedastic noise: y_i = z_i + ε_i, ε_i ~ N(0, σ²_i)).
        causal: if True, frame i's posterior uses only frames 0..i (what a filter can know).

    Returns:
        mean [N, D] = C (C + Σ)⁻¹ Y and var [N] = diag(C − C (C + Σ)⁻¹ C) with Σ = σ²I (eq.
        ``gp-regression``) or diag(σ²_i), or their causal counterparts. The variance is the same for
        every latent dimension.
    """
    y = check_latents(y)
    n = y.shape[0]
    expected = (n, n, 2) if isinstance(kernel, Product) else (n, n)
    if not isinstance(kernel, Matern32 | Product):
        raise ValueError(f"kernel must be Matern32 or Product, got {type(kernel).__name__}")
    if tuple(distance.shape) != expected:
        raise ValueError(
            f"distance must have shape {list(expected)} for {n} frames, got {tuple(distance.shape)}"
        )
    if not bool(torch.isfinite(distance).all()) or bool((distance < 0).any()):
        raise ValueError("distance must be finite and >= 0")
    cov = kernel.covariance(distance.to(device=y.device, dtype=y.dtype))
    chol, info = torch.linalg.cholesky_ex(cov + torch.diag_embed(_noise_diagonal(noise_var, n, y)))
    if int(info) != 0:
        raise ValueError(f"C + σ²I is not positive definite (Cholesky failed at row {int(info) - 1})")
    # whitened[:, i] = L⁻¹ C[:, i]; forward substitution is causal, so its first i+1 rows are the
    # whitened cross-covariance of frame i with frames 0..i under the leading block of L.
    whitened = torch.linalg.solve_triangular(chol, cov, upper=False)
    if causal:
        whitened = torch.triu(whitened)
        mean = whitened.T @ torch.linalg.solve_triangular(chol, y, upper=False)
    else:
        mean = cov @ torch.cholesky_solve(y, chol)
    var = torch.diagonal(cov) - (whitened * whitened).sum(0)
    return mean, var
