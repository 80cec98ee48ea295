"""The ``mipstereo`` command line: a thin skin over the library.

Each sub-command lives in ``mipstereo.commands.<name>`` as two functions, ``add_arguments(parser)``
and ``run(args) -> int``; this module only wires them together, so adding a command touches one
line here.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module under mipstereo.commands, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("demo", "run the main job on the built-in synthetic default"),
    "synth": ("synth", "render a synthetic stereo + IMU sequence in the folder format"),
    "evaluate": ("evaluate", "run every prior on sequences and print the paper's ablation table"),
    "bench": ("bench", "the stress suite: every prior and baseline under named conditions (faults, low light, ...)"),
    "infer": ("infer", "write disparity/depth PNGs, previews and a video for one sequence"),
    "train": ("train", "train a network and its GP priors (stage 1 per frame, stage 2 joint on mini-sequences)"),
    "fit-prior": ("fit_prior", "fit GP hyperparameters to an unlabeled sequence by marginal likelihood"),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; only ``command``'s module is imported (the others just list their help line)."""
    parser = argparse.ArgumentParser(prog="mipstereo", description=__doc__.splitlines()[0])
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
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (FileNotFoundError, FileExistsError, ImportError, ValueError) as error:
        print(f"mipstereo {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
