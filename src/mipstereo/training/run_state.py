"""Training run state, saved per step, rotated and verified on resume (model files: mipstereo.models.checkpoint).

Each step writes a model checkpoint and a training-state file.

Layout under ``RUNDIR/checkpoints/``::

    step-00000200.pt        models.save_checkpoint: network, priors (GPPrior.to_dict()), metadata {"step"}
    step-00000200.state.pt  optimiser, scheduler, RNG states, raw GP parameters, step, the log so far

Both are written atomically (temporary file in the same folder, fsync, ``os.replace``); the state
file is written first and the model file last, so a step whose model file exists is complete. After
a new pair is written the oldest pairs beyond ``keep`` (default 2: the last and the previous) are
deleted. On resume the newest pair is tried first; a pair that is corrupt or truncated, or whose two
files disagree, is refused with an error naming the file, renamed to ``*.corrupt`` (so it is kept
for inspection and never tried again) and the previous pair is used instead.
"""

from __future__ import annotations

import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torch import nn

from mipstereo.atomic import atomic_torch_save
from mipstereo.models import CheckpointError, load_checkpoint, save_checkpoint
from mipstereo.models.checkpoint import read_weights_file

__all__ = ["STATE_FORMAT", "TrainingCheckpoint", "list_checkpoints", "load_latest",
           "load_training_checkpoint", "write_checkpoint"]

STATE_FORMAT = "mipstereo-train-state"
STATE_VERSION = 1
_NAME = re.compile(r"^step-(\d{8})\.pt$")


@dataclass
class TrainingCheckpoint:
    """A verified checkpoint: the network, its priors as dicts, and the training state dict."""

    model_path: Path
    state_path: Path
    network: nn.Module
    priors: dict[str, dict]
    state: dict[str, Any]

    @property
    def step(self) -> int:
        return int(self.state["step"])


def _paths(folder: Path, step: int) -> tuple[Path, Path]:
    return folder / f"step-{step:08d}.pt", folder / f"step-{step:08d}.state.pt"


def list_checkpoints(folder: Path) -> list[int]:
    """Steps with a model file in ``folder``, newest first."""
    if not folder.is_dir():
        return []
    steps = [int(m.group(1)) for p in folder.iterdir() if (m := _NAME.match(p.name))]
    return sorted(steps, reverse=True)


def write_checkpoint(folder: Path, network: nn.Module, priors: dict[str, dict], metadata: dict[str, Any],
                     state: dict[str, Any], keep: int = 2) -> Path:
    """Write the pair for ``state["step"]`` (state first, model last) and delete pairs beyond ``keep``."""
    folder.mkdir(parents=True, exist_ok=True)
    step = int(state["step"])
    model_path, state_path = _paths(folder, step)
    atomic_torch_save({"format": STATE_FORMAT, "version": STATE_VERSION, **state}, state_path)
    save_checkpoint(model_path, network, priors=priors, metadata={**metadata, "step": step})
    for old in list_checkpoints(folder)[keep:]:
        for path in _paths(folder, old):
            path.unlink(missing_ok=True)
    return model_path


def load_training_checkpoint(folder: Path, step: int) -> TrainingCheckpoint:
    """Load and cross-check the pair of ``step``; raise CheckpointError naming the file otherwise."""
    model_path, state_path = _paths(folder, step)
    network, priors, metadata = load_checkpoint(model_path)
    if not state_path.exists():
        raise CheckpointError(f"{state_path}: training-state file missing (its model file {model_path.name} exists)")
    state = read_weights_file(state_path)
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(f"{state_path}: not a mipstereo training state (format {found!r})")
    if state.get("version") != STATE_VERSION:
        raise CheckpointError(f"{state_path}: training-state version {state.get('version')!r} is not supported "
                              f"(this mipstereo reads version {STATE_VERSION})")
    for key in ("step", "optimizer", "scheduler", "gp_state", "log", "rng"):
        if key not in state:
            raise CheckpointError(f"{state_path}: training state lacks {key!r}")
    if state["step"] != step or metadata.get("step") != step:
        raise CheckpointError(f"{model_path}: step mismatch: file name says {step}, model metadata "
                              f"{metadata.get('step')!r}, training state {state['step']!r}")
    return TrainingCheckpoint(model_path, state_path, network, priors, state)


def load_latest(folder: Path) -> TrainingCheckpoint:
    """The newest loadable pair in ``folder``; corrupt ones are renamed ``*.corrupt`` with a warning.

    Raises FileNotFoundError when there is no checkpoint and CheckpointError (listing every refused
    file and why) when none loads.
    """
    steps = list_checkpoints(folder)
    if not steps:
        raise FileNotFoundError(f"no checkpoint to resume from in {folder} (expected step-NNNNNNNN.pt files)")
    refused = []
    for step in steps:
        try:
            return load_training_checkpoint(folder, step)
        except CheckpointError as error:
            refused.append(str(error))
            renamed = []
            for path in _paths(folder, step):
                if path.exists():
                    os.replace(path, path.with_name(path.name + ".corrupt"))
                    renamed.append(f"{path} -> {path.name}.corrupt")
            message = (f"refused checkpoint of step {step}: {error}; renamed {' and '.join(renamed)} (kept for "
                       "inspection); trying the previous one")
            warnings.warn(message, RuntimeWarning, stacklevel=2)
    raise CheckpointError(f"no loadable checkpoint in {folder}: " + "; ".join(refused))
