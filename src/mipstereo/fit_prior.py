"""GP hyperparameters for a new camera from an unlabeled sequence (``mipstereo fit-prior``).

Encodes the sequence once with the network, then fits γ², ℓ, σ² of each named prior — for every
fused level (``levels``: the latent, all the network declares, or a list), each level its own — by
maximising the GP marginal likelihood of that level's codes (:func:`mipstereo.gp.fit_prior`; no
ground truth needed). The result is in the prior-dict form of :mod:`mipstereo.fusion.parameters`
(the latent's prior, plus ``levels``). The start point (``init``): ``auto`` takes the model's own
trained prior of that kind (and level) when it has one and otherwise scales the published values
to the level's codes
(:mod:`mipstereo.training.prior_init`); ``model``, ``latents`` and ``published`` force one.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from mipstereo import gp
from mipstereo.data.sequence import Sequence

__all__ = ["FITTABLE", "INITS", "FitPriorConfig", "PriorFit", "describe_prior", "fit_priors"]

FITTABLE = ("time", "gyro", "pose", "time*gyro")  # none has nothing to fit; pose-full is dense-only
INITS = ("auto", "model", "latents", "published")


@dataclass(frozen=True)
class FitPriorConfig:
    """What :func:`fit_priors` fits, and how."""

    priors: tuple[str, ...] = ("gyro",)  # kinds to fit, each of FITTABLE
    init: str = "auto"  # the model's trained prior when it has one, else scaled to the latents
    steps: int = 300  # Adam steps on the marginal likelihood; ~300 converge from either start
    lr: float = 0.05  # Adam step size on the raw (softplus) parameters
    max_dims: int = 8192  # fit on at most this many latent dimensions (a fixed random subset); all are scored
    batch_size: int = 4  # frames per network batch while encoding
    progress: bool = True  # tqdm bars
    levels: str | tuple[str, ...] = "latent"  # the fused levels to fit ("latent", "all" or names)

    def __post_init__(self) -> None:
        for kind in self.priors:
            if kind not in FITTABLE:
                raise ValueError(f"--prior {kind!r}: fit-prior fits {', '.join(FITTABLE)} (none has nothing to fit, "
                                 "pose-full is dense-only)")
        if self.init not in INITS:
            raise ValueError(f"--init {self.init!r}: expected one of {', '.join(INITS)}")
        if self.steps < 0 or self.lr <= 0 or self.max_dims < 1:
            raise ValueError("--steps must be >= 0, --lr > 0 and --max-dims >= 1")


@dataclass
class PriorFit:
    """What :func:`fit_priors` found: per prior kind, ``GPPrior.to_dict()`` forms and scores.

    log_marginal_likelihood: kind -> {"initial_per_value", "fitted_per_value"}, log p(Y) / Y.numel()
    over all latent dimensions (nats per value).
    """

    priors: dict[str, dict] = field(default_factory=dict)
    initial: dict[str, dict] = field(default_factory=dict)
    log_marginal_likelihood: dict[str, dict[str, float]] = field(default_factory=dict)
    latent_dims: int = 0
    fitted_dims: int = 0


def fit_priors(model: nn.Module, seq: Sequence, config: FitPriorConfig,
               model_priors: dict[str, dict] | None = None) -> PriorFit:
    """Fit each of ``config.priors`` to the codes of ``seq``'s fused levels under ``model``.

    model_priors: the model's trained hyperparameters (prior name -> dict), the ``auto``/``model`` start.
    Scores (log marginal likelihood per value) are the latent level's.
    """
    from mipstereo.fusion import PAPER_FUSION, FusionConfig, SequenceEstimator, prior_inputs

    if len(seq) < 2:
        raise ValueError(f"sequence {seq.name!r} has {len(seq)} frame(s); fitting a temporal prior needs at least 2")
    fusion = FusionConfig(config.levels, PAPER_FUSION.compensate, PAPER_FUSION.noise)  # the codes as encoded
    estimator = SequenceEstimator(model, "time", batch_size=config.batch_size, fusion=fusion)
    levels = _level_codes(estimator, seq, config.progress)
    fit = PriorFit(latent_dims=int(levels[estimator.levels[0]].shape[1]))
    for kind in config.priors:
        inputs = torch.as_tensor(prior_inputs(seq, kind), dtype=torch.float64)
        fitted, initial = {}, {}
        for k, (name, y) in enumerate(levels.items()):
            subset = _subset(y, config.max_dims)
            start = _start(config.init, kind, model_priors or {}, y, inputs, None if k == 0 else name)
            prior = gp.fit_prior(subset, inputs, start, steps=config.steps, lr=config.lr, progress=config.progress)
            fitted[name], initial[name] = prior.to_dict(), start.to_dict()
            if k == 0:
                fit.fitted_dims = int(subset.shape[1])
                with torch.no_grad():
                    before = float(gp.log_marginal_likelihood(y, inputs, start.kernel, start.noise_var)) / y.numel()
                    after = float(gp.log_marginal_likelihood(y, inputs, prior.kernel, prior.noise_var)) / y.numel()
                fit.log_marginal_likelihood[kind] = {"initial_per_value": before, "fitted_per_value": after}
        fit.priors[kind], fit.initial[kind] = _with_levels(fitted), _with_levels(initial)
    return fit


def _with_levels(per_level: dict[str, dict]) -> dict:
    """The latent's prior dict with the other levels' under ``levels`` (mipstereo.fusion.parameters)."""
    names = list(per_level)
    out = dict(per_level[names[0]])
    if len(names) > 1:
        out["levels"] = {name: per_level[name] for name in names[1:]}
    return out


def _subset(y: torch.Tensor, max_dims: int) -> torch.Tensor:
    """At most ``max_dims`` columns of y [N, D] (a fixed random subset)."""
    if y.shape[1] <= max_dims:
        return y
    columns = np.sort(np.random.default_rng(0).choice(y.shape[1], max_dims, replace=False))
    return y[:, torch.from_numpy(columns)]


def _level_codes(estimator, seq: Sequence, progress: bool) -> dict[str, torch.Tensor]:
    """The encoder's codes of every fused level, float64 [N, D_level]."""
    with torch.no_grad():
        encoded = estimator.encode(seq, progress=progress)
    try:
        observed = estimator._level_observations(encoded)
        return {name: y.reshape(len(seq), -1).to(torch.float64).clone() for name, y in observed.items()}
    finally:
        encoded.close()


def _start(init: str, kind: str, model_priors: dict[str, dict], y: torch.Tensor, inputs: torch.Tensor,
           level: str | None = None) -> gp.GPPrior:
    """The starting GPPrior of ``kind`` (of a skip ``level``, None for the latent) for ``init``."""
    from mipstereo.fusion import default_prior
    from mipstereo.training.config import Stage2Config
    from mipstereo.training.prior_init import prior_from_latents

    if init in ("auto", "model") and kind in model_priors:
        trained = model_priors[kind] if level is None else (model_priors[kind].get("levels") or {}).get(level)
        if trained is not None:
            return gp.GPPrior.from_dict(trained)
    if init == "model" and level is None:
        raise ValueError(f"--init model: the model has no trained {kind!r} prior (it has: "
                         f"{', '.join(model_priors) or 'none'}); use --init latents")
    if init == "published":
        return default_prior(kind)
    second_moment = float(y.pow(2).mean())
    return prior_from_latents(kind, second_moment, [inputs.numpy()], Stage2Config().lengthscale_spacings)


def describe_prior(d: dict) -> str:
    """One line of a ``GPPrior.to_dict()``: γ², ℓ (per factor) and σ²."""
    if d["kernel"] == "product":
        parts = [f"factor {i}: γ²={f['magnitude']:.4g} ℓ={f['lengthscale']:.4g}" for i, f in enumerate(d["factors"])]
        return ", ".join(parts) + f", σ²={d['noise_var']:.4g}"
    return f"γ²={d['magnitude']:.4g} ℓ={d['lengthscale']:.4g} σ²={d['noise_var']:.4g}"
