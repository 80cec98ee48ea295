"""``mipstereo train --config CONFIG.toml [--resume] [--out RUNDIR] [--set key=value ...]``.

Parses the command line into a :class:`mipstereo.training.TrainConfig` and calls
:func:`mipstereo.training.train`. Under ``torchrun --nproc_per_node N -m mipstereo train ...`` every
process runs this command and takes its share of each global batch.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True,
                        help="a TOML training config, e.g. configs/dispnetc-small-synthetic.toml")
    parser.add_argument("--out", default=None, help="run folder (default: the config's 'out')")
    parser.add_argument("--resume", action="store_true",
                        help="continue from the newest loadable checkpoint in the run folder")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. --set stage1.steps=200 (TOML syntax; repeatable)")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from mipstereo.commands.common import check_out_folder
    from mipstereo.training import load_config, train

    overrides = list(args.overrides)
    if args.out is not None:
        overrides.append(f"out={_toml_string(args.out)}")
    config = load_config(args.config, overrides)
    flag = "--out" if args.out is not None else f"out (of {args.config})"
    check_out_folder(Path(config.out), flag)  # a file or an unwritable folder: refused before any work
    command = shlex.join(["mipstereo", *sys.argv[1:]]) if os.environ.get("WORLD_SIZE", "1") == "1" else shlex.join(
        ["torchrun", f"--nproc_per_node={os.environ.get('LOCAL_WORLD_SIZE', '?')}", "-m", "mipstereo", *sys.argv[1:]])
    path = train(config, resume=args.resume, command=command)
    if os.environ.get("RANK", "0") == "0":
        print(f"wrote {path}")
    return 0


def _toml_string(text: str) -> str:
    import json

    return json.dumps(text)
