"""Building networks by name and loading weights: ours, bundled ones, and official PSMNet files.

``build(name, **config)`` makes a randomly initialised network; ``load(name_or_path,
checkpoint=None)`` makes a trained one from

(a) a path to a mipstereo checkpoint (:mod:`mipstereo.models.checkpoint`);
(b) an architecture name with ``checkpoint=`` a weights file: a mipstereo checkpoint of that
    architecture, or a bare ``{"state_dict": ...}`` file such as the official PSMNet releases
    (keys prefixed ``module.`` by ``nn.DataParallel``, ``num_batches_tracked`` possibly absent,
    optionally ``epoch`` and ``train_loss``), loaded strictly into ``build(name, **config)``;
(c) the name of a bundled model in ``mipstereo/weights/`` (:data:`BUNDLED_WEIGHTS`).

Loaded models are in eval mode and carry ``priors`` (GP hyperparameters, prior name -> plain
dict; empty when the file has none) and ``metadata`` (plain dict) attributes.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mipstereo.models.checkpoint import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    load_checkpoint,
    load_state_dict_checked,
    read_weights_file,
)
from mipstereo.models.dispnetc import DispNetC
from mipstereo.models.psmnet import PSMNet

__all__ = [
    "ARCHITECTURES",
    "BUNDLED_WEIGHTS",
    "WEIGHTS_DIR",
    "BundledWeights",
    "available_models",
    "build",
    "load",
]

ARCHITECTURES: dict[str, Callable[..., nn.Module]] = {"dispnetc": DispNetC, "psmnet": PSMNet}

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"


@dataclass(frozen=True)
class BundledWeights:
    """A trained model shipped with the package.

    file: checkpoint file name in :data:`WEIGHTS_DIR` (mipstereo format);
    description: one line, shown in listings; recipe: how it was trained (data, epochs, command);
    metrics: measured figures (e.g. ``{"synthetic-val/epe_px": 1.2}``).
    """

    file: str
    description: str
    recipe: str = ""
    metrics: dict[str, float] = field(default_factory=dict)


# name -> bundled model; filled in as trained models are added to src/mipstereo/weights/
BUNDLED_WEIGHTS: dict[str, BundledWeights] = {
    "dispnetc-small-synthetic": BundledWeights(
        file="dispnetc-small-synthetic.pt",
        description="DispNetC width 0.25 (2.8 M parameters) with jointly trained time, gyro, time*gyro and pose "
                    "priors, trained on synthetic handheld + driving sequences at 128x256",
        recipe="mipstereo train --config configs/dispnetc-small-synthetic.toml (1500 per-frame + 750 joint "
               "steps, 26 min on a shared 2-core CPU); model card: dispnetc-small-synthetic.md",
    ),
}

_OFFICIAL_PREFIX = "module."  # nn.DataParallel's wrapper name in the official checkpoints


def build(name: str, **config: Any) -> nn.Module:
    """A randomly initialised network: ``build("dispnetc", width=0.25)``, ``build("psmnet", maxdisp=192)``."""
    if name not in ARCHITECTURES:
        raise ValueError(f"unknown architecture {name!r}; available: {', '.join(sorted(ARCHITECTURES))}")
    return ARCHITECTURES[name](**config)


def available_models() -> dict[str, list[str]]:
    """Names ``build`` and ``load`` accept: ``{"architectures": [...], "bundled": [...]}``."""
    return {"architectures": sorted(ARCHITECTURES), "bundled": sorted(BUNDLED_WEIGHTS)}


def load(
    name_or_path: str | os.PathLike[str],
    checkpoint: str | os.PathLike[str] | None = None,
    map_location: str | torch.device = "cpu",
    **config: Any,
) -> nn.Module:
    """A trained network in eval mode, with ``priors`` and ``metadata`` attributes (see module doc).

    config: architecture keyword arguments for a bare state_dict file (case b), e.g.
    ``load("psmnet", checkpoint="pretrained_model_KITTI2015.tar", maxdisp=192)``; mipstereo
    checkpoints carry their own config, so ``config`` must be empty for them.
    """
    if checkpoint is not None:
        model, priors, metadata = _load_architecture_weights(
            str(name_or_path), Path(checkpoint), map_location, config
        )
    else:
        if config:
            raise ValueError(
                f"load({name_or_path!r}): architecture options {sorted(config)} apply only with "
                "checkpoint= a bare state_dict file"
            )
        model, priors, metadata = _load_named_or_path(name_or_path, map_location)
    model.priors = priors
    model.metadata = metadata
    return model


def _load_named_or_path(
    name_or_path: str | os.PathLike[str], map_location: str | torch.device
) -> tuple[nn.Module, dict, dict]:
    name = str(name_or_path)
    if name in BUNDLED_WEIGHTS:
        entry = BUNDLED_WEIGHTS[name]
        model, priors, metadata = load_checkpoint(WEIGHTS_DIR / entry.file, map_location)
        return model, priors, {"bundled": name, "description": entry.description, **metadata}
    if name in ARCHITECTURES:
        raise ValueError(
            f"load({name!r}) needs weights: pass checkpoint=<file>, or use build({name!r}) for a "
            f"randomly initialised network; bundled models: {_bundled_listing()}"
        )
    path = Path(name_or_path)
    if path.exists():
        return load_checkpoint(path, map_location)
    if os.sep in name or "/" in name or path.suffix:
        raise FileNotFoundError(f"checkpoint not found: {path}")
    raise ValueError(
        f"unknown model {name!r}: not a bundled model ({_bundled_listing()}), not an architecture "
        f"({', '.join(sorted(ARCHITECTURES))}, which need checkpoint=) and not an existing file"
    )


def _load_architecture_weights(
    name: str, path: Path, map_location: str | torch.device, config: dict[str, Any]
) -> tuple[nn.Module, dict, dict]:
    if name not in ARCHITECTURES:
        raise ValueError(
            f"load(..., checkpoint=) needs an architecture name, one of "
            f"{', '.join(sorted(ARCHITECTURES))}; got {name!r}"
        )
    content = read_weights_file(path, map_location)
    if isinstance(content, dict) and content.get("format") == CHECKPOINT_FORMAT:
        if config:
            raise ValueError(
                f"{path} is a mipstereo checkpoint with its own config; drop the options {sorted(config)}"
            )
        model, priors, metadata = load_checkpoint(path, map_location)
        if model.name != name:
            raise CheckpointError(f"{path} holds a {model.name!r} model, not {name!r}")
        return model, priors, metadata
    state_dict = _bare_state_dict(content, path)
    model = build(name, **config)
    load_state_dict_checked(model, state_dict, source=str(path), allowed_missing=("num_batches_tracked",))
    metadata: dict[str, Any] = {"source": str(path)}
    for key in ("epoch", "train_loss"):
        if isinstance(content, dict) and isinstance(content.get(key), int | float):
            metadata[key] = float(content[key]) if key == "train_loss" else int(content[key])
    return model.to(map_location).eval(), {}, metadata


def _bare_state_dict(content: object, path: Path) -> dict[str, torch.Tensor]:
    """The state_dict of a ``{"state_dict": ...}`` file (or a bare state_dict), ``module.`` stripped."""
    state_dict = (
        content.get("state_dict") if isinstance(content, dict) and "state_dict" in content else content
    )
    if not isinstance(state_dict, dict) or not all(isinstance(v, torch.Tensor) for v in state_dict.values()):
        found = sorted(content)[:10] if isinstance(content, dict) else type(content).__name__
        raise CheckpointError(
            f"{path}: expected {{'state_dict': {{name: tensor}}}} (or a bare state_dict), found {found}"
        )
    if state_dict and all(key.startswith(_OFFICIAL_PREFIX) for key in state_dict):
        return {key[len(_OFFICIAL_PREFIX) :]: value for key, value in state_dict.items()}
    return dict(state_dict)


def _bundled_listing() -> str:
    return ", ".join(sorted(BUNDLED_WEIGHTS)) or "none installed yet"
