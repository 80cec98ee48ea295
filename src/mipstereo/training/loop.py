"""``train(config) -> Path``: stage 1 per frame, stage 2 jointly with the GP on mini-sequences.

Stage 1 trains the network on single pairs with its multi-scale loss (:mod:`.losses`). Stage 2
(paper Sec. ``experiments``) encodes mini-sequences of ``stage2.frames`` pairs with random frame
intervals, replaces each sequence's latent codes by the GP posterior mean (``gp.posterior``,
method ``"smoother"``: eq. ``gp-regression``, differentiable), decodes every frame and applies the
same loss to all of them; the gradient reaches the network and the prior's γ², ℓ, σ² (GPPrior raw
softplus parameters, their own Adam learning rate ``stage2.gp_lr``).

One network for all priors. Stage 2 fine-tunes a single network with the prior kind chosen per
step round robin over ``stage2.priors``; each kind's hyperparameters are updated only on its own
steps (the others get no gradient, and Adam skips parameters without one). One network instead of
one copy per prior because (a) the bundled model is one checkpoint whose network serves every
prior, (b) it costs one stage 2 instead of one per prior on a 2-core CPU, and (c) with ``"none"``
in the round robin the same network keeps its per-frame path trained, so the "no prior" baseline
of an ablation uses the very network the priors use, trained as long.

``stage2.train_network = false`` freezes the network in stage 2 (no gradient, eval mode): only the
priors and the noise heads learn, so stage 2 cannot cost the per-frame accuracy stage 1 reached.
``stage2.train_priors = false`` freezes the GP hyperparameters as well: only the noise heads learn.

Besides RUNDIR/model.pt (the model after the last step), RUNDIR/best.pt holds the model at the
validation with the lowest D1-all (prior none, all validation sequences), with ``best_step`` and
``best_d1_all`` in its metadata: a cosine schedule's last steps are not always its best.

Fine-tuning: ``model.init`` names a mipstereo checkpoint or bundled model whose weights (and trained
priors) the run starts from, e.g. the bundled model on a user's own camera data with
``stage1.steps = 0``.

Initial hyperparameters (``stage2.init = "auto"``: a prior that ``model.init`` trained is kept, the
others start as ``"latents"``). The published values (γ² = 3.16, ℓ = 1.16,
σ² = 1.20) belong to the public DispNetC's latent scale and KITTI's time base; ours differ. The
prior is zero-mean, so E[y²] = γ² + σ² for each latent value y: we set γ² + σ² to the mean square of
the latents of the first stage-2 batch (the same batch on every process) and split it in the
published ratio γ² : σ² = 3.16 : 1.20; ℓ is ``stage2.lengthscale_spacings`` times the median gap of
the kernel input between consecutive frames of that batch (per factor for ``time*gyro``, each
factor's magnitude √γ²). ``init = "published"`` keeps the published (or model.init's) values.

Learning rates. Warm-up then cosine decay within each stage, a pure function of the global step
(so the step alone restores the schedule); the GP group keeps ``stage2.gp_lr`` constant.

Multiple processes (``torchrun --nproc_per_node N -m mipstereo train ...``): DDP over gloo (CPU) or
nccl (CUDA). The global batch of every step is split evenly; each process averages its share and
DDP averages gradients, which equals the single-process mean over the global batch. The GP
priors are parameters of the DDP module, so their gradients are averaged too. Networks with batch
norm (PSMNet) normalise with per-process statistics, as DDP does by default, so only networks
without it (DispNetC) match a single process to float tolerance. Only rank 0 writes files and
shows progress; on resume only rank 0 inspects the checkpoints and tells the others which step.
"""

from __future__ import annotations

import math
import os
import shlex
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from tqdm.auto import tqdm

from mipstereo import models
from mipstereo.atomic import atomic_write_text
from mipstereo.fusion import FusionConfig, FusionParameters, get_prior, network_levels
from mipstereo.fusion.engine import head_frames
from mipstereo.fusion.priors import fusing
from mipstereo.models.checkpoint import read_checkpoint
from mipstereo.provenance import git_commit
from mipstereo.training import run_state as checkpoints
from mipstereo.training.config import (
    TEST_SEEDS,
    TRAIN_SEED_START,
    VALIDATION_SEED_START,
    TrainConfig,
    config_from_dict,
    config_to_dict,
    dump_toml,
)
from mipstereo.training.data import Batch, SampleStream, validation_sequences
from mipstereo.training.distributed import Dist, global_mean, hardware, set_threads, setup_distributed
from mipstereo.training.growth import grown_state, loads_into
from mipstereo.training.log import TrainingLog, hyper_columns
from mipstereo.training.module import TrainingModule
from mipstereo.training.prior_init import prior_from_latents

__all__ = ["train"]


# ----------------------------------------------------------------------------------------------------
# learning rates and initial hyperparameters


def _stage_of(config: TrainConfig, step: int) -> tuple[int, int]:
    """Global step (0-based) -> (stage, step within the stage)."""
    return (1, step) if step < config.stage1.steps else (2, step - config.stage1.steps)


def _network_lr(config: TrainConfig, step: int) -> float:
    """Linear warm-up to the stage's lr, then cosine decay to final_lr_ratio x lr at its last step."""
    stage, local = _stage_of(config, step)
    s = config.stage1 if stage == 1 else config.stage2
    if local < s.warmup_steps:
        return s.lr * (local + 1) / (s.warmup_steps + 1)
    span = max(1, s.steps - s.warmup_steps - 1)
    progress = min(1.0, (local - s.warmup_steps) / span)
    floor = s.lr * s.final_lr_ratio
    return floor + (s.lr - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


def _set_learning_rates(optimizer: torch.optim.Optimizer, config: TrainConfig, step: int) -> tuple[float, float]:
    stage, _ = _stage_of(config, step)
    s = config.stage1 if stage == 1 else config.stage2
    network_group, gp_group = optimizer.param_groups
    network_group["lr"], network_group["weight_decay"] = _network_lr(config, step), s.weight_decay
    gp_group["lr"] = config.stage2.gp_lr
    return network_group["lr"], gp_group["lr"]


def _initial_priors(config: TrainConfig, network: nn.Module, trained: dict[str, dict] | None = None
                    ) -> dict[str, FusionParameters]:
    """The fusion parameters of every stage-2 kind: ``trained[kind]`` (from model.init) where given, else
    the published values, for every trained level (a level without its own prior starts as the
    latent's); new noise heads of its kind when ``stage2.noise`` is "learned" or "learned-pixel"."""
    from mipstereo.fusion import default_prior

    kinds = fusing(config.stage2.priors) if config.stage2.steps > 0 else []
    trained = trained or {}
    fusion = config.stage2.fusion()
    levels = fusion.level_names(list(network_levels(network)))
    channels = _level_channels(network, config, levels) if fusion.noise.needs_heads else None
    return {kind: FusionParameters.from_dict(trained[kind] if kind in trained else default_prior(kind).to_dict(),
                                             levels, channels, with_heads=fusion.noise.needs_heads,
                                             head_kind=fusion.noise)
            for kind in kinds}


def _freeze_priors(module: TrainingModule, config: TrainConfig) -> None:
    """With ``stage2.train_priors = false`` the GP hyperparameters get no gradient: only the noise heads
    learn (Adam skips parameters without one)."""
    if not config.stage2.train_priors:
        for params in module.priors.values():
            params.priors.requires_grad_(False)


@torch.no_grad()
def _level_channels(network: nn.Module, config: TrainConfig, levels: tuple[str, ...]) -> dict[str, int]:
    """Channels of each level as its noise head reads it (a cost volume's C·D), from one encoder pass on a
    blank pair of the crop size."""
    h, w = config.data.crop_size
    blank = torch.zeros(1, 3, h, w)
    latent, skips = network.encode(blank, blank)
    return {name: int(head_frames(latent if k == 0 else skips[name]).shape[1]) for k, name in enumerate(levels)}


def _build_network(config: TrainConfig) -> tuple[nn.Module, dict[str, dict]]:
    """The network (random, or ``model.init``'s weights) and the priors ``model.init`` carries."""
    network = models.build(config.model.name, **config.model.build_kwargs())
    if not config.model.init:
        return network, {}
    start = models.load(config.model.init)
    if not loads_into(start, network):
        raise ValueError(f"model.init {config.model.init!r} is a {start.name} {start.config}, but [model] builds a "
                         f"{network.name} {network.config}; make [model] match it (only dispnetc's "
                         "max_displacement may grow, while correlation_skip is off, and its correlation_skip "
                         "be switched on; a stereonet may gain a fine_radius or lose depth)")
    network.load_state_dict(grown_state(start, network))
    return network, dict(getattr(start, "priors", {}) or {})


@torch.no_grad()
def _init_priors(module: TrainingModule, stream: SampleStream, config: TrainConfig, trained: set[str],
                 device: torch.device) -> dict[str, dict]:
    """Stage 2's starting hyperparameters (``stage2.init``); returns them as dicts.

    Priors set from the latents use the first stage-2 global batch, the same on every process
    (:mod:`.prior_init`), each level from its own mean square; ``trained`` names the kinds that came
    from ``model.init``.
    """
    from_latents = [k for k in module.priors if config.stage2.init == "latents"
                    or (config.stage2.init == "auto" and k not in trained)]
    if from_latents:
        batch = stream.batch(2, 0, rank=0, world_size=1, prefetch=False).to(device)
        latent, skips = module.network.encode(batch.left.flatten(0, 1), batch.right.flatten(0, 1))
        for k, name in enumerate(module.levels):
            second_moment = float((latent if k == 0 else skips[name]).double().pow(2).mean())
            for kind in from_latents:
                start = prior_from_latents(kind, second_moment, batch.inputs[kind], config.stage2.lengthscale_spacings)
                module.priors[kind].priors[name].load_state_dict(start.state_dict())
    return module.prior_dicts()


# ----------------------------------------------------------------------------------------------------
# validation


@torch.no_grad()
def _validate(network: nn.Module, priors: nn.ModuleDict, sequences: list, kinds: list[str],
              device: torch.device, fusion: FusionConfig | None = None) -> dict[str, dict[str, dict[str, float]]]:
    """{prior: {preset or "all": {"d1_all", "epe"}}} on the validation sequences (smoother mode)."""
    from mipstereo import metrics
    from mipstereo.fusion import SequenceEstimator

    predictions: dict[str, dict[str, list]] = {kind: {} for kind in kinds}
    truths: dict[str, list] = {}
    was_training = network.training
    try:
        for seq in sequences:
            group = seq.name.rsplit("-s", 1)[0]
            truths.setdefault(group, []).append(np.asarray(seq.disparity))
            encoded = SequenceEstimator(network, "none", device=device).encode(seq)
            try:
                for kind in kinds:
                    gp_prior = priors[kind].to_dict() if get_prior(kind).fuses else None
                    result = SequenceEstimator(network, kind, "smoother", gp_prior=gp_prior, device=device,
                                               fusion=fusion).decode_encoded(seq, encoded)
                    predictions[kind].setdefault(group, []).append(result.disparity)
            finally:
                encoded.close()
    finally:
        network.train(was_training)
    out: dict[str, dict[str, dict[str, float]]] = {}
    for kind in kinds:
        out[kind] = {}
        groups = {**{g: (predictions[kind][g], truths[g]) for g in truths},
                  "all": ([p for g in truths for p in predictions[kind][g]], [t for g in truths for t in truths[g]])}
        for group, (preds, gts) in groups.items():
            pred, gt = np.concatenate(preds), np.concatenate(gts)
            out[kind][group] = {"d1_all": float(metrics.d1_all(pred, gt)), "epe": float(metrics.epe(pred, gt))}
    return out


# ----------------------------------------------------------------------------------------------------
# the loop


@dataclass
class _RunState:
    step: int = 0
    elapsed_s: float = 0.0
    priors_initialised: bool = False
    initial_priors: dict = field(default_factory=dict)
    validation: dict = field(default_factory=dict)
    log: list = field(default_factory=list)
    best_d1: float | None = None  # the lowest validation D1-all (prior none, all sequences) so far


def _prepare_run_folder(config: TrainConfig, out: Path, resume: bool, layout: Dist) -> None:
    ckpt_dir = out / "checkpoints"
    if not resume and checkpoints.list_checkpoints(ckpt_dir):
        raise FileExistsError(f"{out} already holds checkpoints of a run; pass --resume to continue it, "
                              "or choose another --out")
    if layout.main:
        out.mkdir(parents=True, exist_ok=True)
        if not resume or not (out / "config.toml").exists():
            atomic_write_text(out / "config.toml", dump_toml(config))


def _check_resumable(config: TrainConfig, saved: dict[str, Any], where: Path) -> None:
    saved_config = config_from_dict(saved, source=str(where))
    for key in ("seed", "model", "data"):
        theirs, ours = getattr(saved_config, key), getattr(config, key)
        if key == "model":  # an option left out builds the architecture's default (width 0): the same network
            theirs, ours = (replace(m, options=m.options.resolved()) for m in (theirs, ours))
        if theirs != ours:
            raise ValueError(f"cannot resume {where}: {key} differs from the run's own config "
                             f"({theirs!r} vs {ours!r}); resume with --config RUNDIR/config.toml")


def _resume(config: TrainConfig, out: Path, module: TrainingModule, optimizer: torch.optim.Optimizer,
            layout: Dist) -> _RunState:
    folder = out / "checkpoints"
    step = [None]
    if layout.main:
        step[0] = checkpoints.load_latest(folder).step
    if layout.active:
        dist.broadcast_object_list(step, src=0)
    ckpt = checkpoints.load_training_checkpoint(folder, step[0])
    state = ckpt.state
    _check_resumable(config, state["config"], ckpt.state_path)
    module.network.load_state_dict(ckpt.network.state_dict())
    module.priors.load_state_dict(state["gp_state"])
    optimizer.load_state_dict(state["optimizer"])
    torch.set_rng_state(state["rng"]["torch"])
    if torch.cuda.is_available() and state["rng"].get("cuda"):
        torch.cuda.set_rng_state_all(state["rng"]["cuda"])
    best = state.get("best_d1")
    if (out / "best.pt").exists():  # written after the checkpoint resumed from: its score is the one to beat
        written = read_checkpoint(out / "best.pt")["metadata"].get("best_d1_all")
        best = written if best is None or (written is not None and written < best) else best
    return _RunState(step=ckpt.step, elapsed_s=float(state["elapsed_s"]),
                     priors_initialised=bool(state["priors_initialised"]), initial_priors=state["initial_priors"],
                     validation=state["validation"], log=list(state["log"]), best_d1=best)


def _save(config: TrainConfig, out: Path, module: TrainingModule, optimizer: torch.optim.Optimizer,
          run: _RunState) -> None:
    state = {
        "step": run.step,
        "optimizer": optimizer.state_dict(),
        "scheduler": {"kind": "warmup-cosine per stage, a function of the global step", "step": run.step},
        "gp_state": module.priors.state_dict(),
        "rng": {"torch": torch.get_rng_state(),
                "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []},
        "log": run.log,
        "elapsed_s": run.elapsed_s,
        "priors_initialised": run.priors_initialised,
        "initial_priors": run.initial_priors,
        "validation": run.validation,
        "best_d1": run.best_d1,
        "config": config_to_dict(config),
    }
    stage = _stage_of(config, run.step - 1)[0]  # of the last completed step
    checkpoints.write_checkpoint(out / "checkpoints", module.network, module.prior_dicts(), {"stage": stage}, state,
                                 keep=config.keep_checkpoints)


def train(config: TrainConfig, resume: bool = False, command: str | None = None) -> Path:
    """Train ``config``'s network and priors; returns the path of the final checkpoint (RUNDIR/model.pt).

    resume: continue from the newest loadable checkpoint in ``config.out``/checkpoints. command: the
    command line recorded in the checkpoint's metadata (default: this process's argv).
    """
    layout, created_group = setup_distributed(config)
    try:
        return _train(config, resume, command, layout)
    finally:
        if created_group and dist.is_initialized():
            dist.destroy_process_group()


def _train(config: TrainConfig, resume: bool, command: str | None, layout: Dist) -> Path:
    out = Path(config.out)
    commit = git_commit()  # the code that runs, not HEAD when the run ends
    threads = set_threads(config, layout)
    _prepare_run_folder(config, out, resume, layout)
    torch.manual_seed(config.seed)
    network, trained_priors = _build_network(config)
    multiple = int(network.size_multiple)
    if any(s % multiple for size in (config.data.crop_size, *config.data.extra_crop_sizes) for s in size):
        raise ValueError(f"data.crop_size {config.data.crop_size} and data.extra_crop_sizes must be multiples "
                         f"of {multiple} for {config.model.name}")
    loss_kind = config.stage1.loss if config.stage1.loss != "auto" else models.model_entry(config.model.name).loss
    module = TrainingModule(network, _initial_priors(config, network, trained_priors), loss_kind,
                            config.stage2.fusion()).to(layout.device)
    _freeze_priors(module, config)
    optimizer = torch.optim.Adam([{"params": list(module.network.parameters())},
                                  {"params": list(module.priors.parameters())}], lr=config.stage1.lr)
    run = _resume(config, out, module, optimizer, layout) if resume else _RunState()
    model = module
    if layout.active:
        model = nn.parallel.DistributedDataParallel(
            module, device_ids=[layout.device.index] if layout.device.type == "cuda" else None,
            # priors not drawn this step (all of them in stage 1) get no gradient
            find_unused_parameters=len(module.priors) > 0)
    stream = SampleStream(config)
    val_sequences = validation_sequences(config) if layout.main else []
    board = out / "tensorboard" if config.tensorboard else None
    log = TrainingLog(out / "log.csv", run.log, board) if layout.main else None
    if log is not None:
        run.log = log.rows  # one list: what the CSV holds is what a checkpoint saves
    kinds = list(module.priors)
    total = config.total_steps
    bar = tqdm(total=total, initial=run.step, desc="train", unit="step", dynamic_ncols=True,
               disable=not (config.progress and layout.main))
    started = time.perf_counter() - run.elapsed_s
    module.train()
    try:
        while run.step < total:
            stage, local = _stage_of(config, run.step)
            if stage == 2 and not run.priors_initialised:
                run.initial_priors = _init_priors(module, stream, config, set(trained_priors), layout.device)
                run.priors_initialised = True
            prior = config.stage2.priors[local % len(config.stage2.priors)] if stage == 2 else "none"
            batch: Batch = stream.batch(stage, local, layout.rank, layout.world).to(layout.device)
            lr, gp_lr = _set_learning_rates(optimizer, config, run.step)
            frozen = stage == 2 and not config.stage2.train_network
            module.network.requires_grad_(not frozen).train(not frozen)
            loss = model(batch.left, batch.right, batch.disparity, batch.inputs.get(prior), prior,
                         batch.rotations, batch.intrinsics)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            clip = (config.stage1 if stage == 1 else config.stage2).grad_clip
            if clip > 0:
                nn.utils.clip_grad_norm_(module.parameters(), clip)
            optimizer.step()
            value = global_mean(loss, layout)
            if not math.isfinite(value):
                raise FloatingPointError(f"training diverged: loss {value} at step {run.step + 1} (stage {stage}, "
                                         f"prior {prior}); lower stage{stage}.lr")
            run.step += 1
            run.elapsed_s = time.perf_counter() - started
            if log is not None:
                log.add(step=run.step, stage=f"stage{stage}", prior=prior, data="train", loss=value, lr=lr,
                        gp_lr=gp_lr if stage == 2 else None, seconds=run.elapsed_s,
                        **hyper_columns(module.priors[prior] if get_prior(prior).fuses else None))
            bar.set_postfix(stage=stage, prior=prior, loss=f"{value:.3f}", refresh=False)
            bar.update(1)
            every = config.validation.every
            if (every and run.step % every == 0) or run.step == total:
                run.validation = _validate_and_log(module, val_sequences, kinds if stage == 2 else [], run, log,
                                                   layout)
                if layout.main:
                    _keep_best(config, command, run, module, layout, threads, commit)
            if run.step % config.checkpoint_every == 0 or run.step == total:
                if layout.main:
                    _save(config, out, module, optimizer, run)
                if layout.active:
                    dist.barrier()  # nobody runs ahead of a checkpoint that is being written
        if layout.main and not run.validation and val_sequences:
            run.validation = _validate_and_log(module, val_sequences, kinds, run, log, layout)
    finally:
        bar.close()
        stream.close()
        if log is not None:
            log.close()
    final = out / "model.pt"
    if layout.main:
        metadata = _metadata(config, command, run, layout, threads, commit)
        models.save_checkpoint(final, module.network, priors=module.prior_dicts(), metadata=metadata)
    if layout.active:
        dist.barrier()
    return final


def _validate_and_log(module: TrainingModule, sequences: list, kinds: list[str], run: _RunState,
                      log: TrainingLog | None, layout: Dist) -> dict:
    if not layout.main or not sequences:
        return run.validation
    scores = _validate(module.network, module.priors, sequences, ["none", *kinds], layout.device, module.fusion)
    for kind, groups in scores.items():
        for group, values in groups.items():
            log.add(step=run.step, stage="val", prior=kind, data=group, d1_all=values["d1_all"], epe=values["epe"],
                    seconds=run.elapsed_s)
    return scores


def _keep_best(config: TrainConfig, command: str | None, run: _RunState, module: TrainingModule, layout: Dist,
               threads: int, commit: str | None) -> None:
    """RUNDIR/best.pt: the model at the validation with the lowest D1-all (prior none, all validation
    sequences) so far, so that a run whose last steps get worse still has its best network."""
    d1 = run.validation.get("none", {}).get("all", {}).get("d1_all") if run.validation else None
    if d1 is None or (run.best_d1 is not None and d1 >= run.best_d1):
        return
    run.best_d1 = d1
    metadata = {**_metadata(config, command, run, layout, threads, commit), "best_step": run.step, "best_d1_all": d1}
    models.save_checkpoint(Path(config.out) / "best.pt", module.network, priors=module.prior_dicts(), metadata=metadata)


def _metadata(config: TrainConfig, command: str | None, run: _RunState, layout: Dist, threads: int,
              commit: str | None) -> dict:
    val = config.validation
    return {
        "trained_by": "mipstereo train",
        "command": command if command is not None else shlex.join([os.path.basename(sys.argv[0]), *sys.argv[1:]]),
        "config": config_to_dict(config),
        "config_toml": dump_toml(config),
        "seeds": {
            "config_seed": config.seed,
            "training_scenes": f">= {TRAIN_SEED_START}: {TRAIN_SEED_START} + 32-bit hash of (seed, stage, scene)",
            "validation": [VALIDATION_SEED_START + k for k in range(val.sequences)],
            "held_out_test": f"{TEST_SEEDS.start}-{TEST_SEEDS.stop - 1} (never used in training)",
        },
        "steps": {"stage1": config.stage1.steps, "stage2": config.stage2.steps},
        "samples_seen": {"stage1": config.stage1.steps * config.stage1.batch_size,
                         "stage2": config.stage2.steps * config.stage2.batch_size},
        "initial_priors": run.initial_priors,
        "wall_time_s": run.elapsed_s,
        "hardware": hardware(layout, threads),
        "git_commit": commit,  # of the code that ran (the last process, for a resumed run); "-dirty": uncommitted
        "validation": run.validation,
    }
