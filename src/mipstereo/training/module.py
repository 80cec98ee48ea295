"""The module that stage 1 and stage 2 train (and DDP wraps): the network, the fusion parameters of
every trained prior kind, and the loss."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from mipstereo.fusion import Compensation, FusionConfig, FusionParameters, Mode, fuse_offline, get_prior, network_levels
from mipstereo.fusion.compensation import level_warps
from mipstereo.models.protocol import loss_max_disparity_of, multiscale_weights_of
from mipstereo.training.losses import multiscale_loss

__all__ = ["TrainingModule"]


class TrainingModule(nn.Module):
    """Network + the fusion parameters of each trained prior kind; ``forward`` returns the mean loss.

    Everything that needs a gradient is inside, so one DDP wrapper averages all gradients. Stage 2
    fuses the levels of ``fusion`` with the one engine (:func:`mipstereo.fusion.fuse_offline`,
    smoother: exact and differentiable), per mini-sequence.
    """

    def __init__(self, network: nn.Module, priors: dict[str, FusionParameters], loss_kind: str,
                 fusion: FusionConfig | None = None):
        super().__init__()
        self.network = network
        self.priors = nn.ModuleDict(priors)
        self.loss_kind = loss_kind
        self.fusion = fusion or FusionConfig()
        self.strides = network_levels(network)
        self.levels = self.fusion.level_names(list(self.strides))
        self.max_disparity = loss_max_disparity_of(network)

    @property
    def weights(self) -> tuple[float, ...] | None:
        """The network's multiscale loss weights in its current mode (None: equal weights)."""
        weights = getattr(self.network, "multiscale_weights", None)
        return None if weights is None else tuple(float(w) for w in weights)

    def prior_dicts(self) -> dict[str, dict]:
        """Every trained prior kind's fusion parameters as plain dicts, as a checkpoint stores them."""
        return {kind: p.to_dict() for kind, p in self.priors.items()}

    def forward(self, left: Tensor, right: Tensor, disparity: Tensor, inputs: list[np.ndarray] | None,
                prior: str, rotations: list | None = None, intrinsics: list | None = None) -> Tensor:
        """left, right [b, F, 3, h, w]; disparity [b, F, h, w] px; inputs: per-sample kernel inputs
        ([F] or [F, 2]) of ``prior`` (None for "none"); rotations, intrinsics: per sample, for
        motion compensation. Returns the mean over samples of the mean over frames of the multi-scale
        loss (0-dim)."""
        b, frames = left.shape[:2]
        latent, skips = self.network.encode(left.flatten(0, 1), right.flatten(0, 1))
        if get_prior(prior).fuses:
            latent, skips = self._fuse(latent, skips, inputs, self.priors[prior], b, frames, rotations, intrinsics)
        outputs = self.network.decode(latent, skips, multiscale=True)
        weights = multiscale_weights_of(self.network, len(outputs))  # per call: they may depend on the mode
        per_frame = multiscale_loss(outputs, disparity.flatten(0, 1), weights, self.loss_kind, self.max_disparity)
        return per_frame.view(b, frames).mean(dim=1).mean()

    def _fuse(self, latent: Tensor, skips: dict, inputs: list[np.ndarray], params: FusionParameters, b: int,
              frames: int, rotations: list | None, intrinsics: list | None) -> tuple[Tensor, dict]:
        """Each mini-sequence's levels [F, ...] -> their GP posterior mean (eq. gp-regression, smoother)."""
        observed = {name: (latent if k == 0 else skips[name]) for k, name in enumerate(self.levels)}
        fused: dict[str, list[Tensor]] = {name: [] for name in self.levels}
        priors = {name: params.priors[name] for name in self.levels}
        heads = {name: params.heads[name] for name in self.levels if name in params.heads}
        for i in range(b):
            levels = {name: y.view(b, frames, *y.shape[1:])[i] for name, y in observed.items()}
            warps = None
            if self.fusion.compensate is Compensation.ROTATION:
                if not rotations or rotations[i] is None or intrinsics[i] is None:
                    raise ValueError("stage2.compensate = 'rotation' needs training sequences with a gyro or "
                                     "poses and calibration")
                warps = {name: level_warps(rotations[i], intrinsics[i], self.strides[name], *y.shape[-2:],
                                           y.device, y.dtype) for name, y in levels.items()}
            x = torch.as_tensor(np.asarray(inputs[i]), dtype=torch.float64, device=latent.device)
            posterior = fuse_offline(levels, x, priors, Mode.SMOOTHER, noise=self.fusion.noise, heads=heads,
                                     warps=warps)
            for name in self.levels:
                fused[name].append(posterior[name].mean.to(observed[name].dtype))
        out = {name: torch.stack(fused[name]).reshape(observed[name].shape) for name in self.levels}
        if len(self.levels) > 1:
            skips = {**skips, **{name: out[name] for name in self.levels[1:]}}
        return out[self.levels[0]], skips
