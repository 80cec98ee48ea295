"""The main job on the embedded default: a short run of the stress suite on the bundled model.

Every condition of suite ``v1`` (:mod:`mipstereo.bench`) once, on one short held-out sequence each
(test seed 0, which the suite itself does not use; presets taken in turn), with every prior x mode
and the baselines. What it reports first is the default, what ``mipstereo infer`` runs
(:func:`mipstereo.bench.default_method`), against no prior and against smoothing the outputs
causally; the best-of search over every configuration follows in ``summary.md``. Writes under ``out/``:

    results.json, failures.json   the bench schema (docs/results-schema.md)
    summary.md, tables/           the default's table, the best-of table, one table per condition
    figures/                      per condition: EPE bars with intervals, per-frame EPE with faulty frames shaded
    video.mp4                     left | ground truth | no prior | default fusion, for the `faults` sequence
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from mipstereo import viz
from mipstereo.bench import (
    SUITES,
    SequenceSpec,
    aggregate,
    default_headline,
    default_method,
    default_table,
    headline_table,
    run_suite,
    shorter,
    write_outputs,
)
from mipstereo.data.sequence import Sequence
from mipstereo.models.weights import DEFAULT_MODEL

__all__ = ["DemoConfig", "run_demo"]


@dataclass
class DemoConfig:
    """What ``mipstereo demo`` runs; defaults sized to finish within 2 minutes on a 2-core CPU."""

    model: str = DEFAULT_MODEL  # the bundled model every command uses by default
    suite: str = "v1"  # its conditions, once each
    seed: int = 0  # a test seed (0-999, disjoint from training's >= 1,000,000) that suite v1 does not use
    frames: int = 16  # per sequence: 1.6 s at 10 fps, what fits 2 minutes for 8 conditions
    size: tuple[int, int] = (128, 256)  # a size the bundled model was trained at, small enough for 2 minutes
    video: bool = True
    figures: bool = True
    video_condition: str = "faults"  # where the prior has something to repair


def _video_writer(out: Path, condition: str, fps: float = 10.0):
    """A bench hook writing left | GT | no prior | default fusion, labelled, for the first ``condition`` sequence."""
    written: list[Path] = []

    def hook(spec: SequenceSpec, seq: Sequence, outputs: dict[str, np.ndarray]) -> None:
        if written or spec.condition.name != condition:
            return
        gt = None if seq.disparity is None else np.asarray(seq.disparity)
        vmax = float(np.nanpercentile(gt[gt > 0], 99.5)) if gt is not None else float(np.nanmax(outputs["none"]))
        fused = next((k for k in (default_method(), "gyro/filter", "gyro/smoother") if k in outputs), "none")
        labels = ["left", *(["ground truth"] if gt is not None else []), "no prior",
                  "default fusion" if fused == default_method() else fused]

        def frames():
            for i in range(len(seq)):
                panels = [np.asarray(seq.left[i])]
                if gt is not None:
                    panels.append(viz.disparity_to_color(gt[i], vmax=vmax))
                panels += [viz.disparity_to_color(outputs["none"][i], vmax=vmax),
                           viz.disparity_to_color(outputs[fused][i], vmax=vmax)]
                yield viz.labelled_row(panels, labels)

        written.append(viz.write_video(frames(), out / "video.mp4", fps=fps))

    return hook, written


def run_demo(config: DemoConfig, out: Path, progress: bool = True) -> dict:
    """Run the demo; returns {"rows", "aggregated", "failures", "table" (the default's), "headline" (one line),
    "best_table" (the best-of search), "seconds", "video", "meta"}."""
    from mipstereo import models

    start = time.perf_counter()
    model = models.load(config.model)
    suite = replace(shorter(SUITES[config.suite], config.seed, config.frames), size=config.size)
    hook, video = _video_writer(out, config.video_condition) if config.video else (None, [])
    result = run_suite(model, suite, quick=True, gp_priors=models.trained_priors(model), progress=progress,
                       on_outputs=hook)
    out.mkdir(parents=True, exist_ok=True)
    write_outputs(result, out, figures=config.figures)
    aggregated = aggregate(result.rows)
    return {"rows": result.rows, "aggregated": aggregated, "failures": result.failures,
            "table": default_table(aggregated), "headline": default_headline(aggregated),
            "best_table": headline_table(aggregated), "seconds": time.perf_counter() - start,
            "video": video[0] if video else None, "meta": result.meta}
