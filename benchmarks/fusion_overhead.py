"""What the GP prior costs on top of the network: frames/s without prior, with filter, with smoother.

Side by side in one run, on one rendered sequence held in memory, for DispNetC at paper width and
a small width (and PSMNet on a short sequence), then the peak memory of ``filter`` mode for two
sequence lengths, each measured in a fresh process that reads the frames lazily from disk (so the
input does not count). Targets (issue 4): filter >= 0.97x and smoother >= 0.95x the no-prior
throughput; filter's peak memory independent of N (within 10 %).

    python benchmarks/fusion_overhead.py                       # the full table (minutes on a CPU)
    python benchmarks/fusion_overhead.py --frames 20 --size 64x128 --widths 0.25 --no-psmnet   # quick
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time

import torch

from mipstereo import models
from mipstereo.data import folder, synthetic
from mipstereo.fusion import SequenceEstimator
from mipstereo.sources import parse_size


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    gpu = torch.cuda.get_device_name() if torch.cuda.is_available() else "no GPU"
    return f"{platform.node()} {cpu}, {os.cpu_count()} CPUs, torch {torch.__version__} ({torch.get_num_threads()} " \
           f"threads), {gpu}"


CONFIGS = (("none", "filter"), ("gyro", "filter"), ("gyro", "smoother"))


def throughputs(model, seq, batch_size: int, device: str, repeats: int) -> list[tuple[float, float]]:
    """(best frames/s, fusion s/frame of that run) per config; configs interleaved so load drifts hit all."""
    estimators = [SequenceEstimator(model, prior=p, mode=m, batch_size=batch_size, device=device) for p, m in CONFIGS]
    for est in estimators:
        est.run(seq[:batch_size])  # warm-up: allocator, kernels, caches
    best = [(0.0, 0.0)] * len(CONFIGS)
    for _ in range(repeats):
        for k, est in enumerate(estimators):
            start = time.perf_counter()
            result = est.run(seq)
            fps = len(seq) / (time.perf_counter() - start)
            if fps > best[k][0]:
                best[k] = (fps, result.seconds["fusion"] / len(seq))
    return best


def peak_rss_mb(args: argparse.Namespace, seq_dir: str, width: float) -> float:
    """Peak resident memory of a fresh process streaming filter mode over a lazily loaded folder."""
    code = (
        "import resource, sys, torch; from mipstereo import models; from mipstereo.data import folder;"
        "from mipstereo.fusion import SequenceEstimator;"
        f"torch.manual_seed(0); m = models.build('dispnetc', width={width});"
        f"est = SequenceEstimator(m, prior='gyro', mode='filter', batch_size={args.batch_size},"
        f" device='{args.device}');"
        f"seq = folder.load('{seq_dir}');"
        "[None for _ in est.iter_frames(seq)];"  # stream: each frame's output is dropped once produced
        # VmHWM, not ru_maxrss: Linux carries ru_maxrss over from the (large) parent across exec.
        "hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM')];"
        "print(int(hwm[0].split()[1]) / 1024 if hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--size", default="128x256", help="HxW of the rendered sequence")
    parser.add_argument("--widths", default="1.0,0.25", help="DispNetC width multipliers")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--memory-frames", default="20,200", help="sequence lengths for the filter memory check")
    parser.add_argument("--no-psmnet", action="store_true")
    parser.add_argument("--repeats", type=int, default=3, help="runs per configuration; the best is reported")
    args = parser.parse_args()
    size = parse_size(args.size)
    widths = [float(w) for w in args.widths.split(",")]
    seq = synthetic.render("handheld", args.frames, size=size, seed=0)
    print(f"# fusion overhead — {machine()}")
    print(f"# handheld sequence, {args.frames} frames at {size[0]}x{size[1]}, batch {args.batch_size}, "
          f"device {args.device}, prior gyro, best of {args.repeats} interleaved runs\n")
    print("| network | frames | none fps | filter fps | smoother fps | filter / none | smoother / none | "
          "fusion ms/frame (smoother) |")
    print("|---|---|---|---|---|---|---|---|")
    nets = [(f"dispnetc w={w}", models.build("dispnetc", width=w), seq) for w in widths]
    if not args.no_psmnet:
        short = seq[: min(10, len(seq))]
        nets.append(("psmnet w=0.25 maxdisp=64", models.build("psmnet", maxdisp=64, width=0.25,
                                                               spp_pool_sizes=[8, 4, 2, 1]), short))
    for name, model, s in nets:
        torch.manual_seed(0)
        (none, _), (filt, _), (smooth, fusion_s) = throughputs(model, s, args.batch_size, args.device, args.repeats)
        print(f"| {name} | {len(s)} | {none:.2f} | {filt:.2f} | {smooth:.2f} | {filt / none:.3f} | "
              f"{smooth / none:.3f} | {1000 * fusion_s:.2f} |", flush=True)
    lengths = [int(n) for n in args.memory_frames.split(",")]
    print(f"\n| filter mode, dispnetc w={widths[-1]} | " + " | ".join(f"N={n}" for n in lengths) + " | ratio |")
    print("|---|" + "---|" * (len(lengths) + 1))
    with tempfile.TemporaryDirectory() as tmp:
        peaks = []
        for n in lengths:
            path = os.path.join(tmp, f"seq{n}")
            folder.save(synthetic.render("handheld", n, size=size, seed=1), path)
            peaks.append(peak_rss_mb(args, path, widths[-1]))
        print("| peak RSS (MB) | " + " | ".join(f"{p:.0f}" for p in peaks) + f" | {peaks[-1] / peaks[0]:.3f} |")


if __name__ == "__main__":
    main()
