"""``mipstereo fit-prior SEQ --model M --prior gyro [--out PRIOR.json]``: GP hyperparameters for a new camera.

A thin skin over :func:`mipstereo.fit_prior.fit_priors`; the prior file it writes
(:mod:`mipstereo.gp.prior_file`) is what ``evaluate``/``infer`` read with ``--prior-file``.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from mipstereo.commands.common import add_model_arguments, load_model_and_priors, parse_priors
from mipstereo.fit_prior import FITTABLE, INITS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("sequence", metavar="SEQ",
                        help="a folder-format sequence, a KITTI drive, a EuRoC mav0, a ROS bag (.bag, .mcap, "
                             "ROS 2 folder; 'BAG?left=TOPIC&calib=DIR') or synthetic:PRESET[:SEED[:FRAMES[:HxW]]] "
                             "(a sequence: a single pair has no time to fit)")
    add_model_arguments(parser)
    parser.add_argument("--prior", default="gyro",
                        help=f"prior kind(s), comma-separated: {', '.join(FITTABLE)} (default: %(default)s)")
    parser.add_argument("--out", type=Path, default=None, help="prior file to write (default: SEQNAME.prior.json)")
    parser.add_argument("--init", choices=INITS, default="auto",
                        help="starting hyperparameters (default: the model's prior if it has one, else latents)")
    parser.add_argument("--steps", type=int, default=300, help="Adam steps on the marginal likelihood (default: 300)")
    parser.add_argument("--lr", type=float, default=0.05,
                        help="Adam step size on the raw (softplus) parameters (default: 0.05)")
    parser.add_argument("--max-dims", type=int, default=8192,
                        help="fit on at most this many latent dimensions (a fixed random subset; all are scored; "
                             "default: 8192)")
    parser.add_argument("--levels", default="latent",
                        help="the fused levels to fit, each its own prior: latent (the paper), all, or names "
                             "comma-separated (default: %(default)s)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from mipstereo.fit_prior import FitPriorConfig, describe_prior, fit_priors
    from mipstereo.gp import save_prior_file
    from mipstereo.sources import resolve_sources

    config = FitPriorConfig(priors=tuple(parse_priors(args.prior)), init=args.init, steps=args.steps, lr=args.lr,
                            max_dims=args.max_dims, batch_size=args.batch_size, progress=not args.no_progress,
                            levels=args.levels)
    sources = resolve_sources([args.sequence])
    if len(sources) != 1:
        raise ValueError(f"{args.sequence} holds {len(sources)} sequences ({', '.join(n for n, _ in sources[:5])}"
                         f"{', ...' if len(sources) > 5 else ''}); fit-prior fits one sequence: name it")
    name, load = sources[0]
    from mipstereo.commands.common import check_out_file

    check_out_file(args.out if args.out is not None else Path(f"{name}.prior.json"))
    seq = load()
    model, model_priors = load_model_and_priors(args)
    fit = fit_priors(model, seq, config, model_priors)
    for kind, scores in fit.log_marginal_likelihood.items():
        print(f"{kind:>9}: log marginal likelihood per value {scores['initial_per_value']:.4f} -> "
              f"{scores['fitted_per_value']:.4f}   {describe_prior(fit.priors[kind])}")
    out = args.out if args.out is not None else Path(f"{name}.prior.json")
    metadata = {
        "command": shlex.join(["mipstereo", *sys.argv[1:]]),
        "sequence": name, "source": args.sequence, "frames": len(seq),
        "model": str(args.model), "latent_dims": fit.latent_dims, "fitted_dims": fit.fitted_dims,
        "steps": args.steps, "lr": args.lr, "init": args.init, "levels": args.levels, "initial": fit.initial,
        "log_marginal_likelihood": fit.log_marginal_likelihood,
    }
    save_prior_file(out, fit.priors, metadata)
    print(f"wrote {out}")
    return 0
