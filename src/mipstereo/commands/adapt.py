"""``mipstereo adapt SEQ... --out M2.pt``: self-supervised fine-tuning on unlabelled pairs and sequences."""

from __future__ import annotations

import argparse
from pathlib import Path

from mipstereo.commands.common import (
    SEQ_HELP,
    add_model_arguments,
    check_out_file,
    load_model_and_priors,
    non_negative_float,
    positive_float,
    positive_int,
    size_argument,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mipstereo.adapt import AdaptConfig

    defaults = AdaptConfig()
    parser.add_argument("sources", nargs="+", metavar="SEQ",
                        help="what to adapt on, one or more of: " + SEQ_HELP + "; ground truth is never read")
    add_model_arguments(parser)
    parser.add_argument("--out", type=Path, required=True, help="the adapted checkpoint to write (M2.pt); "
                        "its card goes beside it (M2.md)")
    parser.add_argument("--steps", type=int, default=defaults.steps, help=f"Adam steps (default {defaults.steps})")
    parser.add_argument("--lr", type=positive_float, default=defaults.lr,
                        help=f"learning rate (default {defaults.lr:g})")
    parser.add_argument("--pairs-per-step", type=positive_int, default=defaults.pairs_per_step,
                        help=f"stereo pairs per Adam step (default {defaults.pairs_per_step})")
    parser.add_argument("--crop", type=size_argument, default=None, metavar="HxW",
                        help="train on random crops of this size")
    parser.add_argument("--smoothness-weight", type=non_negative_float, default=defaults.smoothness_weight,
                        help="weight of the edge-aware disparity smoothness loss (0 = off) "
                             f"(default {defaults.smoothness_weight:g})")
    parser.add_argument("--temporal-weight", type=non_negative_float, default=defaults.temporal_weight,
                        help="weight of the GP-fused temporal target (sequences only; 0 = off) "
                             f"(default {defaults.temporal_weight:g})")
    parser.add_argument("--checkpoint-every", type=positive_int, default=defaults.checkpoint_every, metavar="K",
                        help=f"write a resumable checkpoint every K steps (default {defaults.checkpoint_every})")
    parser.add_argument("--seed", type=int, default=defaults.seed,
                        help="seeds the frames and crops drawn at each step, so a resumed run draws what an "
                             f"uninterrupted one would (default {defaults.seed})")
    parser.add_argument("--threads", type=positive_int, default=None, help="CPU threads for torch (default: torch's)")
    parser.add_argument("--online", action="store_true",
                        help="adapt while inferring (MADNet-style): one pass over each sequence in order, "
                             "--steps-per-frame steps on each incoming frame; --steps is then unused")
    parser.add_argument("--steps-per-frame", type=positive_int, default=1,
                        help="Adam steps per frame with --online (default %(default)s)")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted run writing --out")
    parser.add_argument("--force", action="store_true",
                        help="replace an existing --out; discard the checkpoints of an interrupted run (OUT.adapt/) "
                             "and start afresh instead of --resume")
    parser.add_argument("--kitti-depth", default=None, metavar="DIR", help=argparse.SUPPRESS)


def run(args: argparse.Namespace) -> int:
    import torch

    from mipstereo.adapt import AdaptConfig, adapt, adapt_online, card_path
    from mipstereo.sources import resolve_sources

    check_out_file(args.out)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    config = AdaptConfig(steps=args.steps, lr=args.lr, pairs_per_step=args.pairs_per_step,
                         crop=args.crop,
                         smoothness_weight=args.smoothness_weight, temporal_weight=args.temporal_weight,
                         checkpoint_every=args.checkpoint_every, seed=args.seed)
    sequences = [load() for _, load in resolve_sources(args.sources, kitti_depth_root=args.kitti_depth)]
    if args.crop is not None:
        for (name, _), seq in zip(resolve_sources(args.sources, kitti_depth_root=args.kitti_depth), sequences,
                                  strict=True):
            if args.crop[0] > seq.size[0] or args.crop[1] > seq.size[1]:
                raise ValueError(f"--crop {args.crop[0]}x{args.crop[1]} is larger than the {seq.size[0]}x"
                                 f"{seq.size[1]} frames of {name}; give a crop within every sequence's frames")
    model, priors = load_model_and_priors(args)
    if args.online:
        if args.resume:
            raise ValueError("--online runs one causal pass and has nothing to resume; drop --resume")
        adapt_online(model, sequences, config, args.steps_per_frame, args.out, priors=priors, base_name=args.model,
                     force=args.force)
        out = args.out
    else:
        out = adapt(model, sequences, args.out, config, priors=priors, base_name=args.model, resume=args.resume,
                    force=args.force, network_batch=args.batch_size)
    print(f"wrote {out} and {card_path(out)}")
    return 0
