"""Hyperparameter fitting: Adam on the O(N·D) marginal likelihood reaches the optimum that SciPy finds
on the dense O(N³) likelihood."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize
import scipy.stats
import torch

from mipstereo.gp import GPPrior, Matern32, fit_prior, log_marginal_likelihood


def _dense_negative_lml(log_params: np.ndarray, t: np.ndarray, y: np.ndarray) -> float:
    magnitude, lengthscale, noise = np.exp(log_params)
    r = np.sqrt(3.0) * np.abs(t[:, None] - t[None, :]) / lengthscale
    cov = magnitude * (1 + r) * np.exp(-r) + noise * np.eye(len(t))
    return -scipy.stats.multivariate_normal(np.zeros(len(t)), cov).logpdf(y.T).sum()


def test_fit_prior_reaches_the_dense_optimum(rng):
    n, d = 40, 8
    t = np.sort(rng.uniform(0, 20, n))
    r = np.sqrt(3.0) * np.abs(t[:, None] - t[None, :]) / 2.0
    cov = 1.5 * (1 + r) * np.exp(-r)
    y = rng.multivariate_normal(np.zeros(n), cov, size=d).T + np.sqrt(0.2) * rng.standard_normal((n, d))
    start = GPPrior(Matern32(1.0, 1.0), 1.0)
    with torch.enable_grad():
        fitted = fit_prior(torch.tensor(y), t, start, steps=150, lr=0.1)
    assert start.to_dict() == GPPrior(Matern32(1.0, 1.0), 1.0).to_dict()  # the start is left alone
    best = scipy.optimize.minimize(
        _dense_negative_lml,
        np.zeros(3),
        args=(t, y),
        method="Nelder-Mead",
        options={"xatol": 1e-8, "fatol": 1e-10, "maxiter": 4000},
    )
    ours = fitted.to_dict()
    np.testing.assert_allclose(
        [ours["magnitude"], ours["lengthscale"], ours["noise_var"]], np.exp(best.x), rtol=0.01
    )
    reached = float(log_marginal_likelihood(torch.tensor(y), t, fitted.kernel, fitted.noise_var))
    assert reached == pytest.approx(-best.fun, abs=1e-3 * abs(best.fun))


def test_fit_prior_argument_errors():
    prior = GPPrior(Matern32(), 1.0)
    with pytest.raises(ValueError, match="steps"):
        fit_prior(torch.zeros(3, 2), [0, 1, 2], prior, steps=-1)
    with pytest.raises(ValueError, match="lr"):
        fit_prior(torch.zeros(3, 2), [0, 1, 2], prior, lr=0.0)
