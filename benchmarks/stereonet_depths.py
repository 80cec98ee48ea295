"""How fast a shallower StereoNet runs: frames/s of layer-dropped depths with the default fusion.

    PYTHONPATH=src python benchmarks/stereonet_depths.py --threads 2 --rounds 4

Each depth is ``--model`` (a StereoNet) with layers dropped (``mipstereo.training.growth.shallower_state``:
untrained, so only its speed means anything). Frames/s of ``SequenceEstimator(model, "gyro", "filter",
fusion=DEFAULT_FUSION).run`` on one rendered hand-held sequence held in memory; the depths run one after
another in each round, so that the VM's drift between minutes falls on all of them alike. Reports the
median over the rounds and the median of each round's ratio to the first depth listed (the full one by
default).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from checkout_rows import machine_line
from mipstereo import models
from mipstereo.data import synthetic
from mipstereo.fusion import DEFAULT_FUSION, SequenceEstimator
from mipstereo.models import StereoNet, weights_of
from mipstereo.models.weights import remember_weights
from mipstereo.sources import parse_size
from mipstereo.training.growth import grown_state, loads_into

# tower blocks, aggregation layers, refinement blocks at 1/4 and at 1/2
DEPTHS = ["4,4,4,2", "2,3,2,1", "2,3,2,0", "2,2,2,1", "2,2,2,0"]
STAGES = ("tower", "aggregation", "refine4", "refine2")


def shallower(model: StereoNet, depth: dict[str, int]) -> StereoNet:
    """``model`` with layers dropped to ``depth``; ValueError if a stage is deeper than ``model``'s."""
    network = StereoNet(**{**model.config, "depth": depth}).eval()
    if network.config != model.config and not loads_into(model, network):
        raise ValueError(f"depth {depth} is deeper than the model's {model.depth} in some stage")
    network.load_state_dict(grown_state(model, network))
    # the estimator reads the trained priors from the model's record (its config still names the full depth:
    # only the priors matter here)
    remember_weights(network, weights_of(model))
    return network


def parse_depth(text: str) -> dict[str, int]:
    """'tower,aggregation,refine4,refine2' -> a StereoNet depth; ValueError naming the text."""
    fields = text.split(",")
    if len(fields) != len(STAGES) or not all(f.strip().isdigit() for f in fields):
        raise ValueError(f"depth {text!r}: expected four non-negative integers 'tower,aggregation,refine4,refine2'")
    return dict(zip(STAGES, (int(f) for f in fields), strict=True))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=models.DEFAULT_MODEL, help="a StereoNet at its full depth")
    parser.add_argument("--depths", default=";".join(DEPTHS),
                        help="';'-separated 'tower,aggregation,refine4,refine2'; ratios are to the first")
    parser.add_argument("--size", default="256x512", help="HxW of the rendered sequence")
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model = models.load(args.model)
    if model.name != "stereonet":
        parser.error(f"--model must be a stereonet, got a {model.name}")
    seq = synthetic.render("handheld", args.frames, size=parse_size(args.size), seed=0)
    estimators = {}
    for text in args.depths.split(";"):
        try:
            network = shallower(model, parse_depth(text))
        except ValueError as error:
            parser.error(str(error))
        estimators[text] = SequenceEstimator(network, prior="gyro", mode="filter", fusion=DEFAULT_FUSION)
        estimators[text].run(seq[:4])  # warm-up
    fps = {name: [] for name in estimators}
    for _ in range(args.rounds):
        for name, estimator in estimators.items():
            start = time.perf_counter()
            estimator.run(seq)
            fps[name].append(len(seq) / (time.perf_counter() - start))
    full = next(iter(fps))
    print(machine_line(args.threads, f"{args.model} made shallower, default fusion, {args.frames} frames at "
                                     f"{args.size}, {args.rounds} rounds"))
    print("| tower, aggregation, refine4, refine2 | parameters | frames/s per round | median | median ratio |")
    print("|---|---:|---|---:|---:|")
    for name, values in fps.items():
        ratio = statistics.median(v / f for v, f in zip(values, fps[full], strict=True))
        params = sum(p.numel() for p in estimators[name].model.parameters())
        print(f"| {name} | {params} | {', '.join(f'{v:.1f}' for v in values)} | {statistics.median(values):.1f} "
              f"| {ratio:.2f} |")


if __name__ == "__main__":
    main()
