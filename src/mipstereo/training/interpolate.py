"""Weight-space interpolation of a fine-tuned network and its initialisation (WiSE-FT).

Wortsman et al., *Robust fine-tuning of zero-shot models* (CVPR 2022): fine-tuning moves a network
towards the new training distribution and away from what it did well before; the weights
``θ(α) = (1 − α) θ_init + α θ_tuned`` of the same architecture often keep both, because the two
lie in one basin of the loss. Here ``init`` may be the smaller network a fine-tune grew from
(:mod:`.growth`): it is grown first, so the weights the tuned network added are interpolated from
zero (a StereoNet's fine-cost projection ``match4``, which growth copies from the tuned network, stays
the tuned one at every alpha), or the deeper StereoNet it was made shallower from (its dropped layers
are dropped first). The priors are the tuned checkpoint's.

    mipstereo interpolate INIT.pt TUNED.pt --alpha 0.5 --out MIX.pt
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mipstereo import models
from mipstereo.training.growth import grown_state, loads_into

__all__ = ["interpolate", "write_interpolated"]


def interpolate(init: nn.Module, tuned: nn.Module, alpha: float) -> nn.Module:
    """A copy of ``tuned`` with weights ``(1 − alpha) · init + alpha · tuned`` (``init`` grown or made shallower
    if needed).

    alpha in [0, 1]: 0 is ``init``'s function, 1 is ``tuned``. Integer buffers (counters) are ``tuned``'s.
    """
    if not 0.0 <= float(alpha) <= 1.0:
        raise ValueError(f"alpha must be in [0, 1] (0 = init, 1 = tuned), got {alpha!r}")
    if not loads_into(init, tuned):
        raise ValueError(f"cannot interpolate a {init.name} {init.config} with a {tuned.name} {tuned.config}: "
                         "the tuned network must have init's architecture, be grown from it or be a shallower "
                         "StereoNet made from it")
    start = grown_state(init, tuned)
    mixed = {}
    for key, value in tuned.state_dict().items():
        if value.is_floating_point():
            mixed[key] = torch.lerp(start[key].to(value.dtype), value, float(alpha))
        else:
            mixed[key] = value.clone()
    out = models.build(tuned.name, **tuned.config)
    out.load_state_dict(mixed)
    return out.eval()


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_interpolated(init: str | Path, tuned: str | Path, alpha: float, out: str | Path,
                       command: str | None = None, force: bool = False) -> Path:
    """Load two checkpoints (or bundled names), interpolate, write ``out`` with the tuned one's priors and
    metadata (so its trained sizes and training record carry over) plus an ``interpolated`` record
    (alpha, both sources with their sha256, the command). An existing ``out`` is kept unless ``force``."""
    if Path(out).exists() and not force:
        raise FileExistsError(f"{out} exists; pass --force to replace it")
    init_model, tuned_model = models.load(init), models.load(tuned)
    mixed = interpolate(init_model, tuned_model, alpha)
    tuned_weights = models.weights_of(tuned_model)
    metadata: dict[str, Any] = dict(tuned_weights.metadata or {})
    sources = {}
    for role, name, model in (("init", init, init_model), ("tuned", tuned, tuned_model)):
        weights = models.weights_of(model)
        path = weights.bundled.path if weights.bundled is not None else Path(weights.source)
        sources[role] = {"source": str(name), "sha256": _sha256(path)}
    metadata["interpolated"] = {"method": "WiSE-FT: (1 - alpha) init + alpha tuned", "alpha": float(alpha),
                                **sources, "command": command}
    return models.save_checkpoint(out, mixed, dict(tuned_weights.priors or {}), metadata)
