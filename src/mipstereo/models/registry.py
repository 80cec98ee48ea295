"""Building networks by name and loading weights: ours, bundled ones, and official PSMNet / RAFT-Stereo files.

``build(name, **config)`` makes a randomly initialised network; ``load(name_or_path,
checkpoint=None)`` makes a trained one from

(a) a path to a mipstereo checkpoint (:mod:`mipstereo.models.checkpoint`);
(b) an architecture name with ``checkpoint=`` a weights file: a mipstereo checkpoint of that
    architecture, or a bare ``{"state_dict": ...}`` file such as the official PSMNet releases
    (keys prefixed ``module.`` by ``nn.DataParallel``, ``num_batches_tracked`` possibly absent,
    optionally ``epoch`` and ``train_loss``), or a bare state_dict such as the official RAFT-Stereo
    releases (``module.`` prefixed too), loaded strictly into ``build(name, **config)``; options the
    file's keys pin down (RAFT-Stereo's context norm) are taken from it unless ``config`` names them;
(c) the name of a bundled model in ``mipstereo/weights/`` (:data:`BUNDLED_WEIGHTS`).

Loaded models are in eval mode; what each is (source, GP priors, metadata, trained input size) is
its :class:`~mipstereo.models.weights.ModelWeights`, found with ``weights_of(model)`` (the GP
hyperparameters alone: ``trained_priors(model)``). ``model.priors`` and ``model.metadata`` are
still set as well, for code that has not moved to ``weights_of`` yet.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mipstereo.models.checkpoint import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    load_state_dict_checked,
    read_checkpoint,
    read_weights_file,
)
from mipstereo.models.dispnetc import DispNetC
from mipstereo.models.psmnet import PSMNet
from mipstereo.models.raft_stereo import (
    build_raft_stereo,
    build_raft_stereo_realtime,
    raft_stereo_config_from_state_dict,
    raft_stereo_variant_of,
)
from mipstereo.models.stereonet import StereoNet
from mipstereo.models.weights import BUNDLED_WEIGHTS, BundledWeights, ModelWeights, remember_weights

__all__ = [
    "ARCHITECTURES",
    "available_models",
    "build",
    "load",
    "load_checkpoint",
]

ARCHITECTURES: dict[str, Callable[..., nn.Module]] = {
    "dispnetc": DispNetC,
    "psmnet": PSMNet,
    "raft-stereo": build_raft_stereo,
    "raft-stereo-realtime": build_raft_stereo_realtime,
    "stereonet": StereoNet,
}

# Options that an official weights file's keys pin down, per architecture: state_dict (``module.``
# stripped) -> config entries, used unless the caller passes them (RAFT-Stereo's context norm).
_CONFIG_FROM_WEIGHTS: dict[str, Callable[[dict[str, torch.Tensor]], dict[str, Any]]] = {
    "raft-stereo": raft_stereo_config_from_state_dict,
    "raft-stereo-realtime": raft_stereo_config_from_state_dict,
}
# The architecture whose layout a weights file has, to name it when the file does not fit the one asked for.
_ARCHITECTURE_OF_WEIGHTS: dict[str, Callable[[dict[str, torch.Tensor]], str]] = {
    "raft-stereo": raft_stereo_variant_of,
    "raft-stereo-realtime": raft_stereo_variant_of,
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
    """A trained network in eval mode; ``weights_of(model)`` says what it is (see module doc).

    config: architecture keyword arguments for a bare state_dict file (case b), e.g.
    ``load("psmnet", checkpoint="pretrained_model_KITTI2015.tar", maxdisp=192)``; mipstereo
    checkpoints carry their own config, so ``config`` must be empty for them.
    """
    if checkpoint is not None:
        model, weights = _load_architecture_weights(str(name_or_path), Path(checkpoint), map_location, config)
    else:
        if config:
            raise ValueError(
                f"load({name_or_path!r}): architecture options {sorted(config)} apply only with "
                "checkpoint= a bare state_dict file"
            )
        model, weights = _load_named_or_path(name_or_path, map_location)
    remember_weights(model, weights)
    # Kept until every caller reads weights_of(model) / trained_priors(model).
    model.priors = weights.priors
    model.metadata = weights.metadata
    return model


def load_checkpoint(
    path: str | os.PathLike[str], map_location: str | torch.device = "cpu"
) -> tuple[nn.Module, dict[str, dict[str, Any]], dict[str, Any]]:
    """A mipstereo checkpoint -> (network in eval mode, priors, metadata).

    Raises FileNotFoundError for a missing file and :class:`CheckpointError` for a corrupt, unsafe
    or foreign file, or weights that do not fit the architecture (listing every missing and
    unexpected key and shape mismatch).
    """
    content = read_checkpoint(path, map_location)
    return _build_from_checkpoint(content, Path(path), map_location), content["priors"], content["metadata"]


def _build_from_checkpoint(content: dict[str, Any], path: Path, map_location: str | torch.device) -> nn.Module:
    try:
        model = build(content["model"], **content["config"])
    except (TypeError, ValueError) as error:
        raise CheckpointError(
            f"{path}: cannot rebuild model {content['model']!r} from its config {content['config']}: {error}"
        ) from error
    load_state_dict_checked(model, content["state_dict"], source=str(path))
    return model.to(map_location).eval()


def _weights(source: str, content: dict[str, Any], bundled: BundledWeights | None = None) -> ModelWeights:
    return ModelWeights(source=source, architecture=content["model"], config=dict(content["config"]),
                        priors=dict(content["priors"]), metadata=dict(content["metadata"]), bundled=bundled)


def _load_named_or_path(
    name_or_path: str | os.PathLike[str], map_location: str | torch.device
) -> tuple[nn.Module, ModelWeights]:
    name = str(name_or_path)
    if name in BUNDLED_WEIGHTS:
        entry = BUNDLED_WEIGHTS[name]
        content = read_checkpoint(entry.path, map_location)
        content["metadata"] = {"bundled": name, "description": entry.description, **content["metadata"]}
        return _build_from_checkpoint(content, entry.path, map_location), _weights(name, content, entry)
    if name in ARCHITECTURES:
        raise ValueError(
            f"model {name!r} needs weights: pass --checkpoint FILE (checkpoint= in Python), or build({name!r}) "
            f"for a randomly initialised network; bundled models: {_bundled_listing()}"
        )
    path = Path(name_or_path)
    if path.exists():
        content = read_checkpoint(path, map_location)
        return _build_from_checkpoint(content, path, map_location), _weights(str(path), content)
    if os.sep in name or "/" in name or path.suffix:
        raise FileNotFoundError(f"checkpoint not found: {path}")
    raise ValueError(
        f"unknown model {name!r}: not a bundled model ({_bundled_listing()}), not an architecture "
        f"({', '.join(sorted(ARCHITECTURES))}, which need --checkpoint) and not an existing file"
    )


def _load_architecture_weights(
    name: str, path: Path, map_location: str | torch.device, config: dict[str, Any]
) -> tuple[nn.Module, ModelWeights]:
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
        checked = read_checkpoint(path, map_location)
        if checked["model"] != name:
            raise CheckpointError(f"{path} holds a {checked['model']!r} model, not {name!r}")
        return _build_from_checkpoint(checked, path, map_location), _weights(str(path), checked)
    state_dict = _bare_state_dict(content, path)
    if name in _CONFIG_FROM_WEIGHTS:
        config = {**_CONFIG_FROM_WEIGHTS[name](state_dict), **config}
    model = build(name, **config)
    try:
        load_state_dict_checked(model, state_dict, source=str(path), allowed_missing=("num_batches_tracked",))
    except CheckpointError as error:
        found = _ARCHITECTURE_OF_WEIGHTS[name](state_dict) if name in _ARCHITECTURE_OF_WEIGHTS else name
        if found == name:
            raise
        raise CheckpointError(f"{error}; the file has the layout of {found!r}: load it with --model {found} "
                              f"(models.load({found!r}, checkpoint=...))") from None
    metadata: dict[str, Any] = {"source": str(path)}
    for key in ("epoch", "train_loss"):
        if isinstance(content, dict) and isinstance(content.get(key), int | float):
            metadata[key] = float(content[key]) if key == "train_loss" else int(content[key])
    weights = ModelWeights(source=str(path), architecture=name, config=dict(getattr(model, "config", config)),
                           priors={}, metadata=metadata)
    return model.to(map_location).eval(), weights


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
