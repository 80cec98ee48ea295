"""The README's picture: the same frames without and with the prior, on a held-out faulty sequence.

    PYTHONPATH=src python benchmarks/readme_figure.py --out docs/img/readme-prior.png

Renders a held-out ``handheld`` sequence through the stress suite's ``faults`` condition
(:mod:`mipstereo.bench`: glare or a dropout on 10 % of the frames, drawn from the seed; no near
occluder below 30 frames), runs the default model (:data:`mipstereo.models.DEFAULT_MODEL`) with no
prior and with what ``mipstereo infer`` runs by default (the gyro prior, causal filter,
:data:`mipstereo.fusion.DEFAULT_FUSION`), and draws: the left image, the two disparity maps on one
colour scale for a few frames around the faulty ones, then per-frame EPE and per-pair temporal error
(TEPE, :func:`mipstereo.metrics.tepe`) of both, faulty frames shaded. It prints both methods' EPE
on faulty and clean frames and TEPE, so the picture can be checked against numbers.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from mipstereo import bench, metrics, models, viz
from mipstereo.commands.common import positive_int
from mipstereo.fusion import DEFAULT_FUSION, SequenceEstimator
from mipstereo.infer import InferConfig
from mipstereo.provenance import git_commit
from mipstereo.sources import parse_size


def shown_frames(bad: np.ndarray, count: int = 4) -> list[int]:
    """``count`` frame indices around the faulty frames: the frame before the first, the faulty ones, the
    frame after the last (fewer faulty frames: more after)."""
    n, faulty = len(bad), [int(i) for i in np.flatnonzero(bad)]
    if not faulty:
        return list(np.linspace(0, n - 1, count).astype(int))
    picked = [max(faulty[0] - 1, 0), *faulty[: count - 2]]
    after = faulty[min(len(faulty), count - 2) - 1] + 1
    while len(picked) < count and after < n:
        picked.append(after)
        after += 1
    return sorted(dict.fromkeys(picked))[:count]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("docs/img/readme-prior.png"))
    parser.add_argument("--seed", type=int, default=5, help="held-out test seed (0-999)")
    parser.add_argument("--frames", type=int, default=24, help="frames (< 30: no near occluder)")
    parser.add_argument("--size", type=parse_size, default=(256, 512), help="HxW, a trained size of the model")
    parser.add_argument("--threads", type=positive_int, default=2)
    parser.add_argument("--dpi", type=int, default=72)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    start = time.perf_counter()
    condition = next(c for c in bench.V1.conditions if c.name == "faults")
    seq = bench.SequenceSpec(condition, "handheld", args.seed, args.frames, tuple(args.size)).render()
    gt = np.asarray(seq.disparity)
    bad = np.asarray(seq.extras["bad_frames"], bool)
    kinds = np.asarray(seq.extras.get("bad_kind", [""] * len(seq)))

    model = models.load(models.DEFAULT_MODEL)
    infer = InferConfig()
    assert (infer.levels, infer.compensate, infer.noise) == tuple(DEFAULT_FUSION.as_dict().values())
    none = SequenceEstimator(model, prior="none", mode="filter").run(seq).disparity
    fused = SequenceEstimator(model, prior=infer.prior, mode=infer.mode, fusion=DEFAULT_FUSION).run(seq).disparity
    none, fused = np.asarray(none), np.asarray(fused)

    epe = {name: metrics.epe(d, gt, reduction="per_frame") for name, d in (("no prior", none), ("prior", fused))}
    tepe = {name: metrics.tepe(d, gt, reduction="per_frame") for name, d in (("no prior", none), ("prior", fused))}
    for name, d in (("no prior", none), ("default fusion", fused)):
        print(f"{name}: EPE faulty {metrics.epe(d[bad], gt[bad]):.3f} px, clean {metrics.epe(d[~bad], gt[~bad]):.3f} "
              f"px, TEPE {metrics.tepe(d, gt):.3f} px")

    frames = shown_frames(bad)
    vmax = float(np.nanpercentile(gt[gt > 0], 99.5))
    fig = Figure(figsize=(2.6 * len(frames) + 0.6, 7.4))
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(4, len(frames) + 1, width_ratios=[1] * len(frames) + [0.05],
                            height_ratios=[1, 1, 1, 1.25], hspace=0.28, wspace=0.05)
    rows = (("left image", lambda i: np.asarray(seq.left[i])),
            ("no prior", lambda i: none[i]),
            ("default fusion", lambda i: fused[i]))
    image = None
    for r, (label, get) in enumerate(rows):
        for c, i in enumerate(frames):
            ax = fig.add_subplot(grid[r, c])
            data = get(i)
            if r == 0:
                ax.imshow(data)
                title = f"frame {i}" + (f": {kinds[i] or 'fault'}" if bad[i] else "")
                ax.set_title(title, fontsize=9, color="firebrick" if bad[i] else "black")
            else:
                image = ax.imshow(data, cmap=viz.DISPARITY_CMAP, vmin=0, vmax=vmax)
                ax.text(0.02, 0.04, f"EPE {epe['no prior' if r == 1 else 'prior'][i]:.2f} px", color="white",
                        fontsize=8, transform=ax.transAxes)
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(label, fontsize=9)
    bar = fig.colorbar(image, cax=fig.add_subplot(grid[1:3, -1]))
    bar.set_label("disparity (px)", fontsize=8)
    bar.ax.tick_params(labelsize=7)

    half = max(1, len(frames) // 2)
    # a pair (t, t + 1) is drawn at t + 0.5; the pairs that touch a faulty frame i lie within i -/+ 1
    plots = ((grid[3, :half], epe, "EPE (px)", "per frame", np.arange(len(seq)), 0.5),
             (grid[3, half:len(frames)], tepe, "TEPE (px)", "temporal error per frame pair: flicker",
              np.arange(len(seq) - 1) + 0.5, 1.0))
    for cell, series, ylabel, title, x, reach in plots:
        ax = fig.add_subplot(cell)
        for i in np.flatnonzero(bad):
            ax.axvspan(i - reach, i + reach, color="firebrick", alpha=0.15, lw=0)
        ax.set_title(title, fontsize=9)
        ax.plot(x, series["no prior"], "o-", ms=3, color="tab:gray", label="no prior")
        ax.plot(x, series["prior"], "o-", ms=3, color="tab:blue", label="default fusion (gyro prior, causal)")
        ax.set_xlabel("frame (faulty shaded)", fontsize=8)
        ax.set_ylabel(ylabel, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(f"{models.DEFAULT_MODEL} on a held-out hand-held sequence with glare / dropout "
                 f"(seed {args.seed}, {args.size[0]}x{args.size[1]}): the same frames without and with the prior",
                 fontsize=10)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=args.dpi, bbox_inches="tight")
    size_kb = args.out.stat().st_size / 1024
    print(f"wrote {args.out} ({size_kb:.0f} KB) in {time.perf_counter() - start:.0f} s; frames {frames}, faulty "
          f"{np.flatnonzero(bad).tolist()}; commit {git_commit(short=True)}; {bench.machine_description(model)}")


if __name__ == "__main__":
    main()
