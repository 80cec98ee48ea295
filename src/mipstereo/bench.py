"""The stress suite: where a prior pays and where it hurts, condition by condition.

A :class:`Suite` is data: a size, seeds, scene presets and named :class:`Condition` s (how each
sequence is rendered), and the methods to run on every sequence: every prior x mode x fusion
configuration of the estimator, plus the baselines ``output-gp``, ``output-ema`` and ``sgbm``.
:func:`run_suite` renders each sequence, encodes it once and decodes every method from the stored
encoding (:func:`mipstereo.evaluate.evaluate_sequence`), scores it, and splits D1/EPE into the
frames the renderer corrupted (``extras["bad_frames"]``) and the others. :func:`aggregate` gives
per (condition, method) the mean over sequences and a 95 % t-interval; :func:`write_outputs`
writes ``results.json`` (``docs/results-schema.md``), a Markdown table per condition and the
figures. ``mipstereo bench`` runs a suite; ``mipstereo demo`` a short one.

Suite ``v1`` (seeds 101-103 for every condition, so conditions differ only in how the same scenes
are rendered; ``long`` uses seed 150; the demo uses seed 0; all are test seeds 0-999, disjoint from
training's >= 1,000,000):

- ``clean``: no image corruption, a noise-free gyro;
- ``default``: the presets' default corruptions (about 5 % of frames hit by glare or a dropout);
- ``faults``: glare, row dropout or whole-frame dropout on 10 % of the frames (at least one);
- ``low-light``: sensor noise x4 (read and shot noise standard deviations) and a 4x longer exposure;
- ``shaky``: bursts of fast hand rotation (1-3 rad/s peaks, about one per 1.5 s) with motion blur
  of an exposure of at least 12 ms;
- ``exposure``: auto-exposure hunting: flicker std 0.25 (log gain) and left/right mismatch 0.08;
- ``gyro-degraded``: gyro bias x5, white noise x5, 50 Hz instead of 200 Hz;
- ``unseen``: ``orbit``, a scene type the bundled model was not trained on, default corruptions;
- ``long``: one 500-frame ``handheld`` sequence (memory and drift), in the full suite only.
"""

from __future__ import annotations

import json
import math
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from mipstereo import metrics, viz
from mipstereo.atomic import atomic_write_text
from mipstereo.data.sequence import Sequence
from mipstereo.evaluate import (
    BASELINES,
    EvaluateConfig,
    evaluate_sequence,
    method_key,
    row_key,
    safe_filename,
    warm_up,
    write_failures,
)
from mipstereo.fusion import NO_PRIOR, Mode, Noise, get_prior
from mipstereo.provenance import git_commit

__all__ = ["Condition", "Suite", "SequenceSpec", "SUITES", "FUSIONS", "BenchResult", "run_suite", "aggregate",
           "headline", "default_method", "default_comparison", "default_headline", "default_table", "write_outputs",
           "METRICS"]

# Every fusion configuration the estimator offers, each SequenceEstimator(..., **fusion); {} is the paper's
# (latent level only, no motion compensation, fixed noise) and runs with every prior x mode. The engine's
# other configurations run with the Markovian priors that see rotation (gyro) or translation (time, pose)
# in the two modes a user picks between; "learned" noise only where the model has trained noise heads.
_ENGINE_SCOPE = {"priors": ("time", "gyro", "pose"), "modes": ("smoother", "filter")}
FUSIONS: tuple[dict, ...] = (
    {},
    {"levels": "all", **_ENGINE_SCOPE},
    {"levels": "all", "compensate": "rotation", **_ENGINE_SCOPE},
    {"levels": "all", "noise": "robust", **_ENGINE_SCOPE},
    {"levels": "all", "noise": "pixel", **_ENGINE_SCOPE},
    {"levels": "all", "compensate": "motion", "noise": "pixel", **_ENGINE_SCOPE},
    {"levels": "all", "noise": "learned", **_ENGINE_SCOPE},
    {"levels": "latent", "noise": "robust", **_ENGINE_SCOPE},
)
# The scene presets every condition renders (unless it names its own). Add a new preset here.
SUITE_PRESETS: tuple[str, ...] = ("handheld", "driving")
METRICS = ("d1_all", "epe", "tepe", "flicker", "ssim", "psnr", "fps", "d1_faulty", "epe_faulty", "d1_clean",
           "epe_clean")
OCCLUDER_MIN_FRAMES = 30  # faults adds a near occluder to sequences at least this long
_FAULT_STREAM = 7  # the faults condition draws its frames from rng([seed, 7]), apart from the renderer's


RenderOptions = Callable[[object, int, int], dict]  # (preset, n_frames, seed) -> synthetic.render keywords


def _no_change(preset, n_frames: int, seed: int) -> dict:
    return {}


def _clean(preset, n_frames: int, seed: int) -> dict:
    return {"clean": True}


def _faults(preset, n_frames: int, seed: int) -> dict:
    rng = np.random.default_rng([int(seed), _FAULT_STREAM])
    occluder = n_frames >= OCCLUDER_MIN_FRAMES  # it spans 3-6 frames: too many of a short sequence
    count = max(1, int(round(0.1 * n_frames)) - (4 if occluder else 0))
    frames = rng.choice(np.arange(1, n_frames) if n_frames > 1 else np.arange(1), count, replace=False)
    corruptions = {"bad_frames": tuple(sorted(int(i) for i in frames)), "bad_kinds": ("glare", "dropout"),
                   "occluders": int(occluder)}  # a near object crossing part of the view for 3-6 frames
    return {"corruptions": corruptions}


def _low_light(preset, n_frames: int, seed: int) -> dict:
    c = preset.corruptions
    return {"corruptions": {"read_noise": 4 * c.read_noise, "shot_noise": 16 * c.shot_noise,  # std x4
                            "exposure_s": 4 * c.exposure_s}}


def _shaky(preset, n_frames: int, seed: int) -> dict:
    from mipstereo.data.synthetic.camera_path import with_rotation_bursts

    return {"world": with_rotation_bursts(preset.world),
            "corruptions": {"exposure_s": max(preset.corruptions.exposure_s, 0.012)}}


def _exposure(preset, n_frames: int, seed: int) -> dict:
    return {"corruptions": {"flicker_std": 0.25, "mismatch_std": 0.08}}


def _gyro_degraded(preset, n_frames: int, seed: int) -> dict:
    g = preset.gyro_noise
    return {"gyro_noise": {"bias_std": 5 * g.bias_std, "noise_density": 5 * g.noise_density}, "imu_rate_hz": 50.0}


@dataclass(frozen=True)
class Condition:
    """One named way of rendering the suite's sequences.

    Attributes:
        name: as in tables and ``results.json``.
        about: one line for people.
        options: (preset, n_frames, seed) -> keyword arguments of ``synthetic.render`` (``clean``,
            ``corruptions``, ``gyro_noise``, ``imu_rate_hz``, ``world``, ...).
        presets: scene presets; None = the suite's.
        frames: frames per sequence; None = the suite's.
        seeds: None = the suite's.
        full_only: left out of ``--quick`` runs.
    """

    name: str
    about: str
    options: RenderOptions = _no_change
    presets: tuple[str, ...] | None = None
    frames: int | None = None
    seeds: tuple[int, ...] | None = None
    full_only: bool = False


@dataclass(frozen=True)
class SequenceSpec:
    """One sequence of a suite run: ``condition`` applied to ``preset`` with ``seed``."""

    condition: Condition
    preset: str
    seed: int
    frames: int
    size: tuple[int, int]

    @property
    def name(self) -> str:
        return f"{self.preset}-s{self.seed}"

    def render(self) -> Sequence:
        from mipstereo.data import synthetic

        options = dict(self.condition.options(synthetic.PRESETS[self.preset], self.frames, self.seed))
        return synthetic.render(self.preset, self.frames, size=self.size, seed=self.seed, **options)


@dataclass(frozen=True)
class Suite:
    """A versioned set of conditions and the methods run on each (see the module docstring for ``v1``).

    Attributes:
        name: the suite's name and version, e.g. "v1"; a changed suite gets a new name.
        size: (H, W) px of every sequence: what the model under test handles (the bundled model: 128x256).
        frames: frames per sequence (10 fps): 40 = 4 s, long enough for the prior's length-scale.
        seeds: the sequences of a condition, per preset.
        quick_frames: frames per sequence of ``--quick`` (one sequence per condition).
        conditions: the conditions, in table order.
        presets: scene presets of every condition that does not name its own.
        priors, modes, fusions: the latent-fusion methods: every combination is run. ``dense`` is
            left out of the modes: it is the O(N³) reference of ``smoother`` (same numbers), and
            ``pose-full`` takes the dense path in every mode anyway.
        baselines: output smoothing and SGBM (:mod:`mipstereo.baselines`).
        lag: look-ahead frames of ``fixed-lag``.
    """

    name: str
    size: tuple[int, int]
    frames: int
    seeds: tuple[int, ...]
    quick_frames: int
    conditions: tuple[Condition, ...]
    presets: tuple[str, ...] = SUITE_PRESETS
    priors: tuple[str, ...] = ("none", "time", "gyro", "time*gyro", "pose", "pose-full")
    modes: tuple[str, ...] = ("smoother", "filter", "fixed-lag")
    fusions: tuple[dict, ...] = FUSIONS
    baselines: tuple[str, ...] = BASELINES
    lag: int = 3

    def sequences(self, quick: bool = False) -> list[SequenceSpec]:
        """The sequences to run: every condition x preset x seed, or for ``quick`` one short sequence
        per condition (the first seed; presets taken in turn so that each is covered)."""
        specs = []
        for k, cond in enumerate(c for c in self.conditions if not (quick and c.full_only)):
            presets = cond.presets or self.presets
            seeds = cond.seeds or self.seeds
            if quick:
                specs.append(SequenceSpec(cond, presets[k % len(presets)], seeds[0], self.quick_frames, self.size))
                continue
            specs += [SequenceSpec(cond, p, s, cond.frames or self.frames, self.size) for p in presets for s in seeds]
        return specs

    def condition_names(self) -> list[str]:
        return [c.name for c in self.conditions]


V1 = Suite(
    name="v1", size=(128, 256), frames=40, seeds=(101, 102, 103), quick_frames=10,
    conditions=(
        Condition("clean", "no image corruption, noise-free gyro", _clean),
        Condition("default", "the presets' default corruptions", _no_change),
        Condition("faults", "glare / row dropout / whole-frame dropout on 10 % of frames, a near occluder",
                  _faults),
        Condition("low-light", "sensor noise x4 and a 4x longer exposure (motion blur)", _low_light),
        Condition("shaky", "bursts of fast hand rotation with motion blur", _shaky),
        Condition("exposure", "auto-exposure hunting: strong flicker, left/right mismatch", _exposure),
        Condition("gyro-degraded", "gyro bias x5, noise x5, 50 Hz instead of 200 Hz", _gyro_degraded),
        Condition("unseen", "a scene type the bundled model was not trained on (orbit)", _no_change,
                  presets=("orbit",)),
        Condition("long", "one 500-frame sequence (memory and drift)", _no_change, presets=("handheld",),
                  frames=500, seeds=(150,), full_only=True),
    ),
)
SUITES: dict[str, Suite] = {"v1": V1}


SpecHook = Callable[[SequenceSpec, Sequence, dict[str, np.ndarray]], None]


@dataclass
class BenchResult:
    """What :func:`run_suite` returns.

    Attributes:
        rows: one per condition x sequence x method (``docs/results-schema.md``).
        failures: (condition/sequence, message) for sequences that failed and priors that could not run.
        curves: (condition, sequence) -> {"bad_frames": [N] bool, "epe": {method: [N] px}}.
        meta: suite, size, model, machine, date, commit, seconds.
    """

    rows: list[dict]
    failures: list[tuple[str, str]]
    curves: dict[tuple[str, str], dict]
    meta: dict = field(default_factory=dict)


def _split_scores(pred: np.ndarray, gt: np.ndarray | None, bad: np.ndarray) -> dict[str, float | None]:
    """D1/EPE over the faulty frames and over the others (None where there are none, or no GT)."""
    out: dict[str, float | None] = dict.fromkeys(("d1_faulty", "epe_faulty", "d1_clean", "epe_clean"))
    if gt is None:
        return out
    for part, frames in (("faulty", bad), ("clean", ~bad)):
        if frames.any() and metrics.valid_mask(gt[frames]).any():
            out[f"d1_{part}"] = float(metrics.d1_all(pred[frames], gt[frames]))
            out[f"epe_{part}"] = float(metrics.epe(pred[frames], gt[frames]))
    return out


def _sequence_rows(suite: Suite, spec: SequenceSpec, seq: Sequence, evaluation) -> tuple[list[dict], dict]:
    gt = None if seq.disparity is None else np.asarray(seq.disparity)
    bad = np.asarray(seq.extras.get("bad_frames", np.zeros(len(seq), bool)), bool)
    rows, epe_curves = [], {}
    for r in evaluation.rows:
        key = row_key(r)
        pred = evaluation.outputs[key]
        row = {"suite": suite.name, "condition": spec.condition.name, "sequence": spec.name, "preset": spec.preset,
               "seed": spec.seed, "method": key, **{k: v for k, v in r.items() if k != "sequence"},
               **_split_scores(pred, gt, bad), "n_faulty": int(bad.sum())}
        rows.append(row)
        if gt is not None:
            epe_curves[key] = metrics.epe(pred, gt, reduction="per_frame")
    return rows, {"bad_frames": bad, "epe": epe_curves}


def runnable_fusions(model: torch.nn.Module, fusions: tuple[dict, ...], gp_priors: dict | None = None
                     ) -> tuple[dict, ...]:
    """``fusions`` without the "learned"-noise entries the model cannot run (no trained noise heads for
    one of the entry's priors)."""
    from mipstereo.models import trained_priors

    priors = {**trained_priors(model), **(gp_priors or {})}

    def runnable(fusion: dict) -> bool:
        kinds = fusion.get("priors", ("gyro",))
        needs_heads = Noise(fusion.get("noise", Noise.FIXED)).needs_heads
        return not needs_heads or all("noise_heads" in priors.get(k, {}) for k in kinds)

    return tuple(f for f in fusions if runnable(f))


def run_suite(model: torch.nn.Module, suite: Suite, quick: bool = False, gp_priors: dict | None = None,
              batch_size: int = 4, progress: bool = True, on_outputs: SpecHook | None = None,
              specs: list[SequenceSpec] | None = None) -> BenchResult:
    """Run every method on every sequence of ``suite`` (``specs``: a chosen subset of its sequences).

    ``on_outputs(spec, seq, outputs)``, when given, receives each sequence's disparity maps keyed by
    method (e.g. to write a video).

    One sequence failing (to render, or later) is recorded in ``failures`` and the others still run.
    The network is warmed up once on the first sequence before anything is timed.
    """
    start, commit = time.perf_counter(), git_commit(short=True)  # the code that runs, not HEAD at the end
    fusions = runnable_fusions(model, suite.fusions, gp_priors)
    if quick:  # one look at each engine configuration: the causal gyro row
        fusions = tuple({**f, "priors": ("gyro",), "modes": ("filter",)} if f else f for f in fusions)
    config = EvaluateConfig(priors=suite.priors, modes=suite.modes, fusions=fusions, lag=suite.lag,
                            baselines=suite.baselines, batch_size=batch_size, figures=False, progress=False,
                            gp_priors=dict(gp_priors or {}))
    specs = suite.sequences(quick) if specs is None else specs
    rows, failures, curves = [], [], {}
    warm = False
    bar = tqdm(specs, desc=f"bench {suite.name}", unit="seq", disable=not progress)
    for spec in bar:
        label = f"{spec.condition.name}/{spec.name}"
        bar.set_postfix_str(label)
        try:
            seq = spec.render()
            if not warm:
                warm_up(model, seq, batch_size)
                warm = True
            hook = None if on_outputs is None else (lambda s, o, spec=spec: on_outputs(spec, s, o))
            evaluation = evaluate_sequence(model, seq, config, on_outputs=hook, name=spec.name)
            seq_rows, seq_curves = _sequence_rows(suite, spec, seq, evaluation)
        except Exception as error:  # reported; the other sequences still run
            failures.append((label, f"{type(error).__name__}: {' '.join(str(error).split())}"))
            continue
        rows += seq_rows
        curves[(spec.condition.name, spec.name)] = seq_curves
        failures += [(label, message) for message in evaluation.skipped]
    meta = {"suite": suite.name, "quick": quick, "size": list(suite.size), "sequences": len(specs),
            "fusions": [dict(f) for f in fusions], "seconds": time.perf_counter() - start,
            "machine": machine_description(model),
            "date": datetime.now(timezone.utc).isoformat(timespec="seconds"), "commit": commit}
    return BenchResult(rows, failures, curves, meta)


def machine_description(model: torch.nn.Module | None = None) -> str:
    """E.g. "2-core x86_64 CPU, torch 2.13.0 (2 threads), cpu"."""
    device = "cpu" if model is None else str(next(model.parameters()).device)
    if device.startswith("cuda"):
        device = f"{device} ({torch.cuda.get_device_name(torch.device(device))})"
    return (f"{os.cpu_count()}-core {platform.machine()} {platform.system()}, torch {torch.__version__} "
            f"({torch.get_num_threads()} threads), device {device}")


# ----------------------------------------------------------------------------------------- aggregate


def t_interval(values: list[float], confidence: float = 0.95) -> tuple[float, float] | None:
    """Student-t interval of the mean of ``values`` (scipy.stats.t); None for fewer than 2 values."""
    from scipy import stats

    if len(values) < 2:
        return None
    v = np.asarray(values, np.float64)
    sem = float(stats.sem(v))
    if sem == 0.0:
        return (float(v.mean()), float(v.mean()))
    low, high = stats.t.interval(confidence, len(v) - 1, loc=float(v.mean()), scale=sem)
    return (float(low), float(high))


PAIRED = ("epe", "d1_all", "epe_faulty", "epe_clean")  # metrics also compared with `none`, sequence by sequence


def aggregate(rows: list[dict]) -> list[dict]:
    """Per (condition, method): the mean of each metric over sequences, its 95 % t-interval
    (``<metric>_ci95`` = [low, high], null for fewer than two sequences) and ``n_<metric>``,
    the sequences that had it (faulty-frame metrics only exist where a sequence had faulty frames).

    For the metrics in :data:`PAIRED` also ``<metric>_vs_none``: the mean over sequences of the
    method's value minus ``none``'s on the same sequence, and its t-interval ``<metric>_vs_none_ci95``:
    the scenes differ far more than the methods, so a difference is judged by this paired interval.
    """
    none = {(r["condition"], r["sequence"]): r for r in rows if r["method"] == NO_PRIOR.name}
    out = []
    for condition, method in dict.fromkeys((r["condition"], r["method"]) for r in rows):
        mine = [r for r in rows if r["condition"] == condition and r["method"] == method]
        agg = {k: mine[0][k] for k in ("suite", "condition", "method", "prior", "mode", "levels", "compensate",
                                       "noise")}
        agg.update(sequence="ALL", n_sequences=len(mine), n_frames=sum(r["n_frames"] for r in mine),
                   n_faulty=sum(r["n_faulty"] for r in mine))
        for metric in METRICS:
            values = [r[metric] for r in mine if r.get(metric) is not None and math.isfinite(r[metric])]
            agg[metric] = float(np.mean(values)) if values else None
            interval = t_interval(values)
            agg[f"{metric}_ci95"] = None if interval is None else list(interval)
            agg[f"n_{metric}"] = len(values)
        for metric in PAIRED:
            diffs = [r[metric] - base[metric] for r in mine
                     if (base := none.get((r["condition"], r["sequence"]))) is not None
                     and r.get(metric) is not None and base.get(metric) is not None]
            agg[f"{metric}_vs_none"] = float(np.mean(diffs)) if diffs else None
            interval = t_interval(diffs)
            agg[f"{metric}_vs_none_ci95"] = None if interval is None else list(interval)
        out.append(agg)
    return out


def _is_fused(row: dict) -> bool:
    return row["prior"] not in BASELINES and get_prior(row["prior"]).fuses


def _paired_output_gp(mode: str) -> str:
    """The output-GP row to compare a fused row with: the causal one for a causal mode."""
    return method_key("output-gp", Mode.FILTER if Mode(mode).causal else Mode.SMOOTHER)


def headline(aggregated: list[dict], metric: str = "epe") -> list[dict]:
    """Per condition: the fused method with the lowest mean ``metric`` against no prior and against the
    output GP of the same causality, with the relative change (negative = the prior helps).

    The best method is picked on the same sequences it is scored on, so its edge is optimistic.
    """
    out = []
    for condition in dict.fromkeys(a["condition"] for a in aggregated):
        mine = {a["method"]: a for a in aggregated if a["condition"] == condition}
        fused = [a for a in mine.values() if _is_fused(a) and a[metric] is not None]
        if not fused:
            continue
        best = min(fused, key=lambda a: a[metric])
        none, ogp = mine.get("none"), mine.get(_paired_output_gp(best["mode"]))
        row = {"condition": condition, "best": best["method"], "metric": metric, "best_value": best[metric],
               "best_faulty": best.get(f"{metric}_faulty")}
        for name, other in (("none", none), ("output_gp", ogp)):
            value = None if other is None else other[metric]
            row[name] = value
            row[f"{name}_faulty"] = None if other is None else other.get(f"{metric}_faulty")
            row[f"change_vs_{name}"] = None if not value else (best[metric] - value) / value
        row["output_gp_method"] = None if ogp is None else ogp["method"]
        row["change_vs_none_ci95"] = best.get(f"{metric}_vs_none_ci95")  # px, paired over sequences
        out.append(row)
    return out


def default_method() -> str:
    """The method key of what ``mipstereo infer`` runs by default (:class:`mipstereo.infer.InferConfig`: the
    gyro prior, causal filter, :data:`mipstereo.fusion.DEFAULT_FUSION`), e.g. "gyro/filter/levels=all/noise=robust"."""
    from mipstereo.infer import InferConfig

    c = InferConfig()
    return method_key(c.prior, c.mode, {"levels": c.levels, "compensate": c.compensate, "noise": c.noise})


DEFAULT_BASELINE = method_key("output-gp", "filter")  # smoothing the outputs, causally: the default's fair rival
_DEFAULT_METRICS = (("epe", "EPE"), ("epe_faulty", "EPE faulty"), ("epe_clean", "EPE clean"), ("tepe", "TEPE"))


def default_comparison(aggregated: list[dict]) -> list[dict]:
    """Per condition: the aggregated rows of ``none``, the default fusion and causal output smoothing,
    ``{"condition", "none", "default", "output_gp"}`` (a value None where the method did not run)."""
    key = default_method()
    out = []
    for condition in dict.fromkeys(a["condition"] for a in aggregated):
        mine = {a["method"]: a for a in aggregated if a["condition"] == condition}
        out.append({"condition": condition, "none": mine.get("none"), "default": mine.get(key),
                    "output_gp": mine.get(DEFAULT_BASELINE)})
    return out


def _relative(rows: list[dict], metric: str, method: str, against: str) -> tuple[float | None, int]:
    """(mean over conditions of ``method``'s ``metric``) / (the same of ``against``) - 1, over the conditions
    where both have it, and how many those are."""
    pairs = [(r[method][metric], r[against][metric]) for r in rows
             if r[method] is not None and r[against] is not None
             and r[method].get(metric) is not None and r[against].get(metric) is not None]
    if not pairs or not sum(b for _, b in pairs):
        return None, len(pairs)
    return sum(a for a, _ in pairs) / sum(b for _, b in pairs) - 1.0, len(pairs)


def default_headline(aggregated: list[dict]) -> str:
    """One line: what the default fusion did here, against no prior and against causal output smoothing
    (relative change of the mean over conditions; negative = lower error with the prior)."""
    rows = default_comparison(aggregated)
    parts = []
    for against, name in (("none", "no prior"), ("output_gp", DEFAULT_BASELINE)):
        faulty, n_faulty = _relative(rows, "epe_faulty", "default", against)
        tepe, _ = _relative(rows, "tepe", "default", against)
        clean, _ = _relative(rows, "epe_clean", "default", against)
        if faulty is None and tepe is None and clean is None:
            continue
        parts.append(f"faulty-frame EPE {_sign(faulty)} ({n_faulty} condition{'s' if n_faulty != 1 else ''} with "
                     f"faulty frames), TEPE {_sign(tepe)}, clean-frame EPE {_sign(clean)} against {name}")
    if not parts:
        return f"default fusion ({default_method()}): not measured"
    return f"default fusion ({default_method()}): " + "; ".join(parts)


def default_table(aggregated: list[dict]) -> str:
    """Per condition, three rows: no prior, the default fusion and causal output smoothing; EPE over all,
    faulty and clean frames and TEPE (px), each fused row's change against no prior."""
    header = " | ".join(f"{label} px | vs none" for _, label in _DEFAULT_METRICS)
    lines = [f"| condition | method | {header} |", "|---|---|" + "---:|---:|" * len(_DEFAULT_METRICS)]
    for r in default_comparison(aggregated):
        for role, label in (("none", "none"), ("default", "default fusion"), ("output_gp", DEFAULT_BASELINE)):
            a = r[role]
            if a is None:
                continue
            cells = []
            for metric, _ in _DEFAULT_METRICS:
                base = None if r["none"] is None else r["none"].get(metric)
                reference = a is r["none"]
                change = None if reference or a.get(metric) is None or not base else (a[metric] - base) / base
                cells += [_v(a.get(metric)), "" if reference else _sign(change)]
            lines.append(f"| {r['condition']} | {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------- outputs


def _pm(agg: dict, metric: str, digits: int) -> str:
    value, interval = agg.get(metric), agg.get(f"{metric}_ci95")
    if value is None:
        return "—"
    if interval is None:
        return f"{value:.{digits}f}"
    return f"{value:.{digits}f} ± {(interval[1] - interval[0]) / 2:.{digits}f}"


_TABLE_COLUMNS = (("D1-all %", "d1_all", 2), ("EPE px", "epe", 3), ("EPE faulty", "epe_faulty", 3),
                  ("EPE clean", "epe_clean", 3), ("D1 faulty %", "d1_faulty", 2), ("TEPE px", "tepe", 3),
                  ("flicker px", "flicker", 3), ("SSIM", "ssim", 4), ("PSNR dB", "psnr", 2), ("fps", "fps", 1))


def condition_table(aggregated: list[dict], condition: str) -> str:
    """A Markdown table of one condition: mean ± half the 95 % interval over its sequences."""
    mine = [a for a in aggregated if a["condition"] == condition]
    lines = ["| method | " + " | ".join(c[0] for c in _TABLE_COLUMNS) + " |",
             "|---|" + "---:|" * len(_TABLE_COLUMNS)]
    for a in mine:
        lines.append(f"| {a['method']} | " + " | ".join(_pm(a, key, d) for _, key, d in _TABLE_COLUMNS) + " |")
    n = mine[0]["n_sequences"] if mine else 0
    return f"### {condition} ({n} sequence{'s' if n != 1 else ''})\n\n" + "\n".join(lines)


def _sign(change: float | None) -> str:
    if change is None:
        return "—"
    return f"{100 * change:+.1f} %"


def _v(value: float | None, digits: int = 3) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


def headline_table(aggregated: list[dict]) -> str:
    """Per condition: best fused configuration vs no prior and vs output-gp (EPE, all and faulty frames)."""
    lines = ["| condition | best fused | EPE best | EPE none | vs none | 95 % CI of best − none (px) | "
             "EPE output-gp | vs output-gp | EPE faulty best / none |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for h in headline(aggregated):
        faulty = ("—" if h["best_faulty"] is None else f"{h['best_faulty']:.3f} / {_v(h['none_faulty'])}")
        ci = h["change_vs_none_ci95"]
        ci_text = "—" if ci is None else f"[{ci[0]:+.3f}, {ci[1]:+.3f}]"
        lines.append(f"| {h['condition']} | {h['best']} | {_v(h['best_value'])} | {_v(h['none'])} | "
                     f"{_sign(h['change_vs_none'])} | {ci_text} | {_v(h['output_gp'])} "
                     f"({h['output_gp_method'] or '—'}) | {_sign(h['change_vs_output_gp'])} | {faulty} |")
    return "\n".join(lines)


def gyro_table(aggregated: list[dict]) -> str:
    """Per condition: κ_gyro smoother and filter against none and output-gp, faulty vs clean frames."""
    methods = ("none", "gyro/smoother", "gyro/filter", "output-gp/smoother", "output-gp/filter")
    lines = ["| condition | " + " | ".join(f"{m} EPE all / faulty / clean" for m in methods) + " |",
             "|---|" + "---:|" * len(methods)]
    for condition in dict.fromkeys(a["condition"] for a in aggregated):
        mine = {a["method"]: a for a in aggregated if a["condition"] == condition}
        cells = []
        for m in methods:
            a = mine.get(m)
            cells.append("—" if a is None else f"{_v(a['epe'])} / {_v(a['epe_faulty'])} / {_v(a['epe_clean'])}")
        lines.append(f"| {condition} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _bar_figure(aggregated: list[dict], condition: str, path: Path) -> Path:
    mine = [a for a in aggregated if a["condition"] == condition and a["epe"] is not None]
    values = {a["method"]: (a["epe"], a["epe_ci95"]) for a in mine}
    network = [a["epe_ci95"][1] if a["epe_ci95"] else a["epe"] for a in mine if a["prior"] != "sgbm"]
    clip = 1.3 * max(network) if network else None  # SGBM's bar may exceed it: cut and labelled
    n = mine[0]["n_sequences"] if mine else 0
    xlabel = "EPE (px), mean over sequences, 95 % t-interval" if n >= 2 else "EPE (px), one sequence: no interval"
    return viz.plot_bars(values, path, xlabel=xlabel,
                         title=f"{condition}: {n} sequence{'s' if n != 1 else ''}", clip_at=clip)


def _curve_figure(result: BenchResult, aggregated: list[dict], condition: str, path: Path) -> Path | None:
    keys = [k for k in result.curves if k[0] == condition]
    if not keys:
        return None
    curves = result.curves[keys[0]]
    best = next((h for h in headline(aggregated) if h["condition"] == condition), None)
    shown = ["none"] + ([best["best"], best["output_gp_method"]] if best else []) + ["output-ema"]
    series = {m: curves["epe"][m] for m in dict.fromkeys(s for s in shown if s) if m in curves["epe"]}
    if not series:
        return None
    return viz.plot_per_frame(series, path, ylabel="EPE (px)", marked=curves["bad_frames"],
                              title=f"{condition}: {keys[0][1]}, per-frame EPE")


def write_outputs(result: BenchResult, out: Path, figures: bool = True) -> dict[str, Path]:
    """results.json, failures.json, tables/<condition>.md, summary.md and figures/ under ``out``."""
    aggregated = aggregate(result.rows)
    out.mkdir(parents=True, exist_ok=True)
    written = {}
    payload = {**result.meta, "rows": result.rows, "aggregated": aggregated,
               "failures": [{"sequence": n, "error": m} for n, m in result.failures]}
    written["results"] = atomic_write_text(out / "results.json", json.dumps(payload, indent=1) + "\n")
    written["failures"] = write_failures(result.failures, out)
    conditions = list(dict.fromkeys(a["condition"] for a in aggregated))
    (out / "tables").mkdir(parents=True, exist_ok=True)
    tables = []
    for condition in conditions:
        table = condition_table(aggregated, condition)
        tables.append(table)
        atomic_write_text(out / "tables" / f"{safe_filename(condition)}.md", table + "\n")
        if figures:
            stem = out / "figures" / safe_filename(condition)
            _bar_figure(aggregated, condition, stem.with_name(stem.name + "_epe_bars.png"))
            _curve_figure(result, aggregated, condition, stem.with_name(stem.name + "_per_frame_epe.png"))
    summary = (f"# mipstereo bench {result.meta.get('suite')}{' --quick' if result.meta.get('quick') else ''}\n\n"
               f"{result.meta.get('machine')}; {result.meta.get('date')}; commit {result.meta.get('commit')}; "
               f"{result.meta.get('seconds', 0):.0f} s\n\n## The default fusion against no prior and output "
               f"smoothing\n\n{default_headline(aggregated)}\n\n{default_table(aggregated)}\n\n"
               f"## Best fused configuration per condition (EPE; picked on these same sequences, so optimistic)"
               f"\n\n{headline_table(aggregated)}\n\n## κ_gyro against none and output-gp (EPE px: all / faulty / "
               f"clean frames)\n\n{gyro_table(aggregated)}\n\n## Per condition\n\n" + "\n\n".join(tables) + "\n")
    written["summary"] = atomic_write_text(out / "summary.md", summary)
    return written


def shorter(suite: Suite, seed: int, frames: int) -> Suite:
    """``suite`` with one seed and ``frames`` per quick sequence (what ``mipstereo demo`` runs)."""
    return replace(suite, seeds=(seed,), quick_frames=frames)
