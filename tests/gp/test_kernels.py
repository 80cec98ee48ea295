"""Kernels: closed form against scikit-learn, state space against scipy's expm, Van Loan and 50-digit
Decimal arithmetic; hyperparameter handling and the prior's dict format."""

from __future__ import annotations

import math
import re
from decimal import Decimal, getcontext

import numpy as np
import pytest
import scipy.linalg
import torch
from sklearn.gaussian_process.kernels import ConstantKernel, Matern

from mipstereo.gp import PUBLISHED_HYPERPARAMETERS, GPPrior, Matern32, Product


@pytest.mark.parametrize("magnitude, lengthscale", [(1.0, 1.0), (3.1585, 1.1634), (0.02, 40.0)])
def test_covariance_matches_sklearn_matern_nu_1_5(magnitude, lengthscale, rng):
    x = np.sort(rng.uniform(0, 5 * lengthscale, 30))[:, None]
    reference = (ConstantKernel(magnitude) * Matern(length_scale=lengthscale, nu=1.5))(x)
    d = torch.tensor(np.abs(x - x.T))
    ours = Matern32(magnitude, lengthscale).covariance(d)
    np.testing.assert_allclose(ours.detach().numpy(), reference, rtol=1e-12, atol=1e-14)


def test_covariance_keeps_dtype_and_device(device, dtype):
    d = torch.linspace(0, 3, 7, dtype=dtype, device=device)
    out = Matern32(2.0, 0.5).covariance(d)
    assert out.dtype == dtype and out.device == d.device
    assert float(out[0].detach()) == pytest.approx(2.0)


def _scipy_transition(kernel: Matern32, dt: float) -> np.ndarray:
    return scipy.linalg.expm(kernel.F().detach().numpy() * dt)


@pytest.mark.parametrize("lengthscale", [0.3, 1.0, 7.0])
def test_transition_equals_expm_of_feedback_matrix(lengthscale):
    kernel = Matern32(1.7, lengthscale)
    dts = np.array([0.0, 1e-6, 0.01, 0.3, 1.0, 4.0, 20.0]) * lengthscale
    ours = kernel.transition(torch.tensor(dts)).detach().numpy()
    for a, dt in zip(ours, dts, strict=True):
        np.testing.assert_allclose(a, _scipy_transition(kernel, dt), rtol=1e-10, atol=1e-13)


def _van_loan_noise(kernel: Matern32, dt: float) -> np.ndarray:
    """Q = ∫₀^dt e^{Fτ} L Qc Lᵀ e^{Fᵀτ} dτ by Van Loan's block exponential, Qc = 4 λ³ γ² for Matérn-3/2."""
    f = kernel.F().detach().numpy()
    lam = math.sqrt(3.0) / float(kernel.lengthscale.detach())
    qc = 4.0 * lam**3 * float(kernel.magnitude.detach())
    block = np.zeros((4, 4))
    block[:2, :2], block[:2, 2:], block[2:, 2:] = -f, np.diag([0.0, qc]), f.T
    e = scipy.linalg.expm(block * dt)
    return e[2:, 2:].T @ e[:2, 2:]


# Van Loan exponentiates -F dt too, whose growth e^{λ dt} limits it to modest gaps.
@pytest.mark.parametrize("dt", [0.05, 0.5, 1.5])
def test_process_noise_equals_van_loan_integral(dt):
    kernel = Matern32(2.5, 1.3)
    ours = kernel.process_noise(torch.tensor([dt], dtype=torch.float64))[0].detach().numpy()
    np.testing.assert_allclose(ours, _van_loan_noise(kernel, dt), rtol=1e-9, atol=1e-12)


def _decimal_noise(gamma2: float, lengthscale: float, dt: float) -> list[float]:
    """Pinf − A Pinf Aᵀ at 60 significant digits: the cancellation that ruins float64 is harmless here."""
    getcontext().prec = 60
    g, lam, t = Decimal(gamma2), Decimal(3).sqrt() / Decimal(lengthscale), Decimal(dt)
    x = lam * t
    e = (-x).exp()
    a = [[e * (1 + x), t * e], [-lam * x * e, e * (1 - x)]]
    p = [g, g * lam * lam]
    apa = [[sum(a[i][k] * p[k] * a[j][k] for k in range(2)) for j in range(2)] for i in range(2)]
    return [float(p[0] - apa[0][0]), float(-apa[0][1]), float(p[1] - apa[1][1])]


@pytest.mark.parametrize("dt", [0.0, 1e-9, 1e-6, 1e-4, 3e-3, 0.2, 0.5, 1.0, 30.0])
def test_process_noise_relative_accuracy_at_small_gaps(dt):
    gamma2, lengthscale = 3.1585, 1.1634
    kernel = Matern32(gamma2, lengthscale)
    ours = kernel.process_noise(torch.tensor([dt], dtype=torch.float64))[0].detach().numpy()
    reference = _decimal_noise(gamma2, lengthscale, dt)
    np.testing.assert_allclose([ours[0, 0], ours[0, 1], ours[1, 1]], reference, rtol=1e-12, atol=1e-300)
    assert ours[0, 1] == ours[1, 0]


def test_state_space_finite_and_valid_over_huge_gap_range():
    kernel = Matern32(2.0, 0.5)
    dts = torch.tensor([0.0, 1e-12, 1e-4, 1.0, 5e2, 1e3 * 0.5, 1e6, 1e30, 1e300], dtype=torch.float64)
    a, q = kernel.transition(dts), kernel.process_noise(dts)
    assert torch.isfinite(a).all() and torch.isfinite(q).all()
    torch.testing.assert_close(a[0], torch.eye(2, dtype=torch.float64))
    assert q[0].abs().max() == 0.0
    # Far beyond the length-scale the state forgets everything: A -> 0, Q -> Pinf.
    torch.testing.assert_close(a[-1], torch.zeros(2, 2, dtype=torch.float64))
    torch.testing.assert_close(q[-1], kernel.Pinf())
    assert (torch.linalg.eigvalsh(q) >= -1e-15).all()


def test_state_space_in_float32_has_no_nan():
    kernel = Matern32(2.0, 0.5)
    dts = torch.tensor([0.0, 1e-7, 1e-4, 1.0, 1e3, 1e30], dtype=torch.float32)
    assert torch.isfinite(kernel.transition(dts)).all() and torch.isfinite(kernel.process_noise(dts)).all()


def test_state_space_reproduces_covariance():
    # H A(dt) Pinf Hᵀ is the covariance between the function values dt apart.
    kernel = Matern32(1.3, 0.8)
    dts = torch.tensor([0.0, 0.1, 0.8, 3.0], dtype=torch.float64)
    ours = (kernel.H() @ kernel.transition(dts) @ kernel.Pinf() @ kernel.H().T)[:, 0, 0]
    torch.testing.assert_close(ours, kernel.covariance(dts))


def test_numpy_state_space_matches_torch():
    for kernel, gaps in [
        (Matern32(1.3, 0.8), [0.0, 1e-5, 0.4, 9.0]),
        (Product(Matern32(1.3, 0.8), Matern32(0.5, 3.0)), [[0.0, 0.1], [0.3, 0.0], [1.0, 2.0]]),
    ]:
        pinf, step = kernel.numpy_state_space()
        np.testing.assert_allclose(pinf, kernel.Pinf().detach().numpy(), rtol=1e-14)
        dt = torch.tensor(gaps, dtype=torch.float64)
        a, q = kernel.transition(dt).detach().numpy(), kernel.process_noise(dt).detach().numpy()
        for i, gap in enumerate(gaps):
            a_np, q_np = step(gap)
            np.testing.assert_allclose(a_np, a[i], rtol=1e-13, atol=1e-16)
            np.testing.assert_allclose(q_np, q[i], rtol=1e-13, atol=1e-16)


def test_product_state_space_is_exact():
    k1, k2 = Matern32(1.5, 0.7), Matern32(0.8, 2.5)
    kernel = Product(k1, k2)
    assert kernel.state_dim == 4
    dt = torch.tensor([[0.0, 0.0], [0.3, 0.0], [0.0, 1.2], [0.4, 0.9], [5.0, 0.1]], dtype=torch.float64)
    a, q, pinf, h = kernel.transition(dt), kernel.process_noise(dt), kernel.Pinf(), kernel.H()
    # The covariance between states dt apart is A Pinf; observed, it is κ1(dt1)·κ2(dt2).
    covariance = (h @ a @ pinf @ h.T)[:, 0, 0]
    expected = k1.covariance(dt[:, 0]) * k2.covariance(dt[:, 1])
    torch.testing.assert_close(covariance, expected, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(q, pinf - a @ pinf @ a.transpose(-1, -2), rtol=1e-10, atol=1e-12)
    # When both inputs advance together, A = expm((F1 ⊕ F2) dt).
    for step in (0.2, 1.5):
        both = torch.tensor([[step, step]], dtype=torch.float64)
        expm = scipy.linalg.expm(kernel.F().detach().numpy() * step)
        np.testing.assert_allclose(kernel.transition(both)[0].detach().numpy(), expm, rtol=1e-10, atol=1e-13)


def test_product_covariance_and_shape_errors():
    kernel = Product(Matern32(2.0, 1.0), Matern32(0.5, 3.0))
    d = torch.tensor([[0.0, 0.0], [1.0, 2.0]], dtype=torch.float64)
    expected = torch.tensor([2.0 * 0.5, 2.0 * 0.5], dtype=torch.float64)
    expected[1] = Matern32(2.0, 1.0).covariance(d[1, 0]) * Matern32(0.5, 3.0).covariance(d[1, 1])
    torch.testing.assert_close(kernel.covariance(d), expected)
    with pytest.raises(ValueError, match=r"\[\.\.\., 2\]"):
        kernel.covariance(torch.zeros(3))
    with pytest.raises(ValueError, match="Matern32"):
        Product(Matern32(), "time")  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), "x"])
def test_non_positive_hyperparameters_raise_naming_the_value(bad):
    shown = re.escape(repr(bad))
    with pytest.raises(ValueError, match=f"magnitude.*{shown}"):
        Matern32(magnitude=bad)
    with pytest.raises(ValueError, match=f"lengthscale.*{shown}"):
        Matern32(lengthscale=bad)
    with pytest.raises(ValueError, match=f"noise_var.*{shown}"):
        GPPrior(Matern32(), bad)


def test_parameters_are_raw_and_positive():
    kernel = Matern32(magnitude=1e-3, lengthscale=250.0)
    assert {name for name, _ in kernel.named_parameters()} == {"raw_magnitude", "raw_lengthscale"}
    assert float(kernel.magnitude) == pytest.approx(1e-3, rel=1e-12)
    assert float(kernel.lengthscale) == pytest.approx(250.0, rel=1e-12)
    with torch.no_grad():
        kernel.raw_magnitude.fill_(-50.0)  # any raw value maps to a positive magnitude
    assert float(kernel.magnitude) > 0


def test_negative_gap_is_rejected():
    with pytest.raises(ValueError, match=r"-0\.5.*index 1"):
        Matern32().transition(torch.tensor([0.1, -0.5], dtype=torch.float64))


def test_prior_dict_round_trip():
    prior = GPPrior(
        Matern32(**{k: PUBLISHED_HYPERPARAMETERS[k] for k in ("magnitude", "lengthscale")}), 1.2047
    )
    as_dict = prior.to_dict()
    assert as_dict.pop("kernel") == "matern32"
    assert as_dict == pytest.approx(PUBLISHED_HYPERPARAMETERS, rel=1e-14)
    assert PUBLISHED_HYPERPARAMETERS == {"magnitude": 3.1585, "lengthscale": 1.1634, "noise_var": 1.2047}
    product = {
        "kernel": "product",
        "factors": [{"magnitude": 2.0, "lengthscale": 0.5}, {"magnitude": 0.25, "lengthscale": 4.0}],
        "noise_var": 0.1,
    }
    restored = GPPrior.from_dict(product)
    assert isinstance(restored.kernel, Product)
    assert restored.to_dict() == product
    assert GPPrior.from_dict(prior.to_dict()).to_dict() == prior.to_dict()


@pytest.mark.parametrize(
    "d, message",
    [
        ({"kernel": "rbf", "magnitude": 1, "lengthscale": 1, "noise_var": 1}, "'matern32' or 'product'"),
        ({"kernel": "matern32", "magnitude": 1, "lengthscale": 1}, "noise_var"),
        ({"kernel": "matern32", "lengthscale": 1, "noise_var": 1}, "magnitude"),
        ({"kernel": "matern32", "magnitude": -2, "lengthscale": 1, "noise_var": 1}, "-2"),
        ({"kernel": "product", "factors": [{"magnitude": 1, "lengthscale": 1}], "noise_var": 1}, "two"),
        ([1, 2], "dict"),
    ],
)
def test_prior_dict_errors(d, message):
    with pytest.raises(ValueError, match=message):
        GPPrior.from_dict(d)
