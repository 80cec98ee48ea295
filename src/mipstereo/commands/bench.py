"""``mipstereo bench``: the stress suite (see :mod:`mipstereo.bench`)."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from mipstereo.commands.common import add_model_arguments, check_out_folder, load_model_and_priors, size_argument


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mipstereo.bench import SUITES

    parser.add_argument("--suite", default="v1", help=f"which suite: {', '.join(SUITES)} (default: v1)")
    parser.add_argument("--quick", action="store_true",
                        help="every condition once, one 10-frame sequence each (no 'long'): under a minute "
                             "on 2 CPU cores")
    add_model_arguments(parser)
    parser.add_argument("--out", type=Path, required=True,
                        help="a new or empty folder for results.json, tables/, summary.md, figures/")
    parser.add_argument("--size", type=size_argument, default=None, metavar="HxW",
                        help="override the suite's image size (e.g. for a model trained at another size)")
    parser.add_argument("--frames", type=int, default=None,
                        help="override the frames per sequence (of --quick's sequences with --quick)")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")


def run(args: argparse.Namespace) -> int:
    from mipstereo.bench import SUITES, run_suite, write_outputs

    if args.suite not in SUITES:
        raise ValueError(f"--suite {args.suite!r} is not a suite; choose one of {', '.join(SUITES)}")
    if args.frames is not None and args.frames < 3:
        raise ValueError(f"--frames must be at least 3, got {args.frames}")
    check_out_folder(args.out, empty=True)
    suite = SUITES[args.suite]
    if args.size is not None:
        suite = replace(suite, size=args.size)
    if args.frames is not None:
        suite = replace(suite, frames=args.frames, quick_frames=args.frames)
    model, priors = load_model_and_priors(args)
    specs = suite.sequences(args.quick)
    print(f"mipstereo bench {suite.name}{' --quick' if args.quick else ''}: model {args.model}, "
          f"{len(specs)} sequences at {suite.size[0]}x{suite.size[1]}", flush=True)
    result = run_suite(model, suite, quick=args.quick, gp_priors=priors, batch_size=args.batch_size, specs=specs)
    args.out.mkdir(parents=True, exist_ok=True)
    written = write_outputs(result, args.out, figures=not args.no_figures)
    print(written["summary"].read_text())
    for name, message in result.failures:
        print(f"failed {name}: {message}", file=sys.stderr)
    print(f"wrote {args.out}/results.json, failures.json, summary.md, tables/"
          f"{'' if args.no_figures else ', figures/'} in {result.meta['seconds']:.0f} s")
    return 1 if result.failures else 0
