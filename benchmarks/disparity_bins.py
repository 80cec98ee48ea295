"""Where in the disparity range a model errs: mean prediction and D1-all per ground-truth bin.

    PYTHONPATH=src python benchmarks/disparity_bins.py --models stereonet-flying-noise,dispnetc-small-flying-wise \
        --preset handheld --seeds 202 --size 128x256 --frames 8

Renders held-out synthetic sequences, runs each model with no prior, and pools the pixels with known
GT of every frame into the bins of ``--bins`` (px, GT in [lo, hi)). A network that snaps to its cost
candidates shows a mean prediction pinned near a candidate across neighbouring bins.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from checkout_rows import machine_line
from mipstereo import models
from mipstereo.commands.common import positive_int
from mipstereo.data import synthetic
from mipstereo.fusion import SequenceEstimator
from mipstereo.sources import parse_size


def predictions(model: torch.nn.Module, sequence) -> tuple[np.ndarray, np.ndarray]:
    """Disparity px of every frame and the GT, both [N, H, W] (the network alone, no prior)."""
    predicted = SequenceEstimator(model, "none").run(sequence).disparity
    return np.asarray(predicted), np.asarray(sequence.disparity, dtype=np.float32)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", default=models.DEFAULT_MODEL, help="comma-separated bundled names or files")
    parser.add_argument("--preset", default="handheld")
    parser.add_argument("--seeds", default="201,202", help="held-out test seeds (0-999)")
    parser.add_argument("--size", default="128x256")
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--bins", default="0,3,6,9,12,24,48,96,192", help="bin edges, px")
    parser.add_argument("--threads", type=positive_int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    edges = [float(e) for e in args.bins.split(",")]
    names = args.models.split(",")
    sequences = [synthetic.render(args.preset, args.frames, size=parse_size(args.size), seed=int(s))
                 for s in args.seeds.split(",")]
    print(machine_line(args.threads, f"{args.preset}, seeds {args.seeds}, {args.frames} frames at {args.size}; "
                                     "prior none; per GT bin: pixels, mean GT, and per model "
                                     "mean prediction px / D1-all %"))
    print("| GT px | pixels | mean GT | " + " | ".join(names) + " |\n|---|---:|---:|" + "---:|" * len(names))
    results = {name: [predictions(models.load(name), seq) for seq in sequences] for name in names}
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        cells, count, mean_gt = [], 0, float("nan")
        for name in names:
            pred = np.concatenate([p.ravel() for p, _ in results[name]])
            gt = np.concatenate([g.ravel() for _, g in results[name]])
            inside = np.isfinite(gt) & (gt >= lo) & (gt < hi)
            count, error = int(inside.sum()), np.abs(pred[inside] - gt[inside])
            if count == 0:
                break
            mean_gt = float(gt[inside].mean())
            d1 = 100 * np.mean((error > 3) & (error > 0.05 * gt[inside]))
            cells.append(f"{pred[inside].mean():.2f} / {d1:.1f}")
        if count:
            print(f"| {lo:g}-{hi:g} | {count} | {mean_gt:.2f} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
