"""How fast a shallower StereoNet runs: frames/s of layer-dropped depths with the default fusion.

    PYTHONPATH=src python benchmarks/stereonet_depths.py --threads 2 --rounds 4

Each depth is ``--model`` (a StereoNet) with layers dropped (``mipstereo.training.growth.shallower_state``:
untrained, so only its speed means anything). Frames/s of ``SequenceEstimator(model, "gyro", "filter",
fusion=DEFAULT_FUSION).run`` on one rendered hand-held sequence held in memory; the depths run one after
another in each round, so that the VM's drift between minutes falls on all of them alike. Reports the
median over the rounds and the median of each round's ratio to the first depth listed (the full one by
default). With ``--accuracy``, also each depth's D1-all (%, no prior) on held-out hand-held and street
sequences (seed 201, 8 frames at ``--size``) as it is, before any fine-tune: how much of the function
dropping those layers keeps.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from checkout_rows import machine_line
from mipstereo import metrics, models
from mipstereo.commands.common import positive_int
from mipstereo.data import synthetic
from mipstereo.fusion import DEFAULT_FUSION, SequenceEstimator
from mipstereo.models import StereoNet, weights_of
from mipstereo.models.weights import remember_weights
from mipstereo.sources import parse_size
from mipstereo.training.growth import grown_state, loads_into

# tower blocks, aggregation layers, refinement blocks at 1/4 and at 1/2
DEPTHS = ["4,4,4,2", "2,3,2,1", "2,3,2,0", "2,2,2,1", "2,2,2,0"]
STAGES = ("tower", "aggregation", "refine4", "refine2")
ACCURACY_PRESETS = ("handheld", "driving")


def shallower(model: StereoNet, depth: dict[str, int]) -> StereoNet:
    """``model`` with layers dropped to ``depth``; ValueError if a stage is deeper than ``model``'s."""
    network = StereoNet(**{**model.config, "depth": depth}).eval()
    if not loads_into(model, network):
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
    parser.add_argument("--threads", type=positive_int, default=torch.get_num_threads())
    parser.add_argument("--accuracy", action="store_true", help="also D1-all of each depth before any fine-tune")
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
    held_out = {preset: synthetic.render(preset, 8, size=parse_size(args.size), seed=201)
                for preset in ACCURACY_PRESETS} if args.accuracy else {}
    accuracy_columns = "".join(f" {preset} D1 % |" for preset in held_out)
    print(f"| tower, aggregation, refine4, refine2 | parameters | frames/s per round | median | median ratio |"
          f"{accuracy_columns}")
    print("|---|---:|---|---:|---:|" + "---:|" * len(held_out))
    for name, values in fps.items():
        ratio = statistics.median(v / f for v, f in zip(values, fps[full], strict=True))
        network = estimators[name].model
        params = sum(p.numel() for p in network.parameters())
        d1 = "".join(f" {d1_without_prior(network, seq):.1f} |" for seq in held_out.values())
        print(f"| {name} | {params} | {', '.join(f'{v:.1f}' for v in values)} | {statistics.median(values):.1f} "
              f"| {ratio:.2f} |{d1}")


def d1_without_prior(network: StereoNet, seq) -> float:
    """D1-all % of ``network``'s per-frame disparities on ``seq`` (pooled over its frames)."""
    return metrics.d1_all(SequenceEstimator(network, prior="none").run(seq).disparity, np.asarray(seq.disparity))


if __name__ == "__main__":
    main()
