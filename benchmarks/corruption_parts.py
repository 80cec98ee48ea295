"""Which part of a stress-suite condition hurts a model: its corruptions applied one at a time.

    PYTHONPATH=src OMP_NUM_THREADS=1 python benchmarks/corruption_parts.py \
        --models stereonet-flying-noise,dispnetc-small-flying-wise

The suite's ``low-light`` condition (:mod:`mipstereo.bench`) multiplies the presets' sensor noise by 4
(read-noise std x4, shot-noise variance x16) and their exposure time by 4 (motion blur). Each
sequence (held-out test seeds) is rendered with the presets' own corruptions, with only the noise,
with only the exposure, and with both; the table gives each model's D1-all % with no prior, the mean
over every frame.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from checkout_rows import machine_line
from mipstereo import metrics, models
from mipstereo.commands.common import positive_int
from mipstereo.data import synthetic
from mipstereo.fusion import SequenceEstimator
from mipstereo.sources import parse_size

PARTS = ("the presets' own", "noise x4 only", "exposure x4 only", "both (low-light)")


def corruptions(preset: str, part: str) -> dict[str, float]:
    """The corruption overrides of one part of ``low-light`` for ``preset``."""
    c = synthetic.PRESETS[preset].corruptions
    noise = {"read_noise": 4 * c.read_noise, "shot_noise": 16 * c.shot_noise}  # std x4
    exposure = {"exposure_s": 4 * c.exposure_s}
    return {PARTS[0]: {}, PARTS[1]: noise, PARTS[2]: exposure, PARTS[3]: {**noise, **exposure}}[part]


def d1_of(model: torch.nn.Module, sequence) -> list[float]:
    """D1-all % of each frame of ``sequence``, the network alone (no prior)."""
    predicted = SequenceEstimator(model, "none").run(sequence).disparity
    return [float(metrics.d1_all(p, np.asarray(g))) for p, g in zip(predicted, sequence.disparity, strict=True)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", default=models.DEFAULT_MODEL, help="comma-separated bundled names or files")
    parser.add_argument("--presets", default="handheld,driving")
    parser.add_argument("--seeds", default="101,102", help="held-out test seeds (0-999)")
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--size", default="128x256")
    parser.add_argument("--threads", type=positive_int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    names = args.models.split(",")
    networks = {name: models.load(name) for name in names}
    size, seeds = parse_size(args.size), [int(s) for s in args.seeds.split(",")]
    print(machine_line(args.threads, f"presets {args.presets}, seeds {args.seeds}, {args.frames} frames at "
                                     f"{args.size}; prior none; D1-all %, mean over the frames"))
    print("| corruption | " + " | ".join(names) + " |\n|---|" + "---:|" * len(names))
    for part in PARTS:
        scores: dict[str, list[float]] = {name: [] for name in names}
        for preset in args.presets.split(","):
            for seed in seeds:
                sequence = synthetic.render(preset, args.frames, size=size, seed=seed,
                                            corruptions=corruptions(preset, part))
                for name, network in networks.items():
                    scores[name] += d1_of(network, sequence)
        print(f"| {part} | " + " | ".join(f"{np.mean(scores[n]):.2f}" for n in names) + " |", flush=True)


if __name__ == "__main__":
    main()
