"""``mipstereo convert SEQ --out DIR``: any sequence source (a bag, EuRoC, KITTI, ...) in the folder format."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", metavar="SEQ",
                        help="a ROS bag (.bag, .mcap, ROS 2 folder; options as BAG?left=TOPIC&calib=DIR), a EuRoC "
                             "mav0, a KITTI drive, a folder-format sequence or synthetic:PRESET[:SEED...]")
    parser.add_argument("--out", type=Path, required=True, help="the sequence folder to write")
    parser.add_argument("--force", action="store_true",
                        help="replace a non-empty --out (never the input, a folder inside it or holding it)")
    parser.add_argument("--kitti-depth", default=None, metavar="DIR", help="root of data_depth_annotated")


def run(args: argparse.Namespace) -> int:
    from mipstereo.commands.common import check_out_folder, check_outputs_apart
    from mipstereo.data import folder
    from mipstereo.sources import resolve_sources, source_paths

    check_out_folder(args.out)
    check_outputs_apart(source_paths(args.source, args.kitti_depth), {"--out": args.out})
    if args.out.is_dir() and any(args.out.iterdir()) and not args.force:
        raise FileExistsError(f"--out {args.out} is not empty; pass --force to replace it")
    sources = resolve_sources([args.source], kitti_depth_root=args.kitti_depth)
    if len(sources) != 1:
        raise ValueError(f"{args.source} holds {len(sources)} sequences; convert takes one (pick a sub-folder)")
    _, load = sources[0]
    seq = load()
    folder.save(seq, args.out, overwrite=args.force, progress=True)
    print(f"wrote {len(seq)} frames to {args.out}")
    return 0
