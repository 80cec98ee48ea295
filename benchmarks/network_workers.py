"""Frames/s of the default model with the default fusion (causal ``filter``) by network workers and batch size.

``SequenceEstimator(model, "gyro", "filter", fusion=DEFAULT_FUSION, workers=W, batch_size=B).run`` on
one rendered hand-held sequence held in memory; the configurations run in interleaved rounds, and
the table gives each one's median and best frames/s, its ratio to the first configuration in the
same rounds (median of the per-round ratios), and the frames read ahead ((2W - 1) x B: how many
frames the estimator reads before its first result, the pipeline's look-ahead). It also checks that
every configuration returns the first one's disparities (to float32 rounding).

    PYTHONPATH=src python benchmarks/network_workers.py --threads 2 --configs 1x4,2x1,2x2,2x4

Target (issue 12): >= 30 frames/s at 256x512 on the 2-core CPU.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from checkout_rows import header, row
from default_fusion_fps import matmul_gflops
from mipstereo import models
from mipstereo.data import synthetic
from mipstereo.data.sequence import Sequence
from mipstereo.fusion import DEFAULT_FUSION, SequenceEstimator, StreamingEstimator
from mipstereo.sources import parse_size


def parse_configs(text: str) -> list[tuple[int, int]]:
    """``"1x4,2x1"`` -> [(workers, batch size), ...]."""
    configs = []
    for part in text.split(","):
        try:
            workers, batch = (int(x) for x in part.strip().lower().split("x"))
        except ValueError:
            raise SystemExit(f"--configs: expected WORKERSxBATCH items such as 2x1, got {part!r}") from None
        if workers < 1 or batch < 1:
            raise SystemExit(f"--configs: workers and batch size must be >= 1, got {part!r}")
        configs.append((workers, batch))
    return configs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=models.DEFAULT_MODEL)
    parser.add_argument("--size", default="256x512", help="HxW of the rendered sequence")
    parser.add_argument("--frames", type=int, default=32)
    parser.add_argument("--configs", default="1x4,2x1,2x2,2x4", type=parse_configs,
                        help="WORKERSxBATCH, comma-separated; the first is the reference (default: %(default)s)")
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds (default: %(default)s)")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    seq = synthetic.render("handheld", args.frames, size=parse_size(args.size), seed=0)
    model = models.load(args.model)
    estimators = {config: SequenceEstimator(model, prior="gyro", mode="filter", fusion=DEFAULT_FUSION,
                                            workers=config[0], batch_size=config[1]) for config in args.configs}
    reference = None
    for config, estimator in estimators.items():  # warm-up, and the same outputs
        disparity = estimator.run(seq).disparity
        if reference is None:
            reference = disparity
        elif not np.allclose(disparity, reference, rtol=1e-4, atol=1e-3):
            worst = float(np.abs(disparity - reference).max())
            raise SystemExit(f"{config[0]}x{config[1]} differs from the reference by up to {worst:.4g} px")
    machine = matmul_gflops()
    fps: dict[tuple[int, int], list[float]] = {config: [] for config in estimators}
    for _ in range(args.rounds):
        for config, estimator in estimators.items():
            start = time.perf_counter()
            estimator.run(seq)
            fps[config].append(len(seq) / (time.perf_counter() - start))
    first = args.configs[0]
    print(header(args.threads, f"{args.model}, default fusion, filter, {args.frames} frames at {args.size}, "
                               f"{args.rounds} rounds; matmul {machine:.0f} GFLOP/s before the rounds",
                 ["workers x batch", "frames read ahead", "median fps", "best fps", "ratio to first"]))
    for config, rates in fps.items():
        ratio = statistics.median(r / f for r, f in zip(rates, fps[first], strict=True))
        print(row([f"{config[0]}x{config[1]}", str((2 * config[0] - 1) * config[1]), f"{statistics.median(rates):.1f}",
                   f"{max(rates):.1f}", f"{ratio:.2f}"]), flush=True)
    live_table(model, seq, args.rounds, args.threads)


def gyro_since_last(seq: Sequence) -> list[tuple[np.ndarray, np.ndarray]]:
    times = np.concatenate([[-np.inf], seq.times])
    return [tuple(x[(seq.gyro.t > times[i]) & (seq.gyro.t <= times[i + 1])] for x in (seq.gyro.t, seq.gyro.omega))
            for i in range(len(seq))]


def live_run(model, seq: Sequence, workers: int) -> tuple[float, np.ndarray]:
    """Frames/s of pushing every frame (push with 1 worker, push_async with more) and the disparities."""
    gyro = gyro_since_last(seq)
    with StreamingEstimator(model, "gyro", K=seq.calib.K, workers=workers, **DEFAULT_FUSION.as_dict()) as live:
        start = time.perf_counter()
        if workers == 1:
            out = [live.push(seq.left[i], seq.right[i], seq.times[i], gyro[i]) for i in range(len(seq))]
        else:
            futures = [live.push_async(seq.left[i], seq.right[i], seq.times[i], gyro[i]) for i in range(len(seq))]
            out = [future.result().disparity for future in futures]
        seconds = time.perf_counter() - start
    return len(seq) / seconds, np.stack(out)


def live_table(model, seq: Sequence, rounds: int, threads: int) -> None:
    _, reference = live_run(model, seq, 1)
    _, pipelined = live_run(model, seq, 2)
    if not np.allclose(pipelined, reference, rtol=1e-4, atol=1e-3):
        raise SystemExit(f"push_async differs from push by up to {np.abs(pipelined - reference).max():.4g} px")
    fps: dict[int, list[float]] = {1: [], 2: []}
    for _ in range(rounds):
        for workers in fps:
            fps[workers].append(live_run(model, seq, workers)[0])
    print(f"\n# live: StreamingEstimator, default fusion, {len(seq)} frames, {rounds} rounds, {threads} threads")
    print("| code | commit | API | median fps | best fps | ratio to push |\n|---|---|---|---:|---:|---:|")
    for workers, rates in fps.items():
        ratio = statistics.median(r / f for r, f in zip(rates, fps[1], strict=True))
        name = "push" if workers == 1 else f"push_async, {workers} workers"
        print(row([name, f"{statistics.median(rates):.1f}", f"{max(rates):.1f}", f"{ratio:.2f}"]), flush=True)


if __name__ == "__main__":
    main()
