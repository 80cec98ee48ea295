"""A dense float64 reference for the per-pixel state-space models of noise "pixel" and "learned-pixel".

For one pixel, the joint Gaussian of the linear state-space model the engine claims to solve —
Matérn-3/2 states x_t (value, derivative), x_t = A_t x_{t-1} + q_t with q_t ~ N(0, Q_t + J_t e₀e₀ᵀ)
(a jump of variance J_t on the value), observed as y_t = x_t[0] + ε_t, ε_t ~ N(0, σ²_t) — written out
densely with SciPy (the transition from the kernel's SDE through ``scipy.linalg.expm``, not the
package's) and conditioned on the frames each mode may see.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg


def matern32_state_space(gap: float, magnitude: float, lengthscale: float
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A(gap), Q(gap) and P∞ of the Matérn-3/2 SDE dx = F x dt + L dβ (Hartikainen & Särkkä)."""
    lam = np.sqrt(3.0) / lengthscale
    F = np.array([[0.0, 1.0], [-lam**2, -2.0 * lam]])
    pinf = np.diag([magnitude, lam**2 * magnitude])
    A = scipy.linalg.expm(F * gap)
    return A, pinf - A @ pinf @ A.T, pinf


def dense_jump_reference(y: np.ndarray, x: np.ndarray, jumps: np.ndarray, noise_var: np.ndarray, mode: str,
                         magnitude: float, lengthscale: float, lag: int = 0) -> np.ndarray:
    """Posterior mean [N, C] of one pixel's values y [N, C] at inputs x [N]. jumps [N] (0 at frame 0),
    noise_var [N]: that pixel's σ²_t; mode "filter", "fixed-lag" (``lag`` frames ahead) or "smoother"."""
    n = y.shape[0]
    steps = [matern32_state_space(x[t] - x[t - 1], magnitude, lengthscale) for t in range(1, n)]
    pinf = matern32_state_space(0.0, magnitude, lengthscale)[2]
    A = [np.zeros((2, 2))] + [step[0] for step in steps]
    Q = [pinf] + [step[1] for step in steps]
    marginal = []
    for t in range(n):
        previous = marginal[-1] if marginal else np.zeros((2, 2))
        marginal.append(A[t] @ previous @ A[t].T + Q[t] + np.diag([jumps[t], 0.0]))
    C = np.empty((n, n))
    for u in range(n):
        ahead = marginal[u]  # Cov(x_t, x_u) = A_t ... A_{u+1} P_u for t >= u
        for t in range(u, n):
            if t > u:
                ahead = A[t] @ ahead
            C[t, u] = C[u, t] = ahead[0, 0]
    mean = np.empty_like(y)
    for i in range(n):
        last = {"filter": i, "fixed-lag": min(i + lag, n - 1)}.get(mode, n - 1)
        seen = slice(0, last + 1)
        factor = scipy.linalg.cho_factor(C[seen, seen] + np.diag(noise_var[seen]))
        mean[i] = C[i, seen] @ scipy.linalg.cho_solve(factor, y[seen])
    return mean
