"""Online adaptation (``mipstereo.adapt.adapt_online``, MADNet-style) on a sequence the model finds hard.

The bundled model was trained at 128x256; at 256x512 its D1 is far worse (issue 12). A held-out synthetic
sequence (seeds 0-999 are never trained on) is rendered at that size; the model runs frame by frame with
and without adapting on each incoming frame (the estimate of frame t is made before the steps on frame t,
so it is causal). GT is used only for scoring. Prints D1/EPE over the first and second half of the frames
and frames/s.

    PYTHONPATH=src OMP_NUM_THREADS=1 python benchmarks/online_adapt.py --frames 30 --size 256x512 --threads 1
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
import torch

from mipstereo import metrics, models
from mipstereo.adapt import AdaptConfig, adapt_online
from mipstereo.commands.common import positive_int
from mipstereo.data import synthetic
from mipstereo.fusion import SequenceEstimator
from mipstereo.sources import parse_size


def halves(pred: np.ndarray, gt: np.ndarray) -> list[str]:
    n = len(gt) // 2
    return [f"{float(metrics.d1_all(pred[a], gt[a])):.1f} | {float(metrics.epe(pred[a], gt[a])):.2f}"
            for a in (slice(0, n), slice(n, None))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="stereonet-flying-noise")
    parser.add_argument("--preset", default="handheld")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--size", default="256x512")
    parser.add_argument("--steps-per-frame", default="1,2")
    parser.add_argument("--threads", type=positive_int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    seq = synthetic.render(args.preset, args.frames, size=parse_size(args.size), seed=args.seed)
    gt = np.asarray(seq.disparity)
    cpu = platform.processor() or platform.machine()
    print(f"# online adapt — {platform.node()} {cpu}, {os.cpu_count()} CPUs, torch {torch.__version__} "
          f"({args.threads} threads); {args.preset} seed {args.seed}, {args.frames} frames at {args.size}")
    print("| run | D1 % first half | EPE first half | D1 % second half | EPE second half | frames/s |")
    print("|---|---:|---:|---:|---:|---:|")
    model = models.load(args.model)
    start = time.perf_counter()
    plain = SequenceEstimator(model, prior="none", batch_size=1).run(seq).disparity
    fps = len(seq) / (time.perf_counter() - start)
    print(f"| {args.model}, no adaptation | {' | '.join(halves(plain, gt))} | {fps:.2f} |", flush=True)
    for k in (int(v) for v in args.steps_per_frame.split(",")):
        result, = adapt_online(models.load(args.model), [seq], AdaptConfig(), steps_per_frame=k, progress=False)
        fps = len(seq) / result.seconds.sum()
        print(f"| online, {k} step(s)/frame | {' | '.join(halves(result.disparity, gt))} | {fps:.2f} |", flush=True)


if __name__ == "__main__":
    main()
