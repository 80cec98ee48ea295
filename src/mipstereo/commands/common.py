"""Arguments and helpers that several sub-commands share."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

# What a SEQ argument may be (mipstereo.sources), for the sub-commands' help.
SEQ_HELP = ("a folder-format sequence, a KITTI drive, a EuRoC mav0, a ROS bag (.bag, .mcap, ROS 2 folder; "
            "options as 'BAG?left=TOPIC&calib=DIR'), a single stereo pair (a folder with im0.png + im1.png, "
            "left.png + right.png, or NAMEL.jpg + NAMER.jpg; middlebury:DIR:SCALE resizes it), or "
            "synthetic:PRESET[:SEED[:FRAMES[:HxW]]]")


def add_model_arguments(parser: argparse.ArgumentParser, batch_size: int | None = 4,
                        batch_size_help: str = "%(default)s") -> None:
    """--model, --checkpoint, --prior-file, --device, --batch-size (default ``batch_size``; None lets the
    command choose, which ``batch_size_help`` then describes)."""
    from mipstereo.models.weights import DEFAULT_MODEL

    parser.add_argument("--model", default=DEFAULT_MODEL,
                        help=f"a bundled model name, a mipstereo checkpoint, or an architecture with --checkpoint: "
                             f"psmnet, raft-stereo, raft-stereo-realtime "
                             f"(default: {DEFAULT_MODEL})")
    parser.add_argument("--checkpoint", default=None,
                        help="a weights file for --model ARCHITECTURE: an official PSMNet or RAFT-Stereo release "
                             "(e.g. raftstereo-middlebury.pth, raftstereo-realtime.pth) or a mipstereo checkpoint")
    parser.add_argument("--prior-file", type=Path, default=None,
                        help="hyperparameters from 'mipstereo fit-prior' (override the model's)")
    parser.add_argument("--device", default=None, help="cpu, cuda, cuda:1, ... (default: cuda if available)")
    parser.add_argument("--batch-size", type=positive_int, default=batch_size,
                        help=f"frames per network batch (default: {batch_size_help})")


def add_fusion_arguments(parser: argparse.ArgumentParser) -> None:
    """--levels, --compensate, --noise: the fusion configuration (mipstereo.fusion.FusionConfig)."""
    from mipstereo.fusion import COMPENSATIONS, DEFAULT_FUSION, NOISE_MODELS

    default = DEFAULT_FUSION.as_dict()
    parser.add_argument("--levels", default=default["levels"],
                        help="the network levels fused: latent (the paper's bottleneck), all, or names "
                             "comma-separated (default: %(default)s)")
    parser.add_argument("--compensate", choices=COMPENSATIONS, default=None,
                        help="warp each level's state by the camera rotation between frames (gyro, else poses) "
                             f"(default: {default['compensate']})")
    parser.add_argument("--noise", choices=NOISE_MODELS, default=None,
                        help="trust in each frame: fixed, robust (distrust frames whose innovation is far above "
                             "the others'), pixel (per-pixel trust: distrust a frame whose median pixel disagrees, "
                             "follow the frame where it disagrees locally: moving objects, disocclusions), learned "
                             "(the model's trained per-frame noise heads), learned-pixel (its trained per-pixel "
                             "trust heads: pixel's noise and jumps times a learned per-pixel factor) "
                             f"(default: {default['noise']}; fixed for the dense-only pose-full)")


def fusion_config(args: argparse.Namespace, prior: str | None = None):
    """The FusionConfig of the parsed --levels/--compensate/--noise. Left out, --compensate and --noise
    take the default fusion's values, except for a dense-only ``prior`` (pose-full), which has neither:
    it then fuses with fixed noise and says so."""
    from mipstereo.fusion import DEFAULT_FUSION, FusionConfig, get_prior

    dense_only = prior is not None and get_prior(prior).fuses and not get_prior(prior).markovian
    config = FusionConfig.with_defaults(args.levels, args.compensate, args.noise, markovian=not dense_only)
    if dense_only and args.noise is None and config.noise != DEFAULT_FUSION.noise:
        print(f"note: prior {prior!r} is dense-only: fusing with --noise {config.noise}", file=sys.stderr)
    return config


def check_out_folder(out: Path | None, flag: str = "--out", empty: bool = False) -> None:
    """Refuse ``--out`` at once (before any work) when it, or the nearest existing path above it, is a file;
    with ``empty``, also when it is a folder that already holds something (results are never mixed)."""
    if out is None:
        return
    existing = next((p for p in (out, *out.parents) if p.exists()), None)
    if existing is not None and not existing.is_dir():
        where = "is a file" if existing == out else f"cannot be made: {existing} is a file"
        raise FileExistsError(f"{flag} {out} {where}; give a folder (new or empty) for the outputs")
    if existing is not None:
        check_writable_folder(existing, flag, out)
    if empty and out.is_dir() and any(out.iterdir()):
        raise FileExistsError(f"{flag} {out} is not empty; choose a new folder (results are never mixed "
                              "with an earlier run's)")


def check_out_file(out: Path | None, flag: str = "--out") -> None:
    """Refuse, before any work, a file output that is an existing folder, or whose folder is missing or
    not writable (so the error comes at once and names the user's path, not a temporary name)."""
    if out is None:
        return
    if out.is_dir():
        raise IsADirectoryError(f"{flag} {out} is a folder; give a file name (a folder is never replaced)")
    check_writable_folder(out.parent if str(out.parent) else Path("."), flag, out)


def check_writable_folder(folder: Path, flag: str, out: Path) -> None:
    """Refuse ``out`` when the nearest existing folder at or above ``folder`` is not writable."""
    existing = next((p for p in (folder, *folder.parents) if p.exists()), None)
    if existing is not None and existing.is_dir() and not os.access(existing, os.W_OK | os.X_OK):
        raise PermissionError(f"{flag} {out}: cannot write in {existing} (permission denied)")


def check_outputs_apart(inputs: list[Path], outputs: dict[str, Path | None], *, inside_ok: bool = False,
                        what: str = "the input") -> None:
    """Refuse, before any work and whatever ``--force`` says, an output (``{flag: path}``) that is one of
    ``inputs``, lies inside one or holds one: writing it would replace, delete or mix into what is read.
    With ``inside_ok`` an output may lie inside an input (a bag file inside ``--out``)."""
    for flag, out in outputs.items():
        if out is None:
            continue
        real_out = Path(os.path.realpath(out))
        for source in inputs:
            real_source = Path(os.path.realpath(source))
            if real_out == real_source:
                relation = "is"
            elif real_source in real_out.parents and not inside_ok:
                relation = "lies inside"
            elif real_out in real_source.parents:
                relation = "holds"
            else:
                continue
            why = "an output never replaces an input, even with --force" if what == "the input" else \
                "one output would replace the other"
            raise ValueError(f"{flag} {out} {relation} {what} {source}; write it somewhere else ({why})")


def check_new_file(path: Path | None, flag: str, force: bool) -> None:
    """Refuse an existing ``path`` without ``--force``, and a folder in place of the file even with it."""
    if path is None or not (path.exists() or path.is_symlink()):
        return
    if path.is_dir():
        raise FileExistsError(f"{flag} {path} is a folder; give a file name (a folder is never replaced)")
    if not force:
        raise FileExistsError(f"{flag} {path} exists; pass --force to replace it")


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (argparse names the flag in its error)."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def _finite_number(text: str, positive: bool) -> float:
    """argparse type: a finite number >= 0 (``positive``: > 0)."""
    import math

    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and (value > 0 if positive else value >= 0)):
        raise argparse.ArgumentTypeError(f"expected a finite number {'>' if positive else '>='} 0, got {text!r}")
    return value


def non_negative_float(text: str) -> float:
    """argparse type: a finite number >= 0."""
    return _finite_number(text, positive=False)


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    return _finite_number(text, positive=True)


def size_argument(text: str) -> tuple[int, int]:
    """argparse type for HxW: :func:`mipstereo.sources.parse_size` with argparse's error type."""
    from mipstereo.sources import parse_size

    try:
        return parse_size(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def parse_priors(text: str) -> list[str]:
    names = [p.strip() for p in text.split(",") if p.strip()]
    if not names:
        raise ValueError("--priors is empty; give e.g. none,time,gyro")
    return names


def pick_device(name: str | None) -> torch.device:
    """The torch device ``--device`` names (default: cuda if available, under torchrun the GPU of this
    process's ``LOCAL_RANK``); a clear error for anything else."""
    import torch

    if name is None:
        if not torch.cuda.is_available():
            return torch.device("cpu")
        if "LOCAL_RANK" in os.environ:
            return torch.device(f"cuda:{int(os.environ['LOCAL_RANK']) % torch.cuda.device_count()}")
        return torch.device("cuda")
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        raise ValueError(f"--device {name!r} is not a device; expected cpu, cuda or cuda:N") from None
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"--device {name!r}: mipstereo runs on cpu or cuda, not {device.type}")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {name}: CUDA is not available on this machine")
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        raise ValueError(f"--device {name}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return device


def load_model_and_priors(args: argparse.Namespace) -> tuple[torch.nn.Module, dict[str, dict]]:
    """The network on the chosen device, and per-prior GP hyperparameters (model's, then prior file's).

    Every prior is checked here (``GPPrior.from_dict``), so a bad one is named with its file before any work.
    """
    from mipstereo import models

    device = pick_device(args.device)  # first: a bad --device fails before the model is read
    model = models.load(args.model, checkpoint=args.checkpoint)
    weights = models.weights_of(model)
    source = weights.bundled.path if weights is not None and weights.bundled is not None else args.model
    priors = _checked_priors(models.trained_priors(model), f"{source}")
    if args.prior_file is not None:
        from mipstereo.gp import load_prior_file

        priors = {**priors, **load_prior_file(args.prior_file)}
    return model.to(device).eval(), priors


def _checked_priors(priors: dict[str, dict], source: str) -> dict[str, dict]:
    from mipstereo.gp import GPPrior

    for name, values in priors.items():
        try:
            GPPrior.from_dict(values)
        except (TypeError, ValueError, KeyError) as error:
            raise ValueError(f"{source}: the checkpoint's prior {name!r} is not valid: {error}") from None
    return priors
