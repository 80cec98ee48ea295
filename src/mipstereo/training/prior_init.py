"""Initial GP hyperparameters scaled to a network's own latent codes (training stage 2 and fit-prior).

The published values (γ² = 3.16, ℓ = 1.16, σ² = 1.20) belong to the public DispNetC's latent scale
and KITTI's time base. The prior is zero-mean, so each latent value y has E[y²] = γ² + σ²: we set
γ² + σ² to the latents' mean square and split it in the published ratio γ² : σ² = 3.16 : 1.20, and
take ℓ = ``spacings`` x the median gap of the kernel input between consecutive frames (per factor
for the ``time*gyro`` product, each factor's magnitude √γ²). A kernel input that never advances
(a still camera) keeps the published ℓ.
"""

from __future__ import annotations

import math

import numpy as np

from mipstereo import gp
from mipstereo.fusion.priors import get_prior

__all__ = ["median_input_gap", "prior_from_latents"]


def median_input_gap(inputs: list[np.ndarray]) -> float | None:
    """Median positive gap between consecutive entries over several input arrays [F] (None if none)."""
    gaps = np.concatenate([np.diff(np.asarray(x, dtype=np.float64)) for x in inputs]) if inputs else np.empty(0)
    gaps = gaps[np.isfinite(gaps) & (gaps > 0)]
    return float(np.median(gaps)) if gaps.size else None


def prior_from_latents(kind: str, second_moment: float, inputs: list[np.ndarray], spacings: float) -> gp.GPPrior:
    """A GPPrior for prior ``kind`` from the latents' mean square and the kernel inputs ([F] or [F, 2] each)."""
    if not math.isfinite(second_moment) or second_moment <= 0:
        raise ValueError(f"latent mean square must be a positive number, got {second_moment!r}")
    published = gp.PUBLISHED_HYPERPARAMETERS
    share = published["magnitude"] / (published["magnitude"] + published["noise_var"])
    magnitude, noise = second_moment * share, second_moment * (1.0 - share)

    def lengthscale(columns: list[np.ndarray]) -> float:
        gap = median_input_gap(columns)
        return spacings * gap if gap else published["lengthscale"]

    if get_prior(kind).columns == 2:  # a product kernel: one factor per input column
        factors = [{"magnitude": math.sqrt(magnitude), "lengthscale": lengthscale([x[:, c] for x in inputs])}
                   for c in (0, 1)]
        return gp.GPPrior.from_dict({"kernel": "product", "factors": factors, "noise_var": noise})
    return gp.GPPrior.from_dict({"kernel": "matern32", "magnitude": magnitude, "lengthscale": lengthscale(inputs),
                                 "noise_var": noise})
