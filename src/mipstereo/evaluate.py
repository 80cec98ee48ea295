"""The paper's evaluation protocol on any set of sequences: every prior, one encoder pass each.

For each sequence the encoder runs once; the stored latents are then fused and decoded under every
requested prior (Table 1 of the paper), and three baselines that the paper did not run are added:

- ``output-gp``: the same GP applied to the *output* disparity maps of the network (no prior in
  the latents), with hyperparameters fitted by marginal likelihood to those outputs;
- ``output-ema``: an exponential moving average of the output disparities (weight ``ema_alpha``
  on the new frame);
- ``sgbm``: OpenCV's semi-global block matching per frame.

Results are rows of the documented schema (``docs/results-schema.md``)::

    {"sequence", "prior", "mode", "d1_all", "epe", "ssim", "psnr", "tepe", "fps", ...}

with null where a metric needs ground truth that is absent. D1-all and EPE are pooled over all
valid ground-truth pixels of a sequence (and, in the ``ALL`` rows, of all sequences), as the
KITTI protocol and the paper's tables do.

Launched with ``torchrun``, each rank evaluates its share of the sequences and rank 0 merges.
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from mipstereo import gp, metrics, viz
from mipstereo.atomic import atomic_path, atomic_write_text
from mipstereo.data.sequence import Sequence
from mipstereo.fusion import MODES, PRIORS, SequenceEstimator, default_prior, prior_inputs
from mipstereo.models import input_size_warning
from mipstereo.sources import SequenceSource

__all__ = ["EvaluateConfig", "BASELINES", "RESULT_FIELDS", "evaluate", "format_table", "write_results"]

BASELINES = ("output-gp", "output-ema", "sgbm")
OutputsHook = Callable[[Sequence, dict[str, np.ndarray]], None]
RESULT_FIELDS = ("sequence", "prior", "mode", "d1_all", "epe", "ssim", "psnr", "tepe", "flicker", "fps",
                 "fps_encoder", "fps_fusion", "fps_decoder", "n_frames")


@dataclass
class EvaluateConfig:
    """What to evaluate and how; the CLI builds one from its arguments."""

    priors: tuple[str, ...] = ("none", "time", "gyro", "time*gyro", "pose")  # the rows of Table 1
    modes: tuple[str, ...] = ("smoother",)  # offline exact posterior, as the paper; add "filter" for causal
    lag: int = 3  # look-ahead frames for mode "fixed-lag": 0.3 s at 10 fps
    baselines: tuple[str, ...] = BASELINES  # what else a user would try instead of the prior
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


def _row(sequence: str, prior: str, mode: str, scores: dict, seconds: dict[str, float], n: int) -> dict:
    def fps(s: float | None) -> float | None:
        return None if s is None or s <= 0 else n / s

    total = sum(v for v in seconds.values() if v is not None)
    row = {"sequence": sequence, "prior": prior, "mode": mode}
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


def _output_gp(seq: Sequence, disparity: np.ndarray, causal: bool = False) -> tuple[np.ndarray, float]:
    """GP smoothing of the output maps, hyperparameters fitted to them by marginal likelihood."""
    prior = "gyro" if seq.gyro is not None else "time"
    x = torch.as_tensor(prior_inputs(seq, prior), dtype=torch.float64)
    start = time.perf_counter()
    y = torch.as_tensor(disparity.reshape(len(seq), -1), dtype=torch.float64)
    mu, sd = y.mean(), y.std().clamp_min(1e-6)
    z = (y - mu) / sd
    scale = float(x[-1] - x[0]) / max(len(seq) - 1, 1) if len(seq) > 1 else 1.0
    init = gp.GPPrior.from_dict({"kernel": "matern32", "magnitude": 1.0,
                                 "lengthscale": max(3 * scale, 1e-3), "noise_var": 0.1})
    # The hyperparameters are shared by all pixels: a sub-sample of 1024 pixels fixes them well.
    fitted = gp.fit_prior(z[:, :: max(1, z.shape[1] // 1024)], x, init, steps=40, lr=0.1)
    with torch.no_grad():
        method = "filter" if causal else "smoother"
        mean, _ = gp.posterior(z, x, fitted.kernel.double(), fitted.noise_var.double(), method=method)
    return (mean * sd + mu).reshape(disparity.shape).numpy().astype(np.float32), time.perf_counter() - start


def _output_ema(disparity: np.ndarray, alpha: float) -> np.ndarray:
    out = np.empty_like(disparity)
    out[0] = disparity[0]
    for i in range(1, len(disparity)):
        out[i] = alpha * disparity[i] + (1 - alpha) * out[i - 1]
    return out


def _sgbm(seq: Sequence, max_disparity: int = 128) -> tuple[np.ndarray, float]:
    import cv2

    # OpenCV needs a multiple of 16 below the image width.
    num = max(16, min(int(math.ceil(max_disparity / 16) * 16), (seq.calib.width // 2) // 16 * 16))
    if seq.calib.width < num + 5:  # OpenCV fails on images not wider than its search range and window
        raise ValueError(f"sequence {seq.name!r}: sgbm needs images at least {num + 5} px wide, "
                         f"this one is {seq.calib.height}x{seq.calib.width}")
    matcher = cv2.StereoSGBM_create(minDisparity=0, numDisparities=num, blockSize=5, P1=8 * 3 * 25,
                                    P2=32 * 3 * 25, uniquenessRatio=10, speckleWindowSize=100,
                                    speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    out = np.empty((len(seq), *seq.size), dtype=np.float32)
    start = time.perf_counter()
    for i in range(len(seq)):
        d = matcher.compute(seq.left[i], seq.right[i]).astype(np.float32) / 16.0
        out[i] = np.where(d > 0, d, 0.0)  # invalid matches count as errors, like a missing estimate
    return out, time.perf_counter() - start


def _score(seq: Sequence, pred: np.ndarray) -> dict:
    left = np.asarray(seq.left)
    right = np.asarray(seq.right)
    gt = None if seq.disparity is None else np.asarray(seq.disparity)
    return metrics.evaluate_sequence(pred, left=left, right=right, gt=gt)


def evaluate_sequence(model: torch.nn.Module, seq: Sequence, config: EvaluateConfig,
                      figures_dir: Path | None = None, on_outputs: OutputsHook | None = None,
                      ) -> tuple[list[dict], dict]:
    """All rows for one sequence, and the pixel counts for pooling ("prior|mode" -> sums).

    ``on_outputs(seq, outputs)``, when given, receives the disparity maps [N, H, W] keyed
    "prior|mode" (and "none"), e.g. to write a video without running the network again.
    """
    rows, outputs, latents = [], {}, {}
    n = len(seq)
    latent_priors = [p for p in config.priors if p in PRIORS and (p == "none" or _has_motion_for(seq, p))]
    base = SequenceEstimator(model, prior="none", batch_size=config.batch_size)
    encoded = base.encode(seq, progress=False)
    try:
        none = base.decode_encoded(seq, encoded)  # the network alone: the baselines smooth its output
        network_seconds = {"encoder": none.seconds["encoder"], "decoder": none.seconds["decoder"]}
        outputs["none"] = none.disparity
        if "none" in latent_priors:
            rows.append(_row(seq.name, "none", "-", _score(seq, none.disparity), none.seconds, n))
        for mode in config.modes:
            for prior in latent_priors:
                if prior == "none":
                    continue
                est = SequenceEstimator(model, prior=prior, mode=mode, gp_prior=config.gp_priors.get(prior),
                                        lag=config.lag, batch_size=config.batch_size,
                                        keep_latents=figures_dir is not None)
                result = est.decode_encoded(seq, encoded)
                outputs.setdefault(prior, result.disparity)  # figures show the first mode
                latents.setdefault(prior, (result.latents, result.fused_latents))
                rows.append(_row(seq.name, prior, mode, _score(seq, result.disparity), result.seconds, n))
                outputs[f"{prior}|{mode}"] = result.disparity
    finally:
        encoded.close()
    for baseline in config.baselines:
        for mode in (config.modes if baseline == "output-gp" else ["-"]):
            if baseline == "output-gp":
                pred, secs = _output_gp(seq, outputs["none"], causal=mode == "filter")
            elif baseline == "output-ema":
                start = time.perf_counter()
                pred = _output_ema(outputs["none"], config.ema_alpha)
                secs = time.perf_counter() - start
            else:
                pred, secs = _sgbm(seq)
            outputs.setdefault(baseline, pred)
            outputs[f"{baseline}|{mode}"] = pred
            # Output smoothing costs the network's time plus its own; SGBM is all "encoder".
            seconds = {"encoder": secs} if baseline == "sgbm" else {**network_seconds, "fusion": secs}
            rows.append(_row(seq.name, baseline, mode, _score(seq, pred), seconds, n))
    pooled = {}
    if seq.disparity is not None:
        gt = np.asarray(seq.disparity)
        pooled = {f"{r['prior']}|{r['mode']}": _pixel_counts(outputs.get(f"{r['prior']}|{r['mode']}",
                                                                         outputs[r["prior"]]), gt) for r in rows}
    if figures_dir is not None:
        _figures(seq, outputs, latents, figures_dir, config)
    if on_outputs is not None:
        on_outputs(seq, outputs)
    return rows, pooled


def _has_motion_for(seq: Sequence, prior: str) -> bool:
    needs_gyro = prior in ("gyro", "time*gyro")
    needs_pose = prior in ("pose", "pose-full")
    return not (needs_gyro and seq.gyro is None) and not (needs_pose and seq.poses is None)


def _figures(seq: Sequence, outputs: dict, latents: dict, out: Path, config: EvaluateConfig) -> None:
    out.mkdir(parents=True, exist_ok=True)
    distances, covariances = {}, {}
    for prior in ("time", "gyro", "pose", "pose-full"):
        if not _has_motion_for(seq, prior):
            continue
        x = prior_inputs(seq, prior)
        distance = x if prior == "pose-full" else gp.pairwise_distance(torch.as_tensor(x, dtype=torch.float64)).numpy()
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
    fused_prior = next((p for p in ("gyro", "pose", "time") if p in latents and latents[p][1] is not None), None)
    if fused_prior is not None:
        raw, fused = latents[fused_prior]
        viz.plot_latent_correlation(raw, fused, out / "latent_correlation.png")
    gt = None if seq.disparity is None else np.asarray(seq.disparity)
    if gt is not None:
        d1 = {p: metrics.d1_all(o, gt, reduction="per_frame") for p, o in outputs.items()}
        ep = {p: metrics.epe(o, gt, reduction="per_frame") for p, o in outputs.items()}
        viz.plot_per_frame(d1, out / "per_frame_d1.png", ylabel="D1-all (%)")
        viz.plot_per_frame(ep, out / "per_frame_epe.png", ylabel="EPE (px)")
    idx = np.linspace(0, len(seq) - 1, min(config.figure_frames, len(seq))).round().astype(int)
    vmax = float(np.nanmax(gt)) if gt is not None else float(np.nanmax(outputs["none"]))
    rows = {"left": [np.asarray(seq.left[i]) for i in idx]}
    if gt is not None:
        rows["ground truth"] = [viz.disparity_to_color(gt[i], vmax=vmax) for i in idx]
    for prior, pred in outputs.items():
        if prior in config.priors or prior == "none":
            rows[prior] = [viz.disparity_to_color(pred[i], vmax=vmax) for i in idx]
    if gt is not None:
        for prior in ("none", "gyro"):
            if prior in outputs:
                rows[f"error {prior}"] = [viz.error_to_color(outputs[prior][i], gt[i]) for i in idx]
    viz.frame_strip(rows, out / "frames.png", column_titles=[f"frame {i}" for i in idx])


def _aggregate(rows: list[dict], pooled: list[dict]) -> list[dict]:
    """One ``ALL`` row per (prior, mode): D1/EPE pooled over pixels, other metrics frame-weighted."""
    out = []
    for prior, mode in dict.fromkeys((r["prior"], r["mode"]) for r in rows):
        mine = [r for r in rows if r["prior"] == prior and r["mode"] == mode]
        frames = sum(r["n_frames"] for r in mine)
        agg = {"sequence": "ALL", "prior": prior, "mode": mode, "n_frames": frames}
        for key in ("ssim", "psnr", "tepe", "flicker"):
            vals = [(r[key], r["n_frames"]) for r in mine if r[key] is not None]
            agg[key] = sum(v * w for v, w in vals) / sum(w for _, w in vals) if vals else None
        sums = [p[f"{prior}|{mode}"] for p in pooled if f"{prior}|{mode}" in p]
        n_valid = sum(s["n_valid"] for s in sums)
        agg["d1_all"] = 100.0 * sum(s["n_outliers"] for s in sums) / n_valid if n_valid else None
        agg["epe"] = sum(s["abs_error"] for s in sums) / n_valid if n_valid else None
        for key in ("fps", "fps_encoder", "fps_fusion", "fps_decoder"):
            secs = [r["n_frames"] / r[key] for r in mine if r[key]]
            agg[key] = frames / sum(secs) if secs and len(secs) == len(mine) else None
        out.append({k: agg.get(k) for k in RESULT_FIELDS})
    return out


def evaluate(model: torch.nn.Module, sources: list[SequenceSource], config: EvaluateConfig,
             out_dir: Path | None = None, on_outputs: OutputsHook | None = None,
             ) -> tuple[list[dict], list[tuple[str, str]]]:
    """Evaluate every source; returns (rows incl. ``ALL`` rows, failures as (name, message)).

    Under ``torchrun`` (``WORLD_SIZE`` > 1) each rank takes sources rank, rank + world, ... and the
    rows are gathered on rank 0, which alone returns the merged result (others return empty lists).
    """
    rank, world = _distributed()
    mine = sources[rank::world]
    rows, pooled, failures = [], [], []
    bar = tqdm(mine, desc="sequences", unit="seq", disable=not config.progress or rank != 0)
    for k, (name, load) in enumerate(bar):
        bar.set_postfix_str(name)
        try:
            seq = load()
        except Exception as error:  # a broken sequence is reported and skipped; the rest still run
            failures.append((name, f"{type(error).__name__}: {error}"))
            continue
        if (warning := input_size_warning(model, seq.size)) is not None:
            tqdm.write(f"warning: {name}: {warning}", file=sys.stderr)
        wants_figures = out_dir is not None and config.figures and k < config.figure_sequences and rank == 0
        figures_dir = out_dir / "figures" / seq.name if wants_figures else None
        seq_rows, seq_pooled = evaluate_sequence(model, seq, config, figures_dir, on_outputs)
        rows.extend(seq_rows)
        pooled.append(seq_pooled)
    if world > 1:
        rows, pooled, failures = _gather(rows, pooled, failures, rank, world)
        if rank != 0:
            return [], []
    return rows + _aggregate(rows, pooled), failures


def _distributed() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return dist.get_rank(), dist.get_world_size()


def _gather(rows, pooled, failures, rank: int, world: int):
    import torch.distributed as dist

    gathered = [None] * world if rank == 0 else None
    dist.gather_object((rows, pooled, failures), gathered, dst=0)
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
        lines.append(f"| {r['prior']} | {r['mode']} | {_fmt(r['d1_all'], 2)} | {_fmt(r['epe'], 3)} | "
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


def print_failures(failures: list[tuple[str, str]]) -> None:
    for name, message in failures:
        print(f"skipped {name}: {message}", file=sys.stderr)
