"""Self-supervised fine-tuning of a stereo network on a user's own unlabelled pairs and sequences.

``adapt(model, sequences, out, config)`` fine-tunes ``model`` for ``config.steps`` Adam steps and
writes ``out`` (a mipstereo checkpoint with the model's GP priors, loadable by
:func:`mipstereo.models.load`) and a Markdown card ``out`` with suffix ``.md`` beside it. Ground
truth, when a sequence carries it, is never read.

Loss of one sample (losses in :mod:`mipstereo.training.self_supervised`)::

    mean over scales s of  photometric(d_s) on left-right consistent pixels
                           + smoothness_weight * edge-aware smoothness(d_s)
    + temporal_weight * mean |d_0 - d_fused|                (sequences of >= 2 frames)

where d_s are the network's first ``config.scales`` multiscale outputs upsampled to the input size
(coarse scales see large disparity errors that the full-resolution warp alone cannot pull in),
and d_fused is the GP-fused prediction of the current network (:class:`mipstereo.fusion.
SequenceEstimator`, smoother, the model's ``gyro`` prior when the sequence has a gyro stream,
else ``time``), recomputed every ``config.target_every`` steps under no_grad and used as a fixed
target: it asks each frame's estimate to agree with what its neighbours in time say.

Runs are resumable: every ``config.checkpoint_every`` steps a checkpoint pair is written atomically
into ``OUT.adapt/`` (the format of :mod:`mipstereo.training.run_state`); ``resume=True`` continues
from the newest one; a run without ``resume`` refuses to discard them unless ``force`` is given. The frame of
each step is drawn from a generator seeded by ``(seed, step)``, so a resumed run sees the frames an
uninterrupted one would. (The fused targets of sequences are recomputed from the resumed network,
so there a resumed run can differ slightly from an uninterrupted one.)

Metadata of the result: ``trained_by = "mipstereo adapt"``, ``adapt`` (sources, settings, steps, loss
summary, command, commit, machine, date, wall time) and ``base_metadata`` (the base model's).
"""

from __future__ import annotations

import datetime
import os
import platform
import shlex
import shutil
import sys
import time
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm.auto import tqdm

from mipstereo.atomic import atomic_path
from mipstereo.data.sequence import Sequence
from mipstereo.models import save_checkpoint
from mipstereo.models.protocol import crop_padding, pad_to_multiple
from mipstereo.provenance import git_commit
from mipstereo.training import run_state as checkpoints
from mipstereo.training.self_supervised import (
    SSIM_WEIGHT,
    flipped_right_disparity,
    left_right_consistent,
    photometric_error,
    smoothness_loss,
)

__all__ = ["AdaptConfig", "OnlineResult", "adapt", "adapt_online", "card_path", "work_folder"]


@dataclass(frozen=True)
class AdaptConfig:
    """Settings of an adaptation run (the CLI's options map one to one)."""

    steps: int = 200  # 1-3 min on one CPU thread per real pair, default model (benchmarks/RESULTS.md, "Real pairs")
    lr: float = 1e-4  # Monodepth's Adam rate; higher rates let the photometric loss collapse texture-less regions
    pairs_per_step: int = 1  # a single pair or a short sequence is the typical input: more adds no new data
    crop: tuple[int, int] | None = None  # random HxW crops of larger frames (None: whole frames), for memory
    ssim_weight: float = SSIM_WEIGHT  # Monodepth's 0.85 SSIM / 0.15 L1
    smoothness_weight: float = 1e-3  # Monodepth2's weight on the mean-normalised disparity
    temporal_weight: float = 0.01  # small: the fused target is the network's own estimate, only smoother in time
    target_every: int = 100  # steps between recomputing the fused targets (a full pass over each sequence)
    scales: int = 4  # multiscale outputs in the photometric loss (full, 1/4, 1/8, 1/16 for DispNetC)
    # Monodepth (v1): compare each scale's output on images downsampled to that scale, whose blur widens
    # the basin of the warp loss to errors of many pixels; False: Monodepth2's loss at full resolution
    image_pyramid: bool = True
    checkpoint_every: int = 50  # steps between resumable checkpoints
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("steps", "pairs_per_step", "target_every", "scales", "checkpoint_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"adapt: {name} must be >= 1, got {getattr(self, name)!r}")
        for name in ("lr", "ssim_weight", "smoothness_weight", "temporal_weight"):
            value = float(getattr(self, name))
            if not np.isfinite(value) or value < 0 or (name == "lr" and value == 0):
                raise ValueError(f"adapt: {name} must be a finite number >= 0 (lr > 0), got {value!r}")
        if self.ssim_weight > 1:
            raise ValueError(f"adapt: ssim_weight is a fraction in [0, 1], got {self.ssim_weight!r}")


def work_folder(out: Path) -> Path:
    """Where the resumable checkpoints of a run writing ``out`` live: ``OUT.adapt/``."""
    return out.with_name(out.name + ".adapt")


def card_path(out: Path) -> Path:
    """The Markdown card beside the checkpoint ``out``."""
    return out.with_suffix(".md")


# ----------------------------------------------------------------------------------------------------
# samples


@dataclass
class _Targets:
    """GP-fused disparity [N, H, W] px per sequence index (sequences of >= 2 frames only) and its prior."""

    disparity: dict[int, np.ndarray]
    priors: dict[int, str]


def _temporal_prior(seq: Sequence) -> str | None:
    if len(seq) < 2:
        return None
    return "gyro" if seq.gyro is not None else "time"


def _fused_targets(model: nn.Module, sequences: list[Sequence], priors: dict[str, dict], batch_size: int) -> _Targets:
    from mipstereo.fusion import PAPER_FUSION, Mode, SequenceEstimator

    out, used = {}, {}
    for k, seq in enumerate(sequences):
        prior = _temporal_prior(seq)
        if prior is None:
            continue
        # the paper's latent fusion: the teacher the measured adapt results were obtained with
        estimator = SequenceEstimator(model, prior=prior, mode=Mode.SMOOTHER, gp_prior=priors.get(prior),
                                      batch_size=batch_size, fusion=PAPER_FUSION)
        out[k], used[k] = estimator.run(seq).disparity.astype(np.float32), prior
    model.train()
    return _Targets(out, used)


def _draw(sequences: list[Sequence], config: AdaptConfig, step: int) -> list[tuple[int, int, int, int]]:
    """(sequence, frame, crop top px, crop left px) of each sample of ``step``, from a (seed, step) generator."""
    rng = np.random.default_rng([config.seed, step])
    sizes = np.array([len(s) for s in sequences], dtype=np.float64)
    samples = []
    for _ in range(config.pairs_per_step):
        k = int(rng.choice(len(sequences), p=sizes / sizes.sum()))
        i = int(rng.integers(len(sequences[k])))
        h, w = sequences[k].size
        ch, cw = config.crop if config.crop is not None else (h, w)
        samples.append((k, i, int(rng.integers(h - min(ch, h) + 1)), int(rng.integers(w - min(cw, w) + 1))))
    return samples


def _batch(sequences: list[Sequence], samples: list, config: AdaptConfig, targets: _Targets,
           device: torch.device) -> tuple[Tensor, Tensor, Tensor | None]:
    """left, right [B, 3, h, w] in [0, 1] and the fused target [B, h, w] px (None if some sample has none)."""
    lefts, rights, fused = [], [], []
    for k, i, top, left in samples:
        seq = sequences[k]
        h, w = seq.size
        ch, cw = config.crop if config.crop is not None else (h, w)
        window = (slice(top, top + min(ch, h)), slice(left, left + min(cw, w)))
        lefts.append(np.asarray(seq.left[i])[window])
        rights.append(np.asarray(seq.right[i])[window])
        fused.append(targets.disparity[k][i][window] if k in targets.disparity else None)
    if len({x.shape for x in lefts}) > 1:
        raise ValueError("adapt: frames of different sizes in one batch; give --crop HxW or --pairs-per-step 1")

    def tensor(images: list[np.ndarray]) -> Tensor:
        return torch.from_numpy(np.stack(images)).to(device).permute(0, 3, 1, 2).float().div_(255.0)

    target = None if any(f is None for f in fused) else torch.from_numpy(np.stack(fused)).to(device)
    return tensor(lefts), tensor(rights), target


# ----------------------------------------------------------------------------------------------------
# the loss


def _multiscale(model: nn.Module, left: Tensor, right: Tensor, scales: int) -> tuple[list[Tensor], list[int]]:
    """The first ``scales`` multiscale outputs, each upsampled to [B, H, W] px of the input, and each
    output's downsampling factor (1, 4, 8, 16 for DispNetC)."""
    multiple = int(model.size_multiple)
    left_p, pad = pad_to_multiple(left, multiple)
    right_p, _ = pad_to_multiple(right, multiple)
    outputs = model.decode(*model.encode(left_p, right_p), multiscale=True)[:scales]
    size = left_p.shape[-2:]
    full = [o if o.shape[-2:] == size else F.interpolate(o[:, None], size=size, mode="bilinear",
                                                         align_corners=False)[:, 0] for o in outputs]
    return [crop_padding(o, pad) for o in full], [max(1, round(size[-1] / o.shape[-1])) for o in outputs]


def _padded_forward(model: nn.Module):
    """``model`` as a function of images of any size: pad to its multiple, run, crop back."""

    def forward(left: Tensor, right: Tensor) -> Tensor:
        left_p, pad = pad_to_multiple(left, int(model.size_multiple))
        right_p, _ = pad_to_multiple(right, int(model.size_multiple))
        return crop_padding(model(left_p, right_p), pad)

    return forward


def _downsampled(left: Tensor, right: Tensor, disparity: Tensor, consistent: Tensor,
                 factor: int) -> tuple[tuple[Tensor, Tensor], Tensor, Tensor]:
    """Images, disparity (in px of the smaller size) and mask area-downsampled by ``factor`` (>= 3 px a side)."""
    height, width = left.shape[-2:]
    size = (max(3, height // factor), max(3, width // factor))
    images = tuple(F.interpolate(x, size=size, mode="area") for x in (left, right))
    d = F.interpolate(disparity[:, None], size=size, mode="area")[:, 0] * (size[1] / width)
    ok = F.interpolate(consistent[:, None].float(), size=size, mode="area")[:, 0] > 0.999  # all of the block
    return images, d, ok


def loss_terms(model: nn.Module, left: Tensor, right: Tensor, target: Tensor | None,
               config: AdaptConfig) -> dict[str, Tensor]:
    """The loss of one batch and its parts: ``{"loss", "photometric", "smoothness", "temporal", "masked"}``.

    left, right: [B, 3, H, W] RGB in [0, 1]; target: fused disparity [B, H, W] px or None.
    ``masked``: fraction of pixels the left-right check and the image border removed.
    """
    disparities, factors = _multiscale(model, left, right, config.scales)
    with torch.no_grad():
        right_view = flipped_right_disparity(_padded_forward(model), left, right)
        consistent = left_right_consistent(disparities[0].detach(), right_view)
    photometric = left.new_zeros(())
    smoothness = left.new_zeros(())
    masked = left.new_zeros(())
    for d, factor in zip(disparities, factors, strict=True):
        images, d, ok = (left, right), d, consistent
        if config.image_pyramid and factor > 1:
            images, d, ok = _downsampled(left, right, d, consistent, factor)
        error, inside = photometric_error(*images, d, alpha=config.ssim_weight)
        mask = (inside & ok[:, 1:-1, 1:-1]).float()
        photometric = photometric + (error * mask).sum() / mask.sum().clamp_min(1.0)
        smoothness = smoothness + smoothness_loss(d, images[0]).mean()
        masked = masked + 1 - mask.mean()
    n = len(disparities)
    photometric, smoothness, masked = photometric / n, smoothness / n, masked / n
    temporal = left.new_zeros(()) if target is None else (disparities[0] - target).abs().mean()
    loss = photometric + config.smoothness_weight * smoothness + config.temporal_weight * temporal
    return {"loss": loss, "photometric": photometric.detach(), "smoothness": smoothness.detach(),
            "temporal": temporal.detach(), "masked": masked.detach()}


# ----------------------------------------------------------------------------------------------------
# the run


def _prepare(out: Path, resume: bool, force: bool, online: bool = False) -> Path:
    """The run's ``OUT.adapt/`` folder, after refusing to replace ``out`` without ``force``, and to discard
    the resumable checkpoints of an interrupted run without ``force`` (as ``train`` and ``infer`` refuse)."""
    if out.suffix == ".md":
        raise ValueError(f"adapt: --out {out} would be overwritten by its own card; give a .pt path")
    if out.exists() and not force:
        raise FileExistsError(f"{out} exists; pass --force to replace it or choose another --out")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"cannot write {out}: folder {out.parent} does not exist")
    folder = work_folder(out)
    if not resume and folder.exists():
        if checkpoints.list_checkpoints(folder):
            if not force:
                how = "" if online else "pass --resume to continue it, or "
                raise FileExistsError(f"{folder} holds the checkpoints of an interrupted run writing {out}; {how}"
                                      "pass --force to discard them and start afresh")
            print(f"adapt: --force: discarding the checkpoints of an earlier run in {folder}", file=sys.stderr)
        shutil.rmtree(folder)
    return folder


def _resume_state(folder: Path, model: nn.Module, optimizer: torch.optim.Optimizer, config: AdaptConfig,
                  names: list[str]) -> dict[str, Any] | None:
    if not checkpoints.list_checkpoints(folder):
        warnings.warn(f"adapt --resume: no checkpoint in {folder}; starting at step 0", RuntimeWarning, stacklevel=3)
        return None
    ckpt = checkpoints.load_latest(folder)
    state = ckpt.state
    for key, now in (("config", _config_dict(config)), ("sources", names)):
        if state.get(key) != now:
            raise ValueError(f"cannot resume {ckpt.state_path}: its {key} {state.get(key)!r} differs from this "
                             f"run's {now!r}; run again with the same options, or without --resume")
    model.load_state_dict(ckpt.network.state_dict())
    optimizer.load_state_dict(state["optimizer"])
    return state


def _config_dict(config: AdaptConfig) -> dict[str, Any]:
    data = asdict(config)
    data["crop"] = None if config.crop is None else list(config.crop)
    return data


def adapt(model: nn.Module, sequences: list[Sequence], out: str | os.PathLike, config: AdaptConfig = AdaptConfig(),
          *, priors: dict[str, dict] | None = None, base_name: str = "", resume: bool = False, force: bool = False,
          progress: bool = True, command: str | None = None, network_batch: int = 4) -> Path:
    """Fine-tune ``model`` on ``sequences`` without ground truth; write ``out`` and its card; return ``out``.

    Args:
        model: a fusable network (``encode``/``decode(multiscale=True)``, ``size_multiple``), on the device
            to train on; it is modified in place.
        sequences: rectified pairs/sequences (their ``disparity`` is never read).
        out: the checkpoint to write (its folder must exist); the card goes to ``out`` with suffix ``.md``.
        config: see :class:`AdaptConfig`.
        priors: GP hyperparameters (prior name -> dict) stored with the result and used for the fused
            targets; default ``model.priors``.
        base_name: what ``model`` was loaded as, for the card.
        resume: continue from the newest checkpoint in ``OUT.adapt/``.
        force: replace an existing ``out``.
        command: the command line, for the card (default: ``sys.argv``).
        network_batch: frames per network batch when computing the fused targets.
    """
    out = Path(out)
    if not sequences:
        raise ValueError("adapt: no sequences to adapt on")

    folder = _prepare(out, resume, force)
    priors = dict(getattr(model, "priors", {}) if priors is None else priors)
    names = [s.name for s in sequences]
    device = next(model.parameters()).device
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    state = _resume_state(folder, model, optimizer, config, names) if resume else None
    step = 0 if state is None else int(state["step"])
    log: list[dict[str, float]] = [] if state is None else list(state["log"])
    elapsed = 0.0 if state is None else float(state["elapsed_s"])
    model.train()
    targets = _Targets({}, {})
    temporal = config.temporal_weight > 0 and any(_temporal_prior(s) for s in sequences)
    bar = tqdm(total=config.steps, initial=step, desc="adapt", unit="step", disable=not progress)
    start = time.perf_counter() - elapsed
    with bar:
        while step < config.steps:
            if temporal and (step % config.target_every == 0 or not targets.disparity):
                targets = _fused_targets(model, sequences, priors, network_batch)
            left, right, target = _batch(sequences, _draw(sequences, config, step), config, targets, device)
            step += 1
            log.append({"step": step, **_step(model, optimizer, left, right, target, config)})
            bar.update(1)
            bar.set_postfix(loss=f"{log[-1]['loss']:.4f}", masked=f"{log[-1]['masked']:.2f}")
            if step % config.checkpoint_every == 0 and step < config.steps:
                _save_state(folder, model, priors, optimizer, config, names, step, log, time.perf_counter() - start)
    elapsed = time.perf_counter() - start
    model.eval()
    _write_result(out, model, priors, _metadata(model, config, sequences, base_name, log, elapsed, command, targets))
    return out


def _step(model: nn.Module, optimizer: torch.optim.Optimizer, left: Tensor, right: Tensor, target: Tensor | None,
          config: AdaptConfig) -> dict[str, float]:
    """One Adam step on a batch; returns the loss terms as floats."""
    terms = loss_terms(model, left, right, target, config)
    optimizer.zero_grad(set_to_none=True)
    terms["loss"].backward()
    optimizer.step()
    return {k: float(v.detach()) for k, v in terms.items()}


@dataclass
class OnlineResult:
    """What :func:`adapt_online` returns: causal disparity [N, H, W] px, seconds per frame [N], the loss log."""

    disparity: np.ndarray
    seconds: np.ndarray
    log: list[dict[str, float]]


def adapt_online(model: nn.Module, sequences: list[Sequence], config: AdaptConfig = AdaptConfig(),
                 steps_per_frame: int = 1, out: str | os.PathLike | None = None, *,
                 priors: dict[str, dict] | None = None, base_name: str = "", force: bool = False, progress: bool = True,
                 command: str | None = None) -> list[OnlineResult]:
    """Adapt while inferring, as MADNet does: each frame's disparity is estimated, then the network takes
    ``steps_per_frame`` Adam steps on that frame (photometric + smoothness; no temporal target, which would
    need future frames). Frame t's output depends on frames <= t only. Sequences are run in order, the
    network carrying over; ``model`` is modified in place.

    Returns per sequence the estimates made *before* adapting on each frame and the wall time per frame
    (estimate + steps). With ``out``, the adapted network and its card are written there as :func:`adapt`
    does (``config.steps`` is ignored: the steps are frames x ``steps_per_frame``).
    """
    if steps_per_frame < 0:
        raise ValueError(f"steps_per_frame must be >= 0, got {steps_per_frame}")
    if out is not None:
        _prepare(Path(out), resume=False, force=force, online=True)
    device = next(model.parameters()).device
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    forward = _padded_forward(model)
    results, log, start = [], [], time.perf_counter()
    for seq in sequences:
        disparity = np.empty((len(seq), *seq.size), dtype=np.float32)
        seconds = np.empty(len(seq))
        for i in tqdm(range(len(seq)), desc=f"adapt online {seq.name}", unit="frame", disable=not progress):
            tick = time.perf_counter()
            left, right, _ = _batch([seq], [(0, i, 0, 0)], replace(config, crop=None), _Targets({}, {}), device)
            model.eval()
            with torch.no_grad():
                disparity[i] = forward(left, right)[0].cpu().numpy()
            model.train()
            for _ in range(steps_per_frame):
                log.append({"step": len(log) + 1, **_step(model, optimizer, left, right, None, config)})
            seconds[i] = time.perf_counter() - tick
        results.append(OnlineResult(disparity, seconds, log[len(log) - len(seq) * steps_per_frame:]))
    model.eval()
    if out is not None:
        metadata = _metadata(model, config, sequences, base_name, log, time.perf_counter() - start, command,
                             _Targets({}, {}))
        metadata["adapt"]["online_steps_per_frame"] = steps_per_frame
        # only the settings a causal pass uses: its steps are frames x steps_per_frame, on whole frames in order
        metadata["adapt"]["config"] = {k: v for k, v in metadata["adapt"]["config"].items()
                                       if k not in _UNUSED_ONLINE}
        _write_result(Path(out), model, dict(getattr(model, "priors", {}) if priors is None else priors), metadata)
    return results


# AdaptConfig fields adapt_online ignores (it takes steps_per_frame steps on each whole frame, in order,
# without a temporal target or checkpoints), left off its card and metadata.
_UNUSED_ONLINE = ("steps", "pairs_per_step", "crop", "temporal_weight", "target_every", "checkpoint_every", "seed")


def _write_result(out: Path, model: nn.Module, priors: dict, metadata: dict) -> None:
    """The card staged, the checkpoint written, the card moved into place (so a failed checkpoint write,
    a full disk, leaves neither), then the resumable checkpoints go."""
    with atomic_path(card_path(out)) as card:
        card.write_text(_card(out, metadata), encoding="utf-8")
        save_checkpoint(out, model, priors=priors, metadata=metadata)
    shutil.rmtree(work_folder(out), ignore_errors=True)


def _save_state(folder: Path, model: nn.Module, priors: dict, optimizer: torch.optim.Optimizer,
                config: AdaptConfig, names: list[str], step: int, log: list, elapsed: float) -> None:
    state = {"step": step, "optimizer": optimizer.state_dict(), "scheduler": {"kind": "constant"},
             "gp_state": {}, "rng": {"note": "frames are drawn from (seed, step)"}, "log": log,
             "elapsed_s": elapsed, "config": _config_dict(config), "sources": names}
    checkpoints.write_checkpoint(folder, model, priors, {"adapting": True}, state)


# ----------------------------------------------------------------------------------------------------
# provenance and the card


def _metadata(model: nn.Module, config: AdaptConfig, sequences: list[Sequence], base_name: str, log: list,
              elapsed: float, command: str | None, targets: _Targets) -> dict[str, Any]:

    device = next(model.parameters()).device
    return {
        "trained_by": "mipstereo adapt",
        "base_metadata": dict(getattr(model, "metadata", None) or {}),
        "adapt": {
            "adapted_from": base_name or (getattr(model, "metadata", None) or {}).get("bundled", ""),
            "sources": [{"name": s.name, "frames": len(s), "size_hw": list(s.size),
                         "temporal_prior": targets.priors.get(k)} for k, s in enumerate(sequences)],
            "config": _config_dict(config),
            "steps": len(log),
            "loss_summary": _loss_summary(log),
            "wall_time_s": round(elapsed, 1),
            "command": command if command is not None else shlex.join(["mipstereo", *sys.argv[1:]]),
            "git_commit": git_commit(),
            "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                        "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                        "device": str(device), "torch": str(torch.__version__),
                        **({"gpu": torch.cuda.get_device_name(device)} if device.type == "cuda" else {})},
        },
    }


def _loss_summary(log: list[dict[str, float]]) -> dict[str, Any]:
    """Mean loss terms over the first and last tenth of the steps, and ten evenly spaced points."""
    if not log:
        return {}
    tenth = max(1, len(log) // 10)
    keys = ("loss", "photometric", "smoothness", "temporal", "masked")
    first = {k: float(np.mean([r[k] for r in log[:tenth]])) for k in keys}
    last = {k: float(np.mean([r[k] for r in log[-tenth:]])) for k in keys}
    picks = np.unique(np.linspace(0, len(log) - 1, min(10, len(log))).round().astype(int))
    return {"first_tenth": first, "last_tenth": last,
            "curve": [[int(log[i]["step"]), round(float(log[i]["loss"]), 5)] for i in picks]}


def _card(out: Path, metadata: dict[str, Any]) -> str:
    info = metadata["adapt"]
    summary = info["loss_summary"]
    sources = "\n".join(f"- `{s['name']}`: {s['frames']} frame(s) at {s['size_hw'][0]}x{s['size_hw'][1]}"
                        + (f", temporal target from the `{s['temporal_prior']}` prior" if s["temporal_prior"] else "")
                        for s in info["sources"])
    rows = "\n".join(f"| {k} | {summary['first_tenth'][k]:.5f} | {summary['last_tenth'][k]:.5f} |"
                     for k in summary.get("first_tenth", {}))
    curve = ", ".join(f"{s}: {v:.4f}" for s, v in summary.get("curve", []))
    config = "\n".join(f"- {k} = {v!r}" for k, v in info["config"].items())
    machine = ", ".join(f"{k} {v}" for k, v in info["machine"].items())
    online = (f"online (one causal pass, {info['online_steps_per_frame']} step(s) per frame), "
              if "online_steps_per_frame" in info else "")
    return f"""# {out.stem}: `{info['adapted_from'] or 'a model'}` adapted without ground truth

`mipstereo adapt` fine-tuned the network self-supervised (photometric SSIM + L1 loss of the right image
warped into the left, left-right consistency mask, edge-aware smoothness, and for sequences a temporal
target from the GP-fused prediction). No ground truth was read. The GP priors are the base model's,
unchanged.

## Adapted on
{sources}

## Run
- {online}steps: {info['steps']}, wall time {info['wall_time_s']} s, {info['date']}
- command: `{info['command']}`
- commit: {info['git_commit'] or 'unknown (not a git checkout)'}
- machine: {machine}

## Settings
{config}

## Loss (means over the first and last tenth of the steps)
| term | first | last |
|---|---|---|
{rows}

Loss curve (step: loss): {curve}
"""

