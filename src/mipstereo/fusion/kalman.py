"""The Kalman step of the general path: a level's state as a field, one s×s covariance per pixel.

The fusion engine's package-private primitives (:mod:`.engine` uses them; nothing else should): the
state of a level is its mean and derivative ``m`` [s, C, h, w] with a covariance ``P`` [s, s, hp, wp]
per pixel, or [s, s, 1, 1] shared by every pixel. :func:`_predict` warps the previous state into the
current grid (motion compensation) and applies the transition, :func:`_update` is the Kalman update
with the frame's noise variance, and :func:`_rts_step` is the general path's RTS step, which carries
a correction back along each pixel's track. The shared-gain RTS smoother and fixed-lag smoother,
used wherever every pixel shares the gains, are :func:`mipstereo.gp.posterior`'s
(docs/fusion.md, "Paths"). The states keep the memory layout of the network's maps (channels-last
on CPU), so the elementwise updates run over matching memory.
"""

from __future__ import annotations

import torch
from torch import Tensor

from mipstereo.fusion.compensation import warp


def _as_field(y: Tensor) -> Tensor:
    """One frame of a level as [C, h, w]: [C, h, w] stays, [C, D, h, w] -> [C·D, h, w], [D] -> [D, 1, 1]."""
    if y.dim() == 3:
        return y
    return y.reshape(-1, *y.shape[-2:]) if y.dim() > 3 else y.reshape(-1, 1, 1)


def _memory_order(x: Tensor) -> tuple[int, ...]:
    """x's dims from the largest stride to the smallest: ``x.permute(order)`` is contiguous for a dense x
    (identity for a contiguous one; (1, 2, 0) for a channels-last [C, h, w] feature map)."""
    order = tuple(sorted(range(x.dim()), key=lambda d: -x.stride(d)))
    return order if x.permute(order).is_contiguous() else tuple(range(x.dim()))


def _flat(x: Tensor) -> Tensor:
    """x [...] as one flat vector in memory order: a view for a dense x, whatever its layout."""
    return x.permute(_memory_order(x)).reshape(-1)


def _in_layout(dense: Tensor, order: tuple[int, ...]) -> Tensor:
    """States [s, ...] stored densely in ``order`` (see :func:`_memory_order`) seen in logical order."""
    inverse = sorted(range(len(order)), key=order.__getitem__)
    return dense.permute(0, *(d + 1 for d in inverse))


def _zeros_in_layout(field: Tensor, states: int) -> Tensor:
    """Zeros [states, *field.shape] with each state laid out in memory as ``field`` is (the convolutions
    give channels-last maps on CPU): the elementwise updates then run over matching memory."""
    order = _memory_order(field)
    return _in_layout(field.new_zeros((states, *(field.shape[d] for d in order))), order)


def _transition(A: Tensor, m: Tensor) -> Tensor:
    """A [s, s] applied to the states m [s, ...]: one GEMM over every pixel and channel, in m's layout."""
    order = _memory_order(m[0])
    dense = m.permute(0, *(d + 1 for d in order)).contiguous()  # a no-op when m is in its layout
    return _in_layout((A @ dense.reshape(A.shape[1], -1)).reshape(dense.shape), order)


def _predict(m: Tensor, P: Tensor, A: Tensor, Q: Tensor, pinf: Tensor,
             warp_t: tuple[Tensor, Tensor] | None, jump: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """m [s, C, h, w], P [s, s, hp, wp] -> the prediction for the next frame (warped first).

    jump: process noise [h, w] added to the value state only (noise "pixel"), or None.
    """
    if warp_t is not None:
        grid, inside, *disparity_scale = warp_t
        m = warp(m, grid) * inside
        if disparity_scale:
            m = _rescale_disparity_axis(m, disparity_scale[0])
        P = P.expand(*P.shape[:2], *inside.shape) if P.shape[-2:] != inside.shape else P
        P = torch.where(inside, warp(P, grid), pinf[:, :, None, None])
    m = _transition(A, m)
    if P.shape[-2:] == (1, 1):  # one covariance for every pixel
        P = (A @ P[:, :, 0, 0] @ A.T + Q)[:, :, None, None]
    else:
        P = torch.einsum("ij,jkhw,lk->ilhw", A, P, A) + Q[:, :, None, None]
    if jump is not None:
        P = _with_jump(P, jump)
    return m, P


def _rescale_disparity_axis(m: Tensor, scale: Tensor) -> Tensor:
    """States m [s, D, h, w] of a level whose channel c is disparity hypothesis c (proportional, from 0)
    after a move that scales each pixel's disparity: the moved state at hypothesis c is the source's at
    c · scale [h, w] (linear between hypotheses; beyond the last one, the last one)."""
    D = m.shape[1]
    position = (torch.arange(D, dtype=m.dtype, device=m.device)[:, None, None] * scale.to(m.dtype)).clamp(0, D - 1)
    low = position.floor().long()
    high = (low + 1).clamp(max=D - 1)
    lead = (m.shape[0], -1, -1, -1)
    return torch.lerp(m.gather(1, low.expand(lead)), m.gather(1, high.expand(lead)), (position - low)[None])


def _with_jump(P: Tensor, jump: Tensor) -> Tensor:
    """P [s, s, hp, wp] with ``jump`` [h, w] added to the value's variance P[0, 0] (per pixel)."""
    P = P.expand(*P.shape[:2], *jump.shape).clone()
    P[0, 0] += jump
    return P


def _update(m: Tensor, P: Tensor, innovation: Tensor, noise_var: Tensor, in_place: bool = False
            ) -> tuple[Tensor, Tensor]:
    """Kalman update of the prediction (m, P) by the innovation y - H m⁻ [C, h, w] of noise variance σ²_t.

    ``in_place`` overwrites m (a fresh prediction, not needed again): no new state-sized tensor; only
    without autograd.
    """
    S = P[0, 0] + noise_var
    K = P[:, 0] / S
    if in_place:
        m = m.addcmul_(K[:, None], innovation[None])
    else:
        m = torch.addcmul(m, K[:, None], innovation[None])  # m + K (y - H m⁻), one pass
    P = P - K[:, None] * K[None, :] * S
    return m, P


def _small_inverse(M: Tensor) -> Tensor:
    """Inverse of [s, s, ...] blocks (s = 2 closed form, else batched)."""
    if M.shape[0] == 2:
        a, b, c, d = M[0, 0], M[0, 1], M[1, 0], M[1, 1]
        det = a * d - b * c
        return torch.stack([torch.stack([d, -b]), torch.stack([-c, a])]) / det
    moved = M.permute(*range(2, M.dim()), 0, 1)
    return torch.linalg.inv(moved).permute(-2, -1, *range(M.dim() - 2))


def _rts_step(m: Tensor, P: Tensor, ms_next: Tensor, Ps_next: Tensor, A: Tensor, Q: Tensor, pinf: Tensor,
              fwd: tuple[Tensor, Tensor] | None, bwd: tuple[Tensor, Tensor] | None,
              jump_next: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Smoothed state at t from the filtered (m, P) at t and the smoothed state at t + 1.

    The gain G = P Aᵀ (A P Aᵀ + Q)⁻¹ is taken along the pixel's track in frame t's grid; the next
    frame's correction (smoothed − predicted) is sampled back along the track (``bwd``), zero where
    the track leaves the view and zero at pixels of t + 1 that restarted from the prior (their
    prediction did not come from frame t, so their correction says nothing about it).
    ``jump_next`` [h, w]: the jumps of frame t + 1 (noise "pixel"), part of its process noise.
    """
    m_pred, P_pred = _predict(m, P, A, Q, pinf, fwd, jump_next)
    PAt = torch.einsum("ijhw,kj->ikhw", P, A)
    P_ahead = torch.einsum("ij,jkhw->ikhw", A, PAt) + Q[:, :, None, None]
    if jump_next is not None:  # along the track: the jump of the pixel of t + 1 that p moves to
        P_ahead = _with_jump(P_ahead, jump_next if bwd is None else warp(jump_next, bwd[0]))
    G = torch.einsum("ijhw,jkhw->ikhw", PAt, _small_inverse(P_ahead))
    dm, dP = ms_next - m_pred, Ps_next - P_pred
    if fwd is not None:  # pixels of t + 1 that restarted from the prior did not come from frame t
        restarted = ~fwd[1]
        dm, dP = dm.masked_fill(restarted, 0.0), dP.masked_fill(restarted, 0.0)
    if bwd is not None:
        grid, inside, *disparity_scale = bwd
        dm = warp(dm, grid) * inside
        if disparity_scale:
            dm = _rescale_disparity_axis(dm, disparity_scale[0])
        dP = warp(dP.expand(*dP.shape[:2], *inside.shape), grid) * inside
    return (m + torch.einsum("ijhw,jchw->ichw", G, dm),
            P + torch.einsum("ijhw,jkhw,lkhw->ilhw", G, dP, G))
