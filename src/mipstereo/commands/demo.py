"""``mipstereo demo``: the main job on the built-in default (see :mod:`mipstereo.demo`)."""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from mipstereo.commands.common import size_argument


def _test_seed(text: str) -> int:
    try:
        seed = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seed must be an integer, got {text!r}") from None
    if not 0 <= seed <= 999:
        raise argparse.ArgumentTypeError(f"--seed must be a test seed in 0-999 (training uses >= 1e6), got {seed}")
    return seed


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mipstereo.demo import DemoConfig

    default = DemoConfig()
    parser.add_argument("--out", type=Path, default=Path("mipstereo-demo"),
                        help="where results, figures and the video go (default: ./mipstereo-demo)")
    parser.add_argument("--model", default=default.model, help=f"model to run (default: {default.model})")
    parser.add_argument("--frames", type=int, default=default.frames, help="frames per sequence (default: %(default)s)")
    parser.add_argument("--size", type=size_argument, default=default.size, metavar="HxW",
                        help=f"rendered image size (default: {default.size[0]}x{default.size[1]}, a size the bundled "
                             "model was trained at)")
    parser.add_argument("--seed", type=_test_seed, default=default.seed,
                        help="test seed (0-999; training uses >= 1e6) (default: %(default)s)")
    parser.add_argument("--quick", action="store_true",
                        help="6 frames per sequence instead of --frames: a smoke test")
    parser.add_argument("--force", action="store_true", help="replace a non-empty --out that is not an earlier demo's")


def run(args: argparse.Namespace) -> int:
    from mipstereo.demo import DemoConfig, run_demo

    if args.frames < 3:
        raise ValueError(f"--frames must be at least 3, got {args.frames}")
    marker = args.out / ".mipstereo-demo"  # a folder an earlier demo wrote is replaced without asking
    if args.out.exists() and any(args.out.iterdir()):
        if not (args.force or marker.is_file()):
            raise FileExistsError(f"{args.out} is not empty and not an earlier demo's output; "
                                  "pass --force to replace it, or --out elsewhere")
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True)
    marker.write_text("written by mipstereo demo\n")
    config = DemoConfig(model=args.model, frames=6 if args.quick else args.frames, size=args.size, seed=args.seed)
    print(f"mipstereo demo: model {config.model}, every condition of bench suite {config.suite} once "
          f"(held-out seed {config.seed}, {config.frames} frames at {config.size[0]}x{config.size[1]})", flush=True)
    result = run_demo(config, args.out)
    print("\nPer condition: what `mipstereo infer` runs by default against no prior and against smoothing the "
          "outputs causally (px; negative change = lower error with the prior)\n")
    print(result["table"])
    print(f"\n{result['headline']}")
    for name, message in result["failures"]:
        print(f"failed {name}: {message}", file=sys.stderr)
    print(f"\nwrote {args.out}/results.json, summary.md (with the best-of search over every configuration), "
          f"tables/, figures/"
          f"{', video.mp4' if result['video'] else ''} in {result['seconds']:.0f} s ({result['meta']['machine']})")
    return 1 if result["failures"] else 0
