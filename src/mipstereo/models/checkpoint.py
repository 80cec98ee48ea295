"""The checkpoint format of mipstereo's own models: weights, architecture, GP hyperparameters, metadata.

This module only reads and writes the validated dict below; :mod:`mipstereo.models.registry`
builds networks from it (so neither imports the other's job).

A checkpoint is one file written by ``torch.save`` holding only tensors and plain Python types, so
that it loads with ``torch.load(..., weights_only=True)`` and no code inside a file ever runs::

    {
        "format": "mipstereo-checkpoint",
        "version": 1,
        "model": "dispnetc",                       # registry name, mipstereo.models.build(model, **config)
        "config": {"width": 0.25, ...},            # constructor keyword arguments
        "state_dict": {"conv1.0.weight": tensor, ...},
        "priors": {"gyro": {...}, ...},            # prior name -> GPPrior.to_dict() (plain floats)
        "metadata": {"epochs": 150, ...},          # free-form: training recipe, metrics, provenance
    }

Files are written atomically (temporary file in the same folder, fsync, ``os.replace``), so a
crash never leaves a half-written checkpoint under the final name.
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from mipstereo.atomic import atomic_torch_save

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "CheckpointError",
    "load_state_dict_checked",
    "read_checkpoint",
    "read_weights_file",
    "save_checkpoint",
]

CHECKPOINT_FORMAT = "mipstereo-checkpoint"
CHECKPOINT_VERSION = 1
_MAX_LISTED_KEYS = 20  # per category in a mismatch message; the rest is counted


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used: corrupt, unsafe, of another format, or not fitting the model."""


def save_checkpoint(
    path: str | os.PathLike[str],
    model: nn.Module,
    priors: Mapping[str, Mapping[str, Any]] | None = None,
    metadata: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``model`` (with its ``name`` and ``config``), GP ``priors`` and ``metadata`` to ``path``.

    priors: prior name -> plain dict (``GPPrior.to_dict()``); metadata: plain dict. Both may hold
    only str-keyed dicts, lists, tuples, str, int, float, bool and None. The weights are stored on
    the CPU. Returns the path written.
    """
    path = Path(path)
    name = getattr(model, "name", None)
    config = getattr(model, "config", None)
    if not isinstance(name, str) or not isinstance(config, dict):
        raise TypeError(
            f"save_checkpoint needs a model with .name (str) and .config (dict), got {type(model).__name__}"
        )
    _check_plain("config", config)
    priors = {str(k): dict(v) for k, v in (priors or {}).items()}
    _check_plain("priors", priors)
    metadata = dict(metadata or {})
    _check_plain("metadata", metadata)
    checkpoint = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "model": name,
        "config": config,
        "state_dict": {key: value.detach().cpu() for key, value in model.state_dict().items()},
        "priors": priors,
        "metadata": metadata,
    }
    atomic_torch_save(checkpoint, path)
    return path


def read_checkpoint(path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The validated content of a file written by :func:`save_checkpoint` (the dict in the module docstring).

    Only the entries' types are checked here; :func:`mipstereo.models.load` builds the network and
    checks that the weights fit it. Raises FileNotFoundError for a missing file and
    :class:`CheckpointError` for a corrupt, unsafe or foreign file.
    """
    path = Path(path)
    checkpoint = read_weights_file(path, map_location)
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        hint = ""
        if isinstance(checkpoint, dict) and "state_dict" in checkpoint:
            hint = ("; an official PSMNet file loads with --model psmnet --checkpoint FILE "
                    "(mipstereo.models.load('psmnet', checkpoint=FILE))")
        found = checkpoint.get("format") if isinstance(checkpoint, dict) else type(checkpoint).__name__
        raise CheckpointError(
            f"{path}: not a mipstereo checkpoint (format {found!r}, expected {CHECKPOINT_FORMAT!r}){hint}"
        )
    if checkpoint.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint version {checkpoint.get('version')!r} is not supported "
            f"(this mipstereo reads version {CHECKPOINT_VERSION})"
        )
    for key, kind in (
        ("model", str),
        ("config", dict),
        ("state_dict", dict),
        ("priors", dict),
        ("metadata", dict),
    ):
        if not isinstance(checkpoint.get(key), kind):
            raise CheckpointError(
                f"{path}: entry {key!r} must be a {kind.__name__}, got {type(checkpoint.get(key)).__name__}"
            )
    for name, values in checkpoint["priors"].items():
        if not isinstance(values, dict):
            raise CheckpointError(f"{path}: prior {name!r} must be a dict of hyperparameters, "
                                  f"got {type(values).__name__}")
    return checkpoint


def read_weights_file(path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> Any:
    """``torch.load(path, weights_only=True)`` with errors that name the file and say what is wrong."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if not path.is_file():
        raise CheckpointError(f"{path}: expected a checkpoint file, found a directory or special file")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as error:
        detail = _unpickling_detail(error)
        if "GLOBAL" not in detail:
            raise CheckpointError(f"{path}: truncated or corrupt checkpoint file ({detail})") from error
        # weights_only refuses every global but tensors and plain types: code in the file (a malicious
        # pickle), whole pickled Python objects, or a legacy pickle cut off in the middle of a name
        raise CheckpointError(
            f"{path}: refused to load: the file holds something other than tensors and plain Python "
            f"types, which could run code, or it is corrupt (torch.load weights_only=True: {detail})"
        ) from error
    except (RuntimeError, EOFError, OSError, ValueError, KeyError, IndexError) as error:
        detail = str(error).strip().splitlines()[0] if str(error).strip() else "no detail"
        raise CheckpointError(
            f"{path}: truncated or corrupt checkpoint file ({type(error).__name__}: {detail})"
        ) from error


def load_state_dict_checked(
    model: nn.Module,
    state_dict: Mapping[str, Tensor],
    source: str,
    allowed_missing: Iterable[str] = (),
) -> None:
    """Load ``state_dict`` into ``model`` strictly, or raise CheckpointError listing every problem.

    allowed_missing: key suffixes that may be absent (e.g. ``"num_batches_tracked"`` for files saved
    by PyTorch < 0.4.1); those buffers keep the model's values. ``source`` names the file in errors.
    """
    expected = model.state_dict()
    suffixes = tuple(allowed_missing)
    missing = [k for k in expected if k not in state_dict and not (suffixes and k.endswith(suffixes))]
    unexpected = [k for k in state_dict if k not in expected]
    mismatched = [
        f"{k}: file {_shape(state_dict[k])}, model {_shape(expected[k])}"
        for k in expected
        if k in state_dict
        and (not isinstance(state_dict[k], Tensor) or state_dict[k].shape != expected[k].shape)
    ]
    if missing or unexpected or mismatched:
        parts = [
            _listing(title, items)
            for title, items in (
                ("missing keys", missing),
                ("unexpected keys", unexpected),
                ("shape mismatches", mismatched),
            )
            if items
        ]
        model_name = getattr(model, "name", type(model).__name__)
        config = getattr(model, "config", {})
        raise CheckpointError(f"{source}: the weights do not fit {model_name} {config}: " + "; ".join(parts))
    model.load_state_dict(dict(state_dict), strict=False)


def _unpickling_detail(error: pickle.UnpicklingError) -> str:
    """The line of torch's weights_only message that names the refused global."""
    inner = error.__context__ if isinstance(error.__context__, pickle.UnpicklingError) else error
    lines = [line.strip() for line in str(inner).splitlines() if line.strip()]
    named = [line for line in lines if "GLOBAL" in line]
    return (named or lines or [type(error).__name__])[0]


def _listing(title: str, items: list[str]) -> str:
    shown = ", ".join(items[:_MAX_LISTED_KEYS])
    more = f", ... and {len(items) - _MAX_LISTED_KEYS} more" if len(items) > _MAX_LISTED_KEYS else ""
    return f"{len(items)} {title}: {shown}{more}"


def _shape(value: object) -> str:
    if isinstance(value, Tensor):
        return "x".join(str(s) for s in value.shape) or "scalar"
    return type(value).__name__


def _check_plain(where: str, value: object) -> None:
    """Raise TypeError unless ``value`` is built of str-keyed dicts, lists, tuples and scalars only."""
    if value is None or isinstance(value, bool | int | float | str):
        return
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str):
                raise TypeError(f"{where}: keys must be str, got {key!r}")
            _check_plain(f"{where}.{key}", item)
        return
    if isinstance(value, list | tuple):
        for index, item in enumerate(value):
            _check_plain(f"{where}[{index}]", item)
        return
    raise TypeError(
        f"{where} must hold only plain Python types (dict, list, str, int, float, bool, None), "
        f"got {type(value).__name__}"
    )
