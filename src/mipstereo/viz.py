"""Colour maps, the paper's figures and videos.

Figures are drawn on :class:`matplotlib.figure.Figure` objects with the Agg canvas, never through
pyplot, so no global figure state leaks between calls or threads. Every writer saves atomically (a
temporary file in the target folder, then :func:`os.replace`), creates missing parent folders and
returns the path it wrote.

* :func:`disparity_to_color`, :func:`error_to_color` -- uint8 RGB images of disparity / error maps.
* :func:`trust_to_color`, :func:`trust_panel` -- a per-pixel trust map in (0, 1], alone / with its colour bar.
* :func:`plot_matrices` -- distance / covariance matrices per kernel (the paper's Fig. 2b/c, Fig. 3).
* :func:`plot_latent_correlation` -- frame-to-frame latent correlation without / with the prior (Fig. 2d/e).
* :func:`plot_per_frame` -- per-frame metric curves of a few methods, marked frames shaded.
* :func:`plot_bars` -- one bar per method with an interval whisker.
* :func:`frame_strip` -- a labelled grid of images, rows x frames (Fig. 4/5).
* :func:`labelled_row` -- images side by side, each under a caption (a video's panels).
* :func:`write_video` -- an H.264 MP4 from uint8 frames.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import imageio.v2 as imageio
import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from mipstereo.atomic import atomic_path
from mipstereo.metrics import D1_ABS_THRESHOLD_PX, D1_REL_THRESHOLD


def _atomic_path(path: str | os.PathLike):
    Path(path).parent.mkdir(parents=True, exist_ok=True)  # figure folders are made on demand
    return atomic_path(path)

__all__ = [
    "disparity_to_color",
    "error_to_color",
    "trust_to_color",
    "trust_panel",
    "frame_correlation",
    "plot_matrices",
    "plot_latent_correlation",
    "plot_per_frame",
    "frame_strip",
    "write_video",
    "DISPARITY_CMAP",
    "TRUST_CMAP",
    "KITTI_ERROR_BINS",
]

# Perceptually uniform, and its darkest colour (dark blue) stays distinguishable from invalid black.
DISPARITY_CMAP = "plasma"
MATRIX_CMAP = "viridis"
# Trust in the prior, 0..1: not plasma, so it is never mistaken for the disparity beside it; dark where
# the frame's own observation was taken over (a moving object, a disocclusion), yellow where the prior held.
TRUST_CMAP = "viridis"
CORRELATION_CMAP = "RdBu_r"  # diverging: correlation runs from -1 to 1 around 0
# The KITTI devkit's error colours (devkit/cpp/io_disp.h, errorImage): upper bound of the normalised
# error E = min(err / 3 px, err / (5 % of gt)) and the RGB colour of each bin. E <= 1 means "not a D1
# outlier": the five blues. Bins are (lower, upper], so an error of exactly 3 px (E = 1) stays blue, as
# d1_all does not count it (the devkit's [lower, upper) would paint it orange).
KITTI_ERROR_BINS: tuple[tuple[float, tuple[int, int, int]], ...] = (
    (0.0625, (49, 54, 149)),
    (0.125, (69, 117, 180)),
    (0.25, (116, 173, 209)),
    (0.5, (171, 217, 233)),
    (1.0, (224, 243, 248)),
    (2.0, (254, 224, 144)),
    (4.0, (253, 174, 97)),
    (8.0, (244, 109, 67)),
    (16.0, (215, 48, 39)),
    (float("inf"), (165, 0, 38)),
)
_DPI = 100


# ----------------------------------------------------------------------------------------------------
# helpers


def _numpy(x: Any, name: str, ndim: int | tuple[int, ...]) -> np.ndarray:
    """``x`` (numpy array or tensor, any device) as a numpy array with the expected number of axes."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    a = np.asarray(x)
    allowed = (ndim,) if isinstance(ndim, int) else ndim
    if a.ndim not in allowed:
        raise ValueError(f"{name} must have {' or '.join(map(str, allowed))} axes, got shape {a.shape}")
    return a


def _save(fig: Figure, path: str | os.PathLike) -> Path:
    FigureCanvasAgg(fig)  # attach the Agg canvas explicitly: no pyplot, no backend switching
    with _atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=_DPI)
    return Path(path)


# ----------------------------------------------------------------------------------------------------
# colour maps


def disparity_to_color(d: Any, vmax: float | None = None) -> np.ndarray:
    """Colour a disparity map with the perceptual ``plasma`` map; invalid pixels are black.

    Args:
        d: disparity [H, W] px (numpy or tensor). Pixels that are not finite or <= 0 are invalid.
        vmax: disparity drawn in the brightest colour; default the largest valid disparity (as the KITTI
            devkit's disp_to_color). Colours run linearly from 0 px to ``vmax``.
    Returns:
        uint8 RGB image [H, W, 3].
    """
    d = _numpy(d, "disparity", 2).astype(np.float64)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d > 0)
    out = np.zeros((*d.shape, 3), np.uint8)
    if not valid.any():
        return out
    top = float(d[valid].max()) if vmax is None else float(vmax)
    if not np.isfinite(top) or top <= 0:
        raise ValueError(f"vmax must be a positive finite disparity, got {vmax!r}")
    rgba = colormaps[DISPARITY_CMAP](np.clip(d[valid] / top, 0.0, 1.0), bytes=True)
    out[valid] = rgba[:, :3]
    return out


def error_to_color(pred: Any, gt: Any, valid: Any | None = None) -> np.ndarray:
    """KITTI-style error map: blues for D1 inliers, oranges to reds for outliers, black without GT.

    The normalised error E = min(|pred - gt| / 3 px, |pred - gt| / (0.05 gt)) picks a colour of
    :data:`KITTI_ERROR_BINS`; E > 1 exactly when :func:`mipstereo.metrics.d1_all` counts an outlier.

    Args:
        pred, gt: predicted / ground-truth disparity [H, W] px; gt 0 / NaN = no ground truth.
        valid: optional extra bool mask [H, W].
    Returns:
        uint8 RGB image [H, W, 3].
    """
    pred = _numpy(pred, "pred", 2).astype(np.float64)
    gt = _numpy(gt, "gt", 2).astype(np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"pred has shape {pred.shape}, gt {gt.shape}; expected equal shapes")
    with np.errstate(invalid="ignore"):
        mask = np.isfinite(gt) & (gt > 0) & np.isfinite(pred)
    if valid is not None:
        mask &= _numpy(valid, "valid", 2).astype(bool)
    err = np.abs(pred[mask] - gt[mask])
    normalised = np.minimum(err / D1_ABS_THRESHOLD_PX, err / (D1_REL_THRESHOLD * gt[mask]))
    upper = np.array([b for b, _ in KITTI_ERROR_BINS[:-1]])
    colours = np.array([c for _, c in KITTI_ERROR_BINS], np.uint8)
    out = np.zeros((*gt.shape, 3), np.uint8)
    out[mask] = colours[np.searchsorted(upper, normalised, side="left")]  # bins are (lower, upper]
    return out


def trust_to_color(trust: Any) -> np.ndarray:
    """Colour a trust map with :data:`TRUST_CMAP` from 0 (dark: the frame's observation taken over) to
    1 (yellow: the prior kept); values outside [0, 1] are clipped, non-finite pixels are black.

    Args:
        trust: trust in the prior [H, W] (numpy or tensor), e.g. :func:`mipstereo.fusion.trust.image_trust`.
    Returns:
        uint8 RGB image [H, W, 3].
    """
    t = _numpy(trust, "trust", 2).astype(np.float64)
    finite = np.isfinite(t)
    out = np.zeros((*t.shape, 3), np.uint8)
    out[finite] = colormaps[TRUST_CMAP](np.clip(t[finite], 0.0, 1.0), bytes=True)[:, :3]
    return out


def _colour_bar(height: int, cmap: str, ticks: Sequence[float]) -> np.ndarray:
    """A vertical colour bar [height, width, 3] uint8 for values 0 (bottom row) to 1 (top row) under
    ``cmap``, the ``ticks`` (in [0, 1]) written in white to its right on black (labelled_row's font)."""
    import cv2

    scale = max(0.3, min(0.6, height / 300))
    labels = [f"{tick:g}" for tick in ticks]
    text_w = max(cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] for label in labels) + 6
    text_h = cv2.getTextSize("0", cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][1]
    gradient_w = max(6, height // 16)
    gradient = colormaps[cmap](np.linspace(1.0, 0.0, height), bytes=True)[:, :3]  # top row: 1
    out = np.zeros((height, 2 + gradient_w + text_w, 3), np.uint8)
    out[:, 2:2 + gradient_w] = gradient[:, None, :]
    for tick, label in zip(ticks, labels, strict=True):
        row = int(round((1.0 - tick) * (height - 1)))
        baseline = min(max(row + text_h // 2, text_h), height - 1)  # the text stays inside the bar
        cv2.putText(out, label, (4 + gradient_w, baseline), cv2.FONT_HERSHEY_SIMPLEX, scale,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return out


def trust_panel(trust: Any) -> np.ndarray:
    """A trust map coloured by :func:`trust_to_color` with its colour bar on the right (1 at the top,
    0 at the bottom, ticks 0, 0.5 and 1): the panel previews and videos put beside the disparity.

    Args:
        trust: trust in the prior [H, W] in [0, 1].
    Returns:
        uint8 RGB image [H, W + bar, 3]; the first W columns are ``trust_to_color(trust)``.
    """
    colour = trust_to_color(trust)
    return np.concatenate([colour, _colour_bar(colour.shape[0], TRUST_CMAP, (0.0, 0.5, 1.0))], axis=1)


# ----------------------------------------------------------------------------------------------------
# figures


def plot_matrices(matrices: dict[str, Any], path: str | os.PathLike, title: str | None = None,
                  columns: int | None = None) -> Path:
    """Frame-by-frame matrices in a grid, one panel each (e.g. distance and covariance per kernel).

    Args:
        matrices: panel title -> square matrix [N, N] (numpy or tensor); NaN shows blank.
        path: PNG to write.
        title: optional figure title.
        columns: panels per row (default: all in one row), filled row by row.
    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    if not matrices:
        raise ValueError("plot_matrices needs at least one matrix")
    arrays = {}
    for name, m in matrices.items():
        a = _numpy(m, f"matrix {name!r}", 2)
        if a.shape[0] != a.shape[1]:
            raise ValueError(f"matrix {name!r} must be square [N, N], got shape {a.shape}")
        arrays[name] = a.astype(np.float64)
    cols = len(arrays) if columns is None else max(1, min(int(columns), len(arrays)))
    rows = -(-len(arrays) // cols)
    fig = Figure(figsize=(3.6 * cols, 3.4 * rows + (0.3 if title else 0.0)), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).reshape(-1)
    for ax in axes[len(arrays):]:
        ax.set_axis_off()
    for ax, (name, a) in zip(axes, arrays.items(), strict=False):
        image = ax.imshow(a, cmap=MATRIX_CMAP, interpolation="nearest", origin="upper")
        fig.colorbar(image, ax=ax, shrink=0.85)
        ax.set_title(name)
        ax.set_xlabel("frame #")
        ax.set_ylabel("frame #")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def frame_correlation(latents: Any) -> np.ndarray:
    """Sample correlation between frames of latent codes, ``np.corrcoef(latents)`` computed in float32.

    Rows are centred and scaled to unit norm, then multiplied (one [N, D] x [D, N] product), which
    keeps memory at one float32 copy of the latents even for D ~ 10^5.

    Args:
        latents: latent codes [N, D] or [N, ...] (flattened per frame), numpy or tensor.
    Returns:
        float32 correlation matrix [N, N] in [-1, 1]; rows/columns of constant frames are NaN.
    """
    x = _numpy(latents, "latents", tuple(range(2, 8)))
    x = x.reshape(x.shape[0], -1).astype(np.float32)  # a copy: the caller's array stays untouched
    x -= x.mean(axis=1, keepdims=True)
    norm = np.linalg.norm(x, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        x /= norm[:, None]
    corr = x @ x.T
    return np.clip(corr, -1.0, 1.0, out=corr)


def plot_latent_correlation(
    latents_without: Any, latents_with: Any, path: str | os.PathLike, title: str | None = None
) -> Path:
    """Frame-to-frame correlation of latent codes without and with the prior, side by side.

    Args:
        latents_without, latents_with: latent codes [N, D] (or [N, C, h, w]) of the same sequence.
        path: PNG to write.
        title: figure title; default "latent correlation between frames".
    """
    panels = {"without prior": frame_correlation(latents_without),
              "with prior": frame_correlation(latents_with)}
    fig = Figure(figsize=(7.6, 3.7), layout="constrained")
    axes = fig.subplots(1, 2)
    for ax, (name, corr) in zip(axes, panels.items(), strict=True):
        image = ax.imshow(corr, cmap=CORRELATION_CMAP, vmin=-1.0, vmax=1.0, interpolation="nearest")
        ax.set_title(name)
        ax.set_xlabel("frame #")
        ax.set_ylabel("frame #")
    fig.colorbar(image, ax=list(axes), shrink=0.85, label="correlation")
    fig.suptitle(title or "latent correlation between frames")
    return _save(fig, path)


def plot_per_frame(
    curves: dict[str, Any], path: str | os.PathLike, ylabel: str, title: str | None = None,
    marked: Any | None = None, marked_label: str = "faulty frame",
) -> Path:
    """One line per method of a per-frame metric (e.g. D1-all or EPE) against the frame number.

    Meant for a few methods (up to 10 get distinct colours); the legend sits outside the axes, and
    the y axis fits the curves given (leave out a method that would flatten the others, e.g. SGBM).

    Args:
        curves: legend label -> values [N] (NaN leaves a gap, e.g. a frame without ground truth).
        path: PNG to write.
        ylabel: the metric and its unit, e.g. ``"D1-all (%)"``.
        title: optional figure title.
        marked: optional bool [N]: frames to shade (e.g. the frames the renderer corrupted).
        marked_label: the legend entry of the shading.
    """
    if not curves:
        raise ValueError("plot_per_frame needs at least one curve")
    fig = Figure(figsize=(8.0, 3.6), layout="constrained")
    ax = fig.subplots()
    colours = colormaps["tab10"].colors
    top = 0.0
    for k, (name, values) in enumerate(curves.items()):
        v = _numpy(values, f"curve {name!r}", 1).astype(np.float64)
        ax.plot(np.arange(v.shape[0]), v, label=name, linewidth=1.4, color=colours[k % len(colours)],
                marker="." if v.shape[0] <= 60 else None)
        if np.isfinite(v).any():
            top = max(top, float(np.nanmax(v)))
    if marked is not None:
        flags = _numpy(marked, "marked", 1).astype(bool)
        for k, i in enumerate(np.flatnonzero(flags)):
            ax.axvspan(i - 0.5, i + 0.5, color="0.6", alpha=0.3, linewidth=0,
                       label=marked_label if k == 0 else None)
    ax.set_ylim(0.0, top * 1.08 if top > 0 else 1.0)
    ax.set_xlabel("frame #")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small", frameon=False)
    if title:
        ax.set_title(title)
    return _save(fig, path)


def plot_bars(
    values: dict[str, tuple[float | None, tuple[float, float] | None]], path: str | os.PathLike, xlabel: str,
    title: str | None = None, clip_at: float | None = None,
) -> Path:
    """Horizontal bars (one per method) with interval whiskers, e.g. a mean and its 95 % interval.

    Args:
        values: method -> (value, (low, high) or None); a None value draws no bar.
        path: PNG to write.
        xlabel: the metric and its unit.
        title: optional figure title.
        clip_at: optional axis limit: bars beyond it are cut there and their value is written on them.
    """
    if not values:
        raise ValueError("plot_bars needs at least one value")
    names = list(values)
    fig = Figure(figsize=(7.0, 0.8 + 0.28 * len(names)), layout="constrained")
    ax = fig.subplots()
    colours = colormaps["tab10"].colors
    for k, name in enumerate(names):
        value, interval = values[name]
        if value is None:
            continue
        shown = value if clip_at is None else min(value, clip_at)
        ax.barh(k, shown, color=colours[k % len(colours)], alpha=0.85)
        if interval is not None and (clip_at is None or interval[1] <= clip_at):
            ax.errorbar(value, k, xerr=[[value - interval[0]], [interval[1] - value]], color="black",
                        capsize=3, linewidth=1)
        if clip_at is not None and value > clip_at:
            ax.text(clip_at, k, f" {value:.3g} ", va="center", ha="right", fontsize="small", color="white")
    if clip_at is not None:
        ax.set_xlim(0.0, clip_at)
    ax.set_yticks(range(len(names)), names, fontsize="small")
    ax.invert_yaxis()
    ax.set_xlabel(xlabel)
    ax.grid(True, axis="x", alpha=0.3)
    if title:
        ax.set_title(title)
    return _save(fig, path)


def frame_strip(
    rows: dict[str, Sequence[Any]],
    path: str | os.PathLike,
    column_titles: Sequence[str] | None = None,
    title: str | None = None,
) -> Path:
    """A grid of images: one labelled row per entry (reference, no prior, each prior, error maps...),
    one column per frame, as the paper's Fig. 4/5.

    Args:
        rows: row label -> images of that row, all rows with the same count; each image uint8 RGB
            [H, W, 3] or a grey/scalar map [H, W] (drawn with a grey scale).
        path: PNG to write.
        column_titles: one per column; default ``"frame 0"``, ``"frame 1"``, ...
        title: optional figure title.
    """
    if not rows:
        raise ValueError("frame_strip needs at least one row")
    counts = {name: len(images) for name, images in rows.items()}
    n_cols = next(iter(counts.values()))
    if n_cols == 0 or any(c != n_cols for c in counts.values()):
        raise ValueError(f"every row needs the same, non-zero number of images, got {counts}")
    titles = list(column_titles) if column_titles is not None else [f"frame {j}" for j in range(n_cols)]
    if len(titles) != n_cols:
        raise ValueError(f"{len(titles)} column titles for {n_cols} columns")
    first = _numpy(next(iter(rows.values()))[0], "image", (2, 3))
    aspect = first.shape[0] / first.shape[1]
    cell_w = 2.6
    fig = Figure(figsize=(cell_w * n_cols + 0.6, cell_w * aspect * len(rows) + 0.5 + (0.3 if title else 0.0)),
                 layout="constrained")
    axes = fig.subplots(len(rows), n_cols, squeeze=False)
    for i, (name, images) in enumerate(rows.items()):
        for j, image in enumerate(images):
            a = _numpy(image, f"image {j} of row {name!r}", (2, 3))
            ax = axes[i, j]
            ax.imshow(a, cmap="gray" if a.ndim == 2 else None, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(titles[j], fontsize="small")
            if j == 0:
                ax.set_ylabel(name, fontsize="small")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


# ----------------------------------------------------------------------------------------------------
# video


def labelled_row(panels: Sequence[np.ndarray], labels: Sequence[str]) -> np.ndarray:
    """uint8 RGB images [H, W, 3] side by side, each under a black caption strip with its label in white.

    Args:
        panels: images of the same height.
        labels: one per panel; a label wider than its panel is cut.
    Returns:
        uint8 [H + strip, sum of widths, 3].
    """
    import cv2

    if len(panels) != len(labels):
        raise ValueError(f"{len(panels)} panels but {len(labels)} labels")
    height = panels[0].shape[0]
    scale = max(0.3, min(0.6, height / 300))
    strip = int(round(26 * scale / 0.6)) + 2
    out = []
    for panel, label in zip(panels, labels, strict=True):
        caption = np.zeros((strip, panel.shape[1], 3), np.uint8)
        cv2.putText(caption, label, (3, strip - 6), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255),
                    1, cv2.LINE_AA)
        out.append(np.concatenate([caption, np.asarray(panel, np.uint8)], axis=0))
    return np.concatenate(out, axis=1)


def write_video(frames: Iterable[Any], path: str | os.PathLike, fps: float = 10) -> Path:
    """Encode uint8 RGB frames as an H.264 MP4 (libx264, yuv420p) through imageio-ffmpeg.

    yuv420p needs even sizes, so odd heights/widths are padded with one black row/column at the
    bottom/right.

    Args:
        frames: uint8 images [H, W, 3], all of the same size (any iterable; consumed once).
        path: the MP4 to write.
        fps: frames per second.
    """
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps!r}")
    with _atomic_path(path) as tmp:
        writer = imageio.get_writer(tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264",
                                    pixelformat="yuv420p", macro_block_size=1, ffmpeg_log_level="error")
        try:
            shape, count = None, 0
            for k, frame in enumerate(frames):
                a = _numpy(frame, f"video frame {k}", 3)
                if a.dtype != np.uint8 or a.shape[2] != 3 or (shape is not None and a.shape != shape):
                    expected = "uint8 [H, W, 3]" if shape is None else f"uint8 {shape}, as frame 0"
                    raise ValueError(f"video frame {k} must be {expected}, got {a.dtype} {a.shape}")
                shape = a.shape
                pad = ((0, a.shape[0] % 2), (0, a.shape[1] % 2), (0, 0))
                writer.append_data(np.pad(a, pad) if any(p[1] for p in pad) else a)
                count += 1
            if count == 0:
                raise ValueError("write_video got no frames")
        finally:
            writer.close()
    return Path(path)
