"""Building networks by name and loading weights: ours, bundled ones, and official PSMNet / RAFT-Stereo files.

Each network module registers itself with :func:`register_model` (torchvision-style): its name, its
config dataclass (an :class:`ArchitectureOptions`: the ``[model]`` options of ``mipstereo train``, each
default explained) and what training and loading need to know (the stage-1 loss, what an official
weights file's keys say). :data:`ARCHITECTURES` and everything below are derived from those
registrations, so a new network touches its own module (and its import in ``models/__init__.py``).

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

import dataclasses
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import torch
from torch import nn

from mipstereo.models.checkpoint import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    load_state_dict_checked,
    read_checkpoint,
    read_weights_file,
)
from mipstereo.models.weights import BUNDLED_WEIGHTS, BundledWeights, ModelWeights, remember_weights

__all__ = [
    "ARCHITECTURES",
    "ArchitectureOptions",
    "ModelEntry",
    "available_models",
    "build",
    "load",
    "load_checkpoint",
    "model_entry",
    "register_model",
    "trainable_architectures",
]


@dataclass
class ArchitectureOptions:
    """Base of a network's config dataclass: its ``[model]`` options in ``mipstereo train``.

    A subclass is a ``@dataclass`` whose fields are the options a training config may set (plain TOML
    types: bool, int, float, str, lists and tables of them), each with a one-line comment saying why its
    default is what it is. By default every field is a keyword argument of the network's builder.
    """

    def check(self) -> None:
        """Raise ValueError ``"<field> <what is wrong>"`` for a value the network cannot take (default: none)."""

    def resolved(self) -> ArchitectureOptions:
        """These options with every default that stands for another value made explicit (e.g. width 0 =
        the architecture's training width): two runs whose resolved options are equal train the same
        network, which is what resuming checks."""
        return self

    def build_kwargs(self) -> dict[str, Any]:
        """The builder's keyword arguments: every field of :meth:`resolved`."""
        return dataclasses.asdict(self.resolved())


@dataclass(frozen=True)
class ModelEntry:
    """What one registered network tells the rest of mipstereo (see :func:`register_model`)."""

    name: str  # the registry name: build(name), a checkpoint's "model", [model] name
    builder: Callable[..., nn.Module]  # builder(**config) -> a randomly initialised network
    options: type[ArchitectureOptions] | None  # its [model] options in training; None: inference only
    loss: str  # stage 1's per-output loss when [stage1] loss = "auto": "l1" or "smooth_l1"
    # an official weights file's state_dict -> the options its keys pin down (None: the file says nothing)
    config_from_weights: Callable[[dict[str, torch.Tensor]], dict[str, Any]] | None
    # an official weights file's state_dict -> the registry name whose layout it has (to say which to use)
    variant_of_weights: Callable[[dict[str, torch.Tensor]], str] | None

    @property
    def trainable(self) -> bool:
        """Whether ``mipstereo train`` builds it (it registered its options)."""
        return self.options is not None


_REGISTRY: dict[str, ModelEntry] = {}
# name -> builder of every registered network, derived from the registrations (torchvision's BUILTIN_MODELS)
ARCHITECTURES: dict[str, Callable[..., nn.Module]] = {}

_Builder = TypeVar("_Builder", bound=Callable[..., nn.Module])


def register_model(
    name: str,
    *,
    options: type[ArchitectureOptions] | None = None,
    loss: str = "l1",
    config_from_weights: Callable[[dict[str, torch.Tensor]], dict[str, Any]] | None = None,
    variant_of_weights: Callable[[dict[str, torch.Tensor]], str] | None = None,
) -> Callable[[_Builder], _Builder]:
    """Decorator that registers a network class or builder function under ``name`` (torchvision-style).

    options: its config dataclass (a subclass of :class:`ArchitectureOptions`); with it ``mipstereo
    train`` accepts ``[model] name = name`` and reads the table's other keys into it. loss: stage 1's
    loss kind for ``loss = "auto"``. config_from_weights / variant_of_weights: see :class:`ModelEntry`.
    The decorated object is returned unchanged; a name registered twice is an error::

        @register_model("mynet", options=MyNetOptions)
        class MyNet(nn.Module):
            name, size_multiple = "mynet", 8
            ...
    """
    if loss not in ("l1", "smooth_l1"):
        raise ValueError(f"register_model({name!r}): loss must be 'l1' or 'smooth_l1', got {loss!r}")
    if options is not None and not (dataclasses.is_dataclass(options) and issubclass(options, ArchitectureOptions)):
        raise TypeError(f"register_model({name!r}): options must be an ArchitectureOptions dataclass, got {options!r}")

    def register(builder: _Builder) -> _Builder:
        if name in _REGISTRY:
            raise ValueError(f"register_model: {name!r} is already registered (by {_REGISTRY[name].builder!r})")
        _REGISTRY[name] = ModelEntry(name, builder, options, loss, config_from_weights, variant_of_weights)
        ARCHITECTURES[name] = builder
        return builder

    return register


def model_entry(name: str) -> ModelEntry:
    """The registration of architecture ``name``; ValueError listing the registered ones if none."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown architecture {name!r}; available: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name]


def trainable_architectures() -> tuple[str, ...]:
    """Names ``mipstereo train`` builds (those registered with options), sorted."""
    return tuple(sorted(name for name, entry in _REGISTRY.items() if entry.trainable))


_OFFICIAL_PREFIX = "module."  # nn.DataParallel's wrapper name in the official checkpoints


def build(name: str, **config: Any) -> nn.Module:
    """A randomly initialised network: ``build("dispnetc", width=0.25)``, ``build("psmnet", maxdisp=192)``."""
    return model_entry(name).builder(**config)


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
    entry = model_entry(name)
    if entry.config_from_weights is not None:
        config = {**entry.config_from_weights(state_dict), **config}
    model = build(name, **config)
    try:
        load_state_dict_checked(model, state_dict, source=str(path), allowed_missing=("num_batches_tracked",))
    except CheckpointError as error:
        found = entry.variant_of_weights(state_dict) if entry.variant_of_weights is not None else name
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
