"""The estimators: encode each frame once, fuse the chosen levels with the engine, decode.

:class:`SequenceEstimator` runs a whole sequence (offline modes, or the causal ``filter`` in one
pass); :class:`StreamingEstimator` takes one stereo pair at a time from a live camera. Both call the
one fusion engine (:mod:`mipstereo.fusion.engine`); priors are :class:`~mipstereo.fusion.priors.PriorKind`
objects.

Modes: ``smoother`` (offline, exact posterior given the whole sequence, O(N)), ``filter`` (causal:
frame t's output depends only on frames <= t; with one network worker a batch's outputs are produced
before the next batch is read, with W workers at batch B after (2W - 1) B frames are read; memory
independent of N),
``fixed-lag`` (frame t sees frames <= t + lag), ``dense`` (the O(N³) reference). ``pose-full`` is
not Markovian, so it always takes the dense path (causal dense in ``filter`` mode).
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import tempfile
import threading
from collections import deque
from collections.abc import Iterator, Mapping
from concurrent.futures import CancelledError, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch
from tqdm.auto import tqdm

from mipstereo import gp
from mipstereo.data.sequence import Sequence
from mipstereo.fusion.compensation import LevelWarps, level_intrinsics, level_warps, rotation_grid
from mipstereo.fusion.engine import (
    MODES,
    CausalStepper,
    FusionConfig,
    LevelPosterior,
    fuse_dense,
    fuse_offline,
    gap_transition,
)
from mipstereo.fusion.parameters import FusionParameters
from mipstereo.fusion.priors import PRIORS, GyroBuffer, PriorKind, frame_rotations, get_prior
from mipstereo.fusion.workers import NetworkWorkers, checked_workers, set_thread_count
from mipstereo.models.protocol import crop_padding, pad_to_multiple
from mipstereo.models.weights import trained_priors
from mipstereo.timing import StageTimer

__all__ = ["EncodedSequence", "FusionResult", "SequenceEstimator", "StreamedFrame", "StreamingEstimator",
           "network_levels"]


def network_levels(model: torch.nn.Module) -> dict[str, int | None]:
    """The levels a network lets fusion fuse, latent first -> stride in input px (None: not spatial).

    From the network's ``fusion_levels``; a network that declares none offers its latent only.
    """
    declared = getattr(model, "fusion_levels", None)
    if not declared:
        return {"latent": None}
    return {str(name): (None if stride is None else int(stride)) for name, stride in dict(declared).items()}


@dataclass
class FusionResult:
    """What :meth:`SequenceEstimator.run` returns.

    Attributes:
        disparity: [N, H, W] px (float32; float64 for a float64 network), at the sequence's image size.
        variance: the latent level's posterior variance per frame [N] (mean over its pixels); 0
            without a prior. A frame whose variance stays high was trusted little.
        noise_var: the latent level's observation-noise variance used per frame [N]: constant for
            noise "fixed", inflated on frames the robust or learned model distrusts (a fault detector).
        seconds: per stage (keys ``encoder``, ``fusion``, ``decoder``), the summed time of its
            calls; with several network workers the calls overlap, so the sum exceeds the wall time.
        prior, mode, config: what produced it.
        level_variance, level_noise_var: the same per fused level.
        level_trust: for noise "pixel", per fused level its trust in the prior [N, h, w] at the level's
            resolution, in (0, 1]: low where a frame disagreed locally and was followed (offline runs).
        latents, fused_latents: the encoder's codes and what the decoder read, [N, D], when the
            estimator was made with ``keep_latents=True``.
    """

    disparity: np.ndarray
    variance: np.ndarray
    seconds: dict[str, float]
    prior: str
    mode: str
    noise_var: np.ndarray | None = None
    config: FusionConfig = field(default_factory=FusionConfig)
    level_variance: dict[str, np.ndarray] = field(default_factory=dict)
    level_noise_var: dict[str, np.ndarray] = field(default_factory=dict)
    level_trust: dict[str, np.ndarray] = field(default_factory=dict)
    latents: np.ndarray | None = None
    fused_latents: np.ndarray | None = None


def _timer(device: torch.device) -> StageTimer:
    timer = StageTimer(device)
    timer.seconds.update(encoder=0.0, fusion=0.0, decoder=0.0)
    return timer


@contextlib.contextmanager
def _eval_mode(model: torch.nn.Module) -> Iterator[None]:
    """Eval mode for the block; the caller's mode (e.g. training) is restored afterwards."""
    was_training = model.training
    model.eval()
    try:
        yield
    finally:
        model.train(was_training)


class _FrameStore:
    """Per-frame latents [N, D] and skips, in RAM or spilled to a temporary folder on disk.

    Latents go into one [N, D] tensor (memory-mapped when spilling, so the GP reads and writes it
    without loading it); skips are written one file per frame and read back with
    ``weights_only=True``.
    """

    def __init__(self, n: int, d: int, dtype: torch.dtype, spill_dir: str | None):
        self.n, self.d = n, d
        self._tmp = tempfile.TemporaryDirectory(prefix="mipstereo-spill-", dir=spill_dir) if spill_dir else None
        self.latents = self.allocate((n, d), dtype, torch.device("cpu"))
        self._skips: list = [None] * n

    def allocate(self, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device) -> torch.Tensor:
        if self._tmp is None or device.type != "cpu":
            return torch.empty(shape, dtype=dtype, device=device)
        fd, path = tempfile.mkstemp(suffix=".bin", dir=self._tmp.name)
        os.close(fd)
        numel = math.prod(shape)
        return torch.from_file(path, shared=True, size=numel, dtype=dtype).view(shape)

    def put_skips(self, i: int, skips) -> None:
        if self._tmp is None:
            self._skips[i] = skips
        else:
            path = os.path.join(self._tmp.name, f"skips-{i:07d}.pt")
            torch.save(skips, path)
            self._skips[i] = path

    def get_skips(self, i: int):
        item = self._skips[i]
        return torch.load(item, weights_only=True) if isinstance(item, str) else item

    def close(self) -> None:
        if self._tmp is not None:
            self._tmp.cleanup()


def _stack_skips(per_frame: list):
    """Batch a list of per-frame skips (tensors, tuples/lists or dicts of tensors with batch 1)."""
    first = per_frame[0]
    if isinstance(first, torch.Tensor):
        return torch.cat(per_frame, dim=0)
    if isinstance(first, dict):
        return {k: _stack_skips([s[k] for s in per_frame]) for k in first}
    return type(first)(_stack_skips([s[j] for s in per_frame]) for j in range(len(first)))


def _split_skips(skips, b: int) -> list:
    if isinstance(skips, torch.Tensor):
        return [skips[j:j + 1] for j in range(b)]
    if isinstance(skips, dict):
        parts = {k: _split_skips(v, b) for k, v in skips.items()}
        return [{k: parts[k][j] for k in skips} for j in range(b)]
    parts = [_split_skips(v, b) for v in skips]
    return [type(skips)(p[j] for p in parts) for j in range(b)]


def _to_device(skips, device: torch.device, non_blocking: bool = False):
    if isinstance(skips, torch.Tensor):
        return skips.to(device, non_blocking=non_blocking)
    if isinstance(skips, dict):
        return {k: _to_device(v, device, non_blocking) for k, v in skips.items()}
    return type(skips)(_to_device(v, device, non_blocking) for v in skips)


def _images_to_tensor(frames: np.ndarray, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """uint8 [B, H, W, 3] -> RGB in [0, 1], [B, 3, H, W]."""
    x = torch.from_numpy(np.ascontiguousarray(frames)).to(device)
    return x.permute(0, 3, 1, 2).to(dtype).div_(255.0)


class SequenceEstimator:
    """Temporally consistent disparity for a stereo sequence from a fusable network and a GP prior.

    Args:
        model: a network implementing the fusable protocol (``encode``/``decode``, ``size_multiple``,
            optionally ``fusion_levels``). Run in eval mode; its own mode is restored after each call.
        prior: one of :data:`PRIORS` (or a :class:`PriorKind`).
        mode: one of :data:`MODES`.
        gp_prior: the kernel hyperparameters and noise variance: a :class:`mipstereo.gp.GPPrior`, its
            ``to_dict()`` form (which may carry per-level priors and noise heads, see
            :mod:`mipstereo.fusion.parameters`), a :class:`FusionParameters`, or None: then the model's
            own (:func:`mipstereo.models.trained_priors`, for checkpoints trained with priors), else
            the published values. A level without its own prior uses the
            latent's.
        lag: frames of look-ahead for ``mode="fixed-lag"``.
        batch_size: frames per encoder/decoder batch.
        device: where the network runs (default: the model's device; a different one moves the model).
        autocast: run the network under ``torch.autocast`` (bfloat16 on CPU, float16 on CUDA);
            latents and the GP stay in the network's float32 (or float64).
        spill_dir: when set, latents and skips of offline runs are kept in a temporary folder there
            (memory-mapped) instead of RAM, for long sequences (fused skip levels are gathered in RAM).
        keep_latents: return the raw and fused latents [N, D] in the result (for figures).
        levels, compensate, noise: the fusion configuration (:class:`FusionConfig`); ``fusion`` gives
            it as one object instead.
        workers: threads that run the network on several batches at once, sharing the torch threads
            (:class:`mipstereo.fusion.workers.NetworkWorkers`; :func:`~mipstereo.fusion.workers.default_workers`
            gives 2 on a multi-core CPU): the same outputs to float32 rounding, more frames/s. The
            causal path then reads (2W - 1) x batch_size frames before its first result.
    """

    def __init__(self, model: torch.nn.Module, prior: str | PriorKind = "gyro", mode: str = "smoother",
                 gp_prior: gp.GPPrior | dict | FusionParameters | None = None, lag: int | None = None,
                 batch_size: int = 4, device: torch.device | str | None = None, autocast: bool = False,
                 spill_dir: str | None = None, keep_latents: bool = False, *, levels: str | tuple = "latent",
                 compensate: str = "none", noise: str = "fixed", fusion: FusionConfig | None = None,
                 workers: int = 1):
        self.kind = get_prior(prior)
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; expected one of {', '.join(MODES)}")
        if mode == "fixed-lag" and (lag is None or int(lag) < 0):
            raise ValueError(f"mode 'fixed-lag' needs lag >= 0 frames, got {lag!r}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.workers = checked_workers(workers)
        self.config = fusion if fusion is not None else FusionConfig(levels, compensate, noise)
        if self.kind.fuses and not self.kind.markovian and (self.config.compensate != "none"
                                                             or self.config.adaptive_noise):
            raise ValueError(f"prior {self.kind.name!r} is not Markovian (dense only): it takes compensate 'none' "
                             "and noise 'fixed' or 'learned'")
        if self.config.noise == "pixel" and mode == "dense":
            raise ValueError("mode 'dense' has no per-pixel trust (noise 'pixel'); use mode smoother, fixed-lag "
                             "or filter")
        self.model = model
        self.prior, self.mode, self.lag = self.kind.name, mode, (None if lag is None else int(lag))
        self.available_levels = network_levels(model)
        self.levels = self.config.level_names(list(self.available_levels)) if self.kind.fuses else ()
        if self.config.compensate != "none":
            flat = [name for name in self.levels if self.available_levels[name] is None]
            if flat:
                raise ValueError(f"compensate {self.config.compensate!r} needs spatial levels; "
                                 f"{', '.join(flat)} has no declared stride (fusion_levels)")
        self.batch_size = int(batch_size)
        self.device = torch.device(device) if device is not None else next(model.parameters()).device
        if self.device.type == "cuda" and self.device.index is None:  # a worker thread's current device may differ
            self.device = torch.device("cuda", torch.cuda.current_device())
        self.model.to(self.device)
        self.parameters = self._fusion_parameters(gp_prior) if self.kind.fuses else None
        self.autocast = autocast
        self.spill_dir = spill_dir
        self.keep_latents = keep_latents

    def _fusion_parameters(self, gp_prior) -> FusionParameters:
        if gp_prior is None:
            gp_prior = trained_priors(self.model).get(self.kind.name)  # trained with the network
        if gp_prior is None:
            gp_prior = self.kind.default_gp_prior()
        if isinstance(gp_prior, FusionParameters):
            params = gp_prior
            missing = [name for name in self.levels if name not in params.priors]
            if missing:
                raise ValueError(f"the fusion parameters have no prior for level(s) {', '.join(missing)}")
        else:
            as_dict = gp_prior.to_dict() if isinstance(gp_prior, gp.GPPrior) else gp_prior
            params = FusionParameters.from_dict(as_dict, self.levels)
        if self.config.noise == "learned":
            missing = [name for name in self.levels if name not in params.heads]
            if missing:
                raise ValueError(f"noise 'learned' needs trained noise heads, and this model has none for "
                                 f"level(s) {', '.join(missing)} (train with noise = 'learned', or use noise "
                                 "'fixed' or 'robust')")
        return params.to(self.device)

    @property
    def gp_prior(self) -> gp.GPPrior | None:
        """The latent level's GP prior (None for prior ``none``)."""
        return None if self.parameters is None else self.parameters.priors[self.levels[0]]

    # -- network stages -------------------------------------------------------------------------

    def _autocast(self):
        dtype = torch.float16 if self.device.type == "cuda" else torch.bfloat16
        return torch.autocast(self.device.type, dtype=dtype, enabled=self.autocast)

    def _encode(self, left: np.ndarray, right: np.ndarray):
        """Encode uint8 pairs [B, H, W, 3]: latents [B, ...], skips, and the padding used."""
        left = _images_to_tensor(left, self.device, self.dtype)
        right = _images_to_tensor(right, self.device, self.dtype)
        left, pad = pad_to_multiple(left, self.model.size_multiple)
        right, _ = pad_to_multiple(right, self.model.size_multiple)
        with self._autocast():
            latent, skips = self.model.encode(left, right)
        return latent.to(self.dtype), skips, pad

    def _decode(self, latent: torch.Tensor, skips, pad) -> np.ndarray:
        with self._autocast():
            disparity = self.model.decode(latent, skips)
        return crop_padding(disparity.to(self.dtype), pad).cpu().numpy()

    @property
    def dtype(self) -> torch.dtype:
        """The network's floating dtype; latents and the GP use it too (float32 under autocast)."""
        dtype = next(self.model.parameters()).dtype
        return dtype if dtype in (torch.float32, torch.float64) else torch.float32

    @staticmethod
    def _pairs(seq: Sequence, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(seq.left[start:stop]), np.asarray(seq.right[start:stop])

    @property
    def _numpy_dtype(self) -> type:
        return np.float64 if self.dtype == torch.float64 else np.float32

    def _batches(self, n: int) -> Iterator[tuple[int, int]]:
        for start in range(0, n, self.batch_size):
            yield start, min(start + self.batch_size, n)

    def _check(self, seq: Sequence) -> None:
        if len(seq) == 0:
            raise ValueError(f"sequence {seq.name!r} has no frames")
        if self.kind.fuses:
            self.kind.check(seq)
            if self.config.compensate == "rotation" and seq.gyro is None and seq.poses is None:
                raise ValueError(f"compensate 'rotation' needs a gyroscope stream or poses, and sequence "
                                 f"{seq.name!r} has neither (use compensate 'none')")

    # -- public API -----------------------------------------------------------------------------

    @property
    def is_causal(self) -> bool:
        """True when frame t's output depends only on frames <= t (mode filter, or no prior)."""
        return not self.kind.fuses or self.mode == "filter"

    @torch.no_grad()
    def run(self, seq: Sequence, progress: bool = False) -> FusionResult:
        """Disparity [N, H, W] px for every frame of ``seq``, fused under the estimator's prior/mode."""
        self._check(seq)
        if self.is_causal:
            return self._run_streaming(seq, progress)
        encoded = self.encode(seq, progress)
        try:
            return self.decode_encoded(seq, encoded, progress)
        finally:
            encoded.close()

    @torch.no_grad()
    def iter_frames(self, seq: Sequence, clock: StageTimer | None = None) -> Iterator[StreamedFrame]:
        """Causal modes only: yield each frame's result, in frame order, as its batch is decoded.

        One pass: encode a batch of frames, fuse each causally, decode; memory independent of N. With
        W = ``workers`` > 1 the workers encode the next batches and decode the last ones while this
        thread fuses (fusion is sequential): a batch is yielded once W - 1 more batches are fused, so
        (2W - 1) x batch_size frames are read before the first result.
        """
        if not self.is_causal:
            raise ValueError(f"mode {self.mode!r} needs the whole sequence; iter_frames is for mode 'filter'")
        self._check(seq)
        clock = clock or _timer(self.device)
        fuse = None
        if self.kind.fuses:
            inputs = self.kind.inputs(seq)
            rotations = frame_rotations(seq) if self.config.compensate == "rotation" else None
            fuse = _CausalFusion(self, seq.calib.K)
        batches = iter(self._batches(len(seq)))
        with _eval_mode(self.model), NetworkWorkers(self.workers) as workers:
            encoding: deque = deque()  # ((start, stop), future of (latent, skips, pad))
            decoding: deque[_Decoding] = deque()

            def encode_next() -> None:
                batch = next(batches, None)
                if batch is not None:
                    encoding.append((batch, workers.submit(self._timed, clock, "encoder", self._encode_frames,
                                                           seq, *batch)))

            for _ in range(workers.workers):
                encode_next()
            while encoding:
                (start, stop), job = encoding.popleft()
                latent, skips, pad = job.result()
                fused_latent, fused_skips = latent, (dict(skips) if len(self.levels) > 1 else skips)
                variance, noise_var = [0.0] * (stop - start), [0.0] * (stop - start)
                if fuse is not None:
                    with clock.stage("fusion"), workers.threads():
                        fused_latent = torch.empty_like(latent)
                        for name in self.levels[1:]:
                            fused_skips[name] = torch.empty_like(skips[name])
                        for j in range(stop - start):
                            i = start + j
                            frame = {name: (latent if k == 0 else skips[name])[j]
                                     for k, name in enumerate(self.levels)}
                            rotation = rotations[i - 1] if rotations is not None and i > 0 else None
                            out = fuse.update(frame, inputs, i, rotation)
                            for k, name in enumerate(self.levels):
                                (fused_latent if k == 0 else fused_skips[name])[j] = out[name]
                            variance[j], noise_var[j] = fuse.variance, fuse.noise_var
                decoding.append(_Decoding(start, latent, fused_latent, variance, noise_var,
                                          workers.submit(self._timed, clock, "decoder", self._decode, fused_latent,
                                                         fused_skips, pad)))
                if len(decoding) >= workers.workers:  # the oldest batch's frames, before more work is queued
                    yield from self._streamed(decoding.popleft())
                encode_next()
            while decoding:
                yield from self._streamed(decoding.popleft())

    @staticmethod
    def _timed(clock: StageTimer, stage: str, job, *args):
        with clock.stage(stage):
            return job(*args)

    def _streamed(self, batch: _Decoding) -> Iterator[StreamedFrame]:
        disparity = batch.disparity.result()
        keep = self.keep_latents
        for j in range(len(disparity)):
            yield StreamedFrame(batch.start + j, disparity[j], batch.variance[j],
                                batch.latent[j].reshape(-1).cpu().numpy() if keep else None,
                                batch.fused_latent[j].reshape(-1).cpu().numpy() if keep else None,
                                batch.noise_var[j])

    def _encode_frames(self, seq: Sequence, start: int, stop: int):
        """Frames start..stop-1 of ``seq``, read and encoded (:meth:`_encode`)."""
        return self._encode(*self._pairs(seq, start, stop))

    def _run_streaming(self, seq: Sequence, progress: bool) -> FusionResult:
        n = len(seq)
        clock = _timer(self.device)
        disparity = np.empty((n, *seq.size), dtype=self._numpy_dtype)
        variance = np.zeros(n, dtype=self._numpy_dtype)
        noise_var = np.zeros(n, dtype=self._numpy_dtype)
        raw, fused = [], []
        for frame in tqdm(self.iter_frames(seq, clock), total=n, desc=f"{self.prior}/{self.mode}", unit="frame",
                          disable=not progress, leave=False):
            disparity[frame.index], variance[frame.index] = frame.disparity, frame.variance
            noise_var[frame.index] = frame.noise_var
            raw.append(frame.latent)
            fused.append(frame.fused_latent)
        keep = self.keep_latents
        return FusionResult(disparity, variance, clock.seconds, self.prior, self.mode, noise_var, self.config,
                            latents=np.stack(raw) if keep else None,
                            fused_latents=np.stack(fused) if keep else None)

    @torch.no_grad()
    def encode(self, seq: Sequence, progress: bool = False) -> EncodedSequence:
        """Run the encoder once over every frame; keep latents [N, D] and skips for any prior.

        The result can be decoded under several priors, modes and fusion configurations
        (:meth:`decode_encoded`), which is how evaluation compares them without re-running the
        encoder. Close it when done.
        """
        n = len(seq)
        clock = _timer(self.device)
        encoded = None
        batches = list(self._batches(n))
        jobs = ((self._timed, clock, "encoder", self._encode_frames, seq, start, stop) for start, stop in batches)
        with _eval_mode(self.model), NetworkWorkers(self.workers) as workers:
            for (start, stop), (latent, skips, pad) in tqdm(zip(batches, workers.ordered(jobs), strict=True),
                                                            total=len(batches), desc="encode", unit="batch",
                                                            disable=not progress, leave=False):
                if encoded is None:
                    store = _FrameStore(n, latent[0].numel(), self.dtype, self.spill_dir)
                    encoded = EncodedSequence(store, tuple(latent.shape[1:]), pad, 0.0)
                encoded.store.latents[start:stop] = latent.reshape(stop - start, -1).cpu()
                for j, frame_skips in enumerate(_split_skips(skips, stop - start)):
                    encoded.store.put_skips(start + j, frame_skips if self.spill_dir is None
                                            else _to_device(frame_skips, torch.device("cpu")))
        encoded.encoder_seconds = clock.seconds["encoder"]
        return encoded

    @torch.no_grad()
    def decode_encoded(self, seq: Sequence, encoded: EncodedSequence, progress: bool = False) -> FusionResult:
        """Fuse the stored levels under this estimator's prior, mode and configuration; decode every frame."""
        self._check(seq)
        n = len(seq)
        clock = _timer(self.device)
        clock.seconds["encoder"] = encoded.encoder_seconds
        y = encoded.store.latents
        posteriors: dict[str, LevelPosterior] = {}
        if self.kind.fuses:
            with clock.stage("fusion"):
                posteriors = self._fuse_offline(seq, encoded)
        fused_latent = posteriors[self.levels[0]].mean.reshape(n, -1) if posteriors else y
        disparity = np.empty((n, *seq.size), dtype=self._numpy_dtype)

        def decode(start: int, stop: int) -> np.ndarray:
            latent = fused_latent[start:stop].to(self.device).view(stop - start, *encoded.latent_shape)
            skips = _to_device(_stack_skips([encoded.store.get_skips(i) for i in range(start, stop)]), self.device)
            if len(self.levels) > 1:
                skips = {**skips, **{name: posteriors[name].mean[start:stop].to(self.device)
                                     for name in self.levels[1:]}}
            return self._decode(latent, skips, encoded.pad)

        batches = list(self._batches(n))
        jobs = ((self._timed, clock, "decoder", decode, start, stop) for start, stop in batches)
        with _eval_mode(self.model), NetworkWorkers(self.workers) as workers:
            for (start, stop), decoded in tqdm(zip(batches, workers.ordered(jobs), strict=True), total=len(batches),
                                               desc=f"{self.prior}/{self.mode}", unit="batch",
                                               disable=not progress, leave=False):
                disparity[start:stop] = decoded
        return self._result(disparity, posteriors, clock, y, fused_latent, n)

    def _result(self, disparity, posteriors, clock, y, fused_latent, n) -> FusionResult:
        def numpy(t: torch.Tensor) -> np.ndarray:
            return t.detach().cpu().numpy().astype(self._numpy_dtype)

        zeros = np.zeros(n, dtype=self._numpy_dtype)
        latent = posteriors.get(self.levels[0]) if posteriors else None
        keep = self.keep_latents
        return FusionResult(disparity, numpy(latent.variance) if latent else zeros, clock.seconds, self.prior,
                            self.mode, numpy(latent.noise_var) if latent else zeros, self.config,
                            level_variance={k: numpy(p.variance) for k, p in posteriors.items()},
                            level_noise_var={k: numpy(p.noise_var) for k, p in posteriors.items()},
                            level_trust={k: numpy(p.trust) for k, p in posteriors.items() if p.trust is not None},
                            latents=y.numpy().copy() if keep else None,
                            fused_latents=fused_latent.cpu().numpy().copy() if keep else None)

    def _level_observations(self, encoded: EncodedSequence) -> dict[str, torch.Tensor]:
        n = encoded.store.n
        out = {self.levels[0]: encoded.store.latents.view(n, *encoded.latent_shape)}
        if len(self.levels) > 1:
            per_frame = [encoded.store.get_skips(i) for i in range(n)]
            for name in self.levels[1:]:
                out[name] = torch.cat([frame[name].cpu() for frame in per_frame])
        return out

    def _fuse_offline(self, seq: Sequence, encoded: EncodedSequence) -> dict[str, LevelPosterior]:
        levels = self._level_observations(encoded)
        # the offline engine runs on the CPU; a copy there, so that the estimator's (and a caller's)
        # parameters stay on their device
        params = self.parameters if self.device.type == "cpu" else copy.deepcopy(self.parameters).cpu()
        priors = {name: params.priors[name] for name in self.levels}
        heads = {name: params.heads[name] for name in self.levels if name in params.heads}
        inputs = torch.as_tensor(self.kind.inputs(seq), dtype=torch.float64)
        if not self.kind.markovian or self.mode == "dense":
            distance = inputs if not self.kind.markovian else gp.pairwise_distance(inputs)
            markov_inputs = inputs if self.kind.markovian else None
            return {name: fuse_dense(y, distance, priors[name], noise=self.config.noise, head=heads.get(name),
                                     inputs=markov_inputs, causal=self.mode == "filter")
                    for name, y in levels.items()}
        warps = self._warps(seq, levels) if self.config.compensate == "rotation" else None
        return fuse_offline(levels, inputs, priors, self.mode, lag=self.lag, noise=self.config.noise,
                            heads=heads, warps=warps, allocate=encoded.store.allocate)

    def _warps(self, seq: Sequence, levels: Mapping[str, torch.Tensor]) -> dict[str, LevelWarps]:
        rotations = frame_rotations(seq)
        return {name: level_warps(rotations, seq.calib.K, self.available_levels[name], *y.shape[-2:], y.device,
                                  y.dtype) for name, y in levels.items()}


@dataclass
class StreamedFrame:
    """One frame from :meth:`SequenceEstimator.iter_frames`."""

    index: int
    disparity: np.ndarray  # [H, W] px
    variance: float  # the latent level's posterior variance (0 without a prior)
    latent: np.ndarray | None  # [D] encoder output, when keep_latents
    fused_latent: np.ndarray | None  # [D] what the decoder read, when keep_latents
    noise_var: float = 0.0  # the latent level's noise variance used for this frame


class _Decoding(NamedTuple):
    """A batch of the causal path between fusion and its decoded disparity."""

    start: int  # its first frame
    latent: torch.Tensor  # the encoder's codes [B, ...]
    fused_latent: torch.Tensor  # what the decoder reads [B, ...]
    variance: list[float]  # per frame, the latent level's posterior variance
    noise_var: list[float]  # per frame, its noise variance
    disparity: Future  # of [B, H, W] px


@dataclass
class EncodedSequence:
    """Encoder outputs of a whole sequence: latents [N, D] and skips (RAM or disk), and the padding."""

    store: _FrameStore
    latent_shape: tuple[int, ...]
    pad: object
    encoder_seconds: float

    def close(self) -> None:
        self.store.close()


class _CausalFusion:
    """Frame-by-frame causal fusion of every fused level (the engine's causal stepper per level).

    With no compensation and fixed noise each level takes :class:`mipstereo.gp.StreamingFilter` (the
    shared-gain path); otherwise :class:`mipstereo.fusion.engine.CausalStepper` with the frame's
    warp. ``pose-full`` (not Markovian) solves the causal dense system over all frames so far.
    """

    def __init__(self, estimator: SequenceEstimator, K: np.ndarray):
        self.kind, self.config, self.levels = estimator.kind, estimator.config, estimator.levels
        self.strides = estimator.available_levels
        self.K = K
        params = estimator.parameters
        self.priors = {name: params.priors[name] for name in self.levels}
        self.heads = {name: params.heads[name] for name in self.levels if name in params.heads}
        self.shared = self.config.compensate == "none" and self.config.noise == "fixed"
        self.variance = 0.0
        self.noise_var = 0.0
        self.reset()

    def reset(self) -> None:
        if not self.kind.markovian:
            self._history: dict[str, list[torch.Tensor]] = {name: [] for name in self.levels}
        elif self.shared:
            self._filters = {name: gp.StreamingFilter(self.priors[name].kernel, self.priors[name].noise_var)
                             for name in self.levels}
        else:
            self._steppers = {name: CausalStepper(self.priors[name], self.config.noise, self.heads.get(name))
                              for name in self.levels}
        self._last_input = None

    def update(self, frame: dict[str, torch.Tensor], inputs, index: int, rotation: np.ndarray | None
               ) -> dict[str, torch.Tensor]:
        """Fuse one frame: level name -> observation (one frame, no batch dim) -> fused value.

        ``inputs``: the sequence's kernel inputs (indexed by ``index``) or this frame's input alone
        (``index`` < 0); ``rotation``: R_prevᵀ R_t for compensation (None on the first frame).
        """
        x = inputs if index < 0 else inputs[index]
        if not self.kind.markovian:
            return self._dense_step(frame, inputs, index)
        out = {}
        gap = None if self._last_input is None else np.asarray(x, dtype=np.float64) - self._last_input
        for k, name in enumerate(self.levels):
            y = frame[name]
            if self.shared:
                out[name] = self._filters[name].update(y, torch.as_tensor(x, dtype=torch.float64))
                variance, noise = self._filters[name].variance, float(self.priors[name].noise_var)
            else:
                stepper = self._steppers[name]
                A, Q = gap_transition(self.priors[name], gap, y.device, torch.float64)
                warp_t = None
                if rotation is not None and self.config.compensate == "rotation" and not np.array_equal(
                        rotation, np.eye(3)):
                    K_s = level_intrinsics(self.K, self.strides[name])
                    warp_t = rotation_grid(rotation, K_s, *y.shape[-2:], y.device, y.dtype)
                m, _, _, _ = stepper.step(y, A, Q, warp_t)
                out[name] = m[0].reshape(y.shape)
                variance, noise = stepper.variance, stepper.noise_var
            if k == 0:
                self.variance, self.noise_var = float(variance), float(noise)
        self._last_input = np.asarray(x, dtype=np.float64)
        return out

    def _dense_step(self, frame, distance, index: int) -> dict[str, torch.Tensor]:
        # Not Markovian: E[z_i | y_1..i] needs all past codes (O(i) memory, O(i³) time), as dense.
        out = {}
        for k, name in enumerate(self.levels):
            self._history[name].append(frame[name])
            y = torch.stack(self._history[name])
            d = torch.as_tensor(distance[: index + 1, : index + 1], dtype=y.dtype)
            post = fuse_dense(y, d, self.priors[name], noise=self.config.noise, head=self.heads.get(name))
            out[name] = post.mean[-1]
            if k == 0:
                self.variance, self.noise_var = float(post.variance[-1]), float(post.noise_var[-1])
        return out


class StreamingEstimator:
    """Live-camera fusion: push one stereo pair at a time, get its disparity back at once.

    Causal (``filter``), so each output depends only on frames pushed so far, and memory does not grow
    with the number of frames. Priors: those whose :attr:`PriorKind.streaming` is true (``none``,
    ``time``, ``gyro``, ``time*gyro``); any levels, compensation and noise model.

    ``push`` waits for the frame's disparity. ``push_async`` returns at once with a future of the
    frame's :class:`StreamedFrame` (disparity, posterior and noise variance): with ``workers`` = 2 on a
    multi-core CPU, frame t + 1 is encoded while frame t is decoded, so the estimator takes more
    frames per second, each a little later (on a 2-core CPU half the frames dropped at 36 Hz, ~20 ms
    more latency: ``benchmarks/network_workers.py``); the same outputs to float32 rounding.
    Close the estimator (or use it as a context manager) to stop its threads.

    Example::

        est = StreamingEstimator(mipstereo.models.load(mipstereo.models.DEFAULT_MODEL), prior="gyro")
        for left, right, t, (t_gyro, omega) in camera:   # uint8 [H, W, 3], s, gyro samples since last
            disparity = est.push(left, right, t, (t_gyro, omega))   # [H, W] px

        with StreamingEstimator(model, prior="gyro", workers=2) as est:   # in a camera callback:
            if est.in_flight <= 2:   # else drop the frame: the camera is faster than the estimator
                est.push_async(left, right, t, (t_gyro, omega)).add_done_callback(
                    lambda done: publish(done.result().disparity))   # in frame order, on a network thread
    """

    def __init__(self, model: torch.nn.Module, prior: str = "gyro", gp_prior: gp.GPPrior | dict | None = None,
                 device: torch.device | str | None = None, *, levels: str | tuple = "latent",
                 compensate: str = "none", noise: str = "fixed", K: np.ndarray | None = None, workers: int = 1):
        kind = get_prior(prior)
        if not kind.streaming:
            streaming = ", ".join(name for name in PRIORS if get_prior(name).streaming)
            raise ValueError(f"streaming supports priors {streaming}; got {prior!r}")
        if compensate != "none" and K is None:
            raise ValueError("compensate 'rotation' needs the camera intrinsics K [3, 3] (StreamingEstimator(K=...))")
        self._estimator = SequenceEstimator(model, kind, "filter", gp_prior, batch_size=1, device=device,
                                            levels=levels, compensate=compensate, noise=noise, workers=workers)
        self.kind = kind
        self.prior = kind.name
        self._K = None if K is None else np.asarray(K, dtype=np.float64)
        self._workers: NetworkWorkers | None = None  # made by the first push_async
        self._fusion_thread: ThreadPoolExecutor | None = None
        self._delivery = _OrderedDelivery()
        self.reset()

    @property
    def variance(self) -> float:
        """The latent level's posterior variance after the last frame fused."""
        return 0.0 if self._fusion is None else self._fusion.variance

    @property
    def noise_var(self) -> float:
        """The latent level's noise variance used for the last frame fused (inflated on a distrusted frame)."""
        return 0.0 if self._fusion is None else self._fusion.noise_var

    def reset(self) -> None:
        """Forget all frames pushed so far (e.g. after a cut in the video); waits for frames in flight."""
        self.wait()
        self._fusion = _CausalFusion(self._estimator, self._K) if self.kind.fuses else None
        self._frames = 0  # pushed since the last reset
        self._delivery = _OrderedDelivery()
        self._t0: float | None = None
        self._t_prev: float | None = None
        self._s = 0.0  # cumulative rotation distance (eq. gyrokernel) up to the previous frame
        self._gyro = GyroBuffer()

    @torch.no_grad()
    def push(self, left: np.ndarray, right: np.ndarray, timestamp: float,
             gyro_since_last: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Disparity [H, W] px for one rectified pair (uint8 [H, W, 3]) taken at ``timestamp`` s.

        ``gyro_since_last`` = (t [M] s, omega [M, 3] rad/s, left-camera frame): the gyro samples
        received since the previous push (for the first push: at least one sample at or before it).
        """
        self.wait()  # frames pushed with push_async are fused first
        x, rotation = self._advance(timestamp, gyro_since_last)
        est = self._estimator
        with _eval_mode(est.model):
            latent, skips, pad = est._encode(np.asarray(left)[None], np.asarray(right)[None])
            latent, skips = self._fuse(latent, skips, x, rotation)
            return est._decode(latent, skips, pad)[0]

    def push_async(self, left: np.ndarray, right: np.ndarray, timestamp: float,
                   gyro_since_last: tuple[np.ndarray, np.ndarray] | None = None) -> Future[StreamedFrame]:
        """As :meth:`push`, without waiting: a future of the frame's :class:`StreamedFrame` (``index``:
        frames pushed before it since the last reset; ``disparity`` [H, W] px; ``variance``,
        ``noise_var``: the latent level's, as :attr:`variance` after :meth:`push`). Push from one thread.

        The images are copied, so a camera may reuse its buffers. The network runs on the estimator's
        ``workers`` (with one, the encoder runs before this returns), the fusion in frame order on a
        thread of its own; the model is put in eval mode. The futures complete in frame order, their
        callbacks on a network thread (keep them short). A bad timestamp or a missing gyro raises here,
        at once; a failure in the network or the fusion is raised by that frame's ``result()``.
        """
        left, right = np.array(left)[None], np.array(right)[None]  # copies; a bad array fails before any state changes
        x, rotation = self._advance(timestamp, gyro_since_last)
        est = self._estimator
        if self._workers is None:
            self._workers = NetworkWorkers(est.workers)
            # one thread, so frames are fused in the order pushed; with a worker's torch threads
            self._fusion_thread = ThreadPoolExecutor(1, thread_name_prefix="fusion", initializer=set_thread_count,
                                                     initargs=(self._workers.threads_per_worker,))
        est.model.eval()
        delivery = self._delivery.ticket()
        try:
            encoded = self._workers.submit(est._encode, left, right)
            self._fusion_thread.submit(self._fuse_and_decode, self._frames - 1, encoded, x, rotation, delivery)
        except BaseException as error:  # the ticket is filled, so the later frames are not held up
            self._delivery.put(delivery, error=error)
            raise
        return delivery.future

    @property
    def in_flight(self) -> int:
        """Frames given to :meth:`push_async` whose disparity is not back yet. A camera faster than the
        estimator makes it grow: a live system drops frames while it is above a bound of its choosing."""
        return self._delivery.pending

    def wait(self, timeout: float | None = None) -> bool:
        """Wait (at most ``timeout`` s) until every frame given to :meth:`push_async` is estimated (a
        failure is left to its future); True if they all are."""
        last = self._delivery.last
        return last is None or not wait([last], timeout).not_done  # the futures complete in order

    def close(self) -> None:
        """Finish the frames in flight and stop the threads (a later ``push_async`` starts them again)."""
        self.wait()
        if self._fusion_thread is not None:
            self._fusion_thread.shutdown(wait=True)
            self._workers.close()  # also gives new threads the caller's torch thread count again
        self._workers = self._fusion_thread = None

    def __enter__(self) -> StreamingEstimator:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _advance(self, timestamp: float, gyro_since_last) -> tuple[np.ndarray | float | None, np.ndarray | None]:
        """Check the frame's time, take its gyro samples: its kernel input (None for prior none) and
        R_prevᵀ R_t (None on the first frame or without a gyro)."""
        est = self._estimator
        t = float(timestamp)
        if self._t_prev is not None and t < self._t_prev:
            raise ValueError(f"timestamp {t} s is before the previous frame's {self._t_prev} s")
        uses_gyro = "gyro" in self.kind.needs or est.config.compensate == "rotation"
        if uses_gyro and gyro_since_last is not None:
            self._gyro.add(*gyro_since_last)
        rotation = None
        if self._t0 is None:
            if uses_gyro and self._gyro.empty:
                raise ValueError(f"prior {self.prior!r} needs gyro samples at or before the first frame; pass "
                                 "gyro_since_last=(t [M] s, omega [M, 3] rad/s)")
            self._t0 = t
        elif uses_gyro:
            step, rotation = self._gyro.step(self._t_prev, t)
            self._s += step
        self._t_prev = t
        self._frames += 1
        return (self.kind.stream_input(t - self._t0, self._s) if self.kind.fuses else None), rotation

    def _fuse(self, latent: torch.Tensor, skips: dict, x, rotation) -> tuple[torch.Tensor, dict]:
        """One frame's levels [1, ...] -> their filtered means (unchanged without a prior)."""
        if self._fusion is None:
            return latent, skips
        est = self._estimator
        frame = {name: (latent if k == 0 else skips[name])[0] for k, name in enumerate(est.levels)}
        out = self._fusion.update(frame, x, -1, rotation)
        if len(est.levels) > 1:
            skips = {**skips, **{name: out[name][None] for name in est.levels[1:]}}
        return out[est.levels[0]][None], skips

    @torch.no_grad()
    def _fuse_and_decode(self, index: int, encoded: Future, x, rotation, delivery: _Ticket) -> None:
        """On the fusion thread: wait for frame ``index``'s codes, fuse them, hand the decode to a
        worker; its result is delivered once every earlier ticket's is."""
        try:
            latent, skips, pad = encoded.result()
            latent, skips = self._fuse(latent, skips, x, rotation)
            fusion = self._fusion
            variance, noise_var = (0.0, 0.0) if fusion is None else (fusion.variance, fusion.noise_var)
            decoded = self._workers.submit(self._estimator._decode, latent, skips, pad)
        except BaseException as error:  # delivered to the frame's future
            self._delivery.put(delivery, error=error)
            return

        def deliver(done: Future) -> None:
            if done.cancelled():
                self._delivery.put(delivery, error=CancelledError())
            elif done.exception() is not None:
                self._delivery.put(delivery, error=done.exception())
            else:
                frame = StreamedFrame(index, done.result()[0], variance, None, None, noise_var)
                self._delivery.put(delivery, value=frame)

        decoded.add_done_callback(deliver)


class _Ticket(NamedTuple):
    number: int  # its place in the delivery order
    future: Future


class _OrderedDelivery:
    """Completes futures in the order their tickets were drawn, whatever order their results arrive in."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._drawn = 0
        self._next = 0
        self._ready: dict[int, tuple[Future, object, BaseException | None]] = {}
        self._delivering = False  # one thread at a time completes futures, so callbacks run in order
        self.last: Future | None = None  # the latest ticket's: the last to complete

    def ticket(self) -> _Ticket:
        """The next place in the order, with its future (running: a caller's cancel() returns False)."""
        future: Future = Future()
        future.set_running_or_notify_cancel()
        with self._lock:
            self._drawn += 1
            self.last = future
            return _Ticket(self._drawn - 1, future)

    @property
    def pending(self) -> int:
        """Tickets drawn whose future is not completed yet."""
        with self._lock:
            return self._drawn - self._next

    def put(self, ticket: _Ticket, value: object = None, error: BaseException | None = None) -> None:
        """Fill ``ticket``; complete, in this thread, every future that is now due (unless another thread
        is completing them: it takes this one too)."""
        with self._lock:
            self._ready[ticket.number] = (ticket.future, value, error)
            if self._delivering:
                return
            self._delivering = True
        raised = None
        while True:
            with self._lock:
                item = self._ready.pop(self._next, None)
                if item is None:
                    self._delivering = False
                    break
                self._next += 1
            future, value, error = item
            try:  # outside the lock: the callbacks may take a while
                if error is not None:
                    future.set_exception(error)
                else:
                    future.set_result(value)
            except BaseException as callback_error:  # a callback's SystemExit: the later frames still come
                raised = raised or callback_error
        if raised is not None:
            raise raised
