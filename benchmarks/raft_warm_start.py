"""An iterative network under the prior: which levels to fuse, and the warm start against iterations.

Held-out stress-suite sequences (`bench.V1`'s conditions, seeds 101-103; here `--seeds`, default 101),
rendered at the RAFT model's `--size` (default 256x512, what it was trained at), `--frames` each
(default 30: the `faults` condition's crossing object needs 30). The GP priors of every level are the
project's plug-and-play init scaled to the model's own codes (`fit-prior --init latents --steps 0`:
gamma², sigma² from the codes' mean square, ell = 3 x the median gyro-distance gap), from one unlabelled
clean calibration sequence per preset (seed 900); the model's own priors are used instead with
`--model-priors`.

Table `levels` (per condition x preset): no prior (cold, and with the `state` warm start), then the
gyro prior in `filter` and `smoother` mode fusing `context0` (the latent), `hidden0` (alone, through
`LatentSwap`), both, or every level (default noise and compensation: `FusionConfig`'s), cold; and
`filter` with the `state` warm start (at the model's own iterations; not for `hidden0` alone).
Columns: D1-all %, EPE px, TEPE px, EPE of the frames the crossing object is in view and of the
glare/dropout frames; means over the seeds.

Table `iters` (clean, per preset): no prior and the gyro prior (`filter`, every level), cold (`off`) and
warm-started (`disparity`: the previous estimate only; `state`: also the GRU's final state; moved by
the gyro's rotation, or with `/motion` by the poses' full motion), at each of `--iters` iterations:
D1-all %, EPE px, TEPE px and frames/s of the whole causal run (encode, fuse, decode) at `--size` on
`--threads` torch threads.

    OMP_NUM_THREADS=1 PYTHONPATH=src python benchmarks/raft_warm_start.py --model runs/raft/best.pt
    PYTHONPATH=src python benchmarks/raft_warm_start.py --model runs/raft/best.pt --tables iters --presets handheld
"""

from __future__ import annotations

import argparse
import platform
import time
import warnings

import numpy as np
import torch
from torch import nn

from fusion_targets import scores  # the benchmarks folder is on the path of a script run from it
from mipstereo import bench, models
from mipstereo.fit_prior import FitPriorConfig, fit_priors
from mipstereo.fusion import FusionConfig, SequenceEstimator
from mipstereo.provenance import git_commit

CALIBRATION_SEED = 900
# label -> FusionConfig levels; "hidden0" alone runs through LatentSwap (the engine takes a fused set's first
# level for the network's latent, so a set without the latent cannot be named directly)
LEVEL_SETS = {"context0": "latent", "hidden0": "latent", "context0+hidden0": ("context0", "hidden0"), "all": "all"}
SWAPPED = {"hidden0": "hidden0"}


class LatentSwap(nn.Module):
    """The same network with the skip ``level`` as its latent (and its latent as a skip), so that fusing the
    "latent" fuses that level alone; no warm start (its state names the original skips)."""

    def __init__(self, network: nn.Module, level: str):
        super().__init__()
        self.network, self.level = network, level
        self.name, self.config, self.size_multiple = f"{network.name}[{level}]", network.config, network.size_multiple
        levels = dict(network.fusion_levels)
        self.latent_name = next(iter(levels))
        self.fusion_levels = {level: levels.pop(level), **levels}

    def encode(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, dict]:
        latent, skips = self.network.encode(left, right)
        skips = dict(skips)
        swapped = skips.pop(self.level)
        return swapped, {**skips, self.latent_name: latent}

    def decode(self, latent: torch.Tensor, skips, multiscale: bool = False):
        skips = dict(skips)
        original = skips.pop(self.latent_name)
        return self.network.decode(original, {**skips, self.level: latent}, multiscale)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        return self.decode(*self.encode(left, right))


def calibrated_priors(model, preset: str, frames: int, size: tuple[int, int], own: bool) -> dict | None:
    """The gyro prior of every level (GPPrior dict with ``levels``): the latents init on a calibration sequence."""
    if own:
        return models.trained_priors(model.network if isinstance(model, LatentSwap) else model).get("gyro")
    clean = {c.name: c for c in bench.V1.conditions}["clean"]
    seq = bench.SequenceSpec(clean, preset, CALIBRATION_SEED, frames, size).render()
    config = FitPriorConfig(priors=("gyro",), init="latents", steps=0, levels="all", progress=False)
    return fit_priors(model, seq, config).priors["gyro"]


def levels_table(model, args, size) -> list[tuple[tuple[str, ...], dict]]:
    conditions = {c.name: c for c in bench.V1.conditions}
    table: dict[tuple[str, ...], list[dict]] = {}
    for preset in args.presets.split(","):
        networks = {None: model, **{level: LatentSwap(model, level) for level in SWAPPED.values()}}
        priors = {key: calibrated_priors(net, preset, args.frames, size, args.model_priors)
                  for key, net in networks.items()}
        for condition in args.conditions.split(","):
            for seed in (int(s) for s in args.seeds.split(",")):
                seq = bench.SequenceSpec(conditions[condition], preset, seed, args.frames, size).render()
                encoded = {key: SequenceEstimator(net, "none").encode(seq) for key, net in networks.items()}
                try:
                    none = SequenceEstimator(model, "none").decode_encoded(seq, encoded[None]).disparity
                    table.setdefault((condition, preset, "none", "-", "off"), []).append(scores(none, seq))
                    warm = SequenceEstimator(model, "none", warm_start="state").run(seq).disparity
                    table.setdefault((condition, preset, "none", "-", "state"), []).append(scores(warm, seq))
                    for label, levels in LEVEL_SETS.items():
                        key = SWAPPED.get(label)
                        fusion = FusionConfig.with_defaults(levels)
                        for mode in ("filter", "smoother"):
                            est = SequenceEstimator(networks[key], "gyro", mode, gp_prior=priors[key], fusion=fusion)
                            pred = est.decode_encoded(seq, encoded[key]).disparity
                            table.setdefault((condition, preset, label, mode, "off"), []).append(scores(pred, seq))
                        if key is None:
                            est = SequenceEstimator(model, "gyro", "filter", gp_prior=priors[key], fusion=fusion,
                                                    warm_start="state")
                            table.setdefault((condition, preset, label, "filter", "state"), []).append(
                                scores(est.run(seq).disparity, seq))
                finally:
                    for codes in encoded.values():
                        codes.close()
    return list(table.items())


def iters_table(model, args, size) -> list[tuple[tuple[str, ...], dict]]:
    clean = {c.name: c for c in bench.V1.conditions}["clean"]
    table: dict[tuple[str, ...], list[dict]] = {}
    for preset in args.presets.split(","):
        priors = calibrated_priors(model, preset, args.frames, size, args.model_priors)
        for seed in (int(s) for s in args.seeds.split(",")):
            seq = bench.SequenceSpec(clean, preset, seed, args.frames, size).render()
            for prior, warms in (("none", args.warms.split(",")), ("gyro", args.gyro_warms.split(","))):
                for iters in (int(i) for i in args.iters.split(",")):
                    for label in (w for w in warms if w):
                        warm, _, compensate = label.partition("/")
                        est = SequenceEstimator(model, prior, "filter", gp_prior=priors if prior == "gyro" else None,
                                                iters=iters, warm_start=warm, compensate=compensate or None)
                        start = time.perf_counter()
                        pred = est.run(seq).disparity
                        fps = len(seq) / (time.perf_counter() - start)
                        row = {**scores(pred, seq), "fps": fps}
                        table.setdefault((preset, prior, str(iters), label), []).append(row)
    return list(table.items())


def mean(rows: list[dict]) -> dict[str, float]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a mean over no frame of a kind
        return {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", required=True,
                        help="a RAFT-style checkpoint (models.load), e.g. a training run's best.pt")
    parser.add_argument("--tables", default="iters,levels")
    parser.add_argument("--conditions", default="clean,faults", help="of the levels table")
    parser.add_argument("--presets", default="handheld,driving")
    parser.add_argument("--seeds", default="101")
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--size", default="256x512", help="HxW px")
    parser.add_argument("--iters", default="1,2,3,4,7,12", help="of the iters table")
    parser.add_argument("--warms", default="off,disparity,state,state/motion",
                        help="of the iters table, prior none: WARM[/COMPENSATION] (motion: the poses' full motion)")
    parser.add_argument("--gyro-warms", default="off,state", help="of the iters table, prior gyro (as --warms)")
    parser.add_argument("--model-priors", action="store_true", help="the checkpoint's priors, not the latents init")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    height, width = (int(v) for v in args.size.lower().split("x"))
    torch.set_num_threads(args.threads)
    model = models.load(args.model)
    meta = (models.weights_of(model).metadata or {}) if models.weights_of(model) else {}
    header = (f"# {platform.node()} {platform.machine()}, torch {torch.__version__} ({args.threads} thread), "
              f"commit {git_commit(short=True)}, model {args.model} (step {meta.get('best_step', '?')}, val D1 "
              f"{meta.get('best_d1_all', float('nan')):.1f} %), seeds {args.seeds}, calibration seed "
              f"{CALIBRATION_SEED}, priors {'the model' if args.model_priors else 'latents init'}, "
              f"{args.frames} frames at {height}x{width}, default iters {getattr(model, 'iters', '?')}")
    for name in args.tables.split(","):
        if name == "iters":
            rows = iters_table(model, args, (height, width))
            print(header)
            print("| preset | prior | iters | warm start | D1-all % | EPE px | TEPE px | frames/s |")
            print("|---|---|---:|---|---:|---:|---:|---:|")
            for key, values in rows:
                m = mean(values)
                print("| " + " | ".join([*key, f"{m['d1']:.2f}", f"{m['epe']:.3f}", f"{m['tepe']:.3f}",
                                         f"{m['fps']:.2f}"]) + " |", flush=True)
        elif name == "levels":
            rows = levels_table(model, args, (height, width))
            print(header)
            print("| condition | preset | levels | mode | warm start | D1-all % | EPE px | TEPE px "
                  "| EPE occluder frames | EPE glare/dropout frames |")
            print("|---|---|---|---|---|---:|---:|---:|---:|---:|")
            for key, values in rows:
                m = mean(values)
                cells = [f"{m['d1']:.2f}", f"{m['epe']:.3f}", f"{m['tepe']:.3f}"]
                cells += ["—" if np.isnan(m[k]) else f"{m[k]:.2f}" for k in ("occluder", "faulty")]
                print("| " + " | ".join([*key, *cells]) + " |", flush=True)
        else:
            parser.error(f"--tables: unknown table {name!r}; expected iters, levels")


if __name__ == "__main__":
    main()
