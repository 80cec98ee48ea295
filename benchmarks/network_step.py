"""A DispNetC training step and inference pass, timed: the network's own cost, without data or fusion.

Seconds of one stage-1 training step (forward with the multiscale outputs, L1 loss, backward, Adam)
on a batch of random pairs, and of a forward pass without gradients, best of ``--repeats`` after a
warm-up; one table row per call. To compare two versions of the network code on the same machine,
run it alternately from each checkout, naming the model (the default is the checkout's own
``DEFAULT_MODEL``, which may differ between them):

    PYTHONPATH=OLD/src python benchmarks/network_step.py --threads 1 --model dispnetc-small-flying-wise
    PYTHONPATH=src python benchmarks/network_step.py --threads 1 --model dispnetc-small-flying-wise

The renderer must keep up with this step (``benchmarks/render_speed.py``; issue 12: >= 2x).
"""

from __future__ import annotations

import argparse
import time

import torch

from checkout_rows import header, row
from mipstereo import models
from mipstereo.commands.common import positive_int
from mipstereo.sources import parse_size


def best_seconds(run, repeats: int) -> float:
    """The fastest of ``repeats`` calls of ``run`` after one warm-up call, in s."""
    run()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=models.DEFAULT_MODEL, help="a bundled model name or checkpoint")
    parser.add_argument("--size", default="256x512", help="HxW of the pairs")
    parser.add_argument("--batch-size", type=int, default=4, help="pairs per step (the recipes' stage 1: 4)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=positive_int, default=torch.get_num_threads())
    parser.add_argument("--header", action="store_true", help="print the machine and the table header first")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    height, width = parse_size(args.size)
    generator = torch.Generator().manual_seed(0)
    left, right = (torch.rand(args.batch_size, 3, height, width, generator=generator) for _ in range(2))
    target = 40.0 * torch.rand(args.batch_size, height, width, generator=generator)
    network = models.load(args.model)
    optimizer = torch.optim.Adam(network.parameters(), lr=1e-6)

    def train_step() -> None:
        network.train()
        outputs = network.decode(*network.encode(left, right), multiscale=True)
        loss = (outputs[0] - target).abs().mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    def forward() -> None:
        network.eval()
        with torch.no_grad():
            network(left, right)

    step_s, forward_s = best_seconds(train_step, args.repeats), best_seconds(forward, args.repeats)
    if args.header:
        print(header(args.threads, f"{args.model}, batch {args.batch_size} at {args.size}",
                     ["training step s", "steps/s", "forward s", "pairs/s"]))
    print(row([f"{step_s:.3f}", f"{1 / step_s:.2f}", f"{forward_s:.3f}", f"{args.batch_size / forward_s:.1f}"]),
          flush=True)


if __name__ == "__main__":
    main()
