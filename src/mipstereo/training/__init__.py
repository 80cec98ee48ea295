"""Training: per-frame (stage 1) and joint network + GP-prior training on mini-sequences (stage 2).

``train(config) -> Path`` runs a :class:`TrainConfig` (read one from TOML with :func:`load_config`)
and returns the final checkpoint. Modules: :mod:`.config` (typed dataclasses, TOML),
:mod:`.data` (the seeded sample stream and augmentations), :mod:`.losses` (multi-scale losses on
valid pixels), :mod:`.checkpoints` (atomic, rotated, verified) and :mod:`.loop` (the loop, DDP).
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
from mipstereo.training.loop import LOG_COLUMNS, TrainingModule, train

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
