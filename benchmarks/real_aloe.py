"""Middlebury Aloe (a real pair) before and after `mipstereo adapt`, beside OpenCV SGBM on the same crop.

For each scale the pair is loaded with :func:`mipstereo.data.middlebury.load` (images area-resized,
GT nearest-resized and scaled), centre-cropped to a multiple of 64 px, a multiple of every bundled
network's ``size_multiple`` (so every network and SGBM see the same pixels and no padding), and
scored with D1-all and EPE over the known GT pixels. ``adapt`` runs on the crop with its GT
removed, so it cannot read it. SGBM is the project's baseline (:func:`mipstereo.baselines.sgbm`,
5x5 blocks, 3-way SGBM, invalid = error), once with its default range (128 px, capped at half the
width: the unmatched left band counts as error) and once with the range fitted to the GT maximum
(rounded up to 16 px; it knows the GT, so it is SGBM's best case).

    PYTHONPATH=src OMP_NUM_THREADS=1 python benchmarks/real_aloe.py --model stereonet-flying-noise \
        --scales 0.25,0.5 --steps 300 --threads 1

``--figure PATH`` also draws, per scale, the left image, the GT and each method's disparity (one
colour scale per row, the GT's range) above their KITTI error maps. ``--steps 0`` skips adaptation.

``--pair motorcycle`` runs the same on a second real pair: Middlebury 2014 *Motorcycle* as
scikit-image ships it (``skimage.data.stereo_motorcycle``: 500x741, a quarter of the full size, GT
7-60 px, inf = unknown). It is written to a temporary Middlebury 2014 folder (im0/im1 PNG, disp0.pfm
by OpenCV's writer, calib.txt from skimage's stated calibration) and read back through
:func:`mipstereo.data.middlebury.load`, as a user's folder would be; ``--scales 1,0.5`` suits it.
Neither pair is ever used for training (the renderer's texture list excludes both).

    PYTHONPATH=src OMP_NUM_THREADS=1 python benchmarks/real_aloe.py --pair motorcycle --scales 1,0.5 --steps 0

``--dy -1,-0.5,0,0.5,1`` adds a table of the model's D1 (no adaptation) and SGBM's (fitted range) with
the right view shifted down by each dy px (bilinear, ``cv2.warpAffine``): how much a rectification
error, which every real rig leaves, costs each.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import torch

from mipstereo import metrics, models, viz
from mipstereo.adapt import AdaptConfig, adapt
from mipstereo.baselines import sgbm as run_sgbm
from mipstereo.commands.common import positive_int
from mipstereo.data import middlebury
from mipstereo.data.sequence import Calibration, Sequence
from mipstereo.fusion import SequenceEstimator
from mipstereo.rectification import shifted_down

CROP_MULTIPLE = 64  # DispNetC's size_multiple; PSMNet's (16) and StereoNet's (8) divide it: one crop for all


def centre_crop(seq: Sequence, multiple: int) -> Sequence:
    """The largest centred crop whose sides are multiples of ``multiple``."""
    h, w = seq.size
    ch, cw = h // multiple * multiple, w // multiple * multiple
    top, left = (h - ch) // 2, (w - cw) // 2
    window = (slice(None), slice(top, top + ch), slice(left, left + cw))
    c = seq.calib
    calib = Calibration(fx=c.fx, fy=c.fy, cx=c.cx - left, cy=c.cy - top, baseline_m=c.baseline_m, width=cw, height=ch)
    return Sequence(left=np.asarray(seq.left)[window], right=np.asarray(seq.right)[window], times=seq.times,
                    calib=calib, disparity=np.asarray(seq.disparity)[window], name=f"{seq.name}-{ch}x{cw}")


# skimage.data.stereo_motorcycle's stated calibration at its (quarter) size.
MOTORCYCLE_CALIB = {"focal_px": 994.978, "cx": 311.193, "cy": 254.877, "doffs_px": 31.086, "baseline_mm": 193.001}


def write_motorcycle(folder: Path) -> Path:
    """skimage's Motorcycle pair as a Middlebury 2014 folder (im0.png, im1.png, disp0.pfm, calib.txt)."""
    import skimage.data

    left, right, disparity = skimage.data.stereo_motorcycle()
    folder.mkdir(parents=True, exist_ok=True)
    for name, image in (("im0.png", left), ("im1.png", right)):
        cv2.imwrite(str(folder / name), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not cv2.imwrite(str(folder / "disp0.pfm"), np.ascontiguousarray(disparity, np.float32)):
        raise SystemExit(f"could not write {folder / 'disp0.pfm'}")
    c = MOTORCYCLE_CALIB
    f, cx, cy, dx = c["focal_px"], c["cx"], c["cy"], c["doffs_px"]
    (folder / "calib.txt").write_text(
        f"cam0=[{f} 0 {cx}; 0 {f} {cy}; 0 0 1]\ncam1=[{f} 0 {cx + dx}; 0 {f} {cy}; 0 0 1]\n"
        f"doffs={dx}\nbaseline={c['baseline_mm']}\nwidth={left.shape[1]}\nheight={left.shape[0]}\n")
    return folder


def score(pred: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    return float(metrics.d1_all(pred, gt)), float(metrics.epe(pred, gt))


def predict(model: torch.nn.Module, seq: Sequence) -> np.ndarray:
    return SequenceEstimator(model, prior="none").run(seq).disparity


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    threads = torch.get_num_threads()
    return f"{platform.node()} {cpu}, {os.cpu_count()} CPUs, torch {torch.__version__} ({threads} threads)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=models.DEFAULT_MODEL)
    parser.add_argument("--root", type=Path, default=None,
                        help="folder with aloeL.jpg, aloeR.jpg, aloeGT.png (or im0/im1/disp0); "
                        "default ../shared/realdata/aloe")
    parser.add_argument("--pair", choices=("aloe", "motorcycle"), default="aloe",
                        help="aloe: the pair in --root; motorcycle: scikit-image's Middlebury 2014 Motorcycle")
    parser.add_argument("--scales", default="0.25,0.5")
    parser.add_argument("--steps", type=int, default=AdaptConfig().steps)
    parser.add_argument("--lr", type=float, default=AdaptConfig().lr)
    parser.add_argument("--threads", type=positive_int, default=1)
    parser.add_argument("--figure", type=Path, help="also write a PNG of the disparities and error maps")
    parser.add_argument("--dy", default="", help="also score the model with the right view shifted down by "
                        "each of these px, e.g. -1,-0.5,0,0.5,1")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with contextlib.ExitStack() as stack:
        if args.pair == "motorcycle" and args.root is not None:
            parser.error("--root names Aloe's folder; --pair motorcycle brings its own pair")
        if args.pair == "aloe" and args.root is None:
            args.root = Path("../shared/realdata/aloe")
        if args.pair == "motorcycle":
            args.root = write_motorcycle(Path(stack.enter_context(tempfile.TemporaryDirectory())) / "motorcycle")
        run(args, parser)


def run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> None:
    """The table (and figure) for the pair in ``args.root``."""
    title = "Aloe" if args.pair == "aloe" else "Motorcycle"
    print(f"# {title} before/after adapt — {machine()}; model {args.model}; adapt {args.steps} steps, lr {args.lr:g}")
    print("| scale | crop | GT range px | SGBM D1 % | SGBM EPE | SGBM fit-range D1 % | SGBM fit-range EPE | model D1 % "
          "| model EPE | adapted D1 % | adapted EPE | D1 change | adapt s |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    rows: dict[str, list[np.ndarray]] = {}
    titles: list[str] = []
    scales = [float(s) for s in args.scales.split(",") if s.strip()]
    if not scales:
        parser.error("--scales needs at least one scale, e.g. 0.25,0.5")
    shifts = [float(v) for v in args.dy.split(",") if v.strip()]
    shifted_rows: list[str] = []
    for scale in scales:
        model = models.load(args.model)
        seq = centre_crop(middlebury.load(args.root, scale=scale), CROP_MULTIPLE)
        gt = np.asarray(seq.disparity)
        known = gt[gt > 0]
        fitted_range = int(np.ceil(known.max() / 16) * 16)
        sgbm_fit_map = run_sgbm(seq.left, seq.right, max_disparity=fitted_range)
        sgbm, sgbm_fit = score(run_sgbm(seq.left, seq.right), gt), score(sgbm_fit_map, gt)
        model_map = predict(model, seq)
        before = score(model_map, gt)
        if shifts:  # before adapt() changes the model
            misaligned = [replace(seq, right=shifted_down(np.asarray(seq.right)[0], dy)[None]) for dy in shifts]
            shifted_rows += [f"| {scale:g} | model | " + " | ".join(f"{score(predict(model, m), gt)[0]:.1f}"
                                                                 for m in misaligned) + " |",
                             f"| {scale:g} | SGBM fit-range | " + " | ".join(
                                 f"{score(run_sgbm(m.left, m.right, max_disparity=fitted_range), gt)[0]:.1f}"
                                 for m in misaligned) + " |"]
        cells = [f"{scale:g}", f"{seq.size[0]}x{seq.size[1]}", f"{known.min():.1f}-{known.max():.1f}",
                 *(f"{d1:.1f} | {epe:.2f}" for d1, epe in (sgbm, sgbm_fit, before))]
        maps = {"SGBM (fitted range)": sgbm_fit_map[0], "model": model_map[0]}
        if args.steps > 0:
            blind = replace(seq, disparity=None)  # adapt never sees the GT
            start = time.perf_counter()
            with tempfile.TemporaryDirectory() as tmp:
                adapt(model, [blind], Path(tmp) / "adapted.pt", AdaptConfig(steps=args.steps, lr=args.lr),
                      base_name=args.model, progress=False)
                adapted = models.load(Path(tmp) / "adapted.pt")
            seconds = time.perf_counter() - start
            maps["adapted"] = predict(adapted, seq)[0]
            after = score(maps["adapted"][None], gt)
            cells += [f"{after[0]:.1f} | {after[1]:.2f}", f"{100 * (after[0] - before[0]) / before[0]:+.0f} %",
                      f"{seconds:.0f}"]
        else:  # nothing adapted
            cells += ["—", "—", "—", "—"]
        top = float(known.max())
        rows[f"1/{1 / scale:g}: disparity"] = [np.asarray(seq.left)[0], viz.disparity_to_color(gt[0], top),
                                               *(viz.disparity_to_color(m, top) for m in maps.values())]
        rows[f"1/{1 / scale:g}: D1 errors"] = [np.asarray(seq.left)[0], viz.disparity_to_color(gt[0], top),
                                               *(viz.error_to_color(m, gt[0]) for m in maps.values())]
        titles = ["left", "GT", *maps]
        print("| " + " | ".join(cells) + " |", flush=True)
    if shifts:
        print(f"\nD1-all % with the right view shifted down by dy px (model: {args.model}, no adaptation):")
        print("| scale | method | " + " | ".join(f"dy {dy:+g}" for dy in shifts) + " |")
        print("|---|---|" + "---:|" * len(shifts))
        print("\n".join(shifted_rows), flush=True)
    if args.figure:
        viz.frame_strip(rows, args.figure, column_titles=titles, title=f"{title}, {args.model}")
        print(f"figure: {args.figure}")


if __name__ == "__main__":
    main()
