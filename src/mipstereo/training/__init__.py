"""Training: per-frame (stage 1) and joint network + GP-prior training on mini-sequences (stage 2).

``train(config) -> Path`` runs a :class:`TrainConfig` (read one from TOML with :func:`load_config`)
and returns the final checkpoint. Modules: :mod:`.config` (typed dataclasses, TOML),
:mod:`.data` (the seeded sample stream and augmentations), :mod:`.losses` (multi-scale losses on
valid pixels), :mod:`.module` (network + fusion parameters + loss: what is trained),
:mod:`.run_state` (checkpoints: atomic, rotated, verified), :mod:`.distributed` (torchrun
processes, devices, threads), :mod:`.log` (log.csv, TensorBoard) and :mod:`.loop` (the schedule,
the initial hyperparameters, validation and the loop).
"""

from mipstereo.training.config import (
    TEST_SEEDS,
    TRAIN_SEED_START,
    VALIDATION_SEED_START,
    DataConfig,
    ModelConfig,
    Stage1Config,
    Stage2Config,
    TrainConfig,
    ValidationConfig,
    config_from_dict,
    dump_toml,
    load_config,
)
from mipstereo.training.log import LOG_COLUMNS
from mipstereo.training.loop import train
from mipstereo.training.module import TrainingModule

__all__ = [
    "LOG_COLUMNS",
    "TEST_SEEDS",
    "TRAIN_SEED_START",
    "VALIDATION_SEED_START",
    "DataConfig",
    "ModelConfig",
    "Stage1Config",
    "Stage2Config",
    "TrainConfig",
    "TrainingModule",
    "ValidationConfig",
    "config_from_dict",
    "dump_toml",
    "load_config",
    "train",
]
