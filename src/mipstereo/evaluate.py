"""The paper's evaluation protocol on any set of sequences: every prior, one encoder pass each.

For each sequence the encoder runs once; the stored latents are then fused and decoded under every
requested prior (Table 1 of the paper), and three baselines that the paper did not run are added:

- ``output-gp``: the same GP applied to the *output* disparity maps of the network (no prior in
  the latents), with hyperparameters fitted by marginal likelihood to those outputs: to the whole
  sequence for ``smoother``, to the past frames only for ``filter`` (:mod:`mipstereo.baselines`);
- ``output-ema``: an exponential moving average of the output disparities (weight ``ema_alpha``
  on the new frame);
- ``sgbm``: OpenCV's semi-global block matching per frame.

Results are rows of the documented schema (``docs/results-schema.md``)::

    {"sequence", "prior", "mode", "levels", "compensate", "noise", "d1_all", "epe", "ssim", "psnr", ...}

with null where a metric needs ground truth that is absent. D1-all and EPE are pooled over all
valid ground-truth pixels of a sequence (and, in the ``ALL`` rows, of all sequences), as the
KITTI protocol and the paper's tables do.

The network is warmed up once on the first sequence before anything is timed, so every row's fps
is measured the same way. A sequence that fails (to load, or later: a truncated image, a gyro that
stops early) and a requested prior a sequence cannot run are reported as failures
(``failures.json``, ``docs/results-schema.md``); the other sequences' rows are still written.

Launched with ``torchrun``, each rank evaluates its share of the sequences and rank 0 merges.
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from mipstereo import baselines, gp, metrics, viz
from mipstereo.atomic import atomic_path, atomic_write_text
from mipstereo.data.sequence import Sequence
from mipstereo.fusion import (
    MODES,
    NO_PRIOR,
    PRIORS,
    FusionConfig,
    Mode,
    SequenceEstimator,
    default_prior,
    get_prior,
    prior_inputs,
)
from mipstereo.fusion import PAPER_FUSION as PAPER_CONFIG
from mipstereo.fusion.priors import fusing
from mipstereo.models import input_size_warning
from mipstereo.rectification import rectification_warning
from mipstereo.sources import SequenceSource, missing_motion

__all__ = ["EvaluateConfig", "BASELINES", "PAPER_FUSION", "RESULT_FIELDS", "SequenceEvaluation", "evaluate",
           "evaluate_sequence", "format_table", "method_key", "row_key", "warm_up", "write_failures",
           "write_results"]

BASELINES = ("output-gp", "output-ema", "sgbm")
# The fusion configuration of the paper: the latent code only, no motion compensation, a fixed noise.
PAPER_FUSION = PAPER_CONFIG.as_dict()  # the paper's: the latent level, no compensation, fixed noise
OutputsHook = Callable[[Sequence, dict[str, np.ndarray]], None]
RESULT_FIELDS = ("sequence", "prior", "mode", "levels", "compensate", "noise", "d1_all", "epe", "ssim", "psnr",
                 "tepe", "flicker", "fps", "fps_encoder", "fps_fusion", "fps_decoder", "n_frames")


@dataclass
class EvaluateConfig:
    """What to evaluate and how; the CLI builds one from its arguments."""

    priors: tuple[str, ...] = ("none", "time", "gyro", "time*gyro", "pose")  # the rows of Table 1
    modes: tuple[str, ...] = ("smoother",)  # offline exact posterior, as the paper; add "filter" for causal
    lag: int = 3  # look-ahead frames for mode "fixed-lag": 0.3 s at 10 fps
    baselines: tuple[str, ...] = BASELINES  # what else a user would try instead of the prior
    # Fusion configurations, each passed as SequenceEstimator(..., **fusion); {} is the paper's.
    fusions: tuple[dict, ...] = ({},)
    batch_size: int = 4  # frames per encoder/decoder batch
    ema_alpha: float = 0.5  # output-ema: weight of the newest frame
    figures: bool = True  # write the paper's figures
    figure_sequences: int = 1  # ... for this many sequences (the first ones rank 0 evaluates)
    figure_frames: int = 4  # frames in the strip figure
    progress: bool = True
    gp_priors: dict[str, dict] = field(default_factory=dict)  # per-prior hyperparameters (else published)

    def __post_init__(self) -> None:
        unknown = [p for p in self.priors if p not in PRIORS] + [b for b in self.baselines if b not in BASELINES]
        if unknown:
            raise ValueError(f"unknown prior(s) {unknown}; expected any of {', '.join(PRIORS + BASELINES)}")
        bad_modes = [m for m in self.modes if m not in MODES]
        if bad_modes or not self.modes:
            raise ValueError(f"unknown mode(s) {bad_modes or self.modes}; expected any of {', '.join(MODES)}")
        if not self.fusions:
            raise ValueError("fusions must hold at least one configuration ({} is the paper's)")


def split_fusion(scoped: dict) -> tuple[dict, tuple[str, ...] | None, tuple[str, ...] | None]:
    """A ``fusions`` entry -> (the estimator's fusion keywords, the priors and the modes it is run
    with: None = all). An entry may limit itself with ``"priors"`` and ``"modes"`` keys, so that costly
    configurations run only where they are meant to be compared."""
    fusion = {k: v for k, v in scoped.items() if k not in ("priors", "modes")}
    priors, modes = scoped.get("priors"), scoped.get("modes")
    return fusion, (None if priors is None else tuple(priors)), (None if modes is None else tuple(modes))


def _defined(prior: str, fusion: dict) -> bool:
    """A dense-only prior (pose-full) has no motion compensation or robust noise: those rows are not run."""
    kind = get_prior(prior)
    config = FusionConfig(**{**PAPER_FUSION, **fusion})
    return kind.markovian or (not config.compensate.warps and not config.adaptive_noise)


def fusion_fields(fusion: dict | None) -> dict[str, str]:
    """The ``levels``, ``compensate`` and ``noise`` columns of a row: the paper's values where ``fusion``
    leaves them out, "-" for rows without latent fusion (``fusion`` None: no prior, baselines)."""
    if fusion is None:
        return dict.fromkeys(PAPER_FUSION, "-")
    merged = {**PAPER_FUSION, **fusion}
    return {k: "+".join(v) if isinstance(v, (list, tuple)) else str(v) for k, v in merged.items()
            if k in PAPER_FUSION}


def method_key(prior: str, mode: str, fusion: dict | None = None) -> str:
    """The name of a row's method: "prior/mode" ("prior" alone for mode "-": ``none``, ``sgbm``), plus
    "/key=value" for each fusion option that differs from the paper's."""
    extra = [f"{k}={v}" for k, v in fusion_fields(fusion).items()
             if fusion is not None and v != PAPER_FUSION[k]]
    return "/".join([prior, *([mode] if mode != "-" else []), *extra])


def _row(sequence: str, prior: str, mode: str, fusion: dict | None, scores: dict, seconds: dict[str, float],
         n: int) -> dict:
    def fps(s: float | None) -> float | None:
        return None if s is None or s <= 0 else n / s

    total = sum(v for v in seconds.values() if v is not None)
    row = {"sequence": sequence, "prior": prior, "mode": mode, **fusion_fields(fusion)}
    for key in ("d1_all", "epe", "ssim", "psnr", "tepe", "flicker"):
        value = scores.get(key)
        row[key] = None if value is None or not math.isfinite(value) else float(value)
    row.update(fps=fps(total), fps_encoder=fps(seconds.get("encoder")), fps_fusion=fps(seconds.get("fusion")),
               fps_decoder=fps(seconds.get("decoder")), n_frames=n)
    return row


def _pixel_counts(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Sums that pool D1-all and EPE over several sequences exactly (pixel-weighted)."""
    valid = metrics.valid_mask(gt)
    n_valid = float(np.count_nonzero(valid))
    if n_valid == 0:
        return {"n_valid": 0.0, "n_outliers": 0.0, "abs_error": 0.0}
    return {"n_valid": n_valid,
            "n_outliers": metrics.d1_all(pred, gt) / 100.0 * n_valid,
            "abs_error": metrics.epe(pred, gt) * n_valid}


def _output_gp_inputs(seq: Sequence) -> np.ndarray:
    """The output GP's kernel input [N]: the gyro distance where a gyro covers the frames, else time (s)."""
    return prior_inputs(seq, "time" if get_prior("gyro").missing(seq) else "gyro")


def _score(seq: Sequence, pred: np.ndarray) -> dict:
    left = np.asarray(seq.left)
    right = np.asarray(seq.right)
    gt = None if seq.disparity is None else np.asarray(seq.disparity)
    return metrics.evaluate_sequence(pred, left=left, right=right, gt=gt)


def warm_up(model: torch.nn.Module, seq: Sequence, batch_size: int, repeats: int = 3) -> None:
    """Run the network on ``seq`` (every batch shape it has) ``repeats`` times before anything is
    timed, so that no timed row pays the first calls (allocator, kernel selection, caches) and every
    row is timed the same way."""
    est = SequenceEstimator(model, prior="none", batch_size=batch_size)
    frames = seq[: min(len(seq), 2 * batch_size - 1)]  # a full batch and a partial one
    for _ in range(repeats):
        encoded = est.encode(frames)
        try:
            est.decode_encoded(frames, encoded)
        finally:
            encoded.close()


@dataclass
class SequenceEvaluation:
    """What :func:`evaluate_sequence` returns.

    Attributes:
        rows: one row of the results schema per method.
        pooled: "method key" -> pixel sums for pooling D1/EPE over sequences (empty without GT).
        skipped: one message per requested prior the sequence could not run (e.g. no gyroscope).
        outputs: "method key" (:func:`method_key`; "none" for the network alone) -> disparity [N, H, W] px.
    """

    rows: list[dict]
    pooled: dict[str, dict[str, float]]
    skipped: list[str]
    outputs: dict[str, np.ndarray]


def evaluate_sequence(model: torch.nn.Module, seq: Sequence, config: EvaluateConfig,
                      figures_dir: Path | None = None, on_outputs: OutputsHook | None = None,
                      name: str | None = None) -> SequenceEvaluation:
    """Every requested prior x mode x fusion configuration and baseline on one sequence (encoded once).

    ``name`` is the rows' ``sequence`` (default: ``seq.name``). ``on_outputs(seq, outputs)``, when
    given, receives the disparity maps (see :class:`SequenceEvaluation`), e.g. to write a video.
    """
    name = name or seq.name
    rows, outputs, latents, keys = [], {}, {}, []
    n = len(seq)
    skipped = [_missing_motion(seq, p) for p in config.priors if _missing_motion(seq, p)]
    latent_priors = [p for p in fusing(config.priors) if not _missing_motion(seq, p)]
    base = SequenceEstimator(model, prior="none", batch_size=config.batch_size)
    encoded = base.encode(seq, progress=False)
    try:
        # The first decode after encoding runs measurably slower (caches filled by the encoder): it is
        # done once untimed, so that the `none` row is timed like every other row.
        base.decode_encoded(seq, encoded)
        none = base.decode_encoded(seq, encoded)  # the network alone: the baselines smooth its output
        network_seconds = {"encoder": none.seconds["encoder"], "decoder": none.seconds["decoder"]}
        outputs[NO_PRIOR.name] = none.disparity
        if NO_PRIOR.name in config.priors:
            rows.append(_row(name, NO_PRIOR.name, "-", None, _score(seq, none.disparity), none.seconds, n))
            keys.append(NO_PRIOR.name)
        for scoped in config.fusions:
            fusion, only_priors, only_modes = split_fusion(scoped)
            for mode in (m for m in config.modes if only_modes is None or m in only_modes):
                for prior in (p for p in latent_priors if (only_priors is None or p in only_priors)
                              and _defined(p, fusion)):
                    est = SequenceEstimator(model, prior=prior, mode=mode, gp_prior=config.gp_priors.get(prior),
                                            lag=config.lag, batch_size=config.batch_size,
                                            keep_latents=figures_dir is not None,
                                            fusion=FusionConfig(**{**PAPER_FUSION, **fusion}))
                    result = est.decode_encoded(seq, encoded)
                    key = method_key(prior, mode, fusion)
                    outputs[key] = result.disparity
                    latents.setdefault(prior, (result.latents, result.fused_latents))
                    rows.append(_row(name, prior, mode, fusion, _score(seq, result.disparity), result.seconds, n))
                    keys.append(key)
    finally:
        encoded.close()
    for baseline in config.baselines:
        for mode in (config.modes if baseline == "output-gp" else ["-"]):
            if baseline == "output-gp" and Mode(mode) not in (Mode.SMOOTHER, Mode.FILTER):
                continue  # the output GP has an offline and a causal form only
            start = time.perf_counter()
            if baseline == "output-gp":
                pred = baselines.output_gp(outputs[NO_PRIOR.name], _output_gp_inputs(seq), causal=Mode(mode).causal)
            elif baseline == "output-ema":
                pred = baselines.output_ema(outputs["none"], config.ema_alpha)
            else:
                pred = baselines.sgbm(np.asarray(seq.left), np.asarray(seq.right))
            secs = time.perf_counter() - start
            key = method_key(baseline, mode)
            outputs[key] = pred
            # Output smoothing costs the network's time plus its own; SGBM is all "encoder".
            seconds = {"encoder": secs} if baseline == "sgbm" else {**network_seconds, "fusion": secs}
            rows.append(_row(name, baseline, mode, None, _score(seq, pred), seconds, n))
            keys.append(key)
    pooled = {}
    if seq.disparity is not None:
        gt = np.asarray(seq.disparity)
        pooled = {key: _pixel_counts(outputs[key], gt) for key in keys}
    if figures_dir is not None:
        _figures(seq, outputs, latents, figures_dir, config)
    if on_outputs is not None:
        on_outputs(seq, outputs)
    return SequenceEvaluation(rows, pooled, skipped, outputs)


def row_key(row: dict) -> str:
    """:func:`method_key` of a result row."""
    fusion = None if row.get("levels", "-") == "-" else {k: row[k] for k in PAPER_FUSION}
    return method_key(row["prior"], row["mode"], fusion)


def _missing_motion(seq: Sequence, prior: str) -> str:
    """Why ``seq`` cannot run ``prior`` ("" when it can), naming the loader's file (:func:`missing_motion`)."""
    return missing_motion(seq, prior) or ""


def _figures(seq: Sequence, outputs: dict, latents: dict, out: Path, config: EvaluateConfig) -> None:
    out.mkdir(parents=True, exist_ok=True)
    distances, covariances = {}, {}
    for prior in (p for p in PRIORS if get_prior(p).columns < 2 and get_prior(p).fuses):  # one-input kernels
        if _missing_motion(seq, prior):
            continue
        x = prior_inputs(seq, prior)
        distance = x if not get_prior(prior).markovian else gp.pairwise_distance(
            torch.as_tensor(x, dtype=torch.float64)).numpy()
        given = config.gp_priors.get(prior)
        prior_module = gp.GPPrior.from_dict(given) if given is not None else default_prior(prior)
        with torch.no_grad():
            d = torch.as_tensor(distance, dtype=torch.float64)
            covariances[f"K {prior}"] = prior_module.kernel.double().covariance(d).numpy()
        distances[f"D {prior}"] = distance
    matrices = {**distances, **covariances}  # distances on the first row, covariances below
    if matrices:
        viz.plot_matrices(matrices, out / "distance_covariance.png", title=f"{seq.name}: distances and covariances",
                          columns=len(distances))
    first = {p: method_key(p, config.modes[0], split_fusion(config.fusions[0])[0]) for p in fusing(config.priors)}
    ranked = sorted((p for p in latents if get_prior(p).figure_rank is not None and latents[p][1] is not None),
                    key=lambda p: get_prior(p).figure_rank)
    fused_prior = ranked[0] if ranked else None
    if fused_prior is not None:
        raw, fused = latents[fused_prior]
        viz.plot_latent_correlation(raw, fused, out / "latent_correlation.png")
    gt = None if seq.disparity is None else np.asarray(seq.disparity)
    if gt is not None:
        shown = {"none": "none", **{k: k for k in (first.get("gyro") or first.get("time"),
                                                   method_key("output-gp", "smoother"), method_key("output-ema", "-"))
                                    if k in outputs}}
        bad = seq.extras.get("bad_frames")
        for metric, label, file in ((metrics.d1_all, "D1-all (%)", "per_frame_d1.png"),
                                    (metrics.epe, "EPE (px)", "per_frame_epe.png")):
            curves = {name: metric(outputs[key], gt, reduction="per_frame") for name, key in shown.items()}
            viz.plot_per_frame(curves, out / file, ylabel=label, marked=bad, title=seq.name)
    idx = np.linspace(0, len(seq) - 1, min(config.figure_frames, len(seq))).round().astype(int)
    vmax = float(np.nanmax(gt)) if gt is not None else float(np.nanmax(outputs["none"]))
    rows = {"left": [np.asarray(seq.left[i]) for i in idx]}
    if gt is not None:
        rows["ground truth"] = [viz.disparity_to_color(gt[i], vmax=vmax) for i in idx]
    rows["none"] = [viz.disparity_to_color(outputs["none"][i], vmax=vmax) for i in idx]
    for prior, key in first.items():
        if key in outputs:
            rows[prior] = [viz.disparity_to_color(outputs[key][i], vmax=vmax) for i in idx]
    if gt is not None:
        for prior, key in (("none", "none"), ("gyro", first.get("gyro"))):
            if key in outputs:
                rows[f"error {prior}"] = [viz.error_to_color(outputs[key][i], gt[i]) for i in idx]
    viz.frame_strip(rows, out / "frames.png", column_titles=[f"frame {i}" for i in idx])


def _aggregate(rows: list[dict], pooled: list[dict]) -> list[dict]:
    """One ``ALL`` row per method: D1/EPE pooled over pixels, other metrics frame-weighted."""
    out = []
    for key in dict.fromkeys(row_key(r) for r in rows):
        mine = [r for r in rows if row_key(r) == key]
        frames = sum(r["n_frames"] for r in mine)
        agg = {**{k: mine[0][k] for k in ("prior", "mode", *PAPER_FUSION)}, "sequence": "ALL", "n_frames": frames}
        for metric in ("ssim", "psnr", "tepe", "flicker"):
            vals = [(r[metric], r["n_frames"]) for r in mine if r[metric] is not None]
            agg[metric] = sum(v * w for v, w in vals) / sum(w for _, w in vals) if vals else None
        sums = [p[key] for p in pooled if key in p]
        n_valid = sum(s["n_valid"] for s in sums)
        agg["d1_all"] = 100.0 * sum(s["n_outliers"] for s in sums) / n_valid if n_valid else None
        agg["epe"] = sum(s["abs_error"] for s in sums) / n_valid if n_valid else None
        for metric in ("fps", "fps_encoder", "fps_fusion", "fps_decoder"):
            secs = [r["n_frames"] / r[metric] for r in mine if r[metric]]
            agg[metric] = frames / sum(secs) if secs and len(secs) == len(mine) else None
        out.append({k: agg.get(k) for k in RESULT_FIELDS})
    return out


def unique_names(sources: list[SequenceSource]) -> list[SequenceSource]:
    """Sources with distinct names: a repeated name (two folders called ``seq``) gets "#2", "#3", ..."""
    seen: dict[str, int] = {}
    out = []
    for name, load in sources:
        seen[name] = seen.get(name, 0) + 1
        out.append((name if seen[name] == 1 else f"{name}#{seen[name]}", load))
    return out


def evaluate(model: torch.nn.Module, sources: list[SequenceSource], config: EvaluateConfig,
             out_dir: Path | None = None, on_outputs: OutputsHook | None = None,
             ) -> tuple[list[dict], list[tuple[str, str]]]:
    """Evaluate every source; returns (rows incl. ``ALL`` rows, failures as (name, message)).

    A sequence that fails to load or to evaluate is a failure and adds no rows; so is each
    requested prior a sequence cannot run (its other rows are kept). Rows are named by the source
    (made unique by :func:`unique_names`). Under ``torchrun`` (``WORLD_SIZE`` > 1) each rank takes
    sources rank, rank + world, ... and the rows are gathered on rank 0, which alone returns the
    merged result (others return empty lists).
    """
    with _process_group() as (rank, world):
        return _evaluate_share(model, unique_names(sources)[rank::world], config, out_dir, on_outputs, rank, world)


def _evaluate_share(model: torch.nn.Module, mine: list[SequenceSource], config: EvaluateConfig,
                    out_dir: Path | None, on_outputs: OutputsHook | None, rank: int, world: int,
                    ) -> tuple[list[dict], list[tuple[str, str]]]:
    """This rank's share of :func:`evaluate`: (named) sources ``mine``; rank 0 gathers and merges."""
    rows, pooled, failures = [], [], []
    warm = False
    bar = tqdm(mine, desc="sequences", unit="seq", disable=not config.progress or rank != 0)
    for k, (name, load) in enumerate(bar):
        bar.set_postfix_str(name)
        try:
            seq = load()
            if not warm:
                warm_up(model, seq, config.batch_size)
                warm = True
            wants_figures = out_dir is not None and config.figures and k < config.figure_sequences and rank == 0
            figures_dir = out_dir / "figures" / safe_filename(name) if wants_figures else None
            result = evaluate_sequence(model, seq, config, figures_dir, on_outputs, name=name)
        except Exception as error:  # a broken sequence is reported and skipped; the rest still run
            failures.append((name, _describe_error(error)))
            continue
        for warning in (input_size_warning(model, seq.size), rectification_warning(seq.left, seq.right)):
            if warning is not None:
                tqdm.write(f"warning: {name}: {warning}", file=sys.stderr)
        rows.extend(result.rows)
        pooled.append(result.pooled)
        failures.extend((name, message) for message in result.skipped)
    if world > 1:
        rows, pooled, failures = _gather(rows, pooled, failures, rank, world)
        if rank != 0:
            return [], []
    return rows + _aggregate(rows, pooled), failures


def safe_filename(name: str) -> str:
    """``name`` with every character but letters, digits and ``-_.`` replaced by ``_`` (for paths)."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def _describe_error(error: Exception) -> str:
    """One line: the error's type and message (messages name the file and line where they can)."""
    text = " ".join(str(error).split())
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


@contextmanager
def _process_group() -> Iterator[tuple[int, int]]:
    """(rank, world) of the torchrun process group, joined here if needed and then destroyed.

    A process that exits with a gloo group still alive can abort in the group's threads at
    interpreter shutdown ("terminate called without an active exception").
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        yield 0, 1
        return
    import torch.distributed as dist

    created = not dist.is_initialized()
    if created:  # gloo even with GPUs: only Python objects on the CPU are gathered
        dist.init_process_group("gloo")
    try:
        yield dist.get_rank(), dist.get_world_size()
    finally:
        if created and dist.is_initialized():
            dist.destroy_process_group()


def _gather(rows, pooled, failures, rank: int, world: int):
    import torch.distributed as dist

    gathered = [None] * world if rank == 0 else None
    dist.gather_object((rows, pooled, failures), gathered, dst=0)
    dist.barrier()  # no rank tears its group down while rank 0 still receives
    if rank != 0:
        return [], [], []
    all_rows, all_pooled, all_failures = [], [], []
    for r, p, f in gathered:
        all_rows.extend(r)
        all_pooled.extend(p)
        all_failures.extend(f)
    return all_rows, all_pooled, all_failures


def _fmt(value, digits: int) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


def format_table(rows: list[dict], sequence: str = "ALL") -> str:
    """A markdown table shaped like the paper's Table 1, for one sequence (default: all pooled)."""
    head = "| prior | mode | D1-all (%) | EPE (px) | SSIM | PSNR (dB) | TEPE (px) | fps | fps enc | fps fusion |"
    lines = [head, "|" + "|".join(["---"] * 10) + "|"]
    for r in rows:
        if r["sequence"] != sequence:
            continue
        mode = row_key(r).split("/", 1)[1] if "/" in row_key(r) else "-"  # fusion options after the mode
        lines.append(f"| {r['prior']} | {mode} | {_fmt(r['d1_all'], 2)} | {_fmt(r['epe'], 3)} | "
                     f"{_fmt(r['ssim'], 4)} | {_fmt(r['psnr'], 2)} | {_fmt(r['tepe'], 3)} | {_fmt(r['fps'], 1)} | "
                     f"{_fmt(r['fps_encoder'], 1)} | {_fmt(r['fps_fusion'], 0)} |")
    return "\n".join(lines)


def write_results(rows: list[dict], out_dir: Path) -> tuple[Path, Path]:
    """results.json (a list of rows) and results.csv, each written atomically."""
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path, csv_path = out_dir / "results.json", out_dir / "results.csv"
    atomic_write_text(json_path, json.dumps([{k: r.get(k) for k in RESULT_FIELDS} for r in rows], indent=1))
    with atomic_path(csv_path) as tmp, open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=RESULT_FIELDS)
        writer.writeheader()
        for r in rows:
            writer.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in RESULT_FIELDS})
    return json_path, csv_path


def write_failures(failures: list[tuple[str, str]], out_dir: Path) -> Path:
    """failures.json: a list of {"sequence", "error"}, empty when nothing failed (docs/results-schema.md)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    return atomic_write_text(out_dir / "failures.json",
                             json.dumps([{"sequence": n, "error": m} for n, m in failures], indent=1) + "\n")


def print_failures(failures: list[tuple[str, str]]) -> None:
    for name, message in failures:
        print(f"skipped {name}: {message}", file=sys.stderr)
