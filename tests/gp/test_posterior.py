"""Posterior inference: every state-space method against the dense Cholesky solve (float64), the dense
solve against scikit-learn's GaussianProcessRegressor, the log marginal likelihood against a dense
multivariate normal, gradients by gradcheck, and the errors."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.linalg
import scipy.stats
import torch
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import ConstantKernel, Matern
from torch.distributions import MultivariateNormal
from torch.func import functional_call

from mipstereo.gp import (
    GPPrior,
    Matern32,
    Product,
    StreamingFilter,
    dense_posterior,
    log_marginal_likelihood,
    pairwise_distance,
    posterior,
)

F64 = torch.float64


def irregular_times(rng: np.random.Generator, n: int, scale: float = 1.0) -> np.ndarray:
    """Non-decreasing times with short, long and zero gaps (repeated frames)."""
    gaps = rng.exponential(0.4 * scale, n) * rng.choice([0.05, 1.0, 6.0], n)
    gaps[rng.random(n) < 0.15] = 0.0
    return np.cumsum(gaps) - gaps[0]


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.detach().double() - b.detach().double()).abs().max() / b.detach().double().abs().max())


def latents(rng: np.random.Generator, n: int, d: int) -> torch.Tensor:
    return torch.tensor(rng.standard_normal((n, d)) * 1.5 + 0.3, dtype=F64)


GRID = list(itertools.product([0.5, 3.1585], [0.2, 1.1634, 10.0], [0.01, 1.2047, 20.0]))


@pytest.mark.parametrize("magnitude, lengthscale, noise_var", GRID)
@pytest.mark.parametrize("n", [1, 2, 37])
def test_smoother_equals_dense(magnitude, lengthscale, noise_var, n, rng):
    t = torch.tensor(irregular_times(rng, n, lengthscale))
    y = latents(rng, n, 3)
    kernel = Matern32(magnitude, lengthscale)
    mean_dense, var_dense = dense_posterior(y, pairwise_distance(t), kernel, noise_var)
    mean, var = posterior(y, t, kernel, noise_var)
    assert rel_err(mean, mean_dense) < 1e-8
    assert rel_err(var, var_dense) < 1e-8
    # method="dense" against a solve written here with SciPy, not against dense_posterior (the same code)
    dense_mean, dense_var = posterior(y, t, kernel, noise_var, method="dense")
    ref_mean, ref_var = _scipy_latent_posterior(t.numpy(), y.numpy(), magnitude, lengthscale, noise_var)
    assert rel_err(dense_mean, torch.from_numpy(ref_mean)) < 1e-8
    assert rel_err(dense_var, torch.from_numpy(ref_var)) < 1e-8


def _scipy_latent_posterior(t, y, magnitude, lengthscale, noise_var):
    """E[z | y] [N, D] and Var[z_i | y] [N] for y = z + noise, z ~ GP(0, Matérn-3/2), by a float64 Cholesky solve."""
    r = np.sqrt(3.0) * np.abs(t[:, None] - t[None, :]) / lengthscale
    k = magnitude * (1.0 + r) * np.exp(-r)
    factor = scipy.linalg.cho_factor(k + noise_var * np.eye(len(t)))
    mean = k @ scipy.linalg.cho_solve(factor, y)
    var = np.diag(k) - np.einsum("ij,ji->i", k, scipy.linalg.cho_solve(factor, k))
    return mean, var


def _sklearn_latent_posterior(t, y, magnitude, lengthscale, noise_var):
    kernel = ConstantKernel(magnitude, "fixed") * Matern(
        length_scale=lengthscale, length_scale_bounds="fixed", nu=1.5
    )
    gpr = GaussianProcessRegressor(kernel=kernel, alpha=noise_var, optimizer=None, normalize_y=False)
    x = np.asarray(t)[:, None]
    gpr.fit(x, y.numpy())
    mean, std = gpr.predict(x, return_std=True)
    std = std[:, 0] if std.ndim == 2 else std
    return torch.tensor(mean.reshape(len(x), -1)), torch.tensor(std**2)


@pytest.mark.parametrize("magnitude, lengthscale, noise_var", [(3.1585, 1.1634, 1.2047), (0.7, 0.3, 0.05)])
def test_dense_and_smoother_equal_sklearn(magnitude, lengthscale, noise_var, rng):
    t = irregular_times(rng, 30, lengthscale)
    y = latents(rng, 30, 4)
    kernel = Matern32(magnitude, lengthscale)
    ref_mean, ref_var = _sklearn_latent_posterior(t, y, magnitude, lengthscale, noise_var)
    for method in ("dense", "smoother"):
        mean, var = posterior(y, t, kernel, noise_var, method=method)
        assert rel_err(mean, ref_mean) < 1e-8, method
        assert rel_err(var, ref_var) < 1e-7, method


def test_causal_dense_equals_sklearn_on_each_prefix(rng):
    t = irregular_times(rng, 12)
    y = latents(rng, 12, 2)
    mean, var = dense_posterior(y, pairwise_distance(torch.tensor(t)), Matern32(1.3, 0.9), 0.4, causal=True)
    for i in range(12):
        ref_mean, ref_var = _sklearn_latent_posterior(t[: i + 1], y[: i + 1], 1.3, 0.9, 0.4)
        assert rel_err(mean[i], ref_mean[i]) < 1e-9
        assert abs(float(var[i].detach()) - float(ref_var[i])) < 1e-9


@pytest.mark.parametrize("magnitude, lengthscale, noise_var", GRID[::3])
def test_filter_equals_dense_causal(magnitude, lengthscale, noise_var, rng):
    t = torch.tensor(irregular_times(rng, 25, lengthscale))
    y = latents(rng, 25, 3)
    kernel = Matern32(magnitude, lengthscale)
    ref_mean, ref_var = dense_posterior(y, pairwise_distance(t), kernel, noise_var, causal=True)
    mean, var = posterior(y, t, kernel, noise_var, method="filter")
    assert rel_err(mean, ref_mean) < 1e-8
    assert rel_err(var, ref_var) < 1e-8


def _windowed_dense(y, distance, kernel, noise_var, lag):
    n = y.shape[0]
    mean, var = torch.empty_like(y), torch.empty(n, dtype=y.dtype)
    for i in range(n):
        j = min(i + lag, n - 1)
        m, v = dense_posterior(y[: j + 1], distance[: j + 1, : j + 1], kernel, noise_var)
        mean[i], var[i] = m[i], v[i]
    return mean, var


@pytest.mark.parametrize("lag", [0, 1, 2, 3, 6, 18, 19, 25])
def test_fixed_lag_equals_dense_on_each_window(lag, rng):
    n = 20
    t = torch.tensor(irregular_times(rng, n))
    y = latents(rng, n, 3)
    kernel = Matern32(2.0, 0.8)
    ref_mean, ref_var = _windowed_dense(y, pairwise_distance(t), kernel, 0.3, lag)
    mean, var = posterior(y, t, kernel, 0.3, method="fixed-lag", lag=lag)
    assert rel_err(mean, ref_mean) < 1e-8
    assert rel_err(var, ref_var) < 1e-8


def product_inputs(rng: np.random.Generator, n: int) -> torch.Tensor:
    return torch.tensor(np.stack([irregular_times(rng, n), irregular_times(rng, n, 2.0)], 1))


@pytest.mark.parametrize("method", ["smoother", "filter", "fixed-lag"])
def test_product_kernel_equals_dense_product(method, rng):
    n = 24
    x = product_inputs(rng, n)
    y = latents(rng, n, 3)
    kernel = Product(Matern32(1.5, 0.7), Matern32(0.8, 2.5))
    distance = pairwise_distance(x)
    assert distance.shape == (n, n, 2)
    if method == "fixed-lag":
        ref_mean, ref_var = _windowed_dense(y, distance, kernel, 0.2, lag=4)
        mean, var = posterior(y, x, kernel, 0.2, method=method, lag=4)
    else:
        ref_mean, ref_var = dense_posterior(y, distance, kernel, 0.2, causal=method == "filter")
        mean, var = posterior(y, x, kernel, 0.2, method=method)
    assert rel_err(mean, ref_mean) < 1e-8
    assert rel_err(var, ref_var) < 1e-8


def test_single_frame_is_the_hand_computed_posterior():
    y = torch.tensor([[2.0, -1.0, 0.5]], dtype=F64)
    magnitude, noise = 3.0, 1.0
    for method, extra in [("smoother", {}), ("filter", {}), ("dense", {}), ("fixed-lag", {"lag": 0})]:
        mean, var = posterior(y, [5.0], Matern32(magnitude, 0.4), noise, method=method, **extra)
        torch.testing.assert_close(mean, y * magnitude / (magnitude + noise))
        torch.testing.assert_close(var, torch.tensor([magnitude * noise / (magnitude + noise)], dtype=F64))


def test_repeated_frames_equal_one_frame_of_their_average(rng):
    # Two observations at the same time are one observation of their mean with half the noise; the
    # reference is that heteroscedastic GP solved directly.
    t = torch.tensor([0.0, 0.5, 0.5, 1.3], dtype=F64)
    y = latents(rng, 4, 2)
    kernel = Matern32(1.0, 0.6)
    mean, var = posterior(y, t, kernel, 0.8)
    merged_y = torch.stack([y[0], (y[1] + y[2]) / 2, y[3]])
    c = kernel.covariance(pairwise_distance(t[[0, 1, 3]])).detach()
    noise = torch.diag(torch.tensor([0.8, 0.4, 0.8], dtype=F64))
    expected_mean = c @ torch.linalg.solve(c + noise, merged_y)
    expected_var = torch.diagonal(c - c @ torch.linalg.solve(c + noise, c))
    assert rel_err(mean[[0, 1, 3]], expected_mean) < 1e-10
    assert rel_err(var[[0, 1, 3]], expected_var) < 1e-10
    assert rel_err(mean[2], mean[1]) < 1e-12


@pytest.mark.parametrize("shape", [(6,), (2, 3, 4)])
def test_streaming_filter_equals_batch_filter(shape, rng):
    n = 30
    t = torch.tensor(irregular_times(rng, n))
    d = int(np.prod(shape))
    y = latents(rng, n, d)
    kernel = Matern32(1.7, 0.6)
    ref_mean, ref_var = posterior(y, t, kernel, 0.5, method="filter")
    stream = StreamingFilter(kernel, 0.5)
    out = torch.empty(shape, dtype=F64)
    for i in range(n):
        estimate = stream.update(y[i].reshape(shape), float(t[i]), out=out if i % 2 else None)
        assert estimate.shape == shape
        assert float((estimate.reshape(-1) - ref_mean[i]).abs().max()) < 1e-10
        assert abs(stream.variance - float(ref_var[i])) < 1e-10
    stream.reset()
    first = stream.update(y[0], 0.0)
    assert float((first - ref_mean[0]).abs().max()) < 1e-12


def test_streaming_filter_product_kernel(rng):
    n = 20
    x = product_inputs(rng, n)
    y = latents(rng, n, 5)
    kernel = Product(Matern32(1.5, 0.7), Matern32(0.8, 2.5))
    ref_mean, _ = posterior(y, x, kernel, 0.2, method="filter")
    stream = StreamingFilter(kernel, 0.2)
    for i in range(n):
        assert float((stream.update(y[i], x[i].tolist()) - ref_mean[i]).abs().max()) < 1e-10


def test_streaming_filter_errors():
    stream = StreamingFilter(Matern32(), 0.5)
    stream.update(torch.zeros(3, dtype=F64), 1.0)
    with pytest.raises(ValueError, match=r"non-decreasing.*0\.5.*1\.0"):
        stream.update(torch.zeros(3, dtype=F64), 0.5)
    with pytest.raises(ValueError, match="earlier frames had 3"):
        stream.update(torch.zeros(4, dtype=F64), 2.0)
    with pytest.raises(ValueError, match="finite"):
        stream.update(torch.tensor([0.0, float("nan"), 1.0], dtype=F64), 2.0)
    with pytest.raises(ValueError, match="finite"):
        stream.update(torch.zeros(3, dtype=F64), float("inf"))
    with pytest.raises(ValueError, match="2 finite"):
        StreamingFilter(Product(Matern32(), Matern32()), 0.5).update(torch.zeros(3), 1.0)
    # The rejected frames left the filter where it was: it now equals a filter that never saw them.
    after = stream.update(torch.ones(3, dtype=F64), 2.0)
    clean = StreamingFilter(Matern32(), 0.5)
    clean.update(torch.zeros(3, dtype=F64), 1.0)
    torch.testing.assert_close(after, clean.update(torch.ones(3, dtype=F64), 2.0), rtol=0, atol=0)


def test_log_marginal_likelihood_equals_dense_normal(rng):
    n, d = 18, 4
    t = irregular_times(rng, n)
    y = latents(rng, n, d)
    kernel = Matern32(2.2, 0.7)
    cov = kernel.covariance(pairwise_distance(torch.tensor(t))) + 0.35 * torch.eye(n, dtype=F64)
    reference = MultivariateNormal(torch.zeros(n, dtype=F64), cov.detach()).log_prob(y.T).sum()
    scipy_reference = (
        scipy.stats.multivariate_normal(np.zeros(n), cov.detach().numpy()).logpdf(y.numpy().T).sum()
    )
    ours = log_marginal_likelihood(y, t, kernel, 0.35)
    assert ours.dim() == 0
    assert float(ours) == pytest.approx(float(reference), rel=1e-10)
    assert float(ours) == pytest.approx(scipy_reference, rel=1e-10)


def test_log_marginal_likelihood_product_kernel(rng):
    n = 15
    x = product_inputs(rng, n)
    y = latents(rng, n, 2)
    kernel = Product(Matern32(1.5, 0.7), Matern32(0.8, 2.5))
    cov = kernel.covariance(pairwise_distance(x)) + 0.2 * torch.eye(n, dtype=F64)
    reference = MultivariateNormal(torch.zeros(n, dtype=F64), cov.detach()).log_prob(y.T).sum()
    assert float(log_marginal_likelihood(y, x, kernel, 0.2)) == pytest.approx(float(reference), rel=1e-10)


class _Fusion(torch.nn.Module):
    """posterior / log-likelihood as a function of a prior's parameters, for functional_call."""

    def __init__(self, prior: GPPrior, what: str, times: torch.Tensor) -> None:
        super().__init__()
        self.prior, self.what, self.times = prior, what, times

    def forward(self, y: torch.Tensor, noise_var: torch.Tensor) -> torch.Tensor:
        if self.what == "lml":
            return log_marginal_likelihood(y, self.times, self.prior.kernel, noise_var)
        method, lag = (self.what, None) if self.what != "fixed-lag" else ("fixed-lag", 2)
        return posterior(y, self.times, self.prior.kernel, noise_var, method=method, lag=lag)[0]


def _raw(value: torch.Tensor) -> torch.Tensor:
    return value + torch.log(-torch.expm1(-value))  # inverse softplus, differentiable


@pytest.mark.parametrize("what", ["smoother", "lml", "filter", "fixed-lag"])
def test_gradcheck_hyperparameters_and_latents(what, rng):
    t = torch.tensor(irregular_times(rng, 6))
    module = _Fusion(GPPrior(Matern32(), 1.0), what, t)

    def fused(magnitude, lengthscale, noise_var, y):
        parameters = {
            "prior.kernel.raw_magnitude": _raw(magnitude),
            "prior.kernel.raw_lengthscale": _raw(lengthscale),
        }
        return functional_call(module, parameters, (y, noise_var))

    inputs = [torch.tensor(v, dtype=F64, requires_grad=True) for v in (1.7, 0.6, 0.3)]
    y = latents(rng, 6, 2).requires_grad_()
    with torch.enable_grad():
        assert torch.autograd.gradcheck(fused, (*inputs, y))


def test_gradient_with_respect_to_latents_equals_dense(rng):
    t = torch.tensor(irregular_times(rng, 12))
    kernel = Matern32(1.2, 0.5)
    weights = latents(rng, 12, 3)
    grads = {}
    for method in ("dense", "smoother"):
        y = latents(np.random.default_rng(5), 12, 3).requires_grad_()
        with torch.enable_grad():
            (posterior(y, t, kernel, 0.4, method=method)[0] * weights).sum().backward()
        grads[method] = y.grad
    assert rel_err(grads["smoother"], grads["dense"]) < 1e-10


def test_autograd_path_gives_the_same_values(rng):
    t = torch.tensor(irregular_times(rng, 16))
    y = latents(rng, 16, 3)
    kernel = Matern32(1.2, 0.5)
    for method, lag in [("smoother", None), ("filter", None), ("fixed-lag", 3)]:
        plain = posterior(y, t, kernel, 0.4, method=method, lag=lag)
        with torch.enable_grad():
            tracked = posterior(y, t, kernel, 0.4, method=method, lag=lag)
        assert tracked[0].requires_grad  # through the kernel's parameters
        assert rel_err(tracked[0], plain[0]) < 1e-13 and rel_err(tracked[1], plain[1]) < 1e-13


def test_float32_and_device(device, dtype, rng):
    t = torch.tensor(irregular_times(rng, 40))
    y64 = latents(rng, 40, 5)
    kernel = Matern32(3.1585, 1.1634)
    ref_mean, ref_var = posterior(y64, t, kernel, 1.2047)
    y = y64.to(device=device, dtype=dtype)
    for method, lag in [("smoother", None), ("filter", None), ("fixed-lag", 2), ("dense", None)]:
        mean, var = posterior(y, t.to(device), kernel, 1.2047, method=method, lag=lag)
        assert (
            mean.dtype == dtype and mean.device == y.device and var.dtype == dtype and var.device == y.device
        )
        if method in ("smoother", "dense"):
            assert rel_err(mean.cpu(), ref_mean) < (1e-5 if dtype == torch.float32 else 1e-10)
            assert rel_err(var.cpu(), ref_var) < (1e-5 if dtype == torch.float32 else 1e-10)


def test_allocator_provides_the_output_buffers(rng):
    t = torch.tensor(irregular_times(rng, 10))
    y = latents(rng, 10, 3)
    kernel = Matern32(1.0, 0.5)
    requests = []

    def counting(shape, dtype, device):
        requests.append(shape)
        buffer = torch.empty(shape, dtype=dtype, device=device)
        requests.append(buffer)
        return buffer

    with torch.no_grad():
        mean, _ = posterior(y, t, kernel, 0.3, allocate=counting)
        assert requests[0] == (10, 3) and mean.data_ptr() == requests[1].data_ptr()
        requests.clear()
        posterior(y, t, kernel, 0.3, method="fixed-lag", lag=3, allocate=counting)
        assert [r for r in requests if isinstance(r, tuple)] == [(10, 3), (3, 2, 3)]
    with pytest.raises(ValueError, match="no_grad"), torch.enable_grad():
        posterior(y, t, kernel, 0.3, allocate=counting)  # the kernel's parameters require grad


def test_memory_mapped_output(tmp_path, rng):
    t = torch.tensor(irregular_times(rng, 9))
    y = latents(rng, 9, 4)
    kernel = Matern32(1.0, 0.5)
    path = tmp_path / "posterior.f64"

    def mapped(shape, dtype, device):
        return torch.from_file(str(path), shared=True, size=int(np.prod(shape)), dtype=dtype).view(shape)

    with torch.no_grad():
        mean, _ = posterior(y, t, kernel, 0.3, allocate=mapped)
    on_disk = np.fromfile(path, dtype=np.float64).reshape(9, 4)
    np.testing.assert_allclose(on_disk, mean.numpy(), rtol=0, atol=0)
    assert rel_err(mean, dense_posterior(y, pairwise_distance(t), kernel, 0.3)[0]) < 1e-10


def test_bad_allocator_is_reported():
    with pytest.raises(ValueError, match="allocate"), torch.no_grad():
        posterior(
            torch.zeros(3, 2, dtype=F64),
            [0, 1, 2],
            Matern32(),
            0.5,
            allocate=lambda s, d, dev: torch.empty(2),
        )


@pytest.mark.parametrize(
    "call, message",
    [
        (
            lambda y: posterior(y, [0.0, 1.0, 0.5, 2.0], Matern32(), 0.5),
            r"non-decreasing.*index 2.*0\.5 after 1\.0",
        ),
        (lambda y: posterior(y, [0.0, 1.0, float("nan"), 2.0], Matern32(), 0.5), r"finite.*nan.*index 2"),
        (lambda y: posterior(y, [0.0, 1.0, 2.0], Matern32(), 0.5), "3 entries but y has 4 frames"),
        (lambda y: posterior(y, [0, 1, 2, 3], Matern32(), 0.5, method="kalman"), "'kalman'"),
        (lambda y: posterior(y, [0, 1, 2, 3], Matern32(), 0.5, method="fixed-lag", lag=-1), "-1"),
        (lambda y: posterior(y, [0, 1, 2, 3], Matern32(), 0.5, method="fixed-lag"), "None"),
        (lambda y: posterior(y, [0, 1, 2, 3], Matern32(), 0.5, method="fixed-lag", lag=1.5), "1.5"),
        (lambda y: posterior(y, [0, 1, 2, 3], Matern32(), 0.5, lag=2), "only used by method 'fixed-lag'"),
        (lambda y: posterior(y, [0, 1, 2, 3], Matern32(), 0.0), "noise_var.*0.0"),
        (lambda y: posterior(y, [0, 1, 2, 3], Matern32(), float("nan")), "noise_var.*nan"),
        (lambda y: posterior(y[:, 0], [0, 1, 2, 3], Matern32(), 0.5), r"\[N, D\]"),
        (lambda y: posterior(y, [0, 1, 2, 3], Product(Matern32(), Matern32()), 0.5), r"\[N, 2\]"),
        (
            lambda y: posterior(y, [[0, 0], [1, 1], [2, 0.5], [3, 3]], Product(Matern32(), Matern32()), 0.5),
            r"index 2 \(column 1\)",
        ),
        (lambda y: posterior(y, [0, 1, 2, 3], "matern", 0.5), "Matern32 or Product"),
        (lambda y: log_marginal_likelihood(y, [0.0, 2.0, 1.0, 3.0], Matern32(), 0.5), "non-decreasing"),
    ],
)
def test_errors_name_the_problem(call, message):
    with pytest.raises(ValueError, match=message):
        call(torch.zeros(4, 3, dtype=F64))


def test_non_finite_latents_are_located():
    y = torch.zeros(5, 3, dtype=F64)
    y[3, 1] = float("inf")
    with pytest.raises(ValueError, match="inf at frame 3, dim 1"):
        posterior(y, [0, 1, 2, 3, 4], Matern32(), 0.5)
    y[3, 1] = float("nan")
    with pytest.raises(ValueError, match="nan at frame 3, dim 1"):
        dense_posterior(y, torch.zeros(5, 5, dtype=F64), Matern32(), 0.5)
    with pytest.raises(ValueError, match="at least one frame"):
        posterior(torch.zeros(0, 3), [], Matern32(), 0.5)


def test_dense_posterior_checks_distance_shape():
    with pytest.raises(ValueError, match=r"\[3, 3, 2\]"):
        dense_posterior(
            torch.zeros(3, 2, dtype=F64), torch.zeros(3, 3, dtype=F64), Product(Matern32(), Matern32()), 1
        )
    with pytest.raises(ValueError, match=">= 0"):
        dense_posterior(torch.zeros(2, 2, dtype=F64), -torch.ones(2, 2, dtype=F64), Matern32(), 1)


def _scipy_windowed(y: np.ndarray, t: np.ndarray, magnitude: float, lengthscale: float, noise_var: np.ndarray,
                    last: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Frame i's posterior given frames 0..last[i] under diag(σ²_k) noise, by a SciPy Cholesky (float64)."""
    C = _matern(t, magnitude, lengthscale)
    mean, var = np.empty_like(y), np.empty(len(t))
    for i, j in enumerate(last):
        seen = slice(0, j + 1)
        factor = scipy.linalg.cho_factor(C[seen, seen] + np.diag(noise_var[seen]))
        mean[i] = C[i, seen] @ scipy.linalg.cho_solve(factor, y[seen])
        var[i] = C[i, i] - C[i, seen] @ scipy.linalg.cho_solve(factor, C[seen, i])
    return mean, var


@pytest.mark.parametrize("method, lag", [("smoother", None), ("filter", None), ("fixed-lag", 2), ("dense", None)])
@pytest.mark.parametrize("autograd", [False, True], ids=["inference", "autograd"])
def test_per_frame_noise_equals_scipy_heteroscedastic_solve(method, lag, autograd, rng):
    n = 15
    t = irregular_times(rng, n)
    y = latents(rng, n, 4)
    noise_var = rng.uniform(0.05, 2.0, n)
    noise_var[6] = 80.0  # a distrusted frame
    last = {"filter": list(range(n)), "fixed-lag": [min(i + 2, n - 1) for i in range(n)]}.get(method, [n - 1] * n)
    ref_mean, ref_var = _scipy_windowed(y.numpy(), t, 1.7, 0.9, noise_var, last)
    with torch.set_grad_enabled(autograd):
        mean, var = posterior(y, torch.tensor(t), Matern32(1.7, 0.9), torch.tensor(noise_var), method=method, lag=lag)
    np.testing.assert_allclose(mean.detach().numpy(), ref_mean, atol=1e-9, rtol=0)
    np.testing.assert_allclose(var.detach().numpy(), ref_var, atol=1e-9, rtol=0)
    if method != "dense":
        ref_lml = sum(scipy.stats.multivariate_normal(np.zeros(n), np.diag(noise_var) + _matern(t, 1.7, 0.9)
                                                      ).logpdf(y.numpy()[:, d]) for d in range(4))
        lml = log_marginal_likelihood(y, torch.tensor(t), Matern32(1.7, 0.9), torch.tensor(noise_var))
        assert abs(float(lml) - ref_lml) < 1e-8 * abs(ref_lml)


def _matern(t: np.ndarray, magnitude: float, lengthscale: float) -> np.ndarray:
    r = np.sqrt(3.0) * np.abs(t[:, None] - t[None, :]) / lengthscale
    return magnitude * (1.0 + r) * np.exp(-r)


def test_per_frame_noise_needs_one_positive_variance_per_frame():
    y = torch.zeros(4, 2, dtype=F64)
    with pytest.raises(ValueError, match="3 entries for 4 frames"):
        posterior(y, [0, 1, 2, 3], Matern32(), torch.tensor([0.5, 0.5, 0.5], dtype=F64))
    with pytest.raises(ValueError, match="finite and > 0"):
        posterior(y, [0, 1, 2, 3], Matern32(), torch.tensor([0.5, 0.0, 0.5, 0.5], dtype=F64))
