"""RAFT-Stereo's correlation: the full volume against the memory-light lookup, time and peak memory.

Per image size, the standard model's matching features at 1/4 (256 channels, random) are built into
each lookup and looked up ``--iters`` times at random positions, as the iterations do. Each row runs
in its own process, so its peak resident memory (``ru_maxrss``) is its own; "added" is the peak less
that of the same process before the lookup was built (the features themselves included).

    PYTHONPATH=src python benchmarks/raft_correlation.py                  # 384x1280 and 1984x2880
    PYTHONPATH=src python benchmarks/raft_correlation.py --sizes 384x1280 --iters 32 --threads 2
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

import torch

from mipstereo.sources import parse_size

FACTOR, CHANNELS, LEVELS, RADIUS = 4, 256, 4, 4  # the standard release


def peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def one_row(size: tuple[int, int], implementation: str, iters: int, threads: int) -> dict:
    """Build one lookup and look it up ``iters`` times (this process only)."""
    from mipstereo.models.raft_corr import correlation_pyramid

    torch.set_num_threads(threads)
    generator = torch.Generator().manual_seed(0)
    height, width = size[0] // FACTOR, size[1] // FACTOR
    before = peak_mib()
    left = torch.randn(1, CHANNELS, height, width, generator=generator)
    right = torch.randn(1, CHANNELS, height, width, generator=generator)
    positions = torch.rand(iters, 1, height, width, generator=generator) * width
    start = time.perf_counter()
    lookup = correlation_pyramid(left, right, LEVELS, RADIUS, implementation)
    built = time.perf_counter() - start
    for k in range(iters):
        lookup(positions[k])
    total = time.perf_counter() - start
    return {"build_s": built, "per_lookup_s": (total - built) / iters, "total_s": total,
            "added_mib": peak_mib() - before}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", default="384x1280,1984x2880", help="image sizes HxW, comma-separated")
    parser.add_argument("--iters", type=int, default=32, help="lookups per row (the standard model's iterations)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--row", help=argparse.SUPPRESS)  # internal: run one row, print JSON
    args = parser.parse_args()
    if args.row:
        size, implementation = args.row.split(":")
        print(json.dumps(one_row(parse_size(size), implementation, args.iters, args.threads)))
        return
    print(f"machine: {platform.machine()} {platform.processor() or ''}, {os.cpu_count()} cores, "
          f"torch {torch.__version__}, {args.threads} thread(s), {args.iters} lookups, "
          f"features 1/{FACTOR} x {CHANNELS} ch, {LEVELS} levels, radius {RADIUS}")
    print("| image | lookup | volume (MiB) | build (s) | per lookup (ms) | total (s) | peak added (MiB) |")
    print("|---|---|---|---|---|---|---|")
    for size_text in args.sizes.split(","):
        size = parse_size(size_text)
        volume = 4 * (size[0] // FACTOR) * (size[1] // FACTOR) ** 2 / 2**20
        for implementation in ("volume", "on-the-fly"):
            out = subprocess.run([sys.executable, __file__, "--row", f"{size_text}:{implementation}",
                                  "--iters", str(args.iters), "--threads", str(args.threads)],
                                 capture_output=True, text=True, check=True)
            r = json.loads(out.stdout)
            print(f"| {size_text} | {implementation} | {volume:.0f} | {r['build_s']:.2f} | "
                  f"{1000 * r['per_lookup_s']:.0f} | {r['total_s']:.2f} | {r['added_mib']:.0f} |")


if __name__ == "__main__":
    main()
