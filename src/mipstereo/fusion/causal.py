"""Causal fusion frame by frame: the per-level stepper behind the streaming path and ``iter_frames``."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from mipstereo import gp
from mipstereo.fusion.compensation import level_intrinsics, rotation_grid
from mipstereo.fusion.config import Compensation
from mipstereo.fusion.engine import CausalStepper, fuse_dense, gap_transition

if TYPE_CHECKING:
    from mipstereo.fusion.sequence import SequenceEstimator

__all__ = ["CausalFusion"]


class CausalFusion:
    """Frame-by-frame causal fusion of every fused level (the engine's causal stepper per level).

    With no compensation and fixed noise each level takes :class:`mipstereo.gp.StreamingFilter` (the
    shared-gain path); otherwise :class:`mipstereo.fusion.engine.CausalStepper` with the frame's
    warp. ``pose-full`` (not Markovian) solves the causal dense system over all frames so far.
    """

    def __init__(self, estimator: SequenceEstimator, K: np.ndarray):
        self.kind, self.config, self.levels = estimator.kind, estimator.config, estimator.levels
        self.strides = estimator.available_levels
        self.K = K
        params = estimator.parameters
        self.priors = {name: params.priors[name] for name in self.levels}
        self.heads = {name: params.heads[name] for name in self.levels if name in params.heads}
        self.shared = self.config.shared_gains
        self.variance = 0.0
        self.noise_var = 0.0
        self.reset()

    def reset(self) -> None:
        if not self.kind.markovian:
            self._history: dict[str, list[torch.Tensor]] = {name: [] for name in self.levels}
        elif self.shared:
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
        if not self.kind.markovian:
            return self._dense_step(frame, inputs, index)
        out = {}
        gap = None if self._last_input is None else np.asarray(x, dtype=np.float64) - self._last_input
        for k, name in enumerate(self.levels):
            y = frame[name]
            if self.shared:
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
        if not self.config.noise.per_pixel or not self.kind.markovian or self.shared:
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
