"""``mipstereo infer``: disparity, depth, previews and a video for a sequence (trust maps for per-pixel noise)."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from mipstereo.commands.common import (
    SEQ_HELP,
    add_fusion_arguments,
    add_model_arguments,
    check_new_file,
    check_out_folder,
    check_outputs_apart,
    fusion_config,
    load_model_and_priors,
    positive_int,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", metavar="SEQ", help=SEQ_HELP)
    add_model_arguments(parser, batch_size=None, batch_size_help="4 / --workers")
    parser.add_argument("--prior", default="gyro",
                        help="none, time, gyro, time*gyro, pose, pose-full; a single stereo pair runs with none "
                             "(default: %(default)s)")
    parser.add_argument("--mode", default="filter", choices=["filter", "smoother", "fixed-lag", "dense"],
                        help="filter is causal and streams (default: %(default)s)")
    parser.add_argument("--lag", type=int, default=None, help="look-ahead frames for --mode fixed-lag (required there)")
    add_fusion_arguments(parser)
    _add_decoder_arguments(parser)
    parser.add_argument("--out", type=Path, required=True,
                        help="output folder (never the input, inside it, or holding it)")
    parser.add_argument("--depth", choices=["png", "npy"], default=None,
                        help="also write depth: png = uint16 millimetres, npy = float32 metres (default: no depth)")
    parser.add_argument("--no-previews", action="store_true", help="skip the colour PNGs")
    parser.add_argument("--no-video", action="store_true", help="skip video.mp4")
    parser.add_argument("--rerun", type=Path, default=None, metavar="FILE.rrd",
                        help="also write a Rerun recording (images, disparity, depth, 3-D points, gyro; the "
                             "trust map with --noise pixel or learned-pixel); "
                             "needs pip install 'mipstereo[rerun]'; an existing file is replaced only with --force")
    parser.add_argument("--bag-out", type=Path, default=None, metavar="OUT.mcap",
                        help="also write a ROS bag (.mcap, .bag, or a ROS 2 bag folder) of the fused disparity "
                             "(stereo_msgs/DisparityImage), depth (32FC1) and posterior variance (with --noise "
                             "pixel also the trust map, 32FC1), stamped like the input frames; a name without a "
                             "suffix is a ROS 2 bag folder. An existing "
                             "target is replaced only with --force, and a folder only if it is itself a ROS 2 "
                             "bag (metadata.yaml): any other folder is never deleted")
    parser.add_argument("--workers", type=_workers, default=None,
                        help="network threads, each on a batch of frames, sharing the torch threads: the same "
                             "output, more frames/s on a multi-core CPU; W workers at batch B read (2W - 1) B "
                             "frames ahead (default: 2 on a CPU with 2 or more threads, else 1)")
    parser.add_argument("--kitti-depth", default=None, metavar="DIR", help="root of data_depth_annotated")
    parser.add_argument("--force", action="store_true",
                        help="write into a non-empty --out; replace an existing --bag-out or --rerun")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")


def _add_decoder_arguments(parser: argparse.ArgumentParser) -> None:
    """--iters, --warm-start / --no-warm-start: an iterative decoder's (a network declaring warm_start_stride)."""
    from mipstereo.fusion import WarmStart
    from mipstereo.fusion.warm_start import WARM_START_DEFAULT, WARM_START_ON

    kinds = [kind.value for kind in WarmStart if kind is not WarmStart.OFF]
    parser.add_argument("--iters", type=positive_int, default=None, metavar="N",
                        help="iterations of an iterative decoder (RAFT-Stereo) (default: the model's own)")
    parser.add_argument("--warm-start", nargs="?", const=WARM_START_ON.value, default=None, choices=kinds,
                        metavar="{" + ",".join(kinds) + "}",
                        help="in the causal path (--mode filter or --prior none), start each frame's iterations "
                             "from the previous frame's result moved by the camera: disparity (the estimate), "
                             f"state (the estimate and the GRU's state; bare --warm-start: {WARM_START_ON}); an "
                             "iterative decoder only (default: "
                             f"{WARM_START_DEFAULT} for networks that support it)")
    parser.add_argument("--no-warm-start", dest="warm_start", action="store_const", const=WarmStart.OFF.value,
                        help="start every frame's iterations cold, as the network was trained")


def _workers(text: str) -> int:
    from mipstereo.fusion.workers import checked_workers

    try:
        return checked_workers(int(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None


def run(args: argparse.Namespace) -> int:
    from mipstereo.bag_writer import check_bag_target
    from mipstereo.fusion import NO_PRIOR, get_prior
    from mipstereo.fusion.workers import default_batch_size, default_workers
    from mipstereo.infer import InferConfig, infer
    from mipstereo.models import input_size_warning
    from mipstereo.rectification import rectification_warning
    from mipstereo.sources import missing_motion, resolve_sources, source_paths

    check_out_folder(args.out)
    inputs = [*source_paths(args.source, args.kitti_depth),
              *(Path(p) for p in (args.model, args.checkpoint, args.prior_file) if p and Path(p).exists())]
    check_outputs_apart(inputs, {"--out": args.out, "--bag-out": args.bag_out, "--rerun": args.rerun})
    check_outputs_apart([args.out], {"--bag-out": args.bag_out, "--rerun": args.rerun}, inside_ok=True,
                        what="--out")
    if args.bag_out is not None:
        check_bag_target(args.bag_out, overwrite=args.force)
    check_new_file(args.rerun, "--rerun", args.force)
    sources = resolve_sources([args.source], kitti_depth_root=args.kitti_depth, streamed=True)
    if len(sources) != 1:
        raise ValueError(f"{args.source} holds {len(sources)} sequences; infer takes one (pick a sub-folder)")
    fusion = fusion_config(args, args.prior)  # a bad fusion option fails before the model is read
    model, gp_priors = load_model_and_priors(args)
    workers = args.workers if args.workers is not None else default_workers(next(model.parameters()).device)
    config = InferConfig(prior=args.prior, mode=args.mode, lag=args.lag, **fusion.as_dict(),
                         depth=args.depth,
                         previews=not args.no_previews, video=not args.no_video,
                         batch_size=args.batch_size if args.batch_size is not None else default_batch_size(workers),
                         workers=workers, iters=args.iters, warm_start=args.warm_start,
                         resume=args.resume, force=args.force, rerun=args.rerun,
                         bag_out=args.bag_out)
    _, load = sources[0]
    seq = load()
    if len(seq) == 1 and get_prior(args.prior).fuses:
        # one pair: nothing to fuse across time (a 'time' prior would only shrink it towards the prior mean)
        print(f"note: {seq.name} is a single stereo pair: no temporal prior to fuse, running with "
              f"--prior {NO_PRIOR.name}", file=sys.stderr)
        args.prior = NO_PRIOR.name
        config = replace(config, prior=NO_PRIOR.name, **fusion_config(args, NO_PRIOR.name).as_dict())
    reason = missing_motion(seq, args.prior)
    if reason is not None:
        raise ValueError(reason)
    for warning in (input_size_warning(model, seq.size), rectification_warning(seq.left, seq.right)):
        if warning:
            print(f"mipstereo infer: warning: {warning}", file=sys.stderr)
    record = infer(model, seq, args.out, config, gp_prior=gp_priors.get(args.prior), model_name=args.model)
    print(f"wrote {record['frames_done']} frames to {args.out}")
    return 0
