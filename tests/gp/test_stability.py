"""Numerical stability: 100,000 frames with gaps from 1e-4 to 1e3 length-scales (and repeats) in float32."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mipstereo.gp import Matern32, posterior


@pytest.mark.slow
def test_float32_smoother_over_100k_frames_agrees_with_float64(rng):
    n, lengthscale = 100_000, 1.0
    gaps = lengthscale * 10.0 ** rng.uniform(-4, 3, n - 1)
    gaps[rng.random(n - 1) < 0.05] = 0.0
    t = np.concatenate([[0.0], np.cumsum(gaps)])
    signal = np.sin(t[:, None] / 3.0 + np.arange(3)) + 0.3 * rng.standard_normal((n, 3))
    kernel = Matern32(3.1585, lengthscale)
    mean64, var64 = posterior(torch.tensor(signal), t, kernel, 1.2047)
    mean32, var32 = posterior(torch.tensor(signal, dtype=torch.float32), t, kernel, 1.2047)
    assert torch.isfinite(mean32).all() and torch.isfinite(var32).all()
    assert float((mean32.double() - mean64).norm() / mean64.norm()) < 1e-4
    assert float(((var32.double() - var64).abs() / var64).max()) < 1e-4
