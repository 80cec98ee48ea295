"""The main job on the embedded default: the paper's ablation on held-out synthetic sequences.

Renders a hand-held and a driving sequence from the test seeds (never used in training), runs the
bundled model with no prior and with each prior in ``smoother`` and ``filter`` modes, adds the
output-smoothing baselines and SGBM, and writes under ``out/``:

    results.json, results.csv   the evaluate schema (docs/results-schema.md)
    table.md                    the printed table
    figures/...                 distances/covariances, latent correlation, per-frame errors, frames
    video.mp4                   left | ground truth | no prior | gyro prior, for the hand-held sequence
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mipstereo import viz
from mipstereo.atomic import atomic_write_text
from mipstereo.data.sequence import Sequence
from mipstereo.evaluate import BASELINES, EvaluateConfig, evaluate, format_table, write_results
from mipstereo.sources import SequenceSource

__all__ = ["DemoConfig", "run_demo"]


@dataclass
class DemoConfig:
    """What ``mipstereo demo`` runs; defaults sized to finish in a few minutes on a 2-core CPU."""

    model: str = "dispnetc-small-synthetic"  # the bundled model, trained by configs/dispnetc-small-synthetic.toml
    presets: tuple[str, ...] = ("handheld", "driving")  # the paper's two regimes: ZED-like and KITTI-like
    seed: int = 0  # test seeds 0-999 are disjoint from the training seeds (>= 1,000,000)
    frames: int = 40  # 4 s at 10 fps: long enough for the prior's length-scale to matter
    size: tuple[int, int] = (128, 256)  # what the bundled model was trained at
    priors: tuple[str, ...] = ("none", "time", "gyro", "time*gyro", "pose")  # Table 1's rows
    modes: tuple[str, ...] = ("smoother", "filter")  # offline and causal
    baselines: tuple[str, ...] = BASELINES
    video: bool = True
    figures: bool = True


def _sources(config: DemoConfig) -> list[SequenceSource]:
    from mipstereo.data import synthetic

    def loader(preset: str):
        return lambda: synthetic.render(preset, config.frames, size=config.size, seed=config.seed)

    return [(f"{p}-s{config.seed}", loader(p)) for p in config.presets]


def _video_writer(out: Path, fps: float = 10.0):
    """An evaluate hook that writes left | GT | no prior | gyro for the first sequence it sees."""
    written: list[Path] = []

    def hook(seq: Sequence, outputs: dict[str, np.ndarray]) -> None:
        if written:
            return
        gt = None if seq.disparity is None else np.asarray(seq.disparity)
        vmax = float(np.nanpercentile(gt[gt > 0], 99.5)) if gt is not None else float(np.nanmax(outputs["none"]))
        fused = next((k for k in ("gyro|smoother", "gyro|filter", "time|smoother") if k in outputs), "none")

        def frames():
            for i in range(len(seq)):
                panels = [np.asarray(seq.left[i])]
                if gt is not None:
                    panels.append(viz.disparity_to_color(gt[i], vmax=vmax))
                panels += [viz.disparity_to_color(outputs["none"][i], vmax=vmax),
                           viz.disparity_to_color(outputs[fused][i], vmax=vmax)]
                yield np.concatenate(panels, axis=1)

        written.append(viz.write_video(frames(), out / "video.mp4", fps=fps))

    return hook, written


def run_demo(config: DemoConfig, out: Path, progress: bool = True) -> dict:
    """Run the demo; returns {"rows", "failures", "table", "seconds", "video"}."""
    from mipstereo import models

    start = time.perf_counter()
    model = models.load(config.model)
    out.mkdir(parents=True, exist_ok=True)
    eval_config = EvaluateConfig(priors=config.priors, modes=config.modes, baselines=config.baselines,
                                 figures=config.figures, figure_sequences=len(config.presets), progress=progress,
                                 gp_priors=dict(model.priors))
    hook, video = _video_writer(out) if config.video else (None, [])
    rows, failures = evaluate(model, _sources(config), eval_config, out_dir=out, on_outputs=hook)
    table = format_table(rows)
    write_results(rows, out)
    atomic_write_text(out / "table.md", table + "\n")
    return {"rows": rows, "failures": failures, "table": table, "seconds": time.perf_counter() - start,
            "video": video[0] if video else None}
