"""Real time (issue 12): the bundled model with the CLI's default fusion against the network alone.

Frames/s of ``SequenceEstimator(model, "gyro", "filter", fusion=DEFAULT_FUSION, workers=W,
batch_size=B).run`` and of ``prior="none"`` on one rendered hand-held sequence held in memory,
interleaved, best of ``--repeats``; one table row per call. W and B default to what ``mipstereo
infer`` runs (:func:`mipstereo.fusion.workers.default_workers`: 2 workers on a 2-core CPU, B = 4 / W);
``--workers 1 --batch-size 4`` is the serial estimator of before. To compare two versions of the
engine on the same machine, run it alternately from each checkout:

    PYTHONPATH=OLD/src python benchmarks/default_fusion_fps.py --threads 2
    PYTHONPATH=src python benchmarks/default_fusion_fps.py --threads 2

Target: >= 30 frames/s at 256x512 on the 2-core CPU.

The shared VM's speed moves by up to ~1.6x between hours with the code unchanged, so each row also
gives the machine's float32 matrix-multiply rate at the same threads, measured just before the row's
runs (best of 5 products of two 1024x1024 matrices): rows from different hours compare by it.
"""

from __future__ import annotations

import argparse
import time

import torch

from checkout_rows import header, row
from mipstereo import models
from mipstereo.commands.common import positive_int
from mipstereo.data import synthetic
from mipstereo.fusion import DEFAULT_FUSION, SequenceEstimator
from mipstereo.fusion.workers import default_batch_size, default_workers
from mipstereo.sources import parse_size


def matmul_gflops(size: int = 1024, repeats: int = 5) -> float:
    """GFLOP/s of ``size`` x ``size`` float32 matrix products at torch's current thread count (best of repeats)."""
    generator = torch.Generator().manual_seed(0)
    a, b = (torch.rand(size, size, generator=generator) for _ in range(2))
    a @ b  # warm-up
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return 2 * size**3 / best / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=models.DEFAULT_MODEL)
    parser.add_argument("--size", default="256x512", help="HxW of the rendered sequence")
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=3, help="interleaved runs; the best of each is reported")
    parser.add_argument("--threads", type=positive_int, default=torch.get_num_threads())
    parser.add_argument("--workers", type=int, default=None, help="network workers (default: as mipstereo infer)")
    parser.add_argument("--batch-size", type=int, default=None, help="frames per batch (default: 4 / workers)")
    parser.add_argument("--header", action="store_true", help="print the machine and the table header first")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    workers = args.workers if args.workers is not None else default_workers("cpu")
    batch = args.batch_size if args.batch_size is not None else default_batch_size(workers)
    seq = synthetic.render("handheld", args.frames, size=parse_size(args.size), seed=0)
    model = models.load(args.model)
    estimators = {"none": SequenceEstimator(model, prior="none", workers=workers, batch_size=batch),
                  "default": SequenceEstimator(model, prior="gyro", mode="filter", fusion=DEFAULT_FUSION,
                                               workers=workers, batch_size=batch)}
    for estimator in estimators.values():
        estimator.run(seq[:4])  # warm-up
    machine = matmul_gflops()
    best = dict.fromkeys(estimators, 0.0)
    for _ in range(args.repeats):
        for name, estimator in estimators.items():
            start = time.perf_counter()
            estimator.run(seq)
            best[name] = max(best[name], len(seq) / (time.perf_counter() - start))
    if args.header:
        print(header(args.threads, f"{args.model}, {args.frames} frames at {args.size}",
                     ["workers x batch", "none fps", "default fusion fps", "default / none", "matmul GFLOP/s"]))
    print(row([f"{workers}x{batch}", f"{best['none']:.1f}", f"{best['default']:.1f}",
               f"{best['default'] / best['none']:.3f}", f"{machine:.0f}"]), flush=True)


if __name__ == "__main__":
    main()
