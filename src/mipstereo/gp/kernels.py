"""Covariance functions of the temporal GP: Matérn-3/2 and products of Matérn-3/2 factors.

Each kernel gives its closed form ``covariance(d)`` (eqs. ``timekernel`` and ``gyrokernel`` of the paper,
the same function evaluated on a time or a cumulative gyro distance) and its exact state-space form
(``F``, ``H``, ``Pinf``, ``transition(dt) = expm(F dt)``, ``process_noise(dt) = Pinf - A Pinf A^T``), which
``mipstereo.gp.statespace`` turns into linear-time inference. Hyperparameters are stored unconstrained
(``raw_*``) and exposed positive through a softplus, as GPyTorch does.

The process noise is evaluated in a closed form that does not subtract nearly equal numbers, so it stays
accurate for dt from 0 to far beyond the length-scale: ``Q11 = gamma^2 P(3, 2x)`` with ``P`` the regularised
lower incomplete gamma function and ``x = sqrt(3) dt / lengthscale``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.special
import torch
from torch import Tensor, nn

__all__ = ["Matern32", "Product", "GPPrior", "PUBLISHED_HYPERPARAMETERS", "Kernel"]

# The public code's trained values (time kernel, DispNetC latents); used when nothing else is given.
PUBLISHED_HYPERPARAMETERS: dict[str, float] = {
    "magnitude": 3.1585,
    "lengthscale": 1.1634,
    "noise_var": 1.2047,
}

StepFunction = Callable[[Any], tuple[np.ndarray, np.ndarray]]

# exp(-x) underflows to 0 in float64 beyond x ~ 745, so clamping there changes no value and keeps
# x * exp(-x) away from inf * 0 for huge gaps.
_MAX_SCALED_GAP = 1000.0


def _positive_float(name: str, value: Any) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}") from None
    if not math.isfinite(number) or number <= 0.0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return number


def inverse_softplus(value: float) -> float:
    """The raw parameter whose softplus is ``value`` (> 0), without overflow for large values."""
    return value + math.log(-math.expm1(-value))


def _raw_parameter(name: str, value: Any) -> nn.Parameter:
    # float64: there are only a few, the state-space recursion runs in float64 anyway, and to_dict then
    # gives back exactly the numbers that went in.
    raw = inverse_softplus(_positive_float(name, value))
    return nn.Parameter(torch.tensor(raw, dtype=torch.float64))


class _TorchOps:
    """Array operations for tensors (differentiable)."""

    exp = staticmethod(torch.exp)
    expm1 = staticmethod(torch.expm1)

    @staticmethod
    def gammainc3(u: Tensor) -> Tensor:
        return torch.special.gammainc(torch.full_like(u, 3.0), u)

    @staticmethod
    def clamp_max(x: Tensor, limit: float) -> Tensor:
        return torch.clamp(x, max=limit)


class _FloatOps:
    """The same operations for Python floats (the streaming filter's per-frame path): plain float
    arithmetic costs tens of nanoseconds where a NumPy scalar operation costs about a microsecond."""

    exp = staticmethod(math.exp)
    expm1 = staticmethod(math.expm1)

    @staticmethod
    def gammainc3(u: float) -> float:
        return float(scipy.special.gammainc(3.0, u))

    @staticmethod
    def clamp_max(x: float, limit: float) -> float:
        return min(x, limit)


def _matern32_entries(dt: Any, lam: Any, gamma2: Any, ops: type) -> tuple[tuple[Any, ...], tuple[Any, ...]]:
    """Entries of A = expm(F dt) and Q = Pinf - A Pinf A^T for Matérn-3/2, λ = √3/ℓ.

    Written once for tensors and Python floats (``ops`` picks the backend) so the batch path and the
    streaming path evaluate the very same formulas. Returns ``(a00, a01, a10, a11), (q00, q01, q11)``.
    """
    x = ops.clamp_max(lam * dt, _MAX_SCALED_GAP)
    e = ops.exp(-x)
    transition = (e * (1.0 + x), x * e / lam, -lam * x * e, e * (1.0 - x))
    u = 2.0 * x
    eu = ops.exp(-u)
    q00 = gamma2 * ops.gammainc3(u)
    q01 = 0.5 * gamma2 * lam * u * u * eu
    # 1 - e^{-u}(1 - u + u²/2) as a sum of two terms that are both positive for small u.
    q11 = gamma2 * lam * lam * (-ops.expm1(-u) + eu * u * (1.0 - 0.5 * u))
    return transition, (q00, q01, q11)


def _as_matrix(a: Tensor, b: Tensor, c: Tensor, d: Tensor) -> Tensor:
    """[[a, b], [c, d]] batched over the leading shape of the entries: [..., 2, 2]."""
    return torch.stack([torch.stack([a, b], -1), torch.stack([c, d], -1)], -2)


def _batched_kron(a: Tensor, b: Tensor) -> Tensor:
    """Kronecker product of [N, p, p] and [N, q, q] -> [N, pq, pq]."""
    n, p, q = a.shape[0], a.shape[-1], b.shape[-1]
    return torch.einsum("nij,nkl->nikjl", a, b).reshape(n, p * q, p * q)


def _check_gaps(dt: Tensor, columns: int) -> Tensor:
    dt = torch.as_tensor(dt)
    if dt.ndim != (2 if columns > 1 else 1) or (columns > 1 and dt.shape[1] != columns):
        shape = "[N]" if columns == 1 else f"[N, {columns}]"
        raise ValueError(f"dt must have shape {shape}, got {tuple(dt.shape)}")
    if dt.numel() and not bool(torch.isfinite(dt).all() and (dt >= 0).all()):
        bad = int(torch.nonzero(~(torch.isfinite(dt) & (dt >= 0)))[0, 0])
        raise ValueError(f"dt must be finite and >= 0, got {dt[bad].tolist()} at index {bad}")
    return dt


class Matern32(nn.Module):
    """Matérn-3/2 covariance κ(d) = γ²(1 + √3 d/ℓ) exp(−√3 d/ℓ) (eqs. ``timekernel``, ``gyrokernel``).

    Args:
        magnitude: γ² > 0, the prior variance of each latent dimension.
        lengthscale: ℓ > 0, in the units of the input (seconds for time, the gyro distance for rotation).

    State-space form (Särkkä & Solin 2019, ch. 12): state (f, f'), ``F = [[0, 1], [-λ², -2λ]]``,
    ``H = [1, 0]``, ``Pinf = diag(γ², λ²γ²)`` with λ = √3/ℓ.
    """

    state_dim = 2

    def __init__(self, magnitude: float = 1.0, lengthscale: float = 1.0) -> None:
        super().__init__()
        self.raw_magnitude = _raw_parameter("magnitude", magnitude)
        self.raw_lengthscale = _raw_parameter("lengthscale", lengthscale)

    @property
    def magnitude(self) -> Tensor:
        """γ² (0-dim, positive)."""
        return nn.functional.softplus(self.raw_magnitude)

    @property
    def lengthscale(self) -> Tensor:
        """ℓ (0-dim, positive)."""
        return nn.functional.softplus(self.raw_lengthscale)

    def extra_repr(self) -> str:
        magnitude, lengthscale = float(self.magnitude.detach()), float(self.lengthscale.detach())
        return f"magnitude={magnitude:.6g}, lengthscale={lengthscale:.6g}"

    def _hyper(self, like: Tensor) -> tuple[Tensor, Tensor]:
        gamma2 = self.magnitude.to(device=like.device, dtype=like.dtype)
        lam = math.sqrt(3.0) / self.lengthscale.to(device=like.device, dtype=like.dtype)
        return gamma2, lam

    def covariance(self, d: Tensor) -> Tensor:
        """κ(d) elementwise on distances ``d`` (any shape, >= 0), in d's dtype and device."""
        gamma2, lam = self._hyper(d)
        r = lam * d
        return gamma2 * (1.0 + r) * torch.exp(-r)

    def F(self) -> Tensor:
        """Feedback matrix [2, 2] of the SDE df = F f dt + L dβ."""
        _, lam = self._hyper(self.raw_magnitude)
        zero, one = torch.zeros_like(lam), torch.ones_like(lam)
        return _as_matrix(zero, one, -lam * lam, -2.0 * lam)

    def H(self) -> Tensor:
        """Observation matrix [1, 2]: the function value is the first state component."""
        return torch.tensor([[1.0, 0.0]], dtype=self.raw_magnitude.dtype, device=self.raw_magnitude.device)

    def Pinf(self) -> Tensor:
        """Stationary state covariance [2, 2]."""
        gamma2, lam = self._hyper(self.raw_magnitude)
        zero = torch.zeros_like(gamma2)
        return _as_matrix(gamma2, zero, zero, gamma2 * lam * lam)

    def transition(self, dt: Tensor) -> Tensor:
        """A = expm(F dt) [N, 2, 2] for gaps ``dt`` [N] >= 0 (closed form), in dt's dtype."""
        dt = _check_gaps(dt, 1)
        gamma2, lam = self._hyper(dt)
        (a00, a01, a10, a11), _ = _matern32_entries(dt, lam, gamma2, _TorchOps)
        return _as_matrix(a00, a01, a10, a11)

    def process_noise(self, dt: Tensor) -> Tensor:
        """Q = Pinf − A Pinf Aᵀ [N, 2, 2] for gaps ``dt`` [N] >= 0, without cancellation at small dt."""
        dt = _check_gaps(dt, 1)
        gamma2, lam = self._hyper(dt)
        _, (q00, q01, q11) = _matern32_entries(dt, lam, gamma2, _TorchOps)
        return _as_matrix(q00, q01, q01, q11)

    def numpy_state_space(self) -> tuple[np.ndarray, StepFunction]:
        """Pinf [2, 2] and a function ``gap -> (A, Q)`` ([2, 2] each), float64, hyperparameters frozen now.

        The same formulas as :meth:`transition`/:meth:`process_noise`, evaluated in NumPy: the streaming
        filter needs them once per frame, where dispatching some thirty tiny torch operations would cost
        more than its whole D-wide update.
        """
        gamma2, lam = float(self.magnitude.detach()), math.sqrt(3.0) / float(self.lengthscale.detach())

        def step(gap: float) -> tuple[np.ndarray, np.ndarray]:
            (a00, a01, a10, a11), (q00, q01, q11) = _matern32_entries(float(gap), lam, gamma2, _FloatOps)
            return np.array([[a00, a01], [a10, a11]]), np.array([[q00, q01], [q01, q11]])

        return np.diag([gamma2, gamma2 * lam * lam]), step


class Product(nn.Module):
    """Product of two Matérn-3/2 factors over different monotone inputs (κ_t · κ_gyro of Table 1).

    Inputs are [N, 2]: column c feeds factor c, and each column must be non-decreasing. The state
    space is exact: A = A1⊗A2, Pinf = P1⊗P2, H = H1⊗H2 (state dim 4), valid because along a path on which
    both inputs are monotone the transitions compose factor by factor.
    """

    state_dim = 4

    def __init__(self, k1: Matern32, k2: Matern32) -> None:
        super().__init__()
        for name, factor in (("k1", k1), ("k2", k2)):
            if not isinstance(factor, Matern32):
                raise ValueError(
                    f"Product factors must be Matern32 kernels, got {type(factor).__name__} for {name}"
                )
        self.k1 = k1
        self.k2 = k2

    @property
    def factors(self) -> tuple[Matern32, Matern32]:
        return (self.k1, self.k2)

    def covariance(self, d: Tensor) -> Tensor:
        """κ1(d[..., 0]) · κ2(d[..., 1]) for distances ``d`` [..., 2]."""
        if d.shape[-1] != 2:
            raise ValueError(f"Product.covariance expects distances [..., 2], got {tuple(d.shape)}")
        return self.k1.covariance(d[..., 0]) * self.k2.covariance(d[..., 1])

    def F(self) -> Tensor:
        """Feedback matrix [4, 4]: F1⊗I + I⊗F2 (the generator of A1⊗A2 when both inputs advance together)."""
        eye = torch.eye(2, dtype=self.k1.raw_magnitude.dtype, device=self.k1.raw_magnitude.device)
        return torch.kron(self.k1.F(), eye) + torch.kron(eye, self.k2.F())

    def H(self) -> Tensor:
        """Observation matrix [1, 4] = H1⊗H2."""
        return torch.kron(self.k1.H(), self.k2.H())

    def Pinf(self) -> Tensor:
        """Stationary state covariance [4, 4] = P1⊗P2."""
        return torch.kron(self.k1.Pinf(), self.k2.Pinf())

    def transition(self, dt: Tensor) -> Tensor:
        """A = A1(dt[:, 0]) ⊗ A2(dt[:, 1]) [N, 4, 4] for gaps ``dt`` [N, 2] >= 0."""
        dt = _check_gaps(dt, 2)
        return _batched_kron(self.k1.transition(dt[:, 0]), self.k2.transition(dt[:, 1]))

    def process_noise(self, dt: Tensor) -> Tensor:
        """Q = Pinf − A Pinf Aᵀ [N, 4, 4], written as P1⊗Q2 + Q1⊗P2 − Q1⊗Q2 to avoid cancellation."""
        dt = _check_gaps(dt, 2)
        q1, q2 = self.k1.process_noise(dt[:, 0]), self.k2.process_noise(dt[:, 1])
        p1 = self.k1.Pinf().to(q1).expand_as(q1)
        p2 = self.k2.Pinf().to(q2).expand_as(q2)
        return _batched_kron(p1, q2) + _batched_kron(q1, p2) - _batched_kron(q1, q2)

    def numpy_state_space(self) -> tuple[np.ndarray, StepFunction]:
        """Pinf [4, 4] and ``gaps -> (A, Q)`` for a pair of gaps; see :meth:`Matern32.numpy_state_space`."""
        (p1, step1), (p2, step2) = self.k1.numpy_state_space(), self.k2.numpy_state_space()

        def step(gaps: Any) -> tuple[np.ndarray, np.ndarray]:
            (a1, q1), (a2, q2) = step1(gaps[0]), step2(gaps[1])
            return np.kron(a1, a2), np.kron(p1, q2) + np.kron(q1, p2) - np.kron(q1, q2)

        return np.kron(p1, p2), step


Kernel = Matern32 | Product


class GPPrior(nn.Module):
    """A kernel and the observation-noise variance σ² of eq. ``gp``: everything the GP fusion needs.

    Args:
        kernel: a :class:`Matern32` or :class:`Product`.
        noise_var: σ² > 0, the variance of the encoder's "corruption" of each latent value.
    """

    def __init__(self, kernel: Kernel, noise_var: float) -> None:
        super().__init__()
        if not isinstance(kernel, Matern32 | Product):
            raise ValueError(f"kernel must be Matern32 or Product, got {type(kernel).__name__}")
        self.kernel = kernel
        self.raw_noise_var = _raw_parameter("noise_var", noise_var)

    @property
    def noise_var(self) -> Tensor:
        """σ² (0-dim, positive)."""
        return nn.functional.softplus(self.raw_noise_var)

    def extra_repr(self) -> str:
        return f"noise_var={float(self.noise_var.detach()):.6g}"

    def to_dict(self) -> dict[str, Any]:
        """Plain floats: {"kernel": "matern32", "magnitude", "lengthscale", "noise_var"} or
        {"kernel": "product", "factors": [{"magnitude", "lengthscale"}, {...}], "noise_var"}."""
        noise = _plain(self.noise_var)
        if isinstance(self.kernel, Matern32):
            return {"kernel": "matern32", **_factor_dict(self.kernel), "noise_var": noise}
        return {
            "kernel": "product",
            "factors": [_factor_dict(k) for k in self.kernel.factors],
            "noise_var": noise,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GPPrior:
        """Inverse of :meth:`to_dict`; raises ValueError naming a missing or bad key."""
        if not isinstance(d, dict):
            raise ValueError(f"GP prior must be a dict, got {type(d).__name__}")
        kind = d.get("kernel")
        if "noise_var" not in d:
            raise ValueError(f"GP prior dict lacks 'noise_var': {d!r}")
        if kind == "matern32":
            kernel: Kernel = _factor_from_dict(d, "GP prior")
        elif kind == "product":
            factors = d.get("factors")
            if not isinstance(factors, list | tuple) or len(factors) != 2:
                raise ValueError(f"product GP prior needs 'factors' as a list of two dicts, got {factors!r}")
            kernel = Product(*(_factor_from_dict(f, f"factor {i}") for i, f in enumerate(factors)))
        else:
            raise ValueError(f"GP prior 'kernel' must be 'matern32' or 'product', got {kind!r}")
        _check_sane("GP prior", "noise_var", d["noise_var"])
        return cls(kernel, d["noise_var"])


def _plain(value: Tensor) -> float:
    # 15 significant digits: softplus(inverse_softplus(0.1)) is 0.10000000000000002, and files should
    # show the 0.1 that went in.
    return float(f"{float(value.detach()):.15g}")


def _factor_dict(kernel: Matern32) -> dict[str, float]:
    return {"magnitude": _plain(kernel.magnitude), "lengthscale": _plain(kernel.lengthscale)}


# The range a stored hyperparameter must lie in. Trained and fitted values lie within 1e-5..1e2; far
# outside, the float32 fusion overflows or underflows (a magnitude of 1e40 or a lengthscale of 1e-30 gives
# all-zero disparities), so a file or checkpoint with such a value is refused when read.
SANE_RANGE = (1e-8, 1e8)


def _check_sane(where: str, key: str, value: Any) -> None:
    low, high = SANE_RANGE
    try:
        number = float(value)
    except (TypeError, ValueError):
        return  # the constructor names a value that is not a number
    if math.isfinite(number) and number > 0 and not low <= number <= high:
        raise ValueError(f"{where} {key!r} must be between {low:g} and {high:g}, got {value!r}")


def _factor_from_dict(d: Any, where: str) -> Matern32:
    if not isinstance(d, dict) or "magnitude" not in d or "lengthscale" not in d:
        raise ValueError(f"{where} needs 'magnitude' and 'lengthscale', got {d!r}")
    for key in ("magnitude", "lengthscale"):
        _check_sane(where, key, d[key])
    return Matern32(d["magnitude"], d["lengthscale"])
