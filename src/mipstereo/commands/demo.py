"""``mipstereo demo`` (interim): GP fusion of generated latent codes, until the stereo demo exists.

Samples a smooth latent trajectory from the time-kernel GP prior (eq. ``timekernel``), corrupts it with
the observation noise of eq. ``gp`` (what the encoder's output is modelled as), fuses it with the Kalman
filter and the RTS smoother, and prints each estimate's error against the clean latent next to the error
the posterior itself predicts, and the fusion time per frame.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

from mipstereo.gp import PUBLISHED_HYPERPARAMETERS, Matern32, posterior

HEADER = (
    "mipstereo demo (interim): a GP-fusion example on GENERATED latent codes.\n"
    "The full stereo demo (networks on a rendered sequence) is not built yet; this runs the temporal GP it\n"
    "will use (eq. gp, time kernel) on latents sampled from that prior, so the true latent is known."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=200, help="sequence length N (default 200)")
    parser.add_argument("--dims", type=int, default=64, help="latent dimensions D (default 64)")
    parser.add_argument("--rate-hz", type=float, default=10.0, help="mean frame rate (default 10, as KITTI)")
    parser.add_argument("--seed", type=int, default=0)


def _check(args: argparse.Namespace) -> None:
    if args.frames < 2:
        raise ValueError(f"--frames must be at least 2, got {args.frames}")
    if args.dims < 1:
        raise ValueError(f"--dims must be at least 1, got {args.dims}")
    if not (math.isfinite(args.rate_hz) and args.rate_hz > 0):
        raise ValueError(f"--rate-hz must be a positive number, got {args.rate_hz}")


def generate(
    frames: int, dims: int, rate_hz: float, seed: int
) -> tuple[np.ndarray, torch.Tensor, torch.Tensor]:
    """Frame times [N] (s, jittered), clean latents z [N, D] ~ GP prior, noisy codes y = z + ε [N, D]."""
    rng = np.random.default_rng(seed)
    times = np.cumsum(rng.uniform(0.5, 1.5, frames) / rate_hz)
    kernel = Matern32(PUBLISHED_HYPERPARAMETERS["magnitude"], PUBLISHED_HYPERPARAMETERS["lengthscale"])
    with torch.no_grad():
        cov = kernel.covariance(torch.tensor(np.abs(times[:, None] - times[None, :])))
    chol = torch.linalg.cholesky(cov + 1e-9 * torch.eye(frames, dtype=cov.dtype))
    clean = chol @ torch.tensor(rng.standard_normal((frames, dims)))
    noise = math.sqrt(PUBLISHED_HYPERPARAMETERS["noise_var"]) * torch.tensor(
        rng.standard_normal((frames, dims))
    )
    return times, clean, clean + noise


def run(args: argparse.Namespace) -> int:
    _check(args)
    hp = PUBLISHED_HYPERPARAMETERS
    times, clean, codes = generate(args.frames, args.dims, args.rate_hz, args.seed)
    kernel = Matern32(hp["magnitude"], hp["lengthscale"])
    print(HEADER)
    print()
    print(
        f"{args.frames} frames at ~{args.rate_hz:g} Hz, {args.dims} latent dims, float64; prior "
        f"γ²={hp['magnitude']}, ℓ={hp['lengthscale']} s, noise σ²={hp['noise_var']} (public code's values)"
    )
    print()
    rows = [("none (noisy codes y)", codes, hp["noise_var"], None)]
    with torch.no_grad():
        for label, method in (("filter (causal)", "filter"), ("smoother (whole sequence)", "smoother")):
            posterior(codes[:2], times[:2], kernel, hp["noise_var"], method=method)  # warm-up
            start = time.perf_counter()
            mean, var = posterior(codes, times, kernel, hp["noise_var"], method=method)
            per_frame = (time.perf_counter() - start) / args.frames
            rows.append((label, mean, float(var.mean()), per_frame))
    print(f"| {'estimate':<26} | RMSE to clean latent | RMSE the GP predicts | fusion time per frame |")
    print(f"|{'-' * 28}|{'-' * 22}:|{'-' * 22}:|{'-' * 23}:|")
    for label, estimate, predicted_var, per_frame in rows:
        rmse = float(torch.sqrt(((estimate - clean) ** 2).mean()))
        timing = "—" if per_frame is None else f"{per_frame * 1e6:.0f} µs"
        print(f"| {label:<26} | {rmse:>20.3f} | {math.sqrt(predicted_var):>20.3f} | {timing:>21} |")
    print()
    print("'RMSE the GP predicts' is the root mean posterior variance: the filter and smoother should match")
    print("the measured error when the prior is right. Run `mipstereo --help` for what else exists.")
    return 0
