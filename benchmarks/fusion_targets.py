"""The fusion issue's targets on held-out stress-suite sequences: every fusion configuration against no prior.

For each of the suite's `clean`, `default` (the presets' own glare/dropout) and `faults` (glare,
dropout and a near object crossing the view) conditions, on `handheld` and `driving`, seeds
101-103 (the suite's held-out seeds), 40 frames at 128x256: the default model's disparity with no
prior and with the gyro prior fused at every level under each noise model and compensation,
filter and smoother. Each sequence is rendered and encoded once; every configuration decodes the
same codes (as `mipstereo bench` does). Prints one markdown row per condition x preset x
configuration: D1-all, EPE and TEPE, and the EPE of the frames the crossing object is in view and of
the glare/dropout frames; means over the seeds.

    PYTHONPATH=src python benchmarks/fusion_targets.py                       # ~10 min on 2 cores
    PYTHONPATH=src python benchmarks/fusion_targets.py --conditions clean --configs robust,pixel/motion
    PYTHONPATH=src python benchmarks/fusion_targets.py --seeds 201,202,203   # tuning seeds, not the suite's
    PYTHONPATH=src python benchmarks/fusion_targets.py --configs robust,learned-pixel --head-priors runs/x/model.pt
"""

from __future__ import annotations

import argparse
import platform
import warnings

import numpy as np
import torch

from mipstereo import bench, metrics, models
from mipstereo.fusion import FusionConfig, SequenceEstimator
from mipstereo.provenance import git_commit


def scores(pred: np.ndarray, seq) -> dict[str, float]:
    """D1-all %, EPE, TEPE px of a sequence, and the EPE of its crossing-object and glare/dropout frames."""
    gt = np.asarray(seq.disparity)
    kinds = seq.extras["bad_kind"]
    out = {"d1": metrics.d1_all(pred, gt), "epe": metrics.epe(pred, gt), "tepe": metrics.tepe(pred, gt)}
    for name, frames in (("occluder", kinds == "occluder"), ("faulty", (kinds == "glare") | (kinds == "dropout"))):
        out[name] = metrics.epe(pred[frames], gt[frames]) if frames.any() else np.nan
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--conditions", default="clean,default,faults")
    parser.add_argument("--presets", default="handheld,driving")
    parser.add_argument("--seeds", default="101,102,103")
    parser.add_argument("--modes", default="filter,smoother")
    parser.add_argument("--configs", default="robust,pixel,robust/rotation,pixel/rotation,robust/motion,pixel/motion",
                        help="NOISE[/COMPENSATION], comma-separated (every level fused)")
    parser.add_argument("--model", default=models.DEFAULT_MODEL,
                        help="a model name or checkpoint; its trained priors (and noise heads) are fused")
    parser.add_argument("--head-priors", default=None,
                        help="a checkpoint of the same network (a stage 2 with train_network = false) whose trained "
                             "gyro prior and noise heads the configurations with noise 'learned' or 'learned-pixel' "
                             "fuse; the others keep --model's")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    model = models.load(args.model)
    head_priors = models.trained_priors(models.load(args.head_priors)).get("gyro") if args.head_priors else None
    suite = bench.V1
    conditions = {c.name: c for c in suite.conditions}
    table: dict[tuple[str, ...], list[dict]] = {}
    for condition in args.conditions.split(","):
        for preset in args.presets.split(","):
            for seed in (int(s) for s in args.seeds.split(",")):
                seq = bench.SequenceSpec(conditions[condition], preset, seed, suite.frames, suite.size).render()
                encoded = SequenceEstimator(model, "none").encode(seq)
                try:
                    none = SequenceEstimator(model, "none").decode_encoded(seq, encoded).disparity
                    table.setdefault((condition, preset, "none", "-"), []).append(scores(none, seq))
                    for mode in args.modes.split(","):
                        for config in args.configs.split(","):
                            noise, _, compensate = config.partition("/")
                            fusion = FusionConfig("all", compensate or "none", noise)
                            gp_prior = head_priors if fusion.noise.needs_heads else None
                            pred = SequenceEstimator(model, "gyro", mode, gp_prior=gp_prior,
                                                     fusion=fusion).decode_encoded(seq, encoded)
                            table.setdefault((condition, preset, config, mode), []).append(scores(pred.disparity, seq))
                finally:
                    encoded.close()
    print(f"# {platform.machine()} {platform.processor() or ''}, torch {torch.__version__} ({args.threads} thread), "
          f"commit {git_commit(short=True)}, seeds {args.seeds}, model {args.model}"
          + (f", noise heads and their gyro prior from {args.head_priors}" if args.head_priors else ""))
    print("| condition | preset | noise/compensation | mode | D1-all % | EPE px | TEPE px | EPE occluder frames "
          "| EPE glare/dropout frames |")
    print("|---|---|---|---|---:|---:|---:|---:|---:|")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a mean over no frame of a kind
        for key, rows in table.items():
            mean = {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0]}
            cells = [f"{mean['d1']:.2f}", f"{mean['epe']:.3f}", f"{mean['tepe']:.3f}"]
            cells += ["—" if np.isnan(mean[k]) else f"{mean[k]:.2f}" for k in ("occluder", "faulty")]
            print("| " + " | ".join([*key, *cells]) + " |")


if __name__ == "__main__":
    main()
