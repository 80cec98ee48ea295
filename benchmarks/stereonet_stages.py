"""Where a StereoNet-style network's time goes: milliseconds per stage of one forward pass.

    PYTHONPATH=src python benchmarks/stereonet_stages.py --model stereonet-flying-noise --size 256x512 --threads 1

Each stage is timed alone on the tensors the previous one produced (best of ``--repeats`` means of
5 calls, no autograd), then the whole forward for comparison.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F

from checkout_rows import machine_line
from mipstereo import models
from mipstereo.commands.common import positive_int
from mipstereo.models.stereonet import fine_cost_volume, group_cosine_cost_volume, soft_argmin
from mipstereo.sources import parse_size


def best_ms(call: Callable[[], object], repeats: int) -> float:
    call()
    means = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(5):
            call()
        means.append((time.perf_counter() - start) / 5)
    return 1000 * min(means)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="stereonet-flying-noise")
    parser.add_argument("--size", default="256x512", help="HxW, multiples of 8")
    parser.add_argument("--threads", type=positive_int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    net = models.load(args.model)
    if net.name != "stereonet":
        parser.error(f"--model must be a stereonet, got a {net.name}")
    height, width = parse_size(args.size)
    generator = torch.Generator().manual_seed(0)
    left, right = (torch.rand(1, 3, height, width, generator=generator) for _ in range(2))
    with torch.no_grad():
        pair = net.prepare(left, right)
        features = net.features(pair)
        volume = group_cosine_cost_volume(features[:1], features[1:], net.levels, net.groups)
        cost = net.aggregate(volume)
        guide2 = net.guide2(pair[:1])
        guide4 = net.guide4(guide2)
        coarse = 8 * soft_argmin(cost)
        up4 = F.interpolate(coarse, size=guide4.shape[-2:], mode="bilinear")
        refine4_in = [guide4]
        quarter_features = net.features[:2](pair)

        def fine_cost():  # the projection of both views' 1/4 features, sampled and compared, as decode does
            match = net.match4(quarter_features)
            return fine_cost_volume(match[:1], match[1:], up4 / 4, net.fine_radius, net.fine_groups)

        if net.fine_radius:
            refine4_in.append(fine_cost())
        quarter = net.refine4(up4, *refine4_in)
        half_in = F.interpolate(quarter, size=guide2.shape[-2:], mode="bilinear")

        stages = {
            f"feature tower (both views, {net.depth['tower']} blocks)": lambda: net.features(pair),
            "cost volume": lambda: group_cosine_cost_volume(features[:1], features[1:], net.levels, net.groups),
            f"aggregation ({len(net.aggregation)} DisparityConv)": lambda: net.aggregate(volume),
            "guides": lambda: net.guide4(net.guide2(pair[:1])),
            **({"fine cost volume (projection, sampling, cosines)": fine_cost} if net.fine_radius else {}),
            f"refinement at 1/4 ({len(net.refine4.blocks)} blocks)":
                lambda: net.refine4(F.interpolate(coarse, size=guide4.shape[-2:], mode="bilinear"), *refine4_in),
            f"refinement at 1/2 ({len(net.refine2.blocks)} blocks)": lambda: net.refine2(half_in, guide2),
            "whole forward": lambda: net(left, right),
        }
        print(machine_line(args.threads, f"{args.model} at {height}x{width}, best of {args.repeats}"))
        print("| stage | ms |\n|---|---:|")
        for name, call in stages.items():
            print(f"| {name} | {best_ms(call, args.repeats):.1f} |")


if __name__ == "__main__":
    main()
