"""The ``mipstereo`` command line: a thin skin over the library.

Each sub-command lives in ``mipstereo.commands.<name>`` as two functions, ``add_arguments(parser)``
and ``run(args) -> int``; this module only wires them together, so adding a command touches one
line here.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import warnings
from pathlib import Path

# What `mipstereo --help` says first: plain text (the module docstring is for the reader of the code).
DESCRIPTION = ("mipstereo: temporally consistent deep stereo, a Gaussian-process prior fused into stereo "
               "networks. 'mipstereo COMMAND --help' lists a command's options and their defaults.")

# name -> (module under mipstereo.commands, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("demo", "run the main job on the built-in synthetic default"),
    "synth": ("synth", "render a synthetic stereo + IMU sequence in the folder format"),
    "evaluate": ("evaluate", "run every prior on sequences and print the paper's ablation table"),
    "bench": ("bench", "the stress suite: every prior and baseline under named conditions (faults, low light, ...)"),
    "infer": ("infer", "write disparity/depth PNGs, previews and a video for one sequence"),
    "train": ("train", "train a network and its GP priors (stage 1 per frame, stage 2 joint on mini-sequences)"),
    "fit-prior": ("fit_prior", "fit GP hyperparameters to an unlabeled sequence by marginal likelihood"),
    "adapt": ("adapt", "fine-tune a model on your own unlabelled pairs/sequences (self-supervised)"),
    "interpolate": ("interpolate", "mix a fine-tuned model's weights with its initialisation's (WiSE-FT)"),
    "bag-info": ("bag_info", "list a ROS bag's topics and the stereo pair and IMU that discovery picks"),
    "convert": ("convert", "write a sequence (e.g. a ROS bag) in the mipstereo folder format"),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; only ``command``'s module is imported (the others just list their help line)."""
    parser = argparse.ArgumentParser(prog="mipstereo", description=DESCRIPTION)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        command_parser = sub.add_parser(name, help=help_text, description=help_text)
        if name == command:
            module = importlib.import_module(f"mipstereo.commands.{module_name}")
            module.add_arguments(command_parser)
            command_parser.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(command).parse_args(argv)
    original_format = warnings.formatwarning
    warnings.formatwarning = _warning_line(args.command, original_format)
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        _error_line("interrupted")
        return 130
    except (OSError, ImportError, ValueError) as error:
        _error_line(f"mipstereo {args.command}: error: {_describe(error)}")
        return 2
    finally:
        warnings.formatwarning = original_format


def _warning_line(command: str, original):
    """``warnings.formatwarning`` for the CLI: a warning of mipstereo's own (a refused checkpoint renamed
    ``*.corrupt``, ...) as one line "mipstereo COMMAND: warning: ...", not Python's file:line and source
    line; other libraries' warnings as Python shows them."""
    package = str(Path(__file__).resolve().parent)

    def format_warning(message, category, filename, lineno, line=None):
        if str(Path(filename).resolve()).startswith(package):
            return f"mipstereo {command}: warning: {message}\n"
        return original(message, category, filename, lineno, line)

    return format_warning


def _describe(error: BaseException) -> str:
    """One line for a person: an OSError as "what: file" instead of "[Errno 17] File exists: 'x'"."""
    if isinstance(error, OSError) and error.strerror and str(error).startswith("[Errno"):
        return error.strerror + (f": {error.filename}" if error.filename is not None else "")
    return str(error)


def _error_line(text: str) -> None:
    """Print on a line of its own even while a progress bar is drawn (tqdm.write moves the bars aside)."""
    from tqdm.auto import tqdm

    tqdm.write(text, file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
