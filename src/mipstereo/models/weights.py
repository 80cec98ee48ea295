"""What a trained network is: the bundled weights registry and the record every loaded model keeps.

In the spirit of torchvision's weights enums, a :class:`BundledWeights` entry names the file, the
recipe that trained it, its model card and its measured metrics; :data:`DEFAULT_MODEL` is the one
every command uses by default. A loaded model's :class:`ModelWeights` (its source, architecture,
GP priors, metadata and the input size it was trained at) is found with :func:`weights_of`, and its
trained GP hyperparameters with :func:`trained_priors`, instead of attributes set on the module.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torch import nn

__all__ = ["BUNDLED_WEIGHTS", "DEFAULT_MODEL", "WEIGHTS_DIR", "BundledWeights", "ModelWeights",
           "input_size_warning", "remember_weights", "trained_priors", "weights_of"]

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"


@dataclass(frozen=True)
class BundledWeights:
    """A trained model shipped with the package.

    file: checkpoint file name in :data:`WEIGHTS_DIR` (mipstereo format); description: one line, shown
    in listings; recipe: how it was trained (command, steps, machine); card: its model card in
    :data:`WEIGHTS_DIR` (Markdown); metrics: measured figures, ``"split/metric_unit": value``.
    """

    file: str
    description: str
    recipe: str = ""
    card: str = ""
    metrics: dict[str, float] = field(default_factory=dict)

    @property
    def path(self) -> Path:
        return WEIGHTS_DIR / self.file


# name -> bundled model; filled in as trained models are added to src/mipstereo/weights/
BUNDLED_WEIGHTS: dict[str, BundledWeights] = {
    "dispnetc-small-flying-wise": BundledWeights(
        file="dispnetc-small-flying-wise.pt",
        description="the paper's architecture: DispNetC width 0.25, 160-px range, 2.8 M parameters, with a "
                    "cosine-correlation skip; two synthetic fine-tunes (parts C and F) mixed half and half in "
                    "weight space (WiSE-FT), part C's per-level priors and noise heads (the default until "
                    "stereonet-flying-noise replaced it)",
        recipe="mipstereo train --config configs/dispnetc-small-synthetic.toml, then dispnetc-small-flying.toml, "
               "-b.toml, -c.toml (part C) and -f.toml (part F, from part C), then mipstereo interpolate "
               "PART_C.pt PART_F/best.pt --alpha 0.5 (the card gives the chain)",
        card="dispnetc-small-flying-wise.md",
    ),
    "stereonet-flying-noise": BundledWeights(
        file="stereonet-flying-noise.pt",
        description="the default: a StereoNet-style cost-volume network (group-wise cosine cost at 1/8, soft "
                    "argmin, hierarchical refinement; 0.13 M parameters, 192-px range) trained on synthetic "
                    "scenes, then fine-tuned with sensor noise up to 16 grey levels (low light), with per-level "
                    "priors and noise heads",
        recipe="mipstereo train --config configs/stereonet-flying.toml (from scratch: 7000 + 80 steps), then "
               "configs/stereonet-flying-noise.toml (from its model.pt: 3000 per-frame + 80 prior steps)",
        card="stereonet-flying-noise.md",
        # benchmarks/real_aloe.py --model stereonet-flying-noise --steps 0 (model card)
        metrics={"aloe-quarter/d1_all_pct": 25.3, "aloe-half/d1_all_pct": 28.9,
                 "motorcycle-full/d1_all_pct": 25.2, "motorcycle-half/d1_all_pct": 31.9},
    ),
}

# An input whose height or width differs from every trained size by more than this factor gets a warning:
# far from its training sizes a network's D1-all rises steeply (each model card has its table of sizes).
SIZE_WARNING_FACTOR = 1.5

# The model every command uses unless told otherwise.
DEFAULT_MODEL = "stereonet-flying-noise"


@dataclass(frozen=True)
class ModelWeights:
    """A loaded network's record: where it came from and what it was trained with.

    source: the bundled name or the file it was loaded from; architecture: registry name
    (``"dispnetc"``); config: constructor keyword arguments; priors: GP hyperparameters, prior name
    -> ``GPPrior.to_dict()`` (empty when the file has none); metadata: the checkpoint's free-form
    metadata (training recipe, provenance); bundled: the registry entry for a bundled model.
    """

    source: str
    architecture: str
    config: dict[str, Any]
    priors: dict[str, dict[str, Any]]
    metadata: dict[str, Any]
    bundled: BundledWeights | None = None

    @property
    def trained_size(self) -> tuple[int, int] | None:
        """(H, W) px of the crops the network was trained on, from the checkpoint's training config; None if unknown."""
        sizes = self.trained_sizes
        return sizes[0] if sizes else None

    @property
    def trained_sizes(self) -> list[tuple[int, int]]:
        """Every (H, W) px the network was trained at: ``data.crop_size`` and ``data.extra_crop_sizes``."""
        config = self.metadata.get("config")
        data = config.get("data", {}) if isinstance(config, dict) else {}
        if not isinstance(data, dict):
            return []
        candidates = [data.get("crop_size"), *(data.get("extra_crop_sizes") or [])]
        sizes = [(int(s[0]), int(s[1])) for s in candidates
                 if isinstance(s, list | tuple) and len(s) == 2 and all(isinstance(v, int) and v > 0 for v in s)]
        return list(dict.fromkeys(sizes))  # a size repeated in the rotation (trained more often) once

    @property
    def metrics(self) -> dict[str, float]:
        """Measured figures: the registry's for a bundled model, else the checkpoint metadata's ``metrics``."""
        if self.bundled is not None:
            return dict(self.bundled.metrics)
        given = self.metadata.get("metrics")
        return dict(given) if isinstance(given, dict) else {}


_LOADED: weakref.WeakKeyDictionary[nn.Module, ModelWeights] = weakref.WeakKeyDictionary()


def remember_weights(model: nn.Module, weights: ModelWeights) -> None:
    """Record ``weights`` as what ``model`` is (done by :func:`mipstereo.models.load`)."""
    _LOADED[model] = weights


def weights_of(model: nn.Module) -> ModelWeights | None:
    """The record of a model made by :func:`mipstereo.models.load`; None for one built or copied otherwise."""
    return _LOADED.get(model)


def trained_priors(model: nn.Module) -> dict[str, dict[str, Any]]:
    """The GP hyperparameters trained with ``model`` (prior name -> plain dict); empty when it has none."""
    weights = weights_of(model)
    return dict(weights.priors) if weights is not None else {}


def input_size_warning(model: nn.Module, size_hw: tuple[int, int]) -> str | None:
    """A one-line warning when ``size_hw`` (H, W px) is far from the size ``model`` was trained at, else None.

    The trained size is read from the checkpoint's metadata (:attr:`ModelWeights.trained_size`).
    """
    weights = weights_of(model)
    trained = weights.trained_sizes if weights is not None else []
    if not trained:
        return None
    factor = min(max(max(a / b, b / a) for a, b in zip(size_hw, size, strict=True)) for size in trained)
    if factor <= SIZE_WARNING_FACTOR:
        return None
    sizes = ", ".join(f"{h}x{w}" for h, w in trained)
    return (f"model {weights.source!r} was trained on {sizes} inputs and this sequence is "
            f"{size_hw[0]}x{size_hw[1]}; disparities may be much worse far from the trained size (see the "
            f"model card)")
