"""``mipstereo evaluate``: the paper's Table 1 on your own sequences."""

from __future__ import annotations

import argparse
from pathlib import Path

from mipstereo.commands.common import (
    SEQ_HELP,
    add_fusion_arguments,
    add_model_arguments,
    check_out_folder,
    fusion_config,
    load_model_and_priors,
    parse_priors,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("sources", nargs="+", metavar="SEQ_OR_DATASET",
                        help="one or more of: " + SEQ_HELP + "; a folder of those; kitti-val:RAW_ROOT (the "
                             "paper's KITTI split, with --kitti-depth)")
    add_model_arguments(parser)
    parser.add_argument("--priors", default="none,time,gyro,time*gyro,pose,output-gp,output-ema,sgbm",
                        help="comma-separated priors and baselines (default: Table 1 plus the baselines)")
    parser.add_argument("--mode", default="smoother",
                        help="smoother, filter, fixed-lag, dense; comma-separated for several (e.g. smoother,filter) "
                             "(default: %(default)s)")
    parser.add_argument("--out", type=Path, default=None,
                        help="a new or empty folder for results.json, results.csv, failures.json, figures")
    parser.add_argument("--kitti-depth", default=None, metavar="DIR",
                        help="root of data_depth_annotated (its val/ and train/ hold the drives' GT)")
    add_fusion_arguments(parser)
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")


def run(args: argparse.Namespace) -> int:
    from mipstereo.evaluate import (
        BASELINES,
        EvaluateConfig,
        evaluate,
        format_table,
        print_failures,
        write_failures,
        write_results,
    )
    from mipstereo.sources import resolve_sources

    check_out_folder(args.out, empty=True)
    names = parse_priors(args.priors)
    modes = tuple(m.strip() for m in args.mode.split(",") if m.strip())
    fusion = fusion_config(args)
    fusions = ({},) if fusion.is_paper else ({}, fusion.as_dict())  # the paper's rows, and the asked-for ones
    config = EvaluateConfig(priors=tuple(p for p in names if p not in BASELINES), modes=modes, fusions=fusions,
                            baselines=tuple(p for p in names if p in BASELINES), batch_size=args.batch_size,
                            figures=not args.no_figures)
    sources = resolve_sources(args.sources, kitti_depth_root=args.kitti_depth)
    model, config.gp_priors = load_model_and_priors(args)
    rows, failures = evaluate(model, sources, config, out_dir=args.out)
    if not rows and not failures:  # a non-zero torchrun rank: rank 0 reports
        return 0
    print_failures(failures)
    if rows:
        print(format_table(rows))
    if args.out is not None:
        written = [write_failures(failures, args.out)]
        if rows:
            written = [*write_results(rows, args.out), *written]
        print(f"wrote {', '.join(str(p) for p in written)}")
    return 1 if failures else 0
