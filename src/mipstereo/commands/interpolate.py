"""``mipstereo interpolate INIT TUNED --alpha A --out M.pt``: WiSE-FT weight interpolation of a fine-tune."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("init", help="the network the fine-tune started from: a checkpoint or bundled model name")
    parser.add_argument("tuned", help="the fine-tuned network (same architecture, or grown from init)")
    parser.add_argument("--alpha", type=float, default=0.5, help="0 = init, 1 = tuned (default 0.5, WiSE-FT's)")
    parser.add_argument("--out", type=Path, required=True, help="the checkpoint to write")
    parser.add_argument("--force", action="store_true", help="replace an existing --out")


def run(args: argparse.Namespace) -> int:
    from mipstereo.commands.common import check_out_file
    from mipstereo.training.interpolate import write_interpolated

    check_out_file(args.out)
    command = shlex.join(["mipstereo", *sys.argv[1:]])
    path = write_interpolated(args.init, args.tuned, args.alpha, args.out, command=command, force=args.force)
    print(f"wrote {path}: (1 - {args.alpha:g}) x {args.init} + {args.alpha:g} x {args.tuned}")
    return 0
