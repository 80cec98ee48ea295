"""``mipstereo synth``: render a synthetic stereo + IMU sequence and write it in the folder format."""

from __future__ import annotations

import argparse
from pathlib import Path

from mipstereo.commands.common import size_argument


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mipstereo.data.synthetic import PRESETS

    parser.add_argument("--preset", choices=sorted(PRESETS), default="handheld",
                        help="kind of sequence (default: handheld)")
    parser.add_argument("--frames", type=_positive, default=100, help="number of frames (default: 100)")
    parser.add_argument("--size", type=size_argument, default=(256, 512), metavar="HxW",
                        help="image size in pixels (default: 256x512)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the scene, path, noise and corruptions (default: 0)")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder to write")
    parser.add_argument("--force", action="store_true", help="replace DIR if it is not empty")
    parser.add_argument("--clean", action="store_true", help="no image corruptions and a noise-free gyro")
    parser.add_argument("--preview", action="store_true", help="also write DIR/preview.png, a contact sheet")


def run(args: argparse.Namespace) -> int:
    from mipstereo.data import folder, synthetic
    from mipstereo.data.synthetic.preview import contact_sheet

    out: Path = args.out
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not args.force:
        raise FileExistsError(f"--out {out} is not empty; pass --force to replace it")
    seq = synthetic.render(args.preset, args.frames, size=args.size, seed=args.seed, clean=args.clean,
                           progress=True)
    folder.save(seq, out, overwrite=args.force, progress=True)
    if args.preview:
        contact_sheet(seq, out / "preview.png")
    print(f"wrote {len(seq)} frames of {seq.name} ({args.size[0]}x{args.size[1]}) to {out}")
    return 0
