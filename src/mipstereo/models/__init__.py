"""Stereo networks with an encoder--decoder split, ready for latent-space fusion.

DispNetC, PSMNet, a StereoNet-style cost-volume network, and RAFT-Stereo (standard and realtime,
loading the official checkpoints).

``build(name, **config)`` makes a randomly initialised network, ``load(name_or_path,
checkpoint=None)`` a trained one (:data:`DEFAULT_MODEL` is the bundled one every command uses;
``weights_of(model)`` / ``trained_priors(model)`` say what a loaded one is and its GP
priors); every network follows the protocol of
:mod:`mipstereo.models.protocol` (RGB in [0, 1] [B, 3, H, W] -> disparity in px [B, H, W], plus
``encode``/``decode``). This package does not import :mod:`mipstereo.gp`: priors travel as plain
dicts.
"""

from mipstereo.models.blocks import disparity_regression
from mipstereo.models.checkpoint import CheckpointError, read_checkpoint, save_checkpoint
from mipstereo.models.dispnetc import DISPNETC_MULTISCALE_WEIGHTS, DispNetC, correlation1d
from mipstereo.models.protocol import (
    FusableStereoNetwork,
    check_fusable,
    check_stereo_pair,
    crop_padding,
    pad_to_multiple,
)
from mipstereo.models.psmnet import PSMNET_MULTISCALE_WEIGHTS, PSMNet, concat_cost_volume
from mipstereo.models.raft_stereo import RAFTStereo
from mipstereo.models.registry import (
    ARCHITECTURES,
    ArchitectureOptions,
    ModelEntry,
    available_models,
    build,
    load,
    load_checkpoint,
    model_entry,
    register_model,
    trainable_architectures,
)
from mipstereo.models.stereonet import (
    STEREONET_MULTISCALE_WEIGHTS,
    DisparityConv,
    StereoNet,
    fine_cost_volume,
    group_cosine_cost_volume,
    soft_argmin,
)
from mipstereo.models.weights import (
    BUNDLED_WEIGHTS,
    DEFAULT_MODEL,
    BundledWeights,
    ModelWeights,
    input_size_warning,
    trained_priors,
    weights_of,
)

__all__ = [
    "ARCHITECTURES",
    "BUNDLED_WEIGHTS",
    "DEFAULT_MODEL",
    "DISPNETC_MULTISCALE_WEIGHTS",
    "PSMNET_MULTISCALE_WEIGHTS",
    "STEREONET_MULTISCALE_WEIGHTS",
    "ArchitectureOptions",
    "BundledWeights",
    "CheckpointError",
    "ModelEntry",
    "ModelWeights",
    "DispNetC",
    "DisparityConv",
    "FusableStereoNetwork",
    "PSMNet",
    "RAFTStereo",
    "StereoNet",
    "available_models",
    "build",
    "check_fusable",
    "check_stereo_pair",
    "concat_cost_volume",
    "correlation1d",
    "crop_padding",
    "disparity_regression",
    "fine_cost_volume",
    "group_cosine_cost_volume",
    "input_size_warning",
    "load",
    "load_checkpoint",
    "model_entry",
    "pad_to_multiple",
    "read_checkpoint",
    "register_model",
    "save_checkpoint",
    "soft_argmin",
    "trainable_architectures",
    "trained_priors",
    "weights_of",
]
