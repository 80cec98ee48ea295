"""The fusion engine: GP posterior of every fused level of a network, offline or causally.

One engine serves the estimators, training, ``fit-prior`` and the output-GP baseline. A *level* is a
tensor the network lets us fuse — its latent or one of its skips — observed once per frame:
``y_t`` [C, h, w] (a non-spatial code [D] is treated as [D, 1, 1]). Each level has its own GP prior
(kernel hyperparameters and noise σ²) over the prior kind's input, and every channel and pixel of a
level is an independent GP sharing that prior (eq. ``gp``). The model is written out in
docs/fusion.md; in short, per level and pixel p:

    z_t(p) = f(x_t) along the pixel's track,  y_t(p) = z_t(p) + ε_t,  ε_t ~ N(0, σ² · w_t)

where ``w_t`` is 1 (``noise="fixed"``), inflated from the frame's standardized innovation
(``"robust"``, causal), or predicted from the frame's code by a small head (``"learned"``).
``"learned-pixel"`` predicts per pixel both the noise multiplier w_t(p) and a jump λ_t(p) (as
``"pixel"``'s, below) with a small conv head on the code, its innovation and the prior variance
(:class:`mipstereo.fusion.pixel_head.PixelTrustHead`, causal).

``noise="pixel"`` (per-pixel trust) tells a fault from a change of the scene by where the frame
disagrees with the prediction: a frame whose *median* pixel disagrees (glare, dropout) has ``w_t``
inflated as ``"robust"`` does, while the pixels that disagree locally (a moving edge, a
disocclusion, an object crossing the view) take a *jump*: the value state's predicted variance is
multiplied there by λ_t(p) ≥ 1 (process noise J_t(p) = (λ_t(p) − 1) P⁻_t[0, 0](p) added to the
value), so the update follows the new observation and the smoother does not carry it back into
the frames before. ``1 / λ_t(p)`` is the per-pixel trust in the prior, an output
(:attr:`LevelPosterior.trust`). With
``compensate="rotation"`` a pixel's track follows the camera rotation (the infinite homography
K_s R K_s⁻¹ at the level's stride, :mod:`.compensation`): before each prediction the previous state
(mean and derivative, and its covariance) is resampled into the current grid, and pixels whose
source lies outside the previous view restart from the prior.

Two paths compute the same posterior:

* the *shared* path — no compensation and fixed noise — runs :func:`mipstereo.gp.posterior`, whose
  gains are shared by every value of the level (O(N) small matrices, one D-wide pass each way);
* the *general* path keeps one s×s state covariance per pixel (or one per level when nothing differs
  between pixels) and runs the Kalman filter and RTS smoother frame by frame with per-frame noise
  and warps. :class:`CausalStepper` is its forward step, also used live by the streaming estimator.

Both equal a dense float64 GP solve with the same (heteroscedastic) noise where the model is a GP
(tests/fusion/test_engine.py).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from mipstereo import gp
from mipstereo.fusion.compensation import LevelWarps, warp
from mipstereo.fusion.config import Mode, Noise

__all__ = ["LevelPosterior", "LevelWarps", "NoiseHead", "CausalStepper", "fuse_offline", "fuse_dense"]

# A frame whose standardized innovation exceeds this many times the median of the earlier frames'
# has its noise inflated by the excess (faulty frames measured 10-38x the median; clean ones < 2x).
ROBUST_THRESHOLD = 3.0
# noise "pixel": a pixel whose standardized innovation (3x3 mean) exceeds this many times the typical
# frame's takes a jump of its value state. Lower follows the network more: clean D1 closer to no
# prior's, less temporal smoothing (the sweep over 1-9 is in benchmarks/RESULTS.md, "Per-pixel trust").
PIXEL_JUMP_THRESHOLD = 2.0
PIXEL_SUPPORT = 3  # px of the level: the box over which a pixel's standardized innovation is averaged


class NoiseHead(nn.Module):
    """log w_t from a frame's code: global average pool, then a linear map (starts at w_t = 1)."""

    noise = Noise.LEARNED  # the noise model that uses it

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.linear = nn.Linear(channels, 1)
        nn.init.zeros_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)

    def forward(self, y: Tensor) -> Tensor:
        """y: level observations [N, C, h, w] -> log noise multipliers [N]."""
        pooled = y.flatten(2).mean(-1) if y.dim() > 2 else y
        return self.linear(pooled.to(self.linear.weight.dtype))[:, 0].to(y.dtype).clamp(-10.0, 10.0)


@dataclass
class LevelPosterior:
    """Posterior of one level: mean like the observations, and per frame the mean state variance
    over pixels [N] and the noise variance used [N]; for noise "pixel" the per-pixel trust in the
    prior 1 / λ_t(p) [N, h, w] in (0, 1] (1: the prior kept; near 0: the frame's observation taken
    over), else None."""

    mean: Tensor
    variance: Tensor
    noise_var: Tensor
    trust: Tensor | None = None


# ----------------------------------------------------------------------------------------------------
# Kalman steps with one s x s covariance per pixel (or per level), shared by offline and streaming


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


def _pixel_ratio(innovation: Tensor, P: Tensor, noise_var: Tensor) -> Tensor:
    """Per pixel, the channels' mean of (y - H m⁻)² / S [h, w]: about 1 where the frame fits the model."""
    S = P[0, 0] + noise_var
    return (innovation.square() / S).mean(0) if innovation.dim() == 3 else innovation.square() / S


def _pixel_jump(ratio: Tensor, P: Tensor, reference: float) -> tuple[Tensor, Tensor]:
    """noise "pixel": the jump J [h, w] and the trust 1/λ [h, w] of a frame judged by its pixels' ratios
    [h, w] against the typical frame's ``reference`` (see the module docstring)."""
    k = PIXEL_SUPPORT
    local = torch.nn.functional.avg_pool2d(ratio[None, None], k, 1, k // 2, count_include_pad=False)[0, 0]
    lam = (local / (PIXEL_JUMP_THRESHOLD * reference)).clamp(min=1.0)
    return (lam - 1.0) * P[0, 0], 1.0 / lam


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


def _standardized_innovation(innovation: Tensor, P: Tensor, noise_var: Tensor) -> Tensor:
    """mean over the level of (y - H m⁻)² / S: about 1 when the frame fits the model."""
    S = P[0, 0] + noise_var
    if S.numel() == 1:  # a covariance shared by every pixel (no compensation): one pass, no temporary
        flat = _flat(innovation)
        return (flat @ flat) / (flat.numel() * S.reshape(()))
    return (innovation.square() / S).mean()


def _robust_weight(ratio: float, history: list[float]) -> float:
    """Noise multiplier of a frame from its standardized innovation and the earlier frames'."""
    if not history:
        return 1.0
    reference = max(float(np.median(history)), 1e-12)
    return max(1.0, ratio / (ROBUST_THRESHOLD * reference))


def _small_inverse(M: Tensor) -> Tensor:
    """Inverse of [s, s, ...] blocks (s = 2 closed form, else batched)."""
    if M.shape[0] == 2:
        a, b, c, d = M[0, 0], M[0, 1], M[1, 0], M[1, 1]
        det = a * d - b * c
        return torch.stack([torch.stack([d, -b]), torch.stack([-c, a])]) / det
    moved = M.permute(*range(2, M.dim()), 0, 1)
    return torch.linalg.inv(moved).permute(-2, -1, *range(M.dim() - 2))


class CausalStepper:
    """One level's causal GP fusion, frame by frame: the forward pass of the general path.

    Args:
        prior: the level's GP prior. noise: one of :data:`NOISE_MODELS`; head: the level's
        :class:`NoiseHead` for "learned", its :class:`~mipstereo.fusion.pixel_head.PixelTrustHead`
        for "learned-pixel".

    After each step, ``jump`` and ``trust`` are the frame's jump [h, w] and trust map [h, w] for
    noise "pixel" and "learned-pixel" (None otherwise, and on frame 0); ``noise_map`` is the
    per-pixel σ²_t(p) [h, w] of "learned-pixel" (None otherwise; the returned σ²_t is its mean).
    """

    def __init__(self, prior: gp.GPPrior, noise: Noise | str = Noise.FIXED, head: nn.Module | None = None) -> None:
        noise = Noise.parse(noise, "noise model")
        if noise.needs_heads and getattr(head, "noise", None) is not noise:
            found = "none" if head is None else f"one for noise {head.noise.value!r}"
            raise ValueError(f"noise {noise.value!r} needs a trained noise head of its kind for this level, got "
                             f"{found} (train with noise = {noise.value!r}, or use noise 'fixed' or 'robust')")
        self.prior, self.noise, self.head = prior, noise, head
        self.reset()

    def reset(self) -> None:
        self._m: Tensor | None = None
        self._P: Tensor | None = None
        self._history: list[float] = []
        self._frames = 0
        self._innovation: Tensor | None = None  # reused between frames when autograd is off
        self.variance: float | None = None
        self.noise_var: float | None = None
        self.jump: Tensor | None = None
        self.trust: Tensor | None = None
        self.noise_map: Tensor | None = None
        self._ratios: list[Tensor] = []  # "learned-pixel": the frames' median ratios (differentiable)

    def step(self, y: Tensor, A: Tensor, Q: Tensor, warp_t: tuple[Tensor, Tensor] | None = None,
             log_weight: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Fuse one frame: y [C, h, w] (or any shape) with transition A and process noise Q [s, s].

        Returns the filtered mean [s, C, h, w], covariance [s, s, hp, wp], the predicted covariance
        (for the smoother) and σ²_t (0-dim). The fused value is mean[0].
        """
        field = _as_field(y)
        dtype = field.dtype
        A, Q = A.to(dtype), Q.to(dtype)
        pinf = self.prior.kernel.Pinf().to(device=field.device, dtype=dtype)
        if self._m is None:
            s = A.shape[0]
            self._m = _zeros_in_layout(field, s)
            self._P = pinf[:, :, None, None].clone()
            warp_t = None
        m, P = _predict(self._m, self._P, A, Q, pinf, warp_t)
        sigma2 = self.prior.noise_var.to(device=field.device, dtype=dtype)
        inference = not torch.is_grad_enabled()  # then the state-sized temporaries are reused or overwritten
        innovation = torch.sub(field, m[0], out=self._innovation_buffer(field)) if inference else field - m[0]
        if self.noise is Noise.ROBUST:
            ratio = float(_standardized_innovation(innovation, P, sigma2).detach())
            sigma2 = sigma2 * _robust_weight(ratio, self._history)
            if self._frames > 0:  # frame 0 is judged against the prior, not a prediction: not a reference
                self._history.append(ratio)
        elif self.noise is Noise.PIXEL:
            P, sigma2 = self._pixel_trust(innovation, P, sigma2)
        elif self.noise is Noise.LEARNED:
            weight = log_weight if log_weight is not None else self.head(field[None])[0]
            sigma2 = sigma2 * torch.exp(weight)
        elif self.noise is Noise.LEARNED_PIXEL:
            P, sigma2 = self._learned_pixel_trust(field, innovation, P, sigma2, pinf)
        predicted = P
        self._frames += 1
        self._m, self._P = _update(m, P, innovation, sigma2, in_place=inference)
        sigma2 = sigma2.mean() if sigma2.dim() else sigma2  # a per-pixel map's mean: the frame's σ²_t
        self.variance = float(self._P[0, 0].detach().mean())
        self.noise_var = float(sigma2.detach())
        return self._m, self._P, predicted, sigma2

    def _learned_pixel_trust(self, field: Tensor, innovation: Tensor, P: Tensor, sigma2: Tensor, pinf: Tensor
                             ) -> tuple[Tensor, Tensor]:
        """noise "learned-pixel": the head's per-pixel σ² map [h, w] and jump, from the code, the innovation and
        P⁻[0, 0]. Frame 0 (judged against the prior, not a prediction) takes neither, as noise "pixel"."""
        self.jump = self.trust = self.noise_map = None
        if self._frames == 0:
            return P, sigma2
        reference = torch.stack(self._ratios).median() if self._ratios else torch.ones_like(sigma2)
        log_weight, lam = self.head(field, innovation, P[0, 0], sigma2, pinf[0, 0], reference)
        self._ratios.append(_pixel_ratio(innovation, P, sigma2).flatten().median())
        self.jump, self.trust = (lam - 1.0) * P[0, 0], 1.0 / lam
        self.noise_map = sigma2 * torch.exp(log_weight)
        return _with_jump(P, self.jump), self.noise_map

    def _pixel_trust(self, innovation: Tensor, P: Tensor, sigma2: Tensor) -> tuple[Tensor, Tensor]:
        """noise "pixel": the frame's weight from its median pixel ratio, then the local jumps.
        Frame 0 (judged against the prior) and a frame without history take neither."""
        ratio = _pixel_ratio(innovation, P, sigma2)
        median = float(ratio.median().detach())
        earlier = list(self._history)
        if self._frames > 0:  # frame 0 is judged against the prior, not a prediction: not a reference
            self._history.append(median)
        if not earlier:
            self.jump = self.trust = None
            return P, sigma2
        weight = _robust_weight(median, earlier)
        self.jump, self.trust = _pixel_jump(ratio / weight, P, max(float(np.median(earlier)), 1e-12))
        return _with_jump(P, self.jump), sigma2 * weight

    def _innovation_buffer(self, field: Tensor) -> Tensor:
        buffer = self._innovation
        if buffer is None or (buffer.shape, buffer.dtype, buffer.device) != (field.shape, field.dtype, field.device):
            buffer = self._innovation = torch.empty_like(field)
        return buffer


# ----------------------------------------------------------------------------------------------------
# offline


def _shared_path(y: Tensor, inputs: Tensor, prior: gp.GPPrior, mode: Mode, lag: int | None,
                 allocate: Callable | None) -> LevelPosterior:
    n = y.shape[0]
    flat = y.reshape(n, -1)
    mean, var = gp.posterior(flat, inputs, prior.kernel, prior.noise_var, method=mode,
                             lag=lag if mode is Mode.FIXED_LAG else None, allocate=allocate)
    noise = prior.noise_var.detach().to(var.dtype).expand(n)
    return LevelPosterior(mean.view(y.shape), var, noise)


def _general_path(y: Tensor, A: Tensor, Q: Tensor, prior: gp.GPPrior, mode: Mode | str, lag: int | None,
                  noise: Noise | str, head: NoiseHead | None, warps: LevelWarps | None) -> LevelPosterior:
    n = y.shape[0]
    mode, noise = Mode.parse(mode, "mode"), Noise.parse(noise, "noise model")
    stepper = CausalStepper(prior, noise, head)
    log_weights = head(y if y.dim() == 4 else y.reshape(n, -1)) if noise is Noise.LEARNED else None
    means, covs, noise_vars, jumps, trusts = [], [], [], [], []
    for t in range(n):
        warp_t = warps.forward[t] if warps is not None and t > 0 else None
        m, P, _, sigma2 = stepper.step(y[t], A[t], Q[t], warp_t,
                                       None if log_weights is None else log_weights[t])
        means.append(m)
        covs.append(P)
        noise_vars.append(sigma2)
        jumps.append(stepper.jump)
        trusts.append(stepper.trust)
    noise_var = torch.stack(noise_vars)
    trust = _trust_maps(trusts, means[0]) if noise.jumps else None
    if mode.causal:
        mean = torch.stack([m[0] for m in means])
        variance = torch.stack([P[0, 0].mean() for P in covs])
        return LevelPosterior(mean.reshape(y.shape), variance, noise_var, trust)
    pinf = prior.kernel.Pinf().to(device=y.device, dtype=y.dtype)
    A, Q = A.to(y.dtype), Q.to(y.dtype)

    def smooth_from(stop: int, start: int) -> tuple[Tensor, Tensor]:
        """RTS from the filtered state at ``stop`` back to ``start``."""
        ms, Ps = means[stop], covs[stop]
        for t in range(stop - 1, start - 1, -1):
            fwd, bwd = (warps.forward[t + 1], warps.backward[t]) if warps is not None else (None, None)
            ms, Ps = _rts_step(means[t], covs[t], ms, Ps, A[t + 1], Q[t + 1], pinf, fwd, bwd, jumps[t + 1])
        return ms, Ps

    if mode is Mode.FIXED_LAG:
        smoothed = [smooth_from(min(t + int(lag), n - 1), t) for t in range(n)]
    else:
        smoothed = [(means[-1], covs[-1])]
        for t in range(n - 2, -1, -1):
            fwd, bwd = (warps.forward[t + 1], warps.backward[t]) if warps is not None else (None, None)
            smoothed.append(_rts_step(means[t], covs[t], *smoothed[-1], A[t + 1], Q[t + 1], pinf, fwd, bwd,
                                      jumps[t + 1]))
        smoothed.reverse()
    mean = torch.stack([m[0] for m, _ in smoothed])
    variance = torch.stack([P[0, 0].mean() for _, P in smoothed])
    return LevelPosterior(mean.reshape(y.shape), variance, noise_var, trust)


def _trust_maps(trusts: list[Tensor | None], like: Tensor) -> Tensor:
    """The per-frame trust maps [N, h, w] of noise "pixel" or "learned-pixel" (1 on frames that took no jump)."""
    return torch.stack([torch.ones(like.shape[-2:], dtype=like.dtype, device=like.device) if trust is None
                        else trust.detach() for trust in trusts])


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


def fuse_offline(levels: Mapping[str, Tensor], inputs: Tensor, priors: Mapping[str, gp.GPPrior], mode: Mode | str,
                 *, lag: int | None = None, noise: Noise | str = Noise.FIXED,
                 heads: Mapping[str, NoiseHead] | None = None, warps: Mapping[str, LevelWarps] | None = None,
                 allocate: Callable | None = None
                 ) -> dict[str, LevelPosterior]:
    """Posterior of every level given the whole sequence (``smoother``/``fixed-lag``/``dense``) or its
    causal counterpart (``filter``).

    Args:
        levels: level name -> observations [N, C, h, w] (or [N, D]).
        inputs: the prior kind's kernel input per frame, [N] or [N, 2] (non-decreasing).
        priors: level name -> its GP prior.
        mode: one of :data:`MODES`; lag: frames of look-ahead for ``fixed-lag``.
        noise, heads: the noise model and, for "learned", a head per level.
        warps: level name -> :class:`LevelWarps` for motion compensation (None: no compensation).
        allocate: buffer allocator for the shared path (memory-mapped spill of long sequences).

    Returns:
        level name -> :class:`LevelPosterior`.
    """
    mode, noise = Mode.parse(mode, "mode"), Noise.parse(noise, "noise model")
    if mode is Mode.FIXED_LAG and (lag is None or int(lag) < 0):
        raise ValueError(f"mode 'fixed-lag' needs lag >= 0 frames, got {lag!r}")
    if mode is Mode.DENSE:
        if warps:
            raise ValueError("the dense reference has no motion compensation; use mode smoother or filter")
        if not noise.dense:
            raise ValueError(f"the dense reference has no per-pixel trust (noise {noise.value!r}); use mode "
                             "smoother, fixed-lag or filter")
        return {name: fuse_dense(y, gp.pairwise_distance(_as_inputs(inputs, y)), priors[name], noise=noise,
                                 head=(heads or {}).get(name), inputs=inputs) for name, y in levels.items()}
    out = {}
    for name, y in levels.items():
        level_warps = (warps or {}).get(name)
        if level_warps is None and noise is Noise.FIXED:
            out[name] = _shared_path(y, inputs, priors[name], mode, lag, allocate)
            continue
        A, Q = gp.statespace.transitions(priors[name].kernel, inputs.to(torch.float64))
        out[name] = _general_path(y, A.to(y.device), Q.to(y.device), priors[name], mode, lag, noise,
                                  (heads or {}).get(name), level_warps)
    return out


def _as_inputs(inputs: Tensor, y: Tensor) -> Tensor:
    return inputs.to(device=y.device, dtype=torch.float64)


def fuse_dense(y: Tensor, distance: Tensor, prior: gp.GPPrior, *, noise: Noise | str = Noise.FIXED,
               head: NoiseHead | None = None, inputs: Tensor | None = None, causal: bool = False
               ) -> LevelPosterior:
    """The dense O(N³) posterior of one level (the reference, and the path of non-Markovian kernels).

    Per-frame noise for ``robust`` is the one the causal filter assigns (it needs Markovian
    ``inputs``); for ``learned`` the head's.
    """
    noise = Noise.parse(noise, "noise model")
    if not noise.dense:
        raise ValueError(f"the dense posterior has no per-pixel trust (noise {noise.value!r}): it needs a Markovian "
                         "prior in mode smoother, fixed-lag or filter")
    n = y.shape[0]
    flat = y.reshape(n, -1)
    sigma2 = prior.noise_var.to(device=y.device, dtype=y.dtype)
    if noise is Noise.ROBUST:
        if inputs is None:
            raise ValueError("noise 'robust' needs a Markovian prior (its weights come from the filter)")
        A, Q = gp.statespace.transitions(prior.kernel, inputs.to(torch.float64))
        noise_var = _general_path(y, A.to(y.device), Q.to(y.device), prior, Mode.FILTER, None, Noise.ROBUST,
                                  None, None).noise_var
    elif noise is Noise.LEARNED:
        if head is None:
            raise ValueError("noise 'learned' needs a trained noise head for this level")
        noise_var = sigma2 * torch.exp(head(y if y.dim() == 4 else flat))
    else:
        noise_var = sigma2.expand(n)
    mean, var = gp.dense_posterior(flat, distance, prior.kernel,
                                   noise_var if noise is not Noise.FIXED else prior.noise_var, causal=causal)
    return LevelPosterior(mean.view(y.shape), var, noise_var.detach() if not torch.is_grad_enabled() else noise_var)


def gap_transition(prior: gp.GPPrior, gap: float | np.ndarray | None, device: torch.device,
                   dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """A and Q [s, s] for one gap between kernel inputs (None: the first frame, A = 0 and Q = Pinf)."""
    pinf, step = prior.kernel.numpy_state_space()
    if gap is None:
        A, Q = np.zeros_like(pinf), pinf
    else:
        A, Q = step(gap if np.ndim(gap) else float(gap))
    return (torch.as_tensor(A, device=device, dtype=dtype), torch.as_tensor(Q, device=device, dtype=dtype))
