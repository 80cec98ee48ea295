"""How fast the synthetic renderer makes frames (both views + disparity + occlusion + gyro), per preset.

For each preset and image size: frames per second of ``synthetic.render`` with ``clean=True`` (ray
casting, texturing, anti-aliasing, ground truth) and with the preset's corruptions (adds motion blur,
noise, flicker, bad frames), the best of a few repeats; and, for scale, the forward pass of a small
DispNetC at the same size (issue 3's target: rendering is never the bottleneck, i.e. a frame costs
less than the network's forward pass; until a bundled network exists, >= 30 fps at 256x512).

    python benchmarks/render_speed.py                          # 256x512 and 375x1242, all presets
    python benchmarks/render_speed.py --sizes 256x512 --frames 5 --repeats 2 --net-width 0
    python benchmarks/render_speed.py --append benchmarks/RESULTS.md
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import time

import numpy as np
import torch

from mipstereo import models
from mipstereo.data import synthetic
from mipstereo.data.synthetic.textures import texture_atlas
from mipstereo.models import pad_to_multiple
from mipstereo.sources import parse_size


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """'256x512,375x1242' -> [(256, 512), (375, 1242)] through the library's one HxW parser."""
    try:
        return [parse_size(item) for item in text.split(",")]
    except ValueError as error:
        raise SystemExit(f"--sizes: {error}") from None


def seconds_per_frame(preset: str, size: tuple[int, int], frames: int, repeats: int, clean: bool
                      ) -> tuple[float, float]:
    """Best wall and best CPU (this process) time per frame over ``repeats`` renders of ``frames``
    frames, scene setup included. On a shared machine the CPU time is the steadier figure."""
    best_wall = best_cpu = np.inf
    for repeat in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        synthetic.render(preset, frames, size=size, seed=repeat, clean=clean)
        best_wall = min(best_wall, (time.perf_counter() - wall) / frames)
        best_cpu = min(best_cpu, (time.process_time() - cpu) / frames)
    return best_wall, best_cpu


def network_seconds(size: tuple[int, int], width: float, repeats: int) -> float:
    """Best wall time of one DispNetC(width) forward pass on one stereo pair of ``size``."""
    net = models.build("dispnetc", width=width).eval()
    left = torch.rand(1, 3, *size)
    left, _ = pad_to_multiple(left, net.size_multiple)
    right = torch.rand_like(left)
    best = np.inf
    with torch.no_grad():
        net(left, right)  # warm-up
        for _ in range(repeats):
            start = time.perf_counter()
            net(left, right)
            best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", default=",".join(synthetic.PRESETS), help="comma-separated presets")
    parser.add_argument("--sizes", type=parse_sizes, default=[(256, 512), (375, 1242)], help="HxW[,HxW...]")
    parser.add_argument("--frames", type=int, default=8, help="frames per timed render")
    parser.add_argument("--repeats", type=int, default=3, help="timed renders; the best counts")
    parser.add_argument("--net-width", type=float, default=0.25,
                        help="DispNetC width to compare with (0: skip)")
    parser.add_argument("--append", default=None, help="also append the section to this markdown file")
    args = parser.parse_args()

    texture_atlas()  # built once per process (~1 s); not part of a frame's cost
    load = os.getloadavg()[0]
    lines = ["| preset | size | clean fps | clean ms/frame | clean CPU ms/frame | corrupted fps "
             "| corrupted CPU ms/frame | network ms | clean / network |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for size in args.sizes:
        net_s = network_seconds(size, args.net_width, args.repeats) if args.net_width > 0 else float("nan")
        for preset in args.presets.split(","):
            clean, clean_cpu = seconds_per_frame(preset, size, args.frames, args.repeats, clean=True)
            corrupted, corrupted_cpu = seconds_per_frame(preset, size, args.frames, args.repeats, clean=False)
            ratio = f"{clean / net_s:.2f}" if np.isfinite(net_s) else "-"
            net_text = f"{net_s * 1e3:.0f}" if np.isfinite(net_s) else "-"
            lines.append(f"| {preset} | {size[0]}x{size[1]} | {1 / clean:.1f} | {clean * 1e3:.1f} | "
                         f"{clean_cpu * 1e3:.1f} | {1 / corrupted:.1f} | {corrupted_cpu * 1e3:.1f} | "
                         f"{net_text} | {ratio} |")
            print(lines[-1], flush=True)
    load = max(load, os.getloadavg()[0])
    header = (f"## Synthetic renderer speed (issue 3)\n\n"
              f"{datetime.date.today().isoformat()}, {platform.machine()} {os.cpu_count()}-CPU box "
              f"(load average up to {load:.1f} during the run), numpy {np.__version__}, torch "
              f"{torch.__version__} ({torch.get_num_threads()} threads) for the network column. Command: "
              f"`python benchmarks/render_speed.py --frames {args.frames} --repeats {args.repeats} "
              f"--net-width {args.net_width}`. A frame = left + right image, exact disparity, occlusion mask "
              f"(and the gyro samples); best of {args.repeats} renders of {args.frames} frames "
              f"(wall clock, and "
              f"CPU time of the rendering process, steadier on a shared box); network = "
              f"DispNetC(width={args.net_width}) forward on one pair, batch 1, wall clock.\n")
    section = header + "\n" + "\n".join(lines) + "\n"
    print()
    print(section)
    if args.append:
        with open(args.append, "a") as handle:
            handle.write("\n" + section)


if __name__ == "__main__":
    main()
