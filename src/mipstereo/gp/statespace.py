"""Exact linear-time GP inference in state-space form: Kalman filter, RTS smoother, fixed-lag smoother,
a streaming filter and the marginal likelihood (paper Sec. "Probabilistic Gaussian process inference").

All D latent dimensions share one kernel and one noise variance, so everything that does not depend on
y — transitions, gains, covariances — is a sequence of small s×s matrices (s = 2, or 4 for a product
kernel) computed once per sequence, and the D-wide work is one pass forward and one backward with a
few fused operations per frame.

Two decisions shape the code:

* The small matrices are computed in float64 (on y's device) whatever y's dtype, with parallel
  prefix scans (Särkkä & García-Fernández 2021, "Temporal parallelization of Bayesian smoothers"), so
  they cost O(N) vectorised work in O(log N) rounds instead of N Python steps, stay differentiable, and
  the Riccati recursion keeps its positive definiteness at dt = 1e-4 as well as at dt = 1e3. The D-wide
  recursion runs in y's dtype.
* The smoother stores only the innovations v_k = y_k − H m⁻_k ([N, D], in the output buffer): with
  c_k = m^s_k − m⁻_k the RTS recursion becomes c_k = K_k v_k + G_k c_{k+1}, and the smoothed value is
  H m^s_k = y_k − v_k + H c_k, so no [N, s, D] filtered states are kept. One buffer of y's size is all
  the extra memory the smoother needs, whatever the state dimension.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ._checks import check_inputs, check_latents, check_noise_var, check_noise_vars, sum_of_squares_is_finite
from .dense import dense_posterior, pairwise_distance
from .kernels import Kernel, Matern32, Product
from .methods import METHODS, Method

__all__ = ["posterior", "log_marginal_likelihood", "StreamingFilter", "METHODS", "Method", "Allocator", "transitions"]

Allocator = Callable[[tuple[int, ...], torch.dtype, torch.device], Tensor]


def _default_allocate(shape: tuple[int, ...], dtype: torch.dtype, device: torch.device) -> Tensor:
    return torch.empty(shape, dtype=dtype, device=device)


def input_columns(kernel: Kernel) -> int:
    """How many input columns the kernel reads: 1 for Matern32, 2 for Product."""
    if isinstance(kernel, Matern32):
        return 1
    if isinstance(kernel, Product):
        return 2
    raise ValueError(f"kernel must be Matern32 or Product, got {type(kernel).__name__}")


# ----------------------------------------------------------------------------------------------------
# Small matrices: transitions, filter and smoother covariances (float64, O(N) vectorised work)
# ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Filtered:
    transition: Tensor  # A_k [N, s, s] from frame k−1 to k; A_0 = 0 because frame 0 starts from the prior
    predicted: Tensor  # P⁻_k [N, s, s]
    gain: Tensor  # K_k [N, s]
    innovation_var: Tensor  # S_k = H P⁻_k Hᵀ + σ² [N]
    filtered: Tensor  # P_k [N, s, s]


def _state_space(kernel: Kernel, x: Tensor) -> tuple[Tensor, Tensor]:
    """Per-frame transition A_k and process noise Q_k [N, s, s] for inputs x [N] or [N, 2] (float64).

    Frame 0 gets A_0 = 0 and Q_0 = Pinf, so its prediction is the stationary prior and every frame is
    handled by the same formulas.
    """
    dt = x[1:] - x[:-1]
    pinf = kernel.Pinf().to(x)
    first_a = torch.zeros_like(pinf)[None]
    return (torch.cat([first_a, kernel.transition(dt)]), torch.cat([pinf[None], kernel.process_noise(dt)]))


def transitions(kernel: Kernel, inputs: Any) -> tuple[Tensor, Tensor]:
    """Per-frame transition A_k and process noise Q_k [N, s, s] (float64) for kernel inputs [N] or [N, 2].

    A_0 = 0 and Q_0 = Pinf, so frame 0's prediction is the stationary prior. Differentiable in the
    kernel's hyperparameters; the inputs must be finite and non-decreasing.
    """
    n = len(inputs)
    device = inputs.device if isinstance(inputs, Tensor) else torch.device("cpu")
    return _state_space(kernel, check_inputs(inputs, n, input_columns(kernel), device))


def _sym(m: Tensor) -> Tensor:
    return 0.5 * (m + m.transpose(-1, -2))


def small_solve(a: Tensor, b: Tensor) -> Tensor:
    """Solve a x = b for a batch of small systems, a [B, s, s], b [B, s, m], by Gauss–Jordan elimination
    with partial pivoting, vectorised over the batch (s steps of a few elementwise operations).

    torch.linalg.solve handles a batch one LAPACK call per matrix, which costs about ten microseconds
    per 2×2 system on CPU — more than everything else in a long sequence put together. Out of place, so
    differentiable.
    """
    s = a.shape[-1]
    m = torch.cat([a, b], -1)
    rows = torch.arange(s, device=a.device)
    for j in range(s):
        pivot = j + m[:, j:, j].abs().argmax(-1, keepdim=True)  # [B, 1]
        order = torch.where(rows == j, pivot, torch.where(rows == pivot, j, rows))  # swap rows j, pivot
        m = m.gather(1, order[:, :, None].expand_as(m))
        pivot_row = m[:, j : j + 1, :] / m[:, j : j + 1, j : j + 1]
        m = torch.where((rows == j)[None, :, None], pivot_row, m - m[:, :, j : j + 1] * pivot_row)
    return m[:, :, s:]


def _scan(
    elements: tuple[Tensor, ...], combine: Callable[..., tuple[Tensor, ...]], reverse: bool
) -> tuple[Tensor, ...]:
    """Inclusive scan over dim 0 of an associative ``combine(earlier..., later...)``.

    Forward: result k = e_0 ∘ … ∘ e_k. Reverse: result k = e_k ∘ … ∘ e_{N−1}. Work-efficient (about 2N
    combines in log₂N rounds, as jax.lax.associative_scan) and out of place, so autograd can
    differentiate through it.
    """
    if reverse:
        flipped = tuple(torch.flip(e, [0]) for e in elements)
        half = len(elements)

        def swapped(*pair: Tensor) -> tuple[Tensor, ...]:
            return combine(*pair[half:], *pair[:half])

        return tuple(torch.flip(e, [0]) for e in _prefix_scan(flipped, swapped))
    return _prefix_scan(elements, combine)


def _prefix_scan(
    elements: tuple[Tensor, ...], combine: Callable[..., tuple[Tensor, ...]]
) -> tuple[Tensor, ...]:
    n = elements[0].shape[0]
    if n < 2:
        return elements
    # Scan the pairwise combinations: that gives every odd-indexed prefix.
    odd = _prefix_scan(combine(*(e[0 : n - 1 : 2] for e in elements), *(e[1:n:2] for e in elements)), combine)
    # Even-indexed prefixes from the odd ones before them.
    tail = (n - 1) // 2
    even = combine(*(o[:tail] for o in odd), *(e[2:n:2] for e in elements)) if tail else ()
    result = []
    for i, element in enumerate(elements):
        evens = torch.cat([element[:1], even[i]]) if tail else element[:1]
        pairs = torch.stack([evens[: odd[i].shape[0]], odd[i]], 1).flatten(0, 1)
        result.append(torch.cat([pairs, evens[odd[i].shape[0] :]]))
    return tuple(result)


def _combine_filter(
    a_i: Tensor, c_i: Tensor, j_i: Tensor, a_j: Tensor, c_j: Tensor, j_j: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Covariance part (A, C, J) of the associative filtering operator of Särkkä & García-Fernández
    (2021); element i precedes element j."""
    eye = torch.eye(a_i.shape[-1], dtype=a_i.dtype, device=a_i.device)
    m = eye + c_i @ j_j
    solved = small_solve(m, torch.cat([a_i, c_i], -1))
    s = a_i.shape[-1]
    a_ij = a_j @ solved[..., :s]
    c_ij = _sym(a_j @ solved[..., s:] @ a_j.transpose(-1, -2)) + c_j
    # (I + J_j C_i)⁻¹ = (I + C_i J_j)⁻ᵀ because C and J are symmetric.
    j_ij = _sym(a_i.transpose(-1, -2) @ small_solve(m.transpose(-1, -2), j_j @ a_i)) + j_i
    return a_ij, c_ij, j_ij


def _filter_covariances(a: Tensor, q: Tensor, sigma2: Tensor) -> _Filtered:
    """Kalman filter covariances for scalar observations of the first state component (H = e₀ᵀ) with
    noise variance σ² (0-dim) or σ²_k per frame [N]."""
    s = a.shape[-1]
    eye = torch.eye(s, dtype=a.dtype, device=a.device)
    # Element k: the filter step from a known state at k−1 (its own prediction covariance is Q_k).
    s_known = q[:, 0, 0] + sigma2
    k_known = q[:, :, 0] / s_known[:, None]
    i_minus_kh = eye - k_known[:, :, None] * eye[0][None, None, :]
    row0 = a[:, 0, :]
    elements = (
        i_minus_kh @ a,
        _sym(i_minus_kh @ q),
        row0[:, :, None] * row0[:, None, :] / s_known[:, None, None],
    )
    _, filtered, _ = _scan(elements, _combine_filter, reverse=False)
    previous = torch.cat([torch.zeros_like(filtered[:1]), filtered[:-1]])
    predicted = _sym(a @ previous @ a.transpose(-1, -2)) + q
    innovation_var = predicted[:, 0, 0] + sigma2
    gain = predicted[:, :, 0] / innovation_var[:, None]
    return _Filtered(a, predicted, gain, innovation_var, filtered)


def _combine_affine(e_i: Tensor, l_i: Tensor, e_j: Tensor, l_j: Tensor) -> tuple[Tensor, Tensor]:
    """Compose X ↦ E_i X E_iᵀ + L_i after X ↦ E_j X E_jᵀ + L_j (the smoother's covariance maps)."""
    return e_i @ e_j, _sym(e_i @ l_j @ e_i.transpose(-1, -2)) + l_i


def _smoother_gains(f: _Filtered) -> tuple[Tensor, Tensor]:
    """RTS gains G_k = P_k A_{k+1}ᵀ (P⁻_{k+1})⁻¹ (G_{N−1} = 0) and L_k = P_k − G_k P⁻_{k+1} G_kᵀ, [N, s, s]:
    the smoothed covariance obeys P^s_k = L_k + G_k P^s_{k+1} G_kᵀ."""
    a_next, p = f.transition[1:], f.filtered
    gain_t = small_solve(f.predicted[1:], a_next @ p[:-1])
    gain = torch.cat([gain_t.transpose(-1, -2), torch.zeros_like(p[:1])])
    propagated = torch.cat([a_next @ p[:-1], torch.zeros_like(p[:1])])
    return gain, _sym(p - gain @ propagated)


def _smoothed_covariances(gain: Tensor, residual: Tensor) -> Tensor:
    """P^s_k [N, s, s] by a reverse scan of the maps X ↦ G_k X G_kᵀ + L_k."""
    _, smoothed = _scan((gain, residual), _combine_affine, reverse=True)
    return smoothed


@dataclass(frozen=True)
class _LagTerms:
    """Small matrices of the fixed-lag smoother, which works in blocks of B = lag + 1 frames.

    For frame i in the block ending before e, with j = min(i + lag, N−1):
      E[z_i | y_0..y_j] = y_i − v_i + H u_i + r_i · w_j,
    u_i = K_i v_i + G_i u_{i+1} (u_e = 0) sums the block's own innovations, w_j = Σ_{m=e..j} q_m v_m sums
    the next block's, r_i = H G_i ⋯ G_{e−1} and q_m = G_e ⋯ G_{m−1} K_m. This is the two-stack
    sliding-window trick for the affine maps of the RTS recursion: O(1) work per frame for any lag.
    """

    r: Tensor  # [N, s]
    q: Tensor  # [N, s]
    var: Tensor  # [N]


def _lag_terms(f: _Filtered, gain: Tensor, residual: Tensor, lag: int) -> _LagTerms:
    n, s = gain.shape[0], gain.shape[-1]
    block = lag + 1
    blocks = -(-n // block)
    pad = blocks * block - n
    eye = torch.eye(s, dtype=gain.dtype, device=gain.device)

    def blocked(t: Tensor) -> Tensor:
        return torch.cat([t, t.new_zeros((pad, *t.shape[1:]))]).reshape(blocks, block, *t.shape[1:])

    g, l_res, p = blocked(gain), blocked(residual), blocked(f.filtered)
    # Suffix within each block: Φ(i, e) = G_i ⋯ G_{e−1} and Λ_i = Σ_{m=i..e−1} Φ(i,m) L_m Φ(i,m)ᵀ.
    phi_to_end, lam = [eye.expand(blocks, s, s)], [torch.zeros_like(g[:, 0])]
    for pos in range(block - 1, -1, -1):
        phi_to_end.append(g[:, pos] @ phi_to_end[-1])
        lam.append(l_res[:, pos] + _sym(g[:, pos] @ lam[-1] @ g[:, pos].transpose(-1, -2)))
    phi_to_end = torch.stack(phi_to_end[:0:-1], 1).reshape(-1, s, s)[:n]
    lam = torch.stack(lam[:0:-1], 1).reshape(-1, s, s)[:n]
    # Prefix within each block: Φ(b, j) = G_b ⋯ G_{j−1} and Y_j = P^{(j)}_b, the block start's covariance
    # given frames up to j.
    phi = eye.expand(blocks, s, s)
    gamma = torch.zeros_like(phi)
    phi_from_start, y_start = [], []
    for pos in range(block):
        phi_from_start.append(phi)
        y_start.append(_sym(phi @ p[:, pos] @ phi.transpose(-1, -2)) + gamma)
        gamma = gamma + _sym(phi @ l_res[:, pos] @ phi.transpose(-1, -2))
        phi = phi @ g[:, pos]
    phi_from_start = torch.stack(phi_from_start, 1).reshape(-1, s, s)[:n]
    y_start = torch.stack(y_start, 1).reshape(-1, s, s)[:n]

    index = torch.arange(n, device=gain.device)
    end = (index // block + 1) * block
    last = torch.clamp(index + lag, max=n - 1)
    # The covariance the block end contributes: Y_j if the window reaches into the next block, P⁻_e if it
    # stops just before it (f_{e−1}(P⁻_e) = P_{e−1}), nothing after the last frame (G_{N−1} = 0 there).
    tail = torch.where(
        (last >= end)[:, None, None],
        y_start[last],
        torch.where(
            (end < n)[:, None, None], f.predicted[torch.clamp(end, max=n - 1)], torch.zeros_like(lam)
        ),
    )
    r = phi_to_end[:, 0, :]
    var = lam[:, 0, 0] + torch.einsum("ni,nij,nj->n", r, tail, r)
    return _LagTerms(r=r, q=(phi_from_start @ f.gain[:, :, None])[:, :, 0], var=var)


# ----------------------------------------------------------------------------------------------------
# D-wide passes: one code path for both modes
# ----------------------------------------------------------------------------------------------------
#
# Without autograd every per-frame result is written with ``out=`` into preallocated rows (the caller's
# allocator for O(N·D) buffers, two ping-pong [s, D] scratch states otherwise), so nothing is allocated
# per frame and each frame costs a handful of fused operations. Under autograd the same operations run
# with ``out=None`` and the results are collected instead, because autograd cannot record writes into a
# shared buffer.


class _Rows:
    """Per-frame rows [D]: views of a preallocated [N, D] buffer, or (under autograd) a list to fill."""

    def __init__(self, buffer: Tensor | None, n: int) -> None:
        self.buffer = buffer
        self.slots: list[Tensor | None] = list(buffer.unbind(0)) if buffer is not None else [None] * n

    def tensor(self) -> Tensor:
        return self.buffer if self.buffer is not None else torch.stack(self.slots)  # type: ignore[arg-type]


class _PingPong:
    """Two alternating [s, D] scratch states and views of their first rows; (None, None) under autograd,
    where every step makes fresh tensors."""

    def __init__(self, shape: tuple[int, int], like: Tensor, inplace: bool) -> None:
        buffers = (like.new_empty(shape), like.new_empty(shape)) if inplace else ()
        self._pairs = [(b, b[0]) for b in buffers]
        self._index = 0

    def next(self) -> tuple[Tensor | None, Tensor | None]:
        if not self._pairs:
            return None, None
        self._index ^= 1
        return self._pairs[self._index]


def _filter_step(a, k, x, y_k, p_out, p0_out, v_out) -> tuple[Tensor, Tensor, Tensor]:
    """One Kalman step for all D dims: m_{k−1} [s, D] -> (m_k [s, D], H m_k [D], v_k [D]).

    m_k is written into p_out (whose first row is p0_out) and v_k into v_out when they are given.
    """
    p = torch.mm(a, x, out=p_out)  # predicted mean m⁻_k = A_k m_{k−1}
    p0 = p[0] if p0_out is None else p0_out
    v = torch.sub(y_k, p0, out=v_out)  # innovation v_k = y_k − H m⁻_k
    return p.addr_(k, v), p0, v  # m_k = m⁻_k + K_k v_k


def _smoother_step(g, k, c, v, y_k, c_out, c0_out, row_out) -> tuple[Tensor, Tensor]:
    """c_k = K_k v_k + G_k c_{k+1} (into c_out) and H m^s_k = y_k − v_k + H c_k (into row_out, which may
    be v's own storage: v is read before it is overwritten)."""
    c_new = torch.mm(g, c, out=c_out).addr_(k, v)
    c0 = c_new[0] if c0_out is None else c0_out
    return c_new, torch.sub(y_k, v, out=row_out).add_(c0)


def _forward_pass(
    y: Tensor,
    a: Tensor,
    gain: Tensor,
    inplace: bool,
    innovations: _Rows | None = None,
    means: _Rows | None = None,
    squared_innovations: list[Tensor] | None = None,
) -> None:
    """Kalman filter over all frames; keeps innovations v_k, filtered means H m_k and/or Σ_d v_kd²."""
    n, d = y.shape
    s = a.shape[-1]
    x = y.new_zeros(s, d)
    states = _PingPong((s, d), y, inplace)
    scratch = [y.new_empty(d)] * n if inplace and innovations is None else [None] * n
    v_slots = innovations.slots if innovations is not None else scratch
    a_k, k_k, rows = a.unbind(0), gain.unbind(0), y.unbind(0)
    for k in range(n):
        p_out, p0_out = states.next()
        x, x0, v = _filter_step(a_k[k], k_k[k], x, rows[k], p_out, p0_out, v_slots[k])
        if not inplace:
            v_slots[k] = v
        if means is not None:
            if inplace:
                means.slots[k].copy_(x0)  # type: ignore[union-attr]
            else:
                means.slots[k] = x0
        if squared_innovations is not None:
            squared_innovations.append(torch.dot(v, v))


def _smoother_pass(
    y: Tensor, gain_k: Tensor, gain_g: Tensor, inplace: bool, innovations: _Rows, out: _Rows
) -> None:
    """Backward RTS pass in innovation form; ``out`` may share its buffer with ``innovations``."""
    n, d = y.shape
    c = y.new_zeros(gain_g.shape[-1], d)
    states = _PingPong(tuple(c.shape), y, inplace)
    k_k, g_k, rows, v_k, slots = gain_k.unbind(0), gain_g.unbind(0), y.unbind(0), innovations.slots, out.slots
    for k in range(n - 1, -1, -1):
        c_out, c0_out = states.next()
        c, slots[k] = _smoother_step(g_k[k], k_k[k], c, v_k[k], rows[k], c_out, c0_out, slots[k])


def _fixed_lag_pass(
    y: Tensor,
    terms: _LagTerms,
    gain_k: Tensor,
    gain_g: Tensor,
    lag: int,
    inplace: bool,
    innovations: _Rows,
    out: _Rows,
    allocate: Allocator,
) -> None:
    """Block-wise fixed-lag smoother (see _LagTerms); ``out`` may share its buffer with ``innovations``."""
    n, d = y.shape
    s = gain_g.shape[-1]
    block = lag + 1
    window = min(block - 1, max(0, n - block))  # w_j needed per block: j = end .. end + lag − 1
    sums = _Rows(allocate((window, s, d), y.dtype, y.device) if inplace and window else None, window)
    zero_state = y.new_zeros(s, d)
    states = _PingPong((s, d), y, inplace)
    k_k, g_k, rows, v_k, slots = gain_k.unbind(0), gain_g.unbind(0), y.unbind(0), innovations.slots, out.slots
    q_k, r_k = terms.q.unbind(0), terms.r[:, None, :].unbind(0)
    for start in range(0, n, block):
        end = start + block
        # Prefix sums over the next block first: its innovations are still intact.
        for t in range(min(window, n - end)):
            q, v, slot = q_k[end + t], v_k[end + t], sums.slots[t] if inplace else None
            sums.slots[t] = (
                torch.outer(q, v, out=slot) if t == 0 else torch.addr(sums.slots[t - 1], q, v, out=slot)
            )
        c = zero_state
        for i in range(min(end, n) - 1, start - 1, -1):
            c_out, c0_out = states.next()
            c, row = _smoother_step(g_k[i], k_k[i], c, v_k[i], rows[i], c_out, c0_out, slots[i])
            reach = min(i + lag, n - 1) - end
            if reach >= 0:
                row.unsqueeze(0).addmm_(r_k[i], sums.slots[reach])
            slots[i] = row


# ----------------------------------------------------------------------------------------------------
# Public entry points
# ----------------------------------------------------------------------------------------------------


def _prepare(y: Tensor, inputs: Any, kernel: Kernel, noise_var: Any) -> tuple[Tensor, Tensor, Tensor]:
    y = check_latents(y)
    x = check_inputs(inputs, y.shape[0], input_columns(kernel), y.device)
    return y, x, check_noise_vars(noise_var, y.shape[0], y.device)


def _allocate_checked(allocate: Allocator, shape: tuple[int, ...], like: Tensor) -> Tensor:
    buffer = allocate(shape, like.dtype, like.device)
    if not isinstance(buffer, Tensor) or tuple(buffer.shape) != shape or buffer.dtype != like.dtype:
        got = f"{tuple(buffer.shape)} {buffer.dtype}" if isinstance(buffer, Tensor) else type(buffer).__name__
        raise ValueError(f"allocate{shape, like.dtype, like.device} returned {got}")
    if buffer.device != like.device or not buffer.is_contiguous():
        raise ValueError(
            f"allocate must return a contiguous tensor on {like.device}, got one on {buffer.device}"
        )
    return buffer


def posterior(
    y: Tensor,
    inputs: Any,
    kernel: Kernel,
    noise_var: Any,
    method: Method | str = Method.SMOOTHER,
    lag: int | None = None,
    allocate: Allocator | None = None,
) -> tuple[Tensor, Tensor]:
    """Posterior mean and variance of the latent codes under the GP prior of eq. ``gp``.

    Args:
        y: latent codes [N, D] (any float dtype and device; the D-wide work runs there).
        inputs: the kernel's input per frame, non-decreasing (repeats allowed): [N] for a
            :class:`Matern32` (time in s, or the cumulative gyro distance of eq. ``gyrokernel``), [N, 2]
            for a :class:`Product` (one column per factor).
        kernel: the covariance function.
        noise_var: σ² > 0, float or 0-dim tensor, or one variance per frame [N] (heteroscedastic noise
            y_k = z_k + ε_k, ε_k ~ N(0, σ²_k): the gains stay shared by the D dims); differentiable.
        method: a :class:`~mipstereo.gp.methods.Method` or its spelling: ``"smoother"`` (exact batch
            posterior, O(N·D)), ``"filter"`` (causal: frame i sees frames 0..i), ``"fixed-lag"`` (frame
            i sees frames 0..min(i+lag, N−1)), or ``"dense"`` (Cholesky reference, eq.
            ``gp-regression``, O(N³ + N²D)).
        lag: frames of look-ahead for ``"fixed-lag"`` (int >= 0); only that method takes it.
        allocate: ``allocate(shape, dtype, device) -> tensor`` for the O(N·D) buffers (the output, and
            for ``"fixed-lag"`` a [lag, s, D] window), e.g. a memory-mapped ``torch.from_file``; default
            ``torch.empty``. Only without autograd (see below).

    Returns:
        mean [N, D] in y's dtype, var [N] (shared by all D dims).

    Gradients flow to y, noise_var and the kernel's hyperparameters whenever autograd is recording —
    which, as the kernel's parameters require grad, is any call outside ``torch.no_grad()``. That path
    keeps every frame's intermediates for backward (O(N·s·D) memory), so run inference under
    ``torch.no_grad()``: then the only O(N·D) memory is the output buffer, written in place.
    """
    method = Method.parse(method, "method")
    if method is Method.FIXED_LAG:
        if isinstance(lag, bool) or not isinstance(lag, int | np.integer) or lag < 0:
            raise ValueError(f"method 'fixed-lag' needs lag as an int >= 0, got {lag!r}")
        lag = int(lag)
    elif lag is not None:
        raise ValueError(f"lag is only used by method 'fixed-lag', got lag={lag!r} with method {method!r}")
    y, x, sigma2 = _prepare(y, inputs, kernel, noise_var)
    if method is Method.DENSE:
        return dense_posterior(y, pairwise_distance(x), kernel, sigma2)
    n, d = y.shape
    if method is Method.FIXED_LAG and lag >= n - 1:
        method = Method.SMOOTHER  # the window already holds every later frame
    f = _filter_covariances(*_state_space(kernel, x), sigma2)
    gain_g, residual = _smoother_gains(f) if not method.causal else (None, None)
    if method is Method.SMOOTHER:
        var = _smoothed_covariances(gain_g, residual)[:, 0, 0]
    elif method is Method.FILTER:
        var = f.filtered[:, 0, 0]
    else:
        terms = _lag_terms(f, gain_g, residual, lag)
        var = terms.var
    inplace = not _needs_grad(y, f)
    if allocate is not None and not inplace:
        raise ValueError(
            "allocate was given but autograd is recording (the kernel's parameters require grad); "
            "call posterior under torch.no_grad() to write into the allocated buffers"
        )
    out = _Rows(_allocate_checked(allocate or _default_allocate, (n, d), y) if inplace else None, n)
    a, k = f.transition.to(y.dtype), f.gain.to(y.dtype)
    # no_grad on the in-place path: nothing there is differentiable, and it spares autograd's
    # bookkeeping on every per-frame view and operation.
    with torch.no_grad() if inplace else contextlib.nullcontext():
        if method is Method.FILTER:
            _forward_pass(y, a, k, inplace, means=out)
        else:
            # The innovations live in the output buffer until the backward pass overwrites them.
            innovations = out if inplace else _Rows(None, n)
            _forward_pass(y, a, k, inplace, innovations=innovations)
            g = gain_g.to(y.dtype)
            if method is Method.SMOOTHER:
                _smoother_pass(y, k, g, inplace, innovations, out)
            else:
                lag_terms = _LagTerms(terms.r.to(y.dtype), terms.q.to(y.dtype), terms.var)
                allocate = allocate or _default_allocate
                _fixed_lag_pass(y, lag_terms, k, g, lag, inplace, innovations, out, allocate)
    return out.tensor(), var.to(y.dtype)


def _needs_grad(y: Tensor, f: _Filtered) -> bool:
    return torch.is_grad_enabled() and (y.requires_grad or f.gain.requires_grad)


def log_marginal_likelihood(y: Tensor, inputs: Any, kernel: Kernel, noise_var: Any) -> Tensor:
    """log p(y) under eq. ``gp`` (``noise_var`` as in :func:`posterior`: σ², or σ²_k per frame [N]), summed
    over the D independent dims, in O(N·D) by the filter's prediction-error decomposition:
    −½ Σ_k [D log(2π S_k) + Σ_d v_kd² / S_k]. Differentiable; returns a 0-dim tensor in y's dtype
    (accumulated in float64)."""
    y, x, sigma2 = _prepare(y, inputs, kernel, noise_var)
    f = _filter_covariances(*_state_space(kernel, x), sigma2)
    inplace = not _needs_grad(y, f)
    squares: list[Tensor] = []
    with torch.no_grad() if inplace else contextlib.nullcontext():
        _forward_pass(y, f.transition.to(y.dtype), f.gain.to(y.dtype), inplace, squared_innovations=squares)
    ss = torch.stack(squares).to(torch.float64)
    s_k = f.innovation_var
    total = y.shape[1] * torch.log(2.0 * torch.pi * s_k).sum() + (ss / s_k).sum()
    return (-0.5 * total).to(y.dtype)


class StreamingFilter:
    """Causal GP fusion one frame at a time, for real-time use: ``update(y_t, input_t) -> mean_t``.

    Memory is two [s+1, D] buffers and an s×s covariance, whatever the number of frames seen, and the
    D-wide work per frame is one copy of y_t, one [s, s+1] @ [s+1, D] product and the copy out. The result
    equals ``posterior(..., method="filter")`` row by row. The kernel's hyperparameters are read at
    construction and at :meth:`reset`.

    Its small-matrix algebra runs in NumPy float64: per frame it is a dozen 2×2 (or 4×4) operations, for
    which torch's dispatch would cost more than the D-wide update itself.
    """

    def __init__(self, kernel: Kernel, noise_var: Any) -> None:
        self._columns = input_columns(kernel)
        self.kernel = kernel
        self.noise_var = float(check_noise_var(noise_var, torch.device("cpu")).detach())
        self.reset()

    def reset(self) -> None:
        """Forget all frames (the next update starts from the prior) and re-read the hyperparameters."""
        self._pinf, self._state_space = self.kernel.numpy_state_space()
        self._last_input: Any = None
        self._cov: np.ndarray | None = None
        # Two [s+1, D] stacks (state rows, then this frame's y), each with its row views.
        self._buffers: list[tuple[Tensor, Tensor, Tensor, Tensor]] | None = None
        self.variance: float | None = None

    def _gap(self, input_t: Any) -> Any:
        """The gap to the previous frame's input (a float, or an array of 2 for a Product); None first."""
        if isinstance(input_t, Tensor):
            input_t = input_t.detach().cpu().numpy()
        try:
            value = (
                float(input_t) if self._columns == 1 else np.asarray(input_t, dtype=np.float64).reshape(-1)
            )
            valid = (
                math.isfinite(value) if self._columns == 1 else value.size == 2 and np.isfinite(value).all()
            )
        except (TypeError, ValueError):
            valid = False
        if not valid:
            raise ValueError(
                f"input_t must be {self._columns} finite number(s) for this kernel, got {input_t!r}"
            )
        last, self._last_input = self._last_input, value
        if last is None:
            return None
        gap = value - last
        if (gap < 0) if self._columns == 1 else (gap < 0).any():
            self._last_input = last
            raise ValueError(f"input_t must be non-decreasing: got {value} after {last}")
        return gap

    def _gains(self, gap: Any) -> np.ndarray:
        """[Ā | K] [s, s+1] for this frame (m_t = Ā m_{t−1} + K y_t, Ā = (I − K H) A); advances P."""
        if gap is None:
            a, predicted = np.zeros_like(self._pinf), self._pinf
        else:
            a, q = self._state_space(gap)
            predicted = a @ self._cov @ a.T + q
        innovation_var = predicted[0, 0] + self.noise_var
        gain = predicted[:, 0] / innovation_var
        cov = predicted - np.outer(gain, predicted[0])  # = P⁻ − K S Kᵀ
        self._cov = 0.5 * (cov + cov.T)
        self.variance = float(self._cov[0, 0])
        return np.concatenate([a - np.outer(gain, a[0]), gain[:, None]], 1)

    def update(self, y_t: Tensor, input_t: Any, out: Tensor | None = None) -> Tensor:
        """Fuse one frame.

        Args:
            y_t: this frame's latent code, any shape (D = numel), same shape/dtype/device every frame.
            input_t: its kernel input (time, cumulative gyro distance; a pair for a Product kernel),
                not smaller than the previous one.
            out: optional tensor of y_t's shape to write the estimate into (no allocation per frame).

        Returns:
            E[z_t | y_0..y_t] with y_t's shape; its variance is then in :attr:`variance`.
        """
        if not isinstance(y_t, Tensor) or not y_t.is_floating_point():
            raise ValueError(f"y_t must be a floating-point torch.Tensor, got {type(y_t).__name__}")
        flat = y_t.detach().reshape(-1)  # the filter is for inference: nothing here is differentiated
        if self._buffers is not None and (
            flat.numel() != self._numel or flat.dtype != self._dtype or flat.device != self._device
        ):
            raise ValueError(
                f"y_t has {flat.numel()} {flat.dtype} values on {flat.device} but earlier frames had "
                f"{self._numel} {self._dtype} on {self._device}; call reset() to start a new sequence"
            )
        if not sum_of_squares_is_finite(flat) and not bool(torch.isfinite(flat).all()):
            bad = int(torch.nonzero(~torch.isfinite(flat))[0, 0])
            raise ValueError(f"y_t must be finite, got {float(flat[bad])} at element {bad}")
        step = torch.from_numpy(self._gains(self._gap(input_t))).to(device=flat.device, dtype=flat.dtype)
        if self._buffers is None:
            self._numel, self._dtype, self._device = flat.numel(), flat.dtype, flat.device
            s = step.shape[0]
            # [m; y] stacked, so the whole update is one small matrix product: m_t = [Ā | K] [m_{t−1}; y_t].
            stacks = [flat.new_zeros(s + 1, flat.numel()) for _ in range(2)]
            self._buffers = [(stack, stack[s], stack[:s], stack[0]) for stack in stacks]
        (previous, y_row, _, _), (_, _, state_rows, mean) = self._buffers
        y_row.copy_(flat)
        torch.mm(step, previous, out=state_rows)
        self._buffers.reverse()
        if out is None:
            return mean.clone().reshape(y_t.shape)
        out.view(-1).copy_(mean)
        return out
