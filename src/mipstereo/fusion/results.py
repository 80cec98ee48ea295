"""What the estimators return: :class:`FusionResult` for a sequence, :class:`StreamedFrame` per frame."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mipstereo.fusion.config import FusionConfig

__all__ = ["FusionResult", "StreamedFrame"]


@dataclass
class FusionResult:
    """What :meth:`SequenceEstimator.run` returns.

    Attributes:
        disparity: [N, H, W] px (float32; float64 for a float64 network), at the sequence's image size.
        variance: the latent level's posterior variance per frame [N] (mean over its pixels); 0
            without a prior. A frame whose variance stays high was trusted little.
        noise_var: the latent level's observation-noise variance used per frame [N]: constant for
            noise "fixed", inflated on frames the robust or learned model distrusts (a fault detector).
        seconds: per stage (keys ``encoder``, ``fusion``, ``decoder``), the summed time of its
            calls; with several network workers the calls overlap, so the sum exceeds the wall time.
        prior, mode, config: what produced it.
        level_variance, level_noise_var: the same per fused level.
        level_trust: for noise "pixel", per fused level its trust in the prior [N, h, w] at the level's
            resolution, in (0, 1]: low where a frame disagreed locally and was followed (offline and causal
            runs); :func:`mipstereo.fusion.trust.image_trust` gives one map per frame at the image's size.
        latents, fused_latents: the encoder's codes and what the decoder read, [N, D], when the
            estimator was made with ``keep_latents=True``.
    """

    disparity: np.ndarray
    variance: np.ndarray
    seconds: dict[str, float]
    prior: str
    mode: str
    noise_var: np.ndarray | None = None
    config: FusionConfig = field(default_factory=FusionConfig)
    level_variance: dict[str, np.ndarray] = field(default_factory=dict)
    level_noise_var: dict[str, np.ndarray] = field(default_factory=dict)
    level_trust: dict[str, np.ndarray] = field(default_factory=dict)
    latents: np.ndarray | None = None
    fused_latents: np.ndarray | None = None


@dataclass
class StreamedFrame:
    """One frame from :meth:`SequenceEstimator.iter_frames`."""

    index: int
    disparity: np.ndarray  # [H, W] px
    variance: float  # the latent level's posterior variance (0 without a prior)
    latent: np.ndarray | None  # [D] encoder output, when keep_latents
    fused_latent: np.ndarray | None  # [D] what the decoder read, when keep_latents
    noise_var: float = 0.0  # the latent level's noise variance used for this frame
    # per fused level its trust map [h, w] in (0, 1] for a per-pixel noise model (as FusionResult.level_trust)
    trust: dict[str, np.ndarray] = field(default_factory=dict)
