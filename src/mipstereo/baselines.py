"""What a user would try instead of a prior in the latents: smoothing the network's *output*, or SGBM.

- :func:`output_gp`: a Matérn-3/2 GP over the output disparity maps (one GP per pixel, hyperparameters
  shared by all pixels and fitted by marginal likelihood to the maps, which are standardised by one
  global mean and standard deviation). Offline (``causal=False``) it fits on, and smooths with, the
  whole sequence. Causal (``causal=True``) it only uses the past: the hyperparameters and the
  standardisation are refitted at frames 4, 8, 16, 32, ... on the frames before, and each frame's
  output is the Kalman filter's mean at that frame under the latest fit; the first 4 frames, with
  nothing to fit on, are the network's maps unchanged.
- :func:`output_ema`: an exponential moving average of the maps.
- :func:`sgbm`: OpenCV's semi-global block matching per frame.

The GP is the fusion engine's (:func:`mipstereo.fusion.fuse_offline`, fitted with
:func:`mipstereo.gp.fit_prior`): there is one GP and one fusion path in the code base.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from mipstereo import gp
from mipstereo.fusion.engine import fuse_offline

__all__ = ["OutputGP", "fit_output_gp", "apply_output_gp", "output_gp", "output_ema", "sgbm",
           "FIRST_CAUSAL_FIT", "SGBM_BLOCK_SIZE"]

FIRST_CAUSAL_FIT = 4  # frames seen before the causal output GP first fits: fewer say nothing about ℓ
FIT_PIXELS = 1024  # the hyperparameters are shared by all pixels: a sub-sample of 1024 fixes them well
FIT_STEPS = 40  # Adam steps from a sensible start; the marginal likelihood is flat near its optimum
SGBM_BLOCK_SIZE = 5


@dataclass(frozen=True)
class OutputGP:
    """A fitted output GP: the standardisation (mean_px, std_px) and the kernel + noise in its units."""

    mean_px: float
    std_px: float
    prior: gp.GPPrior


def fit_output_gp(disparity: np.ndarray, inputs: np.ndarray) -> OutputGP:
    """Fit an :class:`OutputGP` to maps [N, H, W] px at kernel inputs [N] (s or gyro distance)."""
    y = torch.as_tensor(np.asarray(disparity, np.float64).reshape(len(disparity), -1))
    x = torch.as_tensor(np.asarray(inputs, np.float64))
    mu, sd = float(y.mean()), max(float(y.std()), 1e-6) if y.numel() > 1 else 1.0
    z = (y - mu) / sd
    spacing = float(x[-1] - x[0]) / max(len(x) - 1, 1)
    init = gp.GPPrior.from_dict({"kernel": "matern32", "magnitude": 1.0,
                                 "lengthscale": max(3 * spacing, 1e-3), "noise_var": 0.1})
    fitted = gp.fit_prior(z[:, :: max(1, z.shape[1] // FIT_PIXELS)], x, init, steps=FIT_STEPS, lr=0.1)
    return OutputGP(mu, sd, fitted)


def apply_output_gp(disparity: np.ndarray, inputs: np.ndarray, fitted: OutputGP, causal: bool) -> np.ndarray:
    """GP posterior mean of maps [N, H, W] px under ``fitted``: smoother (all frames) or filter (past)."""
    y = torch.as_tensor(np.asarray(disparity, np.float64).reshape(len(disparity), -1))
    x = torch.as_tensor(np.asarray(inputs, np.float64))
    z = (y - fitted.mean_px) / fitted.std_px
    with torch.no_grad():  # the output maps as one more "level" of the one fusion engine
        mean = fuse_offline({"output": z}, x, {"output": fitted.prior.double()},
                            "filter" if causal else "smoother")["output"].mean
    return (mean * fitted.std_px + fitted.mean_px).reshape(disparity.shape).numpy().astype(np.float32)


def causal_fit_frames(n: int) -> list[int]:
    """Frames at which the causal output GP refits on the frames before: 4, 8, 16, ... below n."""
    frames, k = [], FIRST_CAUSAL_FIT
    while k < n:
        frames.append(k)
        k *= 2
    return frames


def output_gp(disparity: np.ndarray, inputs: np.ndarray, causal: bool) -> np.ndarray:
    """The output-GP baseline on maps [N, H, W] px at kernel inputs [N]; see the module docstring."""
    disparity = np.asarray(disparity)
    if not causal:
        return apply_output_gp(disparity, inputs, fit_output_gp(disparity, inputs), causal=False)
    out = disparity.astype(np.float32, copy=True)
    starts = causal_fit_frames(len(disparity))
    for start, stop in zip(starts, [*starts[1:], len(disparity)][: len(starts)], strict=True):
        fitted = fit_output_gp(disparity[:start], inputs[:start])  # only frames before `start`
        # The filter's mean at frame t uses frames <= t only, so running it to `stop` is causal.
        out[start:stop] = apply_output_gp(disparity[:stop], inputs[:stop], fitted, causal=True)[start:stop]
    return out


def output_ema(disparity: np.ndarray, alpha: float) -> np.ndarray:
    """e_0 = d_0, e_t = alpha d_t + (1 - alpha) e_{t-1} over maps [N, H, W] px (alpha in (0, 1])."""
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"output-ema weight alpha must be in (0, 1], got {alpha!r}")
    disparity = np.asarray(disparity)
    out = np.empty_like(disparity)
    out[0] = disparity[0]
    for i in range(1, len(disparity)):
        out[i] = alpha * disparity[i] + (1 - alpha) * out[i - 1]
    return out


def sgbm_matcher(width: int, max_disparity: int = 128):
    """OpenCV's SGBM with the settings of its stereo sample (3-way, P1 = 8·3·5², P2 = 32·3·5²)."""
    import cv2

    # OpenCV needs a multiple of 16 that leaves some of the image to match.
    num = max(16, min(int(math.ceil(max_disparity / 16) * 16), (width // 2) // 16 * 16))
    if width <= num:
        raise ValueError(f"sgbm needs images wider than {num} px (its smallest disparity range), got {width} px")
    area = SGBM_BLOCK_SIZE**2
    return cv2.StereoSGBM_create(minDisparity=0, numDisparities=num, blockSize=SGBM_BLOCK_SIZE, P1=8 * 3 * area,
                                 P2=32 * 3 * area, uniquenessRatio=10, speckleWindowSize=100,
                                 speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)


def sgbm(left: np.ndarray, right: np.ndarray, max_disparity: int = 128) -> np.ndarray:
    """SGBM disparity [N, H, W] px of uint8 pairs [N, H, W, 3]; failed matches are 0 (count as errors)."""
    n, h, w = len(left), *np.asarray(left[0]).shape[:2]
    matcher = sgbm_matcher(w, max_disparity)
    out = np.empty((n, h, w), dtype=np.float32)
    for i in range(n):
        d = matcher.compute(np.asarray(left[i]), np.asarray(right[i])).astype(np.float32) / 16.0
        out[i] = np.where(d > 0, d, 0.0)
    return out
