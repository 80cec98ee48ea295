"""The causal fusion step that ships, per frame, against one elementwise pass over the same values.

For each level of the default model at a given input size (its fused levels' shapes are read from one
encoded frame), times :class:`mipstereo.fusion.engine.CausalStepper.step` per frame under each noise
model (the general path the default fusion runs live: ``robust``; per-pixel trust: ``pixel``;
``fixed`` takes the shared-gain :class:`mipstereo.gp.StreamingFilter` instead, timed beside it), and
``torch.add(a, b, out=c)`` over a tensor of the level's size: the memory-bandwidth floor. The issue's
target: the streaming update <= 3x the floor. Ratios are side by side in one run, interleaved.

    PYTHONPATH=src python benchmarks/stepper_update.py                 # 256x512, 1 thread
    PYTHONPATH=src python benchmarks/stepper_update.py --size 128x256 --threads 2
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
import torch

from mipstereo import gp, models
from mipstereo.fusion import SequenceEstimator, network_levels
from mipstereo.fusion.engine import CausalStepper, gap_transition
from mipstereo.sources import parse_size


def best_per_call(fn, calls: int, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - start) / calls)
    return best


def level_shapes(size: tuple[int, int]) -> dict[str, tuple[int, ...]]:
    model = models.load(models.DEFAULT_MODEL)
    est = SequenceEstimator(model, "none")
    h, w = size
    latent, skips, _ = est.encode_pairs(np.zeros((1, h, w, 3), np.uint8), np.zeros((1, h, w, 3), np.uint8))
    names = list(network_levels(model))
    return {name: tuple((latent if k == 0 else skips[name]).shape[1:]) for k, name in enumerate(names)}


def time_level(shape: tuple[int, ...], prior: gp.GPPrior, frames: int, repeats: int, gen: torch.Generator
               ) -> tuple[float, list[float]]:
    """(the elementwise floor, [fixed, robust, pixel] seconds per frame) for one level of ``shape``."""
    pool = [torch.randn(shape, generator=gen) for _ in range(4)]
    a, b, c = (torch.randn(shape, generator=gen) for _ in range(3))
    A, Q = gap_transition(prior, 0.1, torch.device("cpu"), torch.float32)
    floor = best_per_call(lambda: torch.add(a, b, out=c), frames, repeats)
    stream, out, clock = gp.StreamingFilter(prior.kernel, prior.noise_var), torch.empty(int(np.prod(shape))), [0]

    def shared() -> None:
        stream.update(pool[clock[0] % 4].reshape(-1), clock[0] * 0.1, out=out)
        clock[0] += 1

    seconds = [best_per_call(shared, frames, repeats)]
    for noise in ("robust", "pixel"):
        stepper = CausalStepper(prior, noise)

        def step(stepper: CausalStepper = stepper) -> None:
            stepper.step(pool[stepper._frames % 4], A, Q)

        with torch.no_grad():
            for _ in range(3):  # past frame 0 and the first references
                step()
            seconds.append(best_per_call(step, frames, repeats))
    return floor, seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", default="256x512")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--frames", type=int, default=30, help="steps per timing")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    prior = gp.GPPrior.from_dict({"kernel": "matern32", **gp.PUBLISHED_HYPERPARAMETERS})
    print(f"# stepper update — {platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__} "
          f"({args.threads} thread), load {os.getloadavg()[0]:.1f}; default model {models.DEFAULT_MODEL} "
          f"at {args.size}; best of {args.repeats} x {args.frames} steps")
    print("| level | shape | floor µs | fixed (StreamingFilter) × | robust × | pixel × |")
    print("|---|---|---:|---:|---:|---:|")
    gen = torch.Generator().manual_seed(0)
    for name, shape in level_shapes(parse_size(args.size)).items():
        floor, seconds = time_level(shape, prior, args.frames, args.repeats, gen)
        ratios = " | ".join(f"{t / floor:.1f}" for t in seconds)
        print(f"| {name} | {'x'.join(map(str, shape))} | {floor * 1e6:.0f} | {ratios} |")


if __name__ == "__main__":
    main()
