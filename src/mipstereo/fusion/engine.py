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
``"learned-pixel"`` corrects ``"pixel"``'s rule (below) per pixel: its noise multiplier and jump are
the rule's times a factor a small conv head predicts from the code, its innovation, the prior
variance and the rule's own choice (:class:`mipstereo.fusion.pixel_head.PixelTrustHead`, causal; a
new head is exactly ``"pixel"``).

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

Which implementation fuses a level is decided in one place, :func:`level_path` (from the mode, the
noise model, whether the level is warped and whether the prior is Markovian), by the offline solve
:func:`fuse_offline` and the causal entry point :class:`CausalFusion` (streaming, ``iter_frames``)
alike:

* ``Path.SHARED`` — no compensation and one noise variance per frame for the whole level (``fixed``;
  offline also ``robust`` and ``learned``, whose σ²_t the causal filter assigns first,
  :func:`frame_noise_vars`): every value of the level shares the gains, and
  :func:`mipstereo.gp.posterior` runs the one shared-gain filter / RTS smoother / fixed-lag smoother
  (O(N) small matrices by prefix scans, one D-wide pass each way, memory-mapped spill of long
  sequences); live, with fixed noise, :class:`mipstereo.gp.StreamingFilter`.
* ``Path.GENERAL`` — compensation (warps), per-pixel trust (jumps), or an adaptive noise while
  filtering: one s×s covariance per pixel (or per level), frame by frame. :class:`CausalStepper` is
  its forward step, offline and live; the backward pass is the field RTS step of :mod:`.kalman`,
  which carries corrections back along each pixel's track (its fixed-lag smoother re-runs it over
  the lag window, O(N · lag)). It is a second RTS only because a warp makes the gain an operator on
  the field, which neither the prefix scans nor the shared gains can express.
* ``Path.DENSE`` — the O(N³) reference, and the only path of a non-Markovian prior (``pose-full``).

All equal a dense float64 GP solve with the same (heteroscedastic) noise where the model is a GP
(tests/fusion/test_engine.py).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import Enum
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor, nn

from mipstereo import gp
from mipstereo.fusion.compensation import LevelWarps, level_intrinsics, rotation_grid
from mipstereo.fusion.config import Compensation, Mode, Noise
from mipstereo.fusion.kalman import _as_field, _flat, _predict, _rts_step, _update, _with_jump, _zeros_in_layout

if TYPE_CHECKING:
    from mipstereo.fusion.sequence import SequenceEstimator

__all__ = ["LevelPosterior", "LevelWarps", "NoiseHead", "CausalStepper", "CausalFusion", "Path", "level_path",
           "fuse_offline", "fuse_dense", "frame_noise_vars"]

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
# the noise models' rules and the causal step (its Kalman primitives are in .kalman)


def _pixel_ratio(innovation: Tensor, P: Tensor, noise_var: Tensor) -> Tensor:
    """Per pixel, the channels' mean of (y - H m⁻)² / S [h, w]: about 1 where the frame fits the model."""
    S = P[0, 0] + noise_var
    return (innovation.square() / S).mean(0) if innovation.dim() == 3 else innovation.square() / S


def _pixel_jump(ratio: Tensor, P: Tensor, reference: float) -> tuple[Tensor, Tensor]:
    """noise "pixel": the jump J [h, w] and the trust 1/λ [h, w] of a frame judged by its pixels' ratios
    [h, w] against the typical frame's ``reference`` (see the module docstring)."""
    lam = _pixel_jump_factor(ratio, reference)
    return (lam - 1.0) * P[0, 0], 1.0 / lam


def _pixel_jump_factor(ratio: Tensor, reference: float | Tensor) -> Tensor:
    """noise "pixel"'s λ_t [h, w] ≥ 1 from the pixels' ratios [h, w] and the typical frame's ``reference``."""
    k = PIXEL_SUPPORT
    local = torch.nn.functional.avg_pool2d(ratio[None, None], k, 1, k // 2, count_include_pad=False)[0, 0]
    return (local / (PIXEL_JUMP_THRESHOLD * reference)).clamp(min=1.0)


def _median_of(values: list[Tensor]) -> Tensor:
    """np.median of 0-dim tensors, differentiably (the mean of the two middle values of an even count)."""
    ordered = torch.stack(values).sort().values
    middle = (len(values) - 1) // 2
    return ordered[middle] if len(values) % 2 else (ordered[middle] + ordered[middle + 1]) / 2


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
        """noise "learned-pixel": noise "pixel"'s rule (its frame weight and jumps, computed as
        :meth:`_pixel_trust` does but differentiably) corrected per pixel by the head, which also sees the
        code, the innovation and P⁻[0, 0]; returns P with the jump and the per-pixel σ² map [h, w]. Frame 0
        (judged against the prior, not a prediction) takes neither, as noise "pixel"."""
        self.jump = self.trust = self.noise_map = None
        if self._frames == 0:
            return P, sigma2
        ratio = _pixel_ratio(innovation, P, sigma2)
        median, earlier = ratio.median(), list(self._ratios)
        self._ratios.append(median)
        if earlier:
            reference = _median_of(earlier).clamp(min=1e-12)
            weight = (median / (ROBUST_THRESHOLD * reference)).clamp(min=1.0)  # _robust_weight
            rule_jump = _pixel_jump_factor(ratio / weight, reference)
        else:  # no typical frame yet: the rule takes neither
            reference = weight = torch.ones_like(median)
            rule_jump = torch.ones_like(ratio)
        weight, lam = self.head(field, innovation, P[0, 0], sigma2, pinf[0, 0], reference, weight, rule_jump)
        self.jump, self.trust = (lam - 1.0) * P[0, 0], 1.0 / lam
        self.noise_map = sigma2 * weight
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
# the one choice of implementation


class Path(Enum):
    """The implementation that fuses a level (:func:`level_path` picks it)."""

    SHARED = "shared"  # every value shares the gains: gp.posterior offline, gp.StreamingFilter live
    GENERAL = "general"  # a covariance per pixel (or per level), frame by frame: CausalStepper, the field RTS
    DENSE = "dense"  # the O(N³) solve: the reference, and the only path of a non-Markovian prior


def level_path(mode: Mode | str, noise: Noise | str, warped: bool, markovian: bool = True) -> Path:
    """Which implementation fuses a level: the one rule, used offline (:func:`fuse_offline`) and live
    (:class:`CausalFusion`) alike.

    Args:
        mode: the fusion mode (``filter`` for the live path). noise: the noise model.
        warped: the level's state is warped between frames (motion compensation).
        markovian: the prior kind has a state-space form (False: ``pose-full``).

    Shared gains need the same covariance at every pixel, so no warps and one noise variance per frame
    (:attr:`Noise.per_frame`); causally also a noise known before the frame (``fixed``), because the
    adaptive noises are set from each frame's innovations as the filter reaches it.
    """
    mode, noise = Mode.parse(mode, "mode"), Noise.parse(noise, "noise model")
    if not markovian or mode is Mode.DENSE:
        return Path.DENSE
    if not warped and (noise is Noise.FIXED or (not mode.causal and noise.per_frame)):
        return Path.SHARED
    return Path.GENERAL


# ----------------------------------------------------------------------------------------------------
# offline


def _shared_path(y: Tensor, inputs: Tensor, prior: gp.GPPrior, mode: Mode, lag: int | None,
                 noise: Noise, head: NoiseHead | None, allocate: Callable | None) -> LevelPosterior:
    """gp.posterior's shared-gain filter / RTS smoother / fixed-lag smoother over the flattened level, with
    the per-frame noise σ²_t the causal filter assigns (:func:`frame_noise_vars`) unless it is fixed."""
    n = y.shape[0]
    flat = y.reshape(n, -1)
    noise_var = prior.noise_var if noise is Noise.FIXED else frame_noise_vars(y, inputs, prior, noise, head)
    mean, var = gp.posterior(flat, inputs, prior.kernel, noise_var, method=mode,
                             lag=lag if mode is Mode.FIXED_LAG else None, allocate=allocate)
    noise_var = noise_var.to(var.dtype).expand(n)
    return LevelPosterior(mean.view(y.shape), var, noise_var if torch.is_grad_enabled() else noise_var.detach())


def frame_noise_vars(y: Tensor, inputs: Tensor, prior: gp.GPPrior, noise: Noise | str,
                     head: NoiseHead | None = None) -> Tensor:
    """σ²_t [N] of every frame of a level y [N, C, h, w] (or [N, D]) under a per-frame noise model: the
    values the causal filter assigns (one forward pass of :class:`CausalStepper`, no warps), which
    the smoother, the fixed-lag smoother and the dense reference then use. ``inputs``: the kernel
    input per frame [N] or [N, 2]. Differentiable in the prior's σ² and, for ``learned``, the head."""
    noise = Noise.parse(noise, "noise model")
    if not noise.per_frame:
        raise ValueError(f"noise {noise!r} has no single variance per frame; expected one of "
                         f"{', '.join(m.value for m in Noise if m.per_frame)}")
    n = y.shape[0]
    if noise is Noise.LEARNED:  # the head's prediction from each frame alone: no filter pass needed
        if head is None or getattr(head, "noise", None) is not Noise.LEARNED:
            raise ValueError("noise 'learned' needs this level's trained noise head (a NoiseHead)")
        sigma2 = prior.noise_var.to(device=y.device, dtype=y.dtype)
        return sigma2 * torch.exp(head(head_frames(y)))
    if noise is Noise.FIXED:
        return prior.noise_var.to(device=y.device, dtype=y.dtype).expand(n)
    A, Q = gp.statespace.transitions(prior.kernel, _as_inputs(inputs, y))
    A, Q = A.to(y.device), Q.to(y.device)
    stepper = CausalStepper(prior, noise, head)
    return torch.stack([stepper.step(y[t], A[t], Q[t])[3] for t in range(n)])


def head_frames(y: Tensor) -> Tensor:
    """A level's frames as a noise head reads them: [N, C, h, w] stays, [N, C, D, h, w] -> [N, C·D, h, w]
    (as :func:`~mipstereo.fusion.kalman._as_field` fuses them), a code [N, D] stays."""
    return y.reshape(y.shape[0], -1, *y.shape[-2:]) if y.dim() >= 4 else y.reshape(y.shape[0], -1)


def _general_path(y: Tensor, A: Tensor, Q: Tensor, prior: gp.GPPrior, mode: Mode | str, lag: int | None,
                  noise: Noise | str, head: NoiseHead | None, warps: LevelWarps | None) -> LevelPosterior:
    n = y.shape[0]
    mode, noise = Mode.parse(mode, "mode"), Noise.parse(noise, "noise model")
    stepper = CausalStepper(prior, noise, head)
    log_weights = head(head_frames(y)) if noise is Noise.LEARNED else None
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
    trust = _trust_maps(trusts, means[0]) if noise.per_pixel else None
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
    if level_path(mode, noise, warped=bool(warps)) is Path.DENSE:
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
        if level_path(mode, noise, warped=level_warps is not None) is Path.SHARED:
            out[name] = _shared_path(y, inputs, priors[name], mode, lag, noise, (heads or {}).get(name), allocate)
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
    if noise is Noise.ROBUST and inputs is None:
        raise ValueError("noise 'robust' needs a Markovian prior (its weights come from the filter)")
    noise_var = frame_noise_vars(y, inputs, prior, noise, head)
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


# ----------------------------------------------------------------------------------------------------
# causal entry point: every fused level, one frame at a time (streaming and iter_frames)


class CausalFusion:
    """Frame-by-frame causal fusion of every fused level: the live counterpart of :func:`fuse_offline`
    in mode ``filter``, taking the same path per level (:func:`level_path`).

    ``Path.SHARED`` (no compensation, fixed noise) runs :class:`mipstereo.gp.StreamingFilter`;
    ``Path.GENERAL`` runs :class:`CausalStepper` with the frame's warp; ``Path.DENSE`` (``pose-full``,
    not Markovian) solves the causal dense system over all frames so far.
    """

    def __init__(self, estimator: SequenceEstimator, K: np.ndarray):
        self.kind, self.config, self.levels = estimator.kind, estimator.config, estimator.levels
        self.strides = estimator.available_levels
        self.K = K
        params = estimator.parameters
        self.priors = {name: params.priors[name] for name in self.levels}
        self.heads = {name: params.heads[name] for name in self.levels if name in params.heads}
        self.path = level_path(Mode.FILTER, self.config.noise, self.config.compensate.warps, self.kind.markovian)
        self.variance = 0.0
        self.noise_var = 0.0
        self.reset()

    def reset(self) -> None:
        if self.path is Path.DENSE:
            self._history: dict[str, list[torch.Tensor]] = {name: [] for name in self.levels}
        elif self.path is Path.SHARED:
            self._filters = {name: gp.StreamingFilter(self.priors[name].kernel, self.priors[name].noise_var)
                             for name in self.levels}
        else:
            self._steppers = {name: CausalStepper(self.priors[name], self.config.noise, self.heads.get(name))
                              for name in self.levels}
        self._last_input = None

    def update(self, frame: dict[str, torch.Tensor], inputs, index: int, rotation: np.ndarray | None,
               warps: dict[str, tuple] | None = None) -> dict[str, torch.Tensor]:
        """Fuse one frame: level name -> observation (one frame, no batch dim) -> fused value.

        ``inputs``: the sequence's kernel inputs (indexed by ``index``) or this frame's input alone
        (``index`` < 0); ``rotation``: R_prevᵀ R_t for compensation (None on the first frame);
        ``warps``: level name -> this frame's warp from the previous one, made by the caller
        (``compensate="motion"``; None: none, or the rotation's).
        """
        x = inputs if index < 0 else inputs[index]
        if self.path is Path.DENSE:
            return self._dense_step(frame, inputs, index)
        out = {}
        gap = None if self._last_input is None else np.asarray(x, dtype=np.float64) - self._last_input
        for k, name in enumerate(self.levels):
            y = frame[name]
            if self.path is Path.SHARED:
                out[name] = self._filters[name].update(y, torch.as_tensor(x, dtype=torch.float64))
                variance, noise = self._filters[name].variance, float(self.priors[name].noise_var)
            else:
                stepper = self._steppers[name]
                A, Q = gap_transition(self.priors[name], gap, y.device, torch.float64)
                warp_t = None if warps is None else warps.get(name)
                if rotation is not None and self.config.compensate is Compensation.ROTATION and not np.array_equal(
                        rotation, np.eye(3)):
                    K_s = level_intrinsics(self.K, self.strides[name])
                    warp_t = rotation_grid(rotation, K_s, *y.shape[-2:], y.device, y.dtype)
                m, _, _, _ = stepper.step(y, A, Q, warp_t)
                out[name] = m[0].reshape(y.shape)
                variance, noise = stepper.variance, stepper.noise_var
            if k == 0:
                self.variance, self.noise_var = float(variance), float(noise)
        self._last_input = np.asarray(x, dtype=np.float64)
        return out

    def trust(self, frame: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Per level, the trust map [h, w] of the frame just fused (``frame``: its observations, as given
        to :meth:`update`) for a per-pixel noise model, 1 where it took no jump; {} for other models."""
        if not self.config.noise.per_pixel or self.path is not Path.GENERAL:
            return {}
        out = {}
        for name, stepper in self._steppers.items():
            y = frame[name]
            out[name] = (stepper.trust.detach() if stepper.trust is not None else
                         torch.ones(y.shape[-2:] if y.dim() >= 3 else (1, 1), dtype=y.dtype, device=y.device))
        return out

    def _dense_step(self, frame, distance, index: int) -> dict[str, torch.Tensor]:
        # Not Markovian: E[z_i | y_1..i] needs all past codes (O(i) memory, O(i³) time), as dense.
        out = {}
        for k, name in enumerate(self.levels):
            self._history[name].append(frame[name])
            y = torch.stack(self._history[name])
            d = torch.as_tensor(distance[: index + 1, : index + 1], dtype=y.dtype)
            post = fuse_dense(y, d, self.priors[name], noise=self.config.noise, head=self.heads.get(name))
            out[name] = post.mean[-1]
            if k == 0:
                self.variance, self.noise_var = float(post.variance[-1]), float(post.noise_var[-1])
        return out
