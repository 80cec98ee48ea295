"""Fitting the GP hyperparameters (γ², ℓ, σ²) to unlabeled latent codes by maximising the marginal
likelihood, which the Kalman filter gives in O(N·D) (:func:`mipstereo.gp.log_marginal_likelihood`)."""

from __future__ import annotations

import copy
import math
from typing import Any

import torch
from torch import Tensor
from tqdm.auto import tqdm

from .kernels import GPPrior
from .statespace import log_marginal_likelihood

__all__ = ["fit_prior", "log_marginal_likelihood"]


def fit_prior(
    y: Tensor, inputs: Any, prior: GPPrior, steps: int = 200, lr: float = 0.05, progress: bool = False
) -> GPPrior:
    """Maximise log p(y | γ², ℓ, σ²) with Adam on the raw (softplus) parameters.

    Args:
        y: latent codes [N, D] (standardise them first if their scale is arbitrary). Under autograd the
            filter keeps every frame's [s+1, D] intermediates, so subsample D for very wide latents.
        inputs: the kernel's inputs [N] (or [N, 2] for a product kernel), non-decreasing.
        prior: the starting point; it is not modified.
        steps: Adam iterations. lr: Adam step size in raw-parameter units (softplus⁻¹ space).
        progress: show a tqdm bar.

    Returns:
        A fitted copy of ``prior``.
    """
    if not isinstance(steps, int) or steps < 0:
        raise ValueError(f"steps must be an int >= 0, got {steps!r}")
    if not (isinstance(lr, int | float) and math.isfinite(lr) and lr > 0):
        raise ValueError(f"lr must be a positive number, got {lr!r}")
    fitted = copy.deepcopy(prior)
    optimizer = torch.optim.Adam(fitted.parameters(), lr=lr)
    # Per-value scale, so lr means the same for any N and D.
    scale = 1.0 / y.numel()
    for step in tqdm(range(steps), desc="fit GP prior", disable=not progress):
        optimizer.zero_grad()
        loss = -log_marginal_likelihood(y, inputs, fitted.kernel, fitted.noise_var) * scale
        if not torch.isfinite(loss):
            raise ValueError(f"the marginal likelihood became {float(loss)} at step {step}; try a smaller lr")
        loss.backward()
        optimizer.step()
    return fitted
