"""Fusion: where the vision side meets the GP (paper Sec. ``gp``, Fig. 1).

:mod:`.config` (``FusionConfig``, its one default, and the modes, noise models and compensations
as enums), :mod:`.priors` (prior kinds as objects), :mod:`.engine` (the one fusion engine: the
offline solve ``fuse_offline`` and the causal entry point ``CausalFusion`` beside it, which take
their implementation from one rule, ``level_path``; per-frame noise), :mod:`.kalman` (the general
path's Kalman and RTS steps on a level's state field), :mod:`.compensation` (warps for motion
compensation), :mod:`.parameters` (per-level priors and noise heads), :mod:`.pixel_head` (the learned per-pixel
trust head), :mod:`.trust` (trust maps at image size), :mod:`.warm_start` (iterative decoders started
from the previous frame), :mod:`.workers` (network threads), :mod:`.stages` (the network
stage runner's parts: levels, the frame store, skip trees, images to tensors), :mod:`.sequence`
(``SequenceEstimator``: encode once, fuse, decode), :mod:`.streaming` (``StreamingEstimator``: one
frame in, one out), :mod:`.results` (``FusionResult``, ``StreamedFrame``), :mod:`.ordered` (futures
completed in order). The model is in docs/fusion.md.
"""

from mipstereo.fusion.config import (
    COMPENSATIONS,
    DEFAULT_FUSION,
    MODES,
    NOISE_MODELS,
    PAPER_FUSION,
    Compensation,
    FusionConfig,
    Mode,
    Noise,
    WarmStart,
)
from mipstereo.fusion.engine import NoiseHead, fuse_offline
from mipstereo.fusion.parameters import FusionParameters
from mipstereo.fusion.priors import NO_PRIOR, PRIORS, PriorKind, default_prior, frame_rotations, get_prior, prior_inputs
from mipstereo.fusion.results import FusionResult, StreamedFrame
from mipstereo.fusion.sequence import SequenceEstimator
from mipstereo.fusion.stages import EncodedSequence, network_levels
from mipstereo.fusion.streaming import StreamingEstimator

__all__ = ["PRIORS", "NO_PRIOR", "MODES", "DEFAULT_FUSION", "PAPER_FUSION", "COMPENSATIONS", "NOISE_MODELS",
           "FusionConfig", "Mode", "Noise", "Compensation", "WarmStart", "FusionParameters",
           "NoiseHead", "PriorKind", "EncodedSequence", "FusionResult", "SequenceEstimator", "StreamedFrame",
           "StreamingEstimator", "default_prior", "get_prior", "prior_inputs", "frame_rotations",
           "fuse_offline", "network_levels"]
