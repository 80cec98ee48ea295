"""``mipstereo fit-prior SEQ --model M --prior gyro [--out PRIOR.json]``: GP hyperparameters for a new camera.

Encodes the sequence once with the network, then fits γ², ℓ, σ² of each named prior by maximising
the GP marginal likelihood of the latent codes (``gp.fit_prior``; no ground truth needed) and writes
a prior file (:mod:`mipstereo.gp.prior_file`) that ``evaluate``/``infer`` read with ``--prior-file``.

The start point (``--init``): ``auto`` takes the model's own trained prior of that kind (or the one
in ``--prior-file``) when it has one and otherwise scales the published values to the latents
(:mod:`mipstereo.training.prior_init`); ``model``, ``latents`` and ``published`` force one.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import numpy as np
import torch

from mipstereo.commands.common import add_model_arguments, parse_priors, pick_device

FITTABLE = ("time", "gyro", "pose", "time*gyro")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("sequence", metavar="SEQ",
                        help="a sequence folder, KITTI drive, EuRoC mav0, ROS bag ('BAG?left=TOPIC&calib=DIR') or "
                             "synthetic:PRESET[:SEED[:FRAMES[:HxW]]]")
    add_model_arguments(parser)
    parser.add_argument("--prior", default="gyro", help=f"prior kind(s), comma-separated: {', '.join(FITTABLE)}")
    parser.add_argument("--out", type=Path, default=None, help="prior file to write (default: SEQNAME.prior.json)")
    parser.add_argument("--init", choices=("auto", "model", "latents", "published"), default="auto",
                        help="starting hyperparameters (default: the model's prior if it has one, else latents)")
    parser.add_argument("--steps", type=int, default=300, help="Adam steps on the marginal likelihood")
    parser.add_argument("--lr", type=float, default=0.05, help="Adam step size on the raw (softplus) parameters")
    parser.add_argument("--max-dims", type=int, default=8192,
                        help="fit on at most this many latent dimensions (a fixed random subset; all are scored)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def _load_model(args: argparse.Namespace) -> tuple[torch.nn.Module, dict[str, dict]]:
    from mipstereo import models
    from mipstereo.commands.common import load_model_and_priors

    if hasattr(models, "load_with_priors"):
        return load_model_and_priors(args)
    # until models.load_with_priors exists: models.load attaches the checkpoint's priors
    model = models.load(args.model, checkpoint=args.checkpoint)
    priors = dict(getattr(model, "priors", {}) or {})
    if args.prior_file is not None:
        from mipstereo.gp import load_prior_file

        priors.update(load_prior_file(args.prior_file))
    return model.to(pick_device(args.device)).eval(), priors


def run(args: argparse.Namespace) -> int:
    from mipstereo import gp
    from mipstereo.fusion import SequenceEstimator, prior_inputs
    from mipstereo.gp import save_prior_file
    from mipstereo.sources import resolve_sources

    kinds = parse_priors(args.prior)
    for kind in kinds:
        if kind not in FITTABLE:
            raise ValueError(f"--prior {kind!r}: fit-prior fits {', '.join(FITTABLE)} (none has nothing to fit, "
                             "pose-full is dense-only)")
    if args.steps < 0 or args.lr <= 0 or args.max_dims < 1:
        raise ValueError("--steps must be >= 0, --lr > 0 and --max-dims >= 1")
    sources = resolve_sources([args.sequence])
    if len(sources) != 1:
        raise ValueError(f"{args.sequence} holds {len(sources)} sequences ({', '.join(n for n, _ in sources[:5])}"
                         f"{', ...' if len(sources) > 5 else ''}); fit-prior fits one sequence: name it")
    name, load = sources[0]
    seq = load()
    if len(seq) < 2:
        raise ValueError(f"sequence {name!r} has {len(seq)} frame(s); fitting a temporal prior needs at least 2")
    model, model_priors = _load_model(args)
    estimator = SequenceEstimator(model, "none", batch_size=args.batch_size)
    with torch.no_grad():
        encoded = estimator.encode(seq, progress=not args.no_progress)
    try:
        y = encoded.store.latents.to(torch.float64).clone()
    finally:
        encoded.close()
    subset = y
    if y.shape[1] > args.max_dims:
        columns = np.sort(np.random.default_rng(0).choice(y.shape[1], args.max_dims, replace=False))
        subset = y[:, torch.from_numpy(columns)]
    fitted, report, starts = {}, {}, {}
    for kind in kinds:
        inputs = torch.as_tensor(prior_inputs(seq, kind), dtype=torch.float64)
        start = _start(args.init, kind, model_priors, y, inputs)
        prior = gp.fit_prior(subset, inputs, start, steps=args.steps, lr=args.lr, progress=not args.no_progress)
        with torch.no_grad():
            before = float(gp.log_marginal_likelihood(y, inputs, start.kernel, start.noise_var)) / y.numel()
            after = float(gp.log_marginal_likelihood(y, inputs, prior.kernel, prior.noise_var)) / y.numel()
        fitted[kind], starts[kind] = prior.to_dict(), start.to_dict()
        report[kind] = {"initial_per_value": before, "fitted_per_value": after}
        print(f"{kind:>9}: log marginal likelihood per value {before:.4f} -> {after:.4f}   {_describe(fitted[kind])}")
    out = args.out if args.out is not None else Path(f"{name}.prior.json")
    metadata = {
        "command": shlex.join(["mipstereo", *sys.argv[1:]]),
        "sequence": name, "source": args.sequence, "frames": len(seq),
        "model": str(args.model), "latent_dims": int(y.shape[1]), "fitted_dims": int(subset.shape[1]),
        "steps": args.steps, "lr": args.lr, "init": args.init, "initial": starts,
        "log_marginal_likelihood": report,
    }
    save_prior_file(out, fitted, metadata)
    print(f"wrote {out}")
    return 0


def _start(init: str, kind: str, model_priors: dict[str, dict], y: torch.Tensor, inputs: torch.Tensor):
    """The starting GPPrior of ``kind`` for ``--init`` (see the module docstring)."""
    from mipstereo import gp
    from mipstereo.fusion import default_prior
    from mipstereo.training.config import Stage2Config
    from mipstereo.training.prior_init import prior_from_latents

    if init in ("auto", "model") and kind in model_priors:
        return gp.GPPrior.from_dict(model_priors[kind])
    if init == "model":
        raise ValueError(f"--init model: the model has no trained {kind!r} prior (it has: "
                         f"{', '.join(model_priors) or 'none'}); use --init latents")
    if init == "published":
        return default_prior(kind)
    second_moment = float(y.pow(2).mean())
    return prior_from_latents(kind, second_moment, [inputs.numpy()], Stage2Config().lengthscale_spacings)


def _describe(d: dict) -> str:
    if d["kernel"] == "product":
        parts = [f"factor {i}: γ²={f['magnitude']:.4g} ℓ={f['lengthscale']:.4g}" for i, f in enumerate(d["factors"])]
        return ", ".join(parts) + f", σ²={d['noise_var']:.4g}"
    return f"γ²={d['magnitude']:.4g} ℓ={d['lengthscale']:.4g} σ²={d['noise_var']:.4g}"
