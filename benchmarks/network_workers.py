"""Frames/s of the default model with the default fusion (causal ``filter``) by network workers and batch size.

``SequenceEstimator(model, "gyro", "filter", fusion=DEFAULT_FUSION, workers=W, batch_size=B).run`` on
one rendered hand-held sequence held in memory; the configurations run in interleaved rounds, and
the table gives each one's median and best frames/s, its ratio to the first configuration in the
same rounds (median of the per-round ratios), and the frames read ahead ((2W - 1) x B: how many
frames the estimator reads before its first result, the pipeline's look-ahead). It also checks that
every configuration returns the first one's disparities (to float32 rounding).

    PYTHONPATH=src python benchmarks/network_workers.py --threads 2 --configs 1x4,2x1,2x2,2x4

A second table times the live camera's API, ``StreamingEstimator`` with the default fusion, on the
same frames: ``push`` (one frame at a time, waiting for each) against ``push_async`` with 2 workers
(frames/s until the last frame's disparity is back; the same outputs, checked). A third paces the
frames as a camera at ``--camera-hz`` would deliver them, drops those the estimator cannot take (as a
live system must), and gives the frames dropped and each taken frame's latency, from its arrival to
its disparity.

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
from mipstereo.commands.common import positive_int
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
    parser.add_argument("--threads", type=positive_int, default=torch.get_num_threads())
    parser.add_argument("--camera-hz", type=float, default=30.0, help="the paced camera's rate (default: %(default)s)")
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
    camera_table(model, seq, args.rounds, args.camera_hz)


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


def camera_run(model, seq: Sequence, workers: int, hz: float) -> tuple[np.ndarray, int]:
    """A camera delivers frame i at i / hz and drops what the estimator cannot take: ``push`` (1 worker)
    takes the newest frame each time it is free, ``push_async`` (more) takes a frame on its arrival if at
    most ``workers`` are in flight. Returns the seconds from arrival to disparity of the frames taken, and
    how many were dropped."""
    n = len(seq)
    done = np.full(n, np.nan)  # nan: dropped
    with StreamingEstimator(model, "gyro", K=seq.calib.K, workers=workers, **DEFAULT_FUSION.as_dict()) as live:
        arrival = time.perf_counter() + 0.05 + np.arange(n) / hz
        i, last = 0, -np.inf  # the next frame to look at; the time of the last frame taken
        while i < n:
            time.sleep(max(0.0, arrival[i] - time.perf_counter()))
            i = max(i, int(np.searchsorted(arrival, time.perf_counter(), side="right")) - 1)  # the newest arrived
            if workers > 1 and live.in_flight > workers:
                i += 1  # dropped
                continue
            since = (seq.gyro.t > last) & (seq.gyro.t <= seq.times[i])  # the gyro samples since the last frame taken
            args = (seq.left[i], seq.right[i], seq.times[i], (seq.gyro.t[since], seq.gyro.omega[since]))
            last = seq.times[i]
            if workers == 1:
                live.push(*args)
                done[i] = time.perf_counter()
            else:
                done[i] = np.inf  # taken; its time is set when it is back
                live.push_async(*args).add_done_callback(lambda _, i=i: done.__setitem__(i, time.perf_counter()))
            i += 1
        live.wait()
    taken = ~np.isnan(done)
    return (done - arrival)[taken], int(n - taken.sum())


def camera_table(model, seq: Sequence, rounds: int, hz: float) -> None:
    runs: dict[int, list[tuple[np.ndarray, int]]] = {1: [], 2: []}
    for _ in range(rounds):
        for workers in runs:
            runs[workers].append(camera_run(model, seq, workers, hz))
    print(f"\n# camera at {hz:g} Hz, dropping the frames the estimator cannot take: {len(seq)} frames, "
          f"{rounds} rounds (medians over the rounds)")
    print("| code | commit | API | frames dropped | latency ms, median | 95th percentile |\n"
          "|---|---|---|---:|---:|---:|")
    for workers, results in runs.items():
        dropped = statistics.median(d for _, d in results)
        median, p95 = (statistics.median(float(f(lat)) * 1000 for lat, _ in results)
                       for f in (np.median, lambda r: np.percentile(r, 95)))
        name = "push" if workers == 1 else f"push_async, {workers} workers, at most {workers + 1} in flight"
        print(row([name, f"{dropped:g}", f"{median:.0f}", f"{p95:.0f}"]), flush=True)


if __name__ == "__main__":
    main()
