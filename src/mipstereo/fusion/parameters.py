"""The trainable part of fusion for one prior kind: a GP prior per level, and a noise head per level.

Stored in checkpoints and prior files inside the kind's prior dict, so that older readers still
find the latent's prior where it always was::

    {"kernel": "matern32", "magnitude": ..., "lengthscale": ..., "noise_var": ...,   # the latent's
     "levels": {"conv5b": {<GPPrior dict>}, ...},                                    # other levels
     "noise_heads": {"conv6b": {"weight": [...], "bias": 0.0}, ...}}                 # noise "learned"

A noise "learned-pixel" head is saved as ``{"kind": "learned-pixel", "channels": C, "reduced": 2,
"hidden": 4, "parameters": {"reduce.weight": [...], ...}}`` (:meth:`PixelTrustHead.to_dict`); an
entry without a "kind" is the per-frame linear head of noise "learned".
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import nn

from mipstereo import gp
from mipstereo.fusion.config import Noise
from mipstereo.fusion.engine import NoiseHead
from mipstereo.fusion.pixel_head import PixelTrustHead

__all__ = ["FusionParameters"]


class FusionParameters(nn.Module):
    """Per-level GP priors and noise heads of one prior kind.

    Args:
        priors: level name -> GPPrior; the first is the latent's.
        heads: level name -> NoiseHead or PixelTrustHead (may be empty).
    """

    def __init__(self, priors: Mapping[str, gp.GPPrior], heads: Mapping[str, nn.Module] | None = None) -> None:
        super().__init__()
        if not priors:
            raise ValueError("FusionParameters needs at least the latent level's prior")
        self.priors = nn.ModuleDict(dict(priors))
        self.heads = nn.ModuleDict(dict(heads or {}))

    @property
    def latent_name(self) -> str:
        return next(iter(self.priors))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], levels: Sequence[str], channels: Mapping[str, int] | None = None,
                  with_heads: bool = False, head_kind: Noise | str = Noise.LEARNED) -> FusionParameters:
        """Priors for ``levels`` (latent first) from a prior dict; a level without its own entry gets
        a copy of the latent's. Heads come from ``noise_heads`` where saved, else (``with_heads``) new
        ones of ``channels[level]`` inputs for the noise model ``head_kind`` ("learned" or
        "learned-pixel"; a saved head of the other kind is replaced by a new one)."""
        if not isinstance(d, Mapping):
            raise ValueError(f"a prior must be a dict, got {type(d).__name__}")
        base = gp.GPPrior.from_dict(dict(d))
        saved = d.get("levels") or {}
        if not isinstance(saved, Mapping):
            raise ValueError(f"the prior's 'levels' must map level names to GP priors, got {saved!r}")
        priors = {}
        for i, name in enumerate(levels):
            entry = saved.get(name)
            priors[name] = gp.GPPrior.from_dict(dict(entry)) if entry is not None else copy.deepcopy(base)
            if i == 0 and entry is None:
                priors[name] = base
        heads = {}
        for name, entry in (d.get("noise_heads") or {}).items():
            if name in priors:
                heads[name] = _head_from_dict(entry, name)
        if with_heads:
            kind = Noise.parse(head_kind, "noise model")
            if not kind.needs_heads:
                raise ValueError(f"noise {kind.value!r} has no noise heads; expected 'learned' or 'learned-pixel'")
            for name in levels:
                if name not in heads or heads[name].noise is not kind:
                    if channels is None or name not in channels:
                        raise ValueError(f"a new noise head for level {name!r} needs its channel count")
                    heads[name] = PixelTrustHead(int(channels[name])) if kind is Noise.LEARNED_PIXEL else NoiseHead(
                        int(channels[name]))
        return cls(priors, heads)

    def to_dict(self) -> dict[str, Any]:
        """The latent's GPPrior dict, plus ``levels`` and ``noise_heads`` (plain floats)."""
        names = list(self.priors)
        out = self.priors[names[0]].to_dict()
        if len(names) > 1:
            out["levels"] = {name: self.priors[name].to_dict() for name in names[1:]}
        if len(self.heads):
            out["noise_heads"] = {name: _head_to_dict(head) for name, head in self.heads.items()}
        return out


def _head_to_dict(head: nn.Module) -> dict[str, Any]:
    if isinstance(head, PixelTrustHead):
        return head.to_dict()
    return {"weight": [float(v) for v in head.linear.weight.detach().reshape(-1)],
            "bias": float(head.linear.bias.detach().reshape(()))}


def _head_from_dict(entry: Any, name: str) -> nn.Module:
    if isinstance(entry, Mapping) and "kind" in entry:
        return PixelTrustHead.from_dict(entry, name)
    if not isinstance(entry, Mapping) or "weight" not in entry or "bias" not in entry:
        raise ValueError(f"noise head of level {name!r} needs 'weight' (a list) and 'bias', got {entry!r}")
    weight = torch.as_tensor(entry["weight"], dtype=torch.float32).reshape(1, -1)
    head = NoiseHead(weight.shape[1])
    with torch.no_grad():
        head.linear.weight.copy_(weight)
        head.linear.bias.fill_(float(entry["bias"]))
    return head
