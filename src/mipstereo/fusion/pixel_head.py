"""The learned per-pixel trust head of noise "learned-pixel": a learned correction of noise "pixel"'s rule.

Per level and frame t the head sees only what the causal filter has at t — the frame's code y_t, its
innovation y_t − m⁻_t against the prediction from frames < t, the prior variance P⁻_t[0, 0] and what
noise "pixel"'s hand rule decided from them (its frame weight w_rule,t and per-pixel jump λ_rule,t(p),
:class:`mipstereo.fusion.engine.CausalStepper`) — and corrects the rule's two maps [h, w]:

* ``w_t(p) = w_rule,t · exp(b_t(p))``, b in [-10, 10]: the observation noise of pixel p is σ² w_t(p)
  (a fault: glare, dropout);
* ``λ_t(p) = max(1, λ_rule,t(p) · exp(a_t(p)))``, a in [-12, 12]: the value state's predicted variance
  is multiplied by it, a jump of process noise J_t(p) = (λ_t(p) − 1) P⁻_t[0, 0](p) on the value (a
  change of the scene: a moving edge, a disocclusion, an object crossing the view).

The head's output (b, a) starts at exactly 0 (its last convolution is all zeros), so a new head *is*
noise "pixel", to the last bit: training moves it away from the rule only where that lowers the loss.

Its per-pixel features, all scale-free (docs/fusion.md, "Noise models"):

1. log r_t(p) − log r̄, with r_t(p) = mean_c (y_t − m⁻_t)² / (P⁻[0, 0] + σ²) the standardized
   innovation (≈ 1 where the frame fits the model) and r̄ the rule's reference, the median of the
   earlier frames' median r (1 before there is one): how much this pixel disagrees;
2. median_p log r_t(p) − log r̄ (the same at every pixel): how much the whole frame disagrees, which
   tells a fault of the frame from a local change;
3. log (P⁻[0, 0](p) / P∞[0, 0]): how much the pixel's prior knows (it restarted, it just jumped);
4. log w_rule,t (the same at every pixel) and log λ_rule,t(p): what the rule decided;
5. a 1x1 reduction of y_t / sqrt(P∞[0, 0]) to ``reduced`` channels: what the code looks like.

Then two 3x3 convolutions (softplus between): ``5 + reduced -> hidden -> 2``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from mipstereo.fusion.config import Noise

__all__ = ["PixelTrustHead", "LOG_WEIGHT_LIMIT", "JUMP_LIMIT"]

LOG_WEIGHT_LIMIT = 10.0  # the correction b of log w_t(p) clamped to [-10, 10], as the per-frame head's log w
JUMP_LIMIT = 12.0  # the correction a of log λ_t(p) clamped to [-12, 12]: e^12 ≈ 1.6e5, the prior forgotten, finite
_FEATURES = 5  # per-pixel features besides the code's reduction (the module docstring's 1-4)
_VERSION = 2  # 2: a correction of the rule (1, unversioned: λ and w predicted alone, no longer read)
_RATIO_FLOOR = 1e-12  # r_t(p) floor before the log (an innovation of exactly zero)
_FORMAT = Noise.LEARNED_PIXEL.value  # the "kind" of a saved head


class PixelTrustHead(nn.Module):
    """Per-pixel w_t(p) and λ_t(p) of one level: noise "pixel"'s rule times a learned factor (module docstring).

    Args:
        channels: C, the level's channels. reduced: channels of the 1x1 reduction of the code.
        hidden: channels between the two 3x3 convolutions.
    """

    noise = Noise.LEARNED_PIXEL  # the noise model that uses it

    def __init__(self, channels: int, reduced: int = 2, hidden: int = 4) -> None:
        super().__init__()
        for name, value in (("channels", channels), ("reduced", reduced), ("hidden", hidden)):
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"PixelTrustHead {name} must be a positive integer, got {value!r}")
        self.channels, self.reduced, self.hidden = int(channels), int(reduced), int(hidden)
        self.reduce = nn.Conv2d(self.channels, self.reduced, 1)
        self.conv1 = nn.Conv2d(_FEATURES + self.reduced, self.hidden, 3, padding=1)
        self.conv2 = nn.Conv2d(self.hidden, 2, 3, padding=1)
        nn.init.zeros_(self.conv2.weight)  # output exactly 0: the rule's w and λ unchanged
        nn.init.zeros_(self.conv2.bias)

    def forward(self, y: Tensor, innovation: Tensor, prior_var: Tensor, noise_var: Tensor, prior_scale: Tensor,
                reference: Tensor, rule_weight: Tensor, rule_jump: Tensor) -> tuple[Tensor, Tensor]:
        """One frame of one level.

        Args:
            y: the code y_t [C, h, w]. innovation: y_t − m⁻_t [C, h, w].
            prior_var: P⁻_t[0, 0] [h, w] (or [1, 1]: one for every pixel). noise_var: σ² (0-dim).
            prior_scale: P∞[0, 0] (0-dim). reference: r̄ (0-dim), the typical frame's median ratio.
            rule_weight: w_rule,t ≥ 1 (0-dim). rule_jump: λ_rule,t [h, w] ≥ 1.

        Returns:
            w_t [h, w] > 0 and λ_t [h, w] ≥ 1, in y's dtype: exactly the rule's w_rule,t and λ_rule,t
            while the head's output is 0 (a new head).
        """
        if y.dim() != 3 or y.shape[0] != self.channels or innovation.shape != y.shape:
            raise ValueError(f"PixelTrustHead of {self.channels} channels needs y and innovation [C={self.channels}, "
                             f"h, w], got {tuple(y.shape)} and {tuple(innovation.shape)}")
        h, w = y.shape[-2:]
        if rule_jump.shape != (h, w):
            raise ValueError(f"PixelTrustHead needs the rule's jump λ_rule [h={h}, w={w}], "
                             f"got {tuple(rule_jump.shape)}")
        out = self._correction(self._features(y, innovation, prior_var.expand(h, w), noise_var, prior_scale,
                                              reference, rule_weight, rule_jump))
        weight = rule_weight * out[0].clamp(-LOG_WEIGHT_LIMIT, LOG_WEIGHT_LIMIT).exp()
        return weight, (rule_jump * out[1].clamp(-JUMP_LIMIT, JUMP_LIMIT).exp()).clamp(min=1.0)

    def _features(self, y: Tensor, innovation: Tensor, prior_var: Tensor, noise_var: Tensor, prior_scale: Tensor,
                  reference: Tensor, rule_weight: Tensor, rule_jump: Tensor) -> Tensor:
        """The per-pixel features [5 + reduced, h, w] of the module docstring, in y's dtype."""
        h, w = y.shape[-2:]
        log_ratio = (innovation.square() / (prior_var + noise_var)).mean(0).clamp(min=_RATIO_FLOOR).log()
        log_reference = reference.clamp(min=_RATIO_FLOOR).log()
        frame = log_ratio.flatten().median()
        scalars = torch.stack([log_ratio - log_reference, (frame - log_reference).expand(h, w),
                               (prior_var / prior_scale).log(), rule_weight.log().expand(h, w), rule_jump.log()])
        code = self.reduce((y / prior_scale.sqrt()).to(self.conv1.weight.dtype)[None])[0].to(y.dtype)
        return torch.cat([scalars, code])

    def _correction(self, features: Tensor) -> Tensor:
        """(b, a) [2, h, w] in the features' dtype: 0 everywhere for a new head."""
        x = features.to(self.conv1.weight.dtype)[None]
        return self.conv2(nn.functional.softplus(self.conv1(x)))[0].to(features.dtype)

    def to_dict(self) -> dict[str, Any]:
        """Plain numbers: ``{"kind": "learned-pixel", "version": 2, "channels", "reduced", "hidden",
        "parameters": {name: [floats, flattened]}}`` (as the prior file's ``noise_heads`` stores it)."""
        return {"kind": _FORMAT, "version": _VERSION, "channels": self.channels, "reduced": self.reduced,
                "hidden": self.hidden,
                "parameters": {name: [float(v) for v in p.detach().reshape(-1)] for name, p in self.named_parameters()}}

    @classmethod
    def from_dict(cls, entry: Mapping[str, Any], level: str) -> PixelTrustHead:
        """The head saved by :meth:`to_dict`; ValueError naming the level and what is wrong otherwise."""
        where = f"noise head of level {level!r}"
        if not isinstance(entry, Mapping) or entry.get("kind") != _FORMAT:
            raise ValueError(f"{where} is not a saved learned-pixel head (needs 'kind': {_FORMAT!r}), got {entry!r}")
        if entry.get("version") != _VERSION:
            raise ValueError(f"{where} has version {entry.get('version')!r}, expected {_VERSION}: heads saved before "
                             "learned-pixel became a correction of the 'pixel' rule predict another quantity; "
                             "train the head again (stage 2, noise 'learned-pixel')")
        sizes = [entry.get(k) for k in ("channels", "reduced", "hidden")]
        if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in sizes):
            raise ValueError(f"{where} needs 'channels', 'reduced' and 'hidden' as integers >= 1, got "
                             f"{dict(zip(('channels', 'reduced', 'hidden'), sizes, strict=True))}")
        head = cls(*sizes)
        saved = entry.get("parameters")
        if not isinstance(saved, Mapping):
            raise ValueError(f"{where} needs 'parameters' mapping parameter names to lists of numbers, got {saved!r}")
        state = {}
        for name, parameter in head.named_parameters():
            values = saved.get(name)
            if not isinstance(values, list) or len(values) != parameter.numel() or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values):
                shown = values if not isinstance(values, list) else f"a list of {len(values)}"
                raise ValueError(f"{where}: parameter {name!r} must be {parameter.numel()} finite numbers "
                                 f"(shape {tuple(parameter.shape)}), got {shown!r}")
            state[name] = torch.tensor(values, dtype=parameter.dtype).reshape(parameter.shape)
        unknown = sorted(set(saved) - set(state))
        if unknown:
            raise ValueError(f"{where} has unknown parameter(s) {', '.join(unknown)}; expected {', '.join(state)}")
        head.load_state_dict(state)
        return head
