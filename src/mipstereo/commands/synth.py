"""``mipstereo synth``: render a synthetic stereo + IMU sequence and write it in the folder format."""

from __future__ import annotations

import argparse
from pathlib import Path

from mipstereo.commands.common import check_out_folder, size_argument


def _at_least(minimum: int):
    """argparse type: an integer >= ``minimum`` (argparse names the flag in its error)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}")
        return value

    return parse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mipstereo.data.synthetic import PRESETS

    parser.add_argument("--preset", choices=sorted(PRESETS), default="handheld",
                        help="kind of sequence (default: handheld)")
    parser.add_argument("--frames", type=_at_least(1), default=100, help="number of frames (default: 100)")
    parser.add_argument("--size", type=size_argument, default=(256, 512), metavar="HxW",
                        help="image size in pixels (default: 256x512)")
    parser.add_argument("--seed", type=_at_least(0), default=0,
                        help="seed of the scene, path, noise and corruptions (default: 0)")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder to write")
    parser.add_argument("--force", action="store_true", help="replace DIR if it is not empty")
    parser.add_argument("--clean", action="store_true", help="no image corruptions and a noise-free gyro")
    parser.add_argument("--preview", action="store_true", help="also write DIR/preview.png, a contact sheet")


def run(args: argparse.Namespace) -> int:
    from mipstereo.data import folder, synthetic
    from mipstereo.data.synthetic.preview import contact_sheet

    out: Path = args.out
    check_out_folder(out)
    if out.is_dir() and any(out.iterdir()) and not args.force:
        raise FileExistsError(f"--out {out} is not empty; pass --force to replace it")
    seq = synthetic.render(args.preset, args.frames, size=args.size, seed=args.seed, clean=args.clean,
                           progress=True)
    folder.save(seq, out, overwrite=args.force, progress=True)
    if args.preview:
        contact_sheet(seq, out / "preview.png")
    # Results (evaluate, infer) name a folder sequence by its folder, not by the preset and seed.
    print(f"wrote {len(seq)} frames ({args.preset}, seed {args.seed}, {args.size[0]}x{args.size[1]}) to {out}; "
          f"results call this sequence {out.resolve().name!r}")
    return 0
