"""Where fusion gains and loses D1 bad pixels against no prior: a map by region class.

    PYTHONPATH=src python benchmarks/fusion_d1_map.py [--seeds 101,102,103] [--frames 40] \
        [--figure docs/img/fusion-d1-map.png] [--threads 1]

Renders the held-out suite v1 sequences of ``clean`` and ``faults`` (``handheld`` and ``driving``,
seeds 101-103, 40 frames at 128x256: what ``mipstereo bench`` runs), encodes each once with the
default model and decodes it with no prior and with the gyro prior, every level, no compensation,
under per-frame trust (``robust``, ``DEFAULT_FUSION``) and per-pixel trust (``pixel``), causal
filter and smoother; ``robust`` with rotation compensation (filter) is one more row. A pixel is bad
by D1's rule (``mipstereo.metrics``: |err| > 3 px and > 5 % of the GT; checked against
``metrics.d1_all``). Each valid GT pixel gets one class, the first that holds:

1. ``moving``: the renderer's crossing object (``faults``' occluder card: its plane in the left view,
   from ``Scene.motions``, ray cast again per frame);
2. ``glare/dropout``: every other pixel of a frame the renderer corrupted (``bad_kind``);
3. ``disocclusion``: the pixel's GT point, moved into the previous frame with the exact poses, falls
   outside that view or behind a surface nearer by more than max(1 px, 5 %) at all four pixels
   around it (no source last frame; frame 0 has none);
4. ``edge``: within 2 px (Chebyshev) of a GT disparity step > 1 px between 4-neighbours (sky = 0);
5. ``near`` / ``far``: the top / bottom quartile of the sequence's valid GT disparity;
6. ``rest``.

Per class and method it prints the class's share of the valid pixels, its D1 with no prior and with
fusion, and the bad pixels **gained** (bad fused, good without) and **lost** (the reverse) as % of
all valid pixels of the group, so that a group's net (gained - lost) over its classes adds up to its
pooled D1 change. Groups: all, each condition, each condition x preset (pixels pooled over the
group's sequences; the suite's tables average per-sequence D1, which differs in the second decimal).
Two more tables split the same counts by the image motion of the pixel's GT point since the
previous frame (static scene, exact poses: what a fusion without compensation assumes is zero) and
by its translation part (the parallax that rotation compensation leaves); the crossing object gets
its own bin there. Last, the mean over sequences of per-sequence D1, as the suite's tables give it.

The figure: (a) net gain per class and method, per condition x preset, and the clean street by
image motion; (b) the clean street frame whose net gain under the default is largest and the
hand-held ``faults`` frame whose crossing object is largest: image, no-prior error, default error,
pixels gained (red) / lost (green) by ``robust`` and by ``pixel`` filter. Run from the repository
root; about 1.5 min on one thread of the 2-core VM.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from dataclasses import dataclass
from datetime import datetime, timezone

import numpy as np
import torch
from scipy import ndimage

from checkout_rows import machine_line
from mipstereo import bench, metrics, models
from mipstereo.data import synthetic
from mipstereo.data.synthetic.generate import build_world, resolve_preset
from mipstereo.data.synthetic.raycast import cast_grid, view_geometry
from mipstereo.fusion import FusionConfig, SequenceEstimator
from mipstereo.provenance import git_commit

CLASSES = ("moving", "glare/dropout", "disocclusion", "edge", "near", "far", "rest")
# image motion of a pixel's GT point since the previous frame (static scene, exact poses), px
MOTION_EDGES_PX = (1.0, 3.0, 10.0)
MOTION_BINS = ("first frame", "moving", "<= 1", "1-3", "3-10", "> 10")
PARTITIONS = {"class": ("region class", CLASSES), "motion": ("image motion px since the last frame", MOTION_BINS),
              "parallax": ("its translation part (parallax) px", MOTION_BINS)}
EDGE_STEP_PX, EDGE_RADIUS_PX = 1.0, 2
# (label, prior, mode, fusion); the first is the reference every other is compared with
METHODS = (
    ("none", "none", "filter", None),
    ("robust filter", "gyro", "filter", FusionConfig("all", "none", "robust")),
    ("robust smoother", "gyro", "smoother", FusionConfig("all", "none", "robust")),
    ("pixel filter", "gyro", "filter", FusionConfig("all", "none", "pixel")),
    ("pixel smoother", "gyro", "smoother", FusionConfig("all", "none", "pixel")),
    ("robust+rot filter", "gyro", "filter", FusionConfig("all", "rotation", "robust")),
)
DEFAULT = "robust filter"
MOTION_PANEL = "clean/driving"  # the group the figure splits by image motion


def bad_pixels(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """D1 outliers [N, H, W] bool, as ``metrics`` counts them (float32, both comparisons strict)."""
    g = gt.astype(np.float32)
    err = np.abs(pred.astype(np.float32) - g)
    return metrics.valid_mask(g) & (err > np.maximum(g * np.float32(metrics.D1_REL_THRESHOLD),
                                                     np.float32(metrics.D1_ABS_THRESHOLD_PX)))


def moving_mask(spec: bench.SequenceSpec, seq) -> np.ndarray:
    """[N, H, W] bool: left pixels showing a plane that moves on its own (``Scene.motions``)."""
    options = dict(spec.condition.options(synthetic.PRESETS[spec.preset], spec.frames, spec.seed))
    clean = bool(options.pop("clean", False))
    config = resolve_preset(spec.preset, clean, **options)
    scene, _ = build_world(config, spec.frames, spec.seed)
    out = np.zeros(np.shape(seq.disparity), bool)
    planes = sorted({p for motion in scene.motions for p in motion.planes})
    if not planes:
        return out
    for i, t in enumerate(np.asarray(seq.times, float)):
        geom = view_geometry(scene.at(float(t)), seq.calib, seq.poses.R[i], seq.poses.p[i])
        out[i] = np.isin(cast_grid(geom).plane, planes)
    return out


def reprojection(gt: np.ndarray, calib, poses) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each valid pixel's GT point moved into the previous frame with the exact poses (static scene).

    Returns [N, H, W]: disoccluded (bool: outside the previous view, or behind a surface nearer by
    more than max(1 px, 5 %) at all four pixels around it), image motion px (|flow| since the previous
    frame) and its translation part px (|flow - the flow of the rotation alone|: the parallax that
    rotation compensation leaves); frame 0 gets False, NaN, NaN.
    """
    n, h, w = gt.shape
    disoccluded = np.zeros(gt.shape, bool)
    motion, parallax = np.full(gt.shape, np.nan), np.full(gt.shape, np.nan)
    fb = calib.fx * calib.baseline_m
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    ray = np.stack([(xs - calib.cx) / calib.fx, (ys - calib.cy) / calib.fy, np.ones_like(xs)], -1)

    def project(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        z = points[..., 2]
        ahead = z > 1e-6
        zs = np.where(ahead, z, 1.0)
        return calib.fx * points[..., 0] / zs + calib.cx, calib.fy * points[..., 1] / zs + calib.cy, np.where(
            ahead, zs, np.nan)

    for t in range(1, n):
        valid = gt[t] > 0
        z = np.where(valid, fb / np.where(valid, gt[t], 1.0), 0.0)
        world = (ray * z[..., None]) @ poses.R[t].T + poses.p[t]
        u, v, zp = project((world - poses.p[t - 1]) @ poses.R[t - 1])  # R^T (X - p), row vectors
        ur, vr, _ = project(ray @ (poses.R[t - 1].T @ poses.R[t]).T)  # the same ray, rotation only
        inside = np.isfinite(zp) & (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)
        d_proj = fb / np.where(np.isfinite(zp), zp, 1.0)
        tol = np.maximum(1.0, 0.05 * d_proj)
        u0 = np.clip(np.floor(u), 0, w - 1).astype(int)
        v0 = np.clip(np.floor(v), 0, h - 1).astype(int)
        nearer = np.ones((h, w), bool)
        for dv in (0, 1):
            for du in (0, 1):
                sample = gt[t - 1][np.minimum(v0 + dv, h - 1), np.minimum(u0 + du, w - 1)]
                nearer &= sample - d_proj > tol
        disoccluded[t] = valid & (~inside | nearer)
        motion[t] = np.where(valid, np.hypot(u - xs, v - ys), np.nan)
        parallax[t] = np.where(valid, np.hypot(u - ur, v - vr), np.nan)
    return disoccluded, motion, parallax


def edge_mask(gt: np.ndarray) -> np.ndarray:
    """[N, H, W] bool: pixels within EDGE_RADIUS_PX of a GT disparity step > EDGE_STEP_PX (sky = 0)."""
    g = np.where(metrics.valid_mask(gt), gt, 0.0)
    step = np.zeros(g.shape, bool)
    dx = np.abs(np.diff(g, axis=2)) > EDGE_STEP_PX
    dy = np.abs(np.diff(g, axis=1)) > EDGE_STEP_PX
    step[:, :, 1:] |= dx
    step[:, :, :-1] |= dx
    step[:, 1:] |= dy
    step[:, :-1] |= dy
    size = 2 * EDGE_RADIUS_PX + 1
    return ndimage.binary_dilation(step, structure=np.ones((1, size, size), bool))


def partitions(spec: bench.SequenceSpec, seq) -> dict[str, np.ndarray]:
    """Per valid pixel, its index into each of PARTITIONS' names [N, H, W] int; -1 where no GT."""
    gt = np.asarray(seq.disparity, np.float64)
    valid = metrics.valid_mask(gt)
    kinds = np.asarray(seq.extras["bad_kind"])
    corrupted = np.isin(kinds, ("glare", "dropout"))[:, None, None] & np.ones_like(valid)
    q25, q75 = np.percentile(gt[valid], [25, 75])
    moving = moving_mask(spec, seq)
    disoccluded, motion, parallax = reprojection(gt, seq.calib, seq.poses)
    masks = (moving, corrupted, disoccluded, edge_mask(gt), gt >= q75, gt <= q25, np.ones_like(valid))
    out = {}
    label = np.full(gt.shape, -1, np.int64)
    for k in reversed(range(len(CLASSES))):  # the first class that holds wins
        label[masks[k]] = k
    out["class"] = label
    for name, px in (("motion", motion), ("parallax", parallax)):
        label = np.digitize(np.nan_to_num(px, nan=0.0), MOTION_EDGES_PX, right=True) + 2
        label[0] = 0
        label[moving] = 1  # the static-scene reprojection does not hold on the crossing object
        out[name] = label
    for label in out.values():
        label[~valid] = -1
    return out


@dataclass
class Counts:
    """Pixels per (group, partition, class) of one method: valid, bad without prior, bad fused, gained, lost."""

    table: dict

    @classmethod
    def empty(cls) -> Counts:
        return cls(defaultdict(lambda: np.zeros(5, np.int64)))

    def add(self, key: tuple, label: np.ndarray, n_classes: int, bad_ref: np.ndarray, bad: np.ndarray) -> None:
        keep = label >= 0
        lab = label[keep]
        parts = (np.ones_like(lab, bool), bad_ref[keep], bad[keep], bad[keep] & ~bad_ref[keep],
                 bad_ref[keep] & ~bad[keep])
        for j, part in enumerate(parts):
            counts = np.bincount(lab[part], minlength=n_classes)
            for c in range(n_classes):
                self.table[(*key, c)][j] += counts[c]


def run(args) -> tuple[dict, dict, list]:
    suite = bench.V1
    seeds = [int(s) for s in args.seeds.split(",")]
    specs = [bench.SequenceSpec(c, preset, seed, args.frames, suite.size) for c in suite.conditions
             if c.name in ("clean", "faults") for preset in ("handheld", "driving") for seed in seeds]
    model = models.load(args.model)
    counts = {label: Counts.empty() for label, *_ in METHODS[1:]}
    seq_d1 = defaultdict(list)
    picks: dict[str, tuple] = {}
    for spec in specs:
        seq = spec.render()
        gt = np.asarray(seq.disparity)
        encoded = SequenceEstimator(model, prior="gyro", mode="filter", fusion=FusionConfig("all", "none", "robust")
                                    ).encode(seq)
        preds = {}
        try:
            for label, prior, mode, fusion in METHODS:
                preds[label] = np.asarray(SequenceEstimator(model, prior=prior, mode=mode, fusion=fusion)
                                          .decode_encoded(seq, encoded).disparity)
        finally:
            encoded.close()
        bad = {label: bad_pixels(p, gt) for label, p in preds.items()}
        for label, p in preds.items():  # the project's D1, to the digit
            ours = 100.0 * bad[label].sum() / metrics.valid_mask(gt).sum()
            assert abs(ours - metrics.d1_all(p, gt)) < 1e-9, (spec.name, label, ours)
            seq_d1[(spec.condition.name, spec.preset, label)].append(ours)
        parts = partitions(spec, seq)
        label_map = parts["class"]
        groups = ("all", spec.condition.name, f"{spec.condition.name}/{spec.preset}")
        for label, *_ in METHODS[1:]:
            for group in groups:
                for partition, (_, names) in PARTITIONS.items():
                    counts[label].add((group, partition), parts[partition], len(names), bad["none"], bad[label])
        # figure candidates: the clean street frame the default loses most on, the largest crossing card
        net = ((bad[DEFAULT] & ~bad["none"]).sum((1, 2)) - (bad["none"] & ~bad[DEFAULT]).sum((1, 2)))
        card = (label_map == 0).sum((1, 2))
        candidates = []
        if spec.condition.name == "clean" and spec.preset == "driving":
            candidates.append(("clean", int(np.argmax(net)), float(net.max())))
        if spec.condition.name == "faults" and spec.preset == "handheld" and card.max() > 0:
            candidates.append(("crossing", int(np.argmax(card)), float(card.max())))
        for kind, frame, score in candidates:
            if kind not in picks or score > picks[kind][0]:
                picks[kind] = (score, f"{spec.condition.name}/{spec.name} frame {frame}", np.asarray(seq.left[frame]),
                               gt[frame], {k: preds[k][frame] for k in ("none", DEFAULT, "pixel filter")},
                               label_map[frame])
        print(f"# {spec.condition.name}/{spec.name}: D1 % " + ", ".join(
            f"{label} {seq_d1[(spec.condition.name, spec.preset, label)][-1]:.2f}" for label, *_ in METHODS),
              flush=True)
    return counts, seq_d1, [picks.get("clean"), picks.get("crossing")]


def _pct(x: float) -> str:
    return f"{x:.2f}"


def print_tables(counts: dict, seq_d1: dict) -> None:
    methods = [label for label, *_ in METHODS[1:]]
    groups = ["all", "clean", "faults", "clean/handheld", "clean/driving", "faults/handheld", "faults/driving"]
    for partition, (title, names) in PARTITIONS.items():
        print(f"\n## by {title} (share and D1 of the class %; gained/lost/net: % of all the group's valid "
              "pixels)\n")
        print("| group | " + ("class" if partition == "class" else "px") + " | share | D1 none | "
              + " | ".join(f"{m}: D1 / +gained / -lost / net" for m in methods) + " |")
        print("|---|---|---:|---:|" + "---|" * len(methods))
        for group in groups:
            first = counts[methods[0]].table
            total = sum(first[(group, partition, c)][0] for c in range(len(names)))
            if not total:
                continue
            sums = defaultdict(float)
            for c, name in enumerate(names):
                base = first[(group, partition, c)]
                if not base[0]:
                    continue
                cells = []
                for m in methods:
                    n, ref, b, gain, loss = counts[m].table[(group, partition, c)]
                    cells.append(f"{100 * b / n:.2f} / +{100 * gain / total:.3f} / -{100 * loss / total:.3f} / "
                                 f"{100 * (gain - loss) / total:+.3f}")
                    sums[m] += 100 * (gain - loss) / total
                print(f"| {group} | {name} | {100 * base[0] / total:.1f} | {100 * base[1] / base[0]:.2f} | "
                      + " | ".join(cells) + " |")
            ref_d1 = sum(first[(group, partition, c)][1] for c in range(len(names))) / total * 100
            cells = []
            for m in methods:
                d1 = sum(counts[m].table[(group, partition, c)][2] for c in range(len(names))) / total * 100
                assert abs(d1 - ref_d1 - sums[m]) < 1e-6
                cells.append(f"**{d1:.2f}** / net **{sums[m]:+.3f}**")
            print(f"| {group} | **all** | 100 | **{ref_d1:.2f}** | " + " | ".join(cells) + " |")
    print("\n## mean over sequences of per-sequence D1 % (as the suite's tables)\n")
    print("| condition | preset | " + " | ".join(label for label, *_ in METHODS) + " |")
    print("|---|---|" + "---:|" * len(METHODS))
    for cond in ("clean", "faults"):
        for preset in ("handheld", "driving"):
            print(f"| {cond} | {preset} | " + " | ".join(
                f"{np.mean(seq_d1[(cond, preset, label)]):.2f}" for label, *_ in METHODS) + " |")


def figure(counts: dict, picks: list, path: str, title: str) -> None:
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch
    from PIL import Image

    methods = [label for label, *_ in METHODS[1:]]
    colours = ["#1f77b4", "#9ecae1", "#d62728", "#fc9272", "#7f7f7f"]
    width = 0.8 / len(methods)
    groups = ["clean/handheld", "clean/driving", "faults/handheld", "faults/driving"]
    fig = plt.figure(figsize=(14.0, 8.8))
    top, bottom = fig.subfigures(2, 1, height_ratios=[1.0, 1.05])
    axes = top.subplots(1, len(groups) + 1, gridspec_kw={"wspace": 0.32, "bottom": 0.3, "top": 0.76, "left": 0.06,
                                                           "right": 0.99, "width_ratios": [1, 1, 1, 1, 0.8]})
    names = [*CLASSES, "all = D1 change"]
    x = np.arange(len(names), dtype=float)
    x[-1] += 0.5
    for ax, group in zip(axes[:-1], groups, strict=True):
        table = counts[methods[0]].table
        total = sum(table[(group, "class", c)][0] for c in range(len(CLASSES)))
        ref = sum(table[(group, "class", c)][1] for c in range(len(CLASSES))) / total * 100
        for k, m in enumerate(methods):
            net = [100 * (counts[m].table[(group, "class", c)][3] - counts[m].table[(group, "class", c)][4]) / total
                   for c in range(len(CLASSES))]
            ax.bar(x + (k - (len(methods) - 1) / 2) * width, [*net, sum(net)], width, color=colours[k], label=m)
        ax.axhline(0, color="k", lw=0.6)
        ax.axvline(x[-1] - 0.75, color="grey", lw=0.6, ls="--")
        ax.set_xticks(x, names, rotation=50, ha="right", fontsize=8)
        ax.tick_params(axis="y", labelsize=8)
        ax.grid(axis="y", lw=0.3)
        ax.set_title(f"{group} (no prior: D1 {ref:.2f} %)", fontsize=9)
    ax, group = axes[-1], MOTION_PANEL
    bins = MOTION_BINS[2:]
    x = np.arange(len(bins), dtype=float)
    total = sum(counts[methods[0]].table[(group, "motion", c)][0] for c in range(len(MOTION_BINS)))
    for k, m in enumerate(methods):
        net = [100 * (counts[m].table[(group, "motion", c)][3] - counts[m].table[(group, "motion", c)][4]) / total
               for c in range(2, len(MOTION_BINS))]
        ax.bar(x + (k - (len(methods) - 1) / 2) * width, net, width, color=colours[k])
    ax.axhline(0, color="k", lw=0.6)
    ax.set_xticks(x, bins, fontsize=8)
    ax.set_xlabel("image motion, px / frame", fontsize=8)
    ax.tick_params(axis="y", labelsize=8)
    ax.grid(axis="y", lw=0.3)
    ax.set_title(f"{group} by motion", fontsize=9)
    axes[0].set_ylabel("net bad pixels gained\n(% of all valid pixels)", fontsize=8)
    top.legend(*axes[0].get_legend_handles_labels(), loc="upper center", ncol=len(methods), fontsize=8, frameon=False,
               bbox_to_anchor=(0.5, 0.92), title="gyro prior, every level, no compensation; > 0: fusion adds bad "
               "pixels", title_fontsize=8)
    top.suptitle(f"(a) bad pixels gained - lost against no prior, by region class ({title}; pixels pooled)",
                 fontsize=10)
    rows = [p for p in picks if p is not None]
    grid = bottom.subplots(len(rows), 5, squeeze=False, gridspec_kw={"wspace": 0.04, "hspace": 0.3, "left": 0.04,
                                                                     "right": 0.93, "bottom": 0.07, "top": 0.86})
    cmap = matplotlib.colormaps["magma"].with_extremes(bad="black")
    im = None
    for r, (_, name, image, gt, preds, _) in enumerate(rows):
        valid = metrics.valid_mask(gt)
        bad = {k: bad_pixels(v[None], gt[None])[0] for k, v in preds.items()}
        grey = np.asarray(image, np.float32).mean(-1) / 255.0
        panels = [("left image", None), ("no prior |error|", "none"), (f"{DEFAULT} |error|", DEFAULT),
                  (f"{DEFAULT}:\nbad gained / lost", DEFAULT), ("pixel filter:\nbad gained / lost", "pixel filter")]
        for c, (title, key) in enumerate(panels):
            ax = grid[r, c]
            ax.set_xticks([])
            ax.set_yticks([])
            if key is None:
                ax.imshow(image)
                ax.set_ylabel(name.replace(" frame", "\nframe"), fontsize=8)
            elif c in (1, 2):
                im = ax.imshow(np.where(valid, np.abs(preds[key] - gt), np.nan), cmap=cmap, vmin=0, vmax=6)
                title = f"{title}\nD1 {100 * bad[key].sum() / valid.sum():.1f} %"
            else:
                rgb = np.repeat((0.3 + 0.45 * grey)[..., None], 3, -1)
                gained, lost = bad[key] & ~bad["none"], bad["none"] & ~bad[key]
                rgb[gained] = (0.9, 0.1, 0.1)
                rgb[lost] = (0.1, 0.75, 0.1)
                ax.imshow(rgb)
                title = f"{title} +{gained.sum()} / -{lost.sum()} px"
            ax.set_title(title, fontsize=8)
    if im is not None:
        cax = bottom.add_axes([0.945, 0.25, 0.01, 0.5])
        bottom.colorbar(im, cax=cax).ax.tick_params(labelsize=7)
        cax.set_ylabel("|error| px (clipped at 6; black: no GT)", fontsize=7)
    bottom.legend(handles=[Patch(color=(0.9, 0.1, 0.1), label="gained: bad fused, good without prior"),
                           Patch(color=(0.1, 0.75, 0.1), label="lost: bad without prior, good fused")],
                  loc="lower center", ncol=2, fontsize=8, frameon=False)
    bottom.suptitle("(b) top: the clean street frame the default loses most on; bottom: the largest crossing "
                    "object (hand-held, faults)", fontsize=10)
    buffer = io.BytesIO()
    fig.savefig(buffer, dpi=90)
    plt.close(fig)
    buffer.seek(0)
    # 256 colours: about 100 KB instead of 350 KB, with no visible loss on plots and error maps
    Image.open(buffer).convert("RGB").quantize(256, method=Image.Quantize.FASTOCTREE).save(path, optimize=True)
    print(f"# figure: {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=models.DEFAULT_MODEL)
    parser.add_argument("--seeds", default="101,102,103")
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--figure", default="docs/img/fusion-d1-map.png", help="'' for none")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    print(machine_line(args.threads, f"{args.model}, suite v1 clean + faults, handheld + driving, seeds "
                                     f"{args.seeds}, {args.frames} frames; commit {git_commit(short=True)}; "
                                     f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC"))
    counts, seq_d1, picks = run(args)
    print_tables(counts, seq_d1)
    if args.figure:
        figure(counts, picks, args.figure, f"held-out suite v1, seeds {args.seeds}, {args.frames} frames")
    print(f"# {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
