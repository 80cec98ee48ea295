"""How a model's accuracy depends on the input size: D1-all and EPE (no prior) on held-out synthetic
sequences rendered at several sizes, side by side for several models.

    python benchmarks/input_sizes.py --models stereonet-flying-noise,dispnetc-small-flying-wise \
        --sizes 64x128,128x256,256x512 --presets handheld,driving,flying --frames 8
"""

from __future__ import annotations

import argparse
import platform

import numpy as np
import torch

from mipstereo import metrics, models
from mipstereo.data import synthetic
from mipstereo.fusion import SequenceEstimator
from mipstereo.sources import parse_size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", default="stereonet-flying-noise")
    parser.add_argument("--sizes", default="64x128,128x256,256x512")
    parser.add_argument("--presets", default="handheld,driving,flying")
    parser.add_argument("--seeds", default="201,202", help="held-out test seeds (0-999)")
    parser.add_argument("--frames", type=int, default=8)
    args = parser.parse_args()
    sizes = [parse_size(s) for s in args.sizes.split(",")]
    presets, seeds = args.presets.split(","), [int(s) for s in args.seeds.split(",")]
    print(f"# input sizes — {platform.node()} {platform.machine()}, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads; presets {', '.join(presets)}, seeds {args.seeds}, "
          f"{args.frames} frames each; prior none; D1-all % / EPE px pooled over the frames\n")
    names = args.models.split(",")
    print("| preset | size | " + " | ".join(names) + " |")
    print("|---|---|" + "---|" * len(names))
    nets = [models.load(name) for name in names]
    for preset in presets:
        for size in sizes:
            seqs = [synthetic.render(preset, args.frames, size=size, seed=s) for s in seeds]
            gt = np.concatenate([np.asarray(s.disparity) for s in seqs])
            cells = []
            for net in nets:
                pred = np.concatenate([SequenceEstimator(net, "none").run(s).disparity for s in seqs])
                cells.append(f"{metrics.d1_all(pred, gt):.1f} / {metrics.epe(pred, gt):.2f}")
            print(f"| {preset} | {size[0]}x{size[1]} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
