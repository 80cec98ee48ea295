"""A contact sheet of a sequence, so that a person can look at what was rendered."""

from __future__ import annotations

import os
import uuid
from pathlib import Path

import numpy as np

from mipstereo.data.sequence import Sequence

__all__ = ["contact_sheet"]


def contact_sheet(seq: Sequence, path: str | os.PathLike, n_frames: int = 4) -> Path:
    """Write a PNG with one row per frame (``n_frames`` spread over the sequence): left image, right
    image and the disparity as a colour map (0 = invalid, shown black). Written atomically.

    Frames flagged in ``seq.extras["bad_frames"]`` are marked in their row's title.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    path = Path(path)
    n = len(seq)
    if n == 0:
        raise ValueError(f"sequence {seq.name!r} has no frames to show")
    frames = np.unique(np.linspace(0, n - 1, min(n_frames, n)).round().astype(int))
    disparities = [None if seq.disparity is None else np.asarray(seq.disparity[i], np.float32)
                   for i in frames]
    d_max = max((float(np.nanmax(d, initial=0.0)) for d in disparities if d is not None), default=1.0) or 1.0
    bad = np.asarray(seq.extras.get("bad_frames", np.zeros(n, bool)))
    h, w = seq.size
    columns = 3 if seq.disparity is not None else 2
    fig, axes = plt.subplots(len(frames), columns, figsize=(columns * 3.2 * w / h, len(frames) * 3.2 + 0.4),
                             squeeze=False)
    for row, (i, d) in enumerate(zip(frames, disparities, strict=True)):
        flag = " (bad frame)" if bad.shape == (n,) and bad[i] else ""
        panels = [(seq.left[i], f"left {i}{flag}"), (seq.right[i], f"right {i}")]
        for col, (image, title) in enumerate(panels):
            axes[row, col].imshow(image)
            axes[row, col].set_title(title, fontsize=9)
        if d is not None:
            cmap = matplotlib.colormaps["turbo"].with_extremes(bad="black")
            shown = axes[row, 2].imshow(np.where(d > 0, d, np.nan), cmap=cmap, vmin=0.0, vmax=d_max)
            axes[row, 2].set_title(f"disparity {i} (px)", fontsize=9)
            fig.colorbar(shown, ax=axes[row, 2], fraction=0.046, pad=0.02)
        for ax in axes[row]:
            ax.set_axis_off()
    fig.suptitle(f"{seq.name}: {n} frames, {w}x{h}", fontsize=10)
    fig.tight_layout()
    partial = path.parent / f".{path.name}.partial-{uuid.uuid4().hex[:8]}.png"
    try:
        fig.savefig(partial, format="png", dpi=100)
        os.replace(partial, path)
    finally:
        plt.close(fig)
        partial.unlink(missing_ok=True)
    return path
