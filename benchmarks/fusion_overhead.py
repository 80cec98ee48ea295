"""What fusion costs on top of the network: frames/s without prior and with each fusion configuration.

Side by side in one run, on one rendered sequence held in memory, for DispNetC at paper width and a
small width (and PSMNet on a short sequence), at each size: no prior; the latent only (the paper) in
filter and smoother mode; every level, without and with rotation compensation, in both modes. Then
the peak memory of ``filter`` mode (all levels, compensated) for two sequence lengths, each in a
fresh process that reads the frames lazily from disk (so the input does not count).

Targets (issue 11): latent-only filter >= 0.97x and smoother >= 0.95x the no-prior throughput; all
levels with rotation compensation, filter >= 0.85x on CPU; filter's peak memory independent of N
(within 10 %). Issue 12: the bundled model with the default fusion (``default filter``) >= 30 fps at
256x512 on the 2-core CPU.

    python benchmarks/fusion_overhead.py                       # the full table (many minutes on a CPU)
    python benchmarks/fusion_overhead.py --frames 20 --sizes 64x128 --widths 0.25 --no-psmnet   # quick
    python benchmarks/fusion_overhead.py --sizes 256x512 --widths 0.25 --models dispnetc-small-flying-wise --no-psmnet \
        --frames 30 --memory-frames 20,21          # real time: the bundled model with the default fusion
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
from mipstereo.fusion import DEFAULT_FUSION, SequenceEstimator
from mipstereo.models.protocol import warm_start_stride_of
from mipstereo.sources import parse_size


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    gpu = torch.cuda.get_device_name() if torch.cuda.is_available() else "no GPU"
    return f"{platform.node()} {cpu}, {os.cpu_count()} CPUs, torch {torch.__version__} ({torch.get_num_threads()} " \
           f"threads), {gpu}"


# (label, prior, mode, fusion configuration)
CONFIGS = (
    ("none", "none", "filter", {}),
    ("latent filter", "gyro", "filter", {}),
    ("latent smoother", "gyro", "smoother", {}),
    ("all filter", "gyro", "filter", {"levels": "all"}),
    ("all smoother", "gyro", "smoother", {"levels": "all"}),
    ("all+rot filter", "gyro", "filter", {"levels": "all", "compensate": "rotation"}),
    ("all+rot smoother", "gyro", "smoother", {"levels": "all", "compensate": "rotation"}),
    ("default filter", "gyro", "filter", DEFAULT_FUSION.as_dict()),  # the CLI's: all levels, robust noise
    ("pixel filter", "gyro", "filter", {"levels": "all", "noise": "pixel"}),  # per-pixel trust, causal
    ("pixel smoother", "gyro", "smoother", {"levels": "all", "noise": "pixel"}),
)


def throughputs(model, seq, batch_size: int, device: str, repeats: int) -> list[tuple[float, float]]:
    """(best frames/s, fusion s/frame of that run) per config; configs interleaved so load drifts hit all."""
    estimators = [SequenceEstimator(model, prior=p, mode=m, batch_size=batch_size, device=device, **f)
                  for _, p, m, f in CONFIGS]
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


def warm_start_rates(model, seq, iters: list[int], batch_size: int, device: str, repeats: int) -> list[str]:
    """Table rows: the default filter at each iteration count, cold and warm-started (``state``), best fps."""
    rows = []
    for n in iters:
        estimators = {warm: SequenceEstimator(model, prior="gyro", mode="filter", batch_size=batch_size, device=device,
                                              iters=n, warm_start=warm) for warm in ("off", "state")}
        for est in estimators.values():
            est.run(seq[:batch_size])
        best = dict.fromkeys(estimators, 0.0)
        for _ in range(repeats):
            for warm, est in estimators.items():
                start = time.perf_counter()
                est.run(seq)
                best[warm] = max(best[warm], len(seq) / (time.perf_counter() - start))
        rows.append(f"{n} | {best['off']:.2f} | {best['state']:.2f}")
    return rows


def peak_rss_mb(args: argparse.Namespace, seq_dir: str, width: float) -> float:
    """Peak resident memory of a fresh process streaming filter mode over a lazily loaded folder."""
    code = (
        "import resource, sys, torch; from mipstereo import models; from mipstereo.data import folder;"
        "from mipstereo.fusion import SequenceEstimator;"
        f"torch.manual_seed(0); m = models.build('dispnetc', width={width});"
        f"est = SequenceEstimator(m, prior='gyro', mode='filter', batch_size={args.batch_size},"
        f" device='{args.device}', levels='all', compensate='rotation');"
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
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--sizes", default="128x256,256x512", help="HxW of the rendered sequences, comma-separated")
    parser.add_argument("--widths", default="1.0,0.25", help="DispNetC width multipliers")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--memory-frames", default="20,200", help="sequence lengths for the filter memory check")
    parser.add_argument("--models", default="", help="bundled models (or checkpoints) to add, comma-separated, "
                        "e.g. dispnetc-small-flying-wise: the real-time figure of issue 12")
    parser.add_argument("--build", default="", help="architectures to add with random weights (speed only), "
                        "comma-separated, e.g. raft-stereo")
    parser.add_argument("--build-frames", type=int, default=12, help="frames of their sequence")
    parser.add_argument("--warm-iters", default="", help="iteration counts at which networks with an iterative "
                        "decoder also run the default filter cold and warm-started (--warm-start state), e.g. 8,32")
    parser.add_argument("--no-psmnet", action="store_true")
    parser.add_argument("--psmnet-width", type=float, default=0.25, help="PSMNet width (1.0 = official)")
    parser.add_argument("--psmnet-maxdisp", type=int, default=64, help="PSMNet disparity levels (192 = official)")
    parser.add_argument("--psmnet-frames", type=int, default=10, help="frames of the PSMNet sequence")
    parser.add_argument("--repeats", type=int, default=2, help="runs per configuration; the best is reported")
    args = parser.parse_args()
    sizes = [parse_size(s) for s in args.sizes.split(",")]
    widths = [float(w) for w in args.widths.split(",") if w]
    print(f"# fusion overhead — {machine()}")
    print(f"# handheld sequences of {args.frames} frames, batch {args.batch_size}, device {args.device}, prior gyro, "
          f"best of {args.repeats} interleaved runs; ratios are fps / no-prior fps\n")
    labels = [label for label, *_ in CONFIGS]
    ratios = " | ".join(f"{k} ×" for k in labels[1:])
    print(f"| network | size | frames | none fps | {ratios} | default filter fps |")
    print("|---|---|---|---|" + "---|" * len(labels))
    warm_rows: list[str] = []
    for size in sizes:
        seq = synthetic.render("handheld", args.frames, size=size, seed=0)
        nets = [(f"dispnetc w={w}", models.build("dispnetc", width=w), seq) for w in widths]
        nets += [(name, models.load(name), seq) for name in filter(None, args.models.split(","))]
        nets += [(f"{name} (random weights)", models.build(name), seq[: min(args.build_frames, len(seq))])
                 for name in filter(None, args.build.split(","))]
        if not args.no_psmnet:
            short = seq[: min(args.psmnet_frames, len(seq))]
            pools = [64, 32, 16, 8] if min(size) >= 4 * 64 else [8, 4, 2, 1]  # smallest side >= 4x the largest pool
            psmnet = models.build("psmnet", maxdisp=args.psmnet_maxdisp, width=args.psmnet_width, spp_pool_sizes=pools)
            nets.append((f"psmnet w={args.psmnet_width} maxdisp={args.psmnet_maxdisp}", psmnet, short))
        for name, model, s in nets:
            torch.manual_seed(0)
            rates = throughputs(model, s, args.batch_size, args.device, args.repeats)
            none = rates[0][0]
            cells = " | ".join(f"{fps / none:.3f}" for fps, _ in rates[1:])
            default_fps = rates[[label for label, *_ in CONFIGS].index("default filter")][0]
            print(f"| {name} | {size[0]}x{size[1]} | {len(s)} | {none:.2f} | {cells} | {default_fps:.2f} |", flush=True)
            if args.warm_iters and warm_start_stride_of(model) is not None:
                iters = [int(n) for n in args.warm_iters.split(",")]
                rows = warm_start_rates(model, s, iters, args.batch_size, args.device, args.repeats)
                warm_rows.extend(f"| {name} | {size[0]}x{size[1]} | {row} |" for row in rows)
    if warm_rows:
        print("\n| network | size | iters | default filter, cold fps | warm-started (state) fps |")
        print("|---|---|---|---|---|")
        print("\n".join(warm_rows), flush=True)
    lengths = [int(n) for n in args.memory_frames.split(",") if n]
    if not lengths or not widths:
        return
    size = sizes[0]
    print(f"\n| filter mode, all levels + rotation, dispnetc w={widths[-1]}, {size[0]}x{size[1]} | "
          + " | ".join(f"N={n}" for n in lengths) + " | ratio |")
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
