"""SequenceEstimator: encode each frame once, fuse the chosen levels with the engine, decode.

:class:`SequenceEstimator` runs a whole sequence (offline modes, or the causal ``filter`` in one
pass); :class:`~mipstereo.fusion.streaming.StreamingEstimator` takes one stereo pair at a time from a
live camera. Both call the one fusion engine (:mod:`mipstereo.fusion.engine`); priors are
:class:`~mipstereo.fusion.priors.PriorKind` objects.

Modes: ``smoother`` (offline, exact posterior given the whole sequence, O(N)), ``filter`` (causal:
frame t's output depends only on frames <= t; with one network worker a batch's outputs are produced
before the next batch is read, with W workers at batch B after (2W - 1) B frames are read; memory
independent of N),
``fixed-lag`` (frame t sees frames <= t + lag), ``dense`` (the O(N³) reference). ``pose-full`` is
not Markovian, so it always takes the dense path (causal dense in ``filter`` mode).
"""

from __future__ import annotations

import copy
from collections import deque
from collections.abc import Iterator, Mapping
from concurrent.futures import Future
from typing import NamedTuple

import numpy as np
import torch
from tqdm.auto import tqdm

from mipstereo import gp
from mipstereo.data.sequence import Sequence
from mipstereo.fusion.compensation import FrameMotion, LevelWarps, level_depth, level_motion_warps, level_warps
from mipstereo.fusion.config import Compensation, FusionConfig, Mode, Noise, WarmStart
from mipstereo.fusion.engine import CausalFusion, LevelPosterior, Path, fuse_dense, fuse_offline, level_path
from mipstereo.fusion.parameters import FusionParameters
from mipstereo.fusion.priors import PriorKind, frame_rotations, get_prior
from mipstereo.fusion.results import FusionResult, StreamedFrame
from mipstereo.fusion.stages import (
    EncodedSequence,
    FrameStore,
    eval_mode,
    images_to_tensor,
    network_levels,
    skips_to_device,
    split_skips,
    stack_skips,
)
from mipstereo.fusion.warm_start import WarmStarter, checked_warm_start, sequence_motion
from mipstereo.fusion.workers import NetworkWorkers, checked_workers
from mipstereo.models.protocol import crop_padding, disparity_levels_of, pad_to_multiple
from mipstereo.models.weights import trained_priors
from mipstereo.timing import StageTimer

__all__ = ["SequenceEstimator"]


def _timer(device: torch.device) -> StageTimer:
    timer = StageTimer(device)
    timer.seconds.update(encoder=0.0, fusion=0.0, decoder=0.0)
    return timer


class SequenceEstimator:
    """Temporally consistent disparity for a stereo sequence from a fusable network and a GP prior.

    Args:
        model: a network implementing the fusable protocol (``encode``/``decode``, ``size_multiple``,
            optionally ``fusion_levels``). Run in eval mode; its own mode is restored after each call.
        prior: one of :data:`PRIORS` (or a :class:`PriorKind`).
        mode: a :class:`Mode` or its spelling ("smoother", "filter", "fixed-lag", "dense").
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
        levels, compensate, noise: the fusion configuration (:class:`FusionConfig`); each left out
            takes :data:`DEFAULT_FUSION`'s (:meth:`FusionConfig.with_defaults`); ``fusion`` gives it
            as one object instead.
        workers: threads that run the network on several batches at once, sharing the torch threads
            (:class:`mipstereo.fusion.workers.NetworkWorkers`; :func:`~mipstereo.fusion.workers.default_workers`
            gives 2 on a multi-core CPU): the same outputs to float32 rounding, more frames/s. The
            causal path then reads (2W - 1) x batch_size frames before its first result.
        iters: iterations of an iterative decoder (a network that declares ``warm_start_stride``,
            RAFT-Stereo); None: the network's own.
        warm_start: in the causal path, start each frame's iterations from the previous frame's result
            moved by the camera (a :class:`WarmStart` or its spelling, True: ``WARM_START_ON``;
            :mod:`mipstereo.fusion.warm_start`); None: ``WARM_START_DEFAULT`` for networks that declare
            ``warm_start_stride`` (off otherwise, and off outside the causal path); a warm start for a
            network that cannot, or outside the causal path, is a ValueError.
    """

    def __init__(self, model: torch.nn.Module, prior: str | PriorKind = "gyro", mode: Mode | str = Mode.SMOOTHER,
                 gp_prior: gp.GPPrior | dict | FusionParameters | None = None, lag: int | None = None,
                 batch_size: int = 4, device: torch.device | str | None = None, autocast: bool = False,
                 spill_dir: str | None = None, keep_latents: bool = False, *, levels: str | tuple | None = None,
                 compensate: Compensation | str | None = None, noise: Noise | str | None = None,
                 fusion: FusionConfig | None = None, workers: int = 1, iters: int | None = None,
                 warm_start: WarmStart | str | bool | None = None):
        self.kind = get_prior(prior)
        mode = Mode.parse(mode, "mode")
        if mode is Mode.FIXED_LAG and (lag is None or int(lag) < 0):
            raise ValueError(f"mode 'fixed-lag' needs lag >= 0 frames, got {lag!r}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.workers = checked_workers(workers)
        loose = {k: v for k, v in (("levels", levels), ("compensate", compensate), ("noise", noise)) if v is not None}
        if fusion is not None and loose:
            raise ValueError(f"give the fusion as fusion=FusionConfig(...) or as {', '.join(loose)}=, not both")
        self.config = fusion if fusion is not None else FusionConfig.with_defaults(
            levels, compensate, noise, markovian=self.kind.markovian)
        if self.kind.fuses and not self.kind.markovian and (self.config.compensate.warps
                                                             or self.config.adaptive_noise):
            raise ValueError(f"prior {self.kind.name!r} is not Markovian (dense only): it takes compensate 'none' "
                             "and noise 'fixed' or 'learned'")
        if not self.config.noise.dense and mode is Mode.DENSE:
            raise ValueError(f"mode 'dense' has no per-pixel trust (noise {self.config.noise.value!r}); use mode "
                             "smoother, fixed-lag or filter")
        self.model = model
        self.prior, self.mode, self.lag = self.kind.name, mode, (None if lag is None else int(lag))
        self.available_levels = network_levels(model)
        self.levels = self.config.level_names(list(self.available_levels)) if self.kind.fuses else ()
        if self.config.compensate.warps:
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
        self.warm_start, self.iters = checked_warm_start(model, warm_start, iters)
        if warm_start is not None and self.warm_start is not WarmStart.OFF and not self.is_causal:
            raise ValueError(f"a warm start runs in the causal path (mode 'filter' or prior 'none'), not mode "
                             f"{self.mode!r}")
        if not self.is_causal:
            self.warm_start = WarmStart.OFF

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
        noise = self.config.noise
        if noise.needs_heads:
            missing = [name for name in self.levels if getattr(params.heads[name] if name in params.heads else None,
                                                               "noise", None) is not noise]
            if missing:
                raise ValueError(f"noise {noise.value!r} needs trained noise heads of its kind, and this model has "
                                 f"none for level(s) {', '.join(missing)} (train with noise = {noise.value!r}, or use "
                                 "noise 'fixed' or 'robust')")
        return params.to(self.device)

    @property
    def gp_prior(self) -> gp.GPPrior | None:
        """The latent level's GP prior (None for prior ``none``)."""
        return None if self.parameters is None else self.parameters.priors[self.levels[0]]

    # -- network stages -------------------------------------------------------------------------

    def _autocast(self):
        dtype = torch.float16 if self.device.type == "cuda" else torch.bfloat16
        return torch.autocast(self.device.type, dtype=dtype, enabled=self.autocast)

    def encode_pairs(self, left: np.ndarray, right: np.ndarray) -> tuple[torch.Tensor, dict, tuple[int, int]]:
        """The network stage before fusion: uint8 pairs [B, H, W, 3] -> latents [B, ...], skips, and the
        padding used (the model's device and dtype; under ``autocast`` when asked)."""
        left = images_to_tensor(left, self.device, self.dtype)
        right = images_to_tensor(right, self.device, self.dtype)
        left, pad = pad_to_multiple(left, self.model.size_multiple)
        right, _ = pad_to_multiple(right, self.model.size_multiple)
        with self._autocast():
            latent, skips = self.model.encode(left, right)
        return latent.to(self.dtype), skips, pad

    def decode_codes(self, latent: torch.Tensor, skips, pad: tuple[int, int]) -> np.ndarray:
        """The network stage after fusion: (fused) latents [B, ...] and skips -> disparity [B, H, W] px,
        the padding of :meth:`encode_pairs` cropped."""
        with self._autocast():
            disparity = (self.model.decode(latent, skips) if self.iters is None
                         else self.model.decode(latent, skips, iters=self.iters))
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
            if self.config.compensate is Compensation.ROTATION and seq.gyro is None and seq.poses is None:
                raise ValueError(f"compensate 'rotation' needs a gyroscope stream or poses, and sequence "
                                 f"{seq.name!r} has neither (use compensate 'none')")
            if self.config.compensate is Compensation.MOTION and seq.poses is None:
                raise ValueError(f"compensate 'motion' needs camera poses, and sequence {seq.name!r} has none "
                                 "(use compensate 'rotation' with a gyro, or 'none')")

    # -- public API -----------------------------------------------------------------------------

    @property
    def is_causal(self) -> bool:
        """True when frame t's output depends only on frames <= t (mode filter, or no prior)."""
        return not self.kind.fuses or self.mode.causal

    @property
    def gives_trust(self) -> bool:
        """The results carry per-pixel trust maps (``FusionResult.level_trust``, ``StreamedFrame.trust``):
        a fused prior under a per-pixel noise model (:attr:`Noise.per_pixel`)."""
        return self.kind.fuses and self.config.noise.per_pixel

    @property
    def streams(self) -> bool:
        """True when :meth:`iter_frames` can run: the causal modes (``motion`` compensation too: each
        batch's depth comes from decoding its codes without fusion first)."""
        return self.is_causal

    @torch.no_grad()
    def run(self, seq: Sequence, progress: bool = False) -> FusionResult:
        """Disparity [N, H, W] px for every frame of ``seq``, fused under the estimator's prior/mode."""
        self._check(seq)
        if self.streams:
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
            rotations = frame_rotations(seq) if self.config.compensate is Compensation.ROTATION else None
            fuse = CausalFusion(self, seq.calib.K)
            moving = (FrameMotion(self.available_levels, disparity_levels_of(self.model), seq.calib.K,
                                  seq.calib.fx * seq.calib.baseline_m) if self.config.compensate.needs_depth else None)
        warm = (WarmStarter(self.model, self.warm_start, seq.calib.K, seq.calib.fx * seq.calib.baseline_m)
                if self.warm_start is not WarmStart.OFF else None)
        motion = sequence_motion(seq, self.config.compensate.needs_depth) if warm is not None else None
        last_decode = None
        batches = iter(self._batches(len(seq)))
        with eval_mode(self.model), NetworkWorkers(self.workers) as workers:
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
                trust: list[dict[str, torch.Tensor]] = [{} for _ in range(stop - start)]
                if fuse is not None:
                    with clock.stage("fusion"), workers.threads():
                        # compensate "motion": the batch's own disparity (its codes decoded without fusion)
                        depths = None if moving is None else self.decode_codes(latent, skips, pad)
                        fused_latent = torch.empty_like(latent)
                        for name in self.levels[1:]:
                            fused_skips[name] = torch.empty_like(skips[name])
                        for j in range(stop - start):
                            i = start + j
                            frame = {name: (latent if k == 0 else skips[name])[j]
                                     for k, name in enumerate(self.levels)}
                            rotation = rotations[i - 1] if rotations is not None and i > 0 else None
                            out = fuse.update(frame, inputs, i, rotation, None if moving is None else
                                              moving.warps(depths[j], frame, seq.poses.R[i], seq.poses.p[i]))
                            for k, name in enumerate(self.levels):
                                (fused_latent if k == 0 else fused_skips[name])[j] = out[name]
                            variance[j], noise_var[j] = fuse.variance, fuse.noise_var
                            trust[j] = fuse.trust(frame)
                decode = ((self.decode_codes, fused_latent, fused_skips, pad) if warm is None else
                          (warm.decode, self, fused_latent, fused_skips, pad,
                           [motion(i) if i > 0 else None for i in range(start, stop)], last_decode))
                last_decode = workers.submit(self._timed, clock, "decoder", *decode)
                decoding.append(_Decoding(start, latent, fused_latent, variance, noise_var, trust, last_decode))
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
                                batch.noise_var[j],
                                {name: t.cpu().numpy().astype(self._numpy_dtype) for name, t in batch.trust[j].items()})

    def _encode_frames(self, seq: Sequence, start: int, stop: int):
        """Frames start..stop-1 of ``seq``, read and encoded (:meth:`_encode`)."""
        return self.encode_pairs(*self._pairs(seq, start, stop))

    def _run_streaming(self, seq: Sequence, progress: bool) -> FusionResult:
        n = len(seq)
        clock = _timer(self.device)
        disparity = np.empty((n, *seq.size), dtype=self._numpy_dtype)
        variance = np.zeros(n, dtype=self._numpy_dtype)
        noise_var = np.zeros(n, dtype=self._numpy_dtype)
        raw, fused, trust = [], [], []
        for frame in tqdm(self.iter_frames(seq, clock), total=n, desc=f"{self.prior}/{self.mode}", unit="frame",
                          disable=not progress, leave=False):
            disparity[frame.index], variance[frame.index] = frame.disparity, frame.variance
            noise_var[frame.index] = frame.noise_var
            raw.append(frame.latent)
            fused.append(frame.fused_latent)
            trust.append(frame.trust)
        keep = self.keep_latents
        return FusionResult(disparity, variance, clock.seconds, self.prior, self.mode, noise_var, self.config,
                            level_trust={name: np.stack([t[name] for t in trust]) for name in trust[0]},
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
        with eval_mode(self.model), NetworkWorkers(self.workers) as workers:
            for (start, stop), (latent, skips, pad) in tqdm(zip(batches, workers.ordered(jobs), strict=True),
                                                            total=len(batches), desc="encode", unit="batch",
                                                            disable=not progress, leave=False):
                if encoded is None:
                    store = FrameStore(n, latent[0].numel(), self.dtype, self.spill_dir)
                    encoded = EncodedSequence(store, tuple(latent.shape[1:]), pad, 0.0)
                encoded.store.latents[start:stop] = latent.reshape(stop - start, -1).cpu()
                for j, frame_skips in enumerate(split_skips(skips, stop - start)):
                    encoded.store.put_skips(start + j, frame_skips if self.spill_dir is None
                                            else skips_to_device(frame_skips, torch.device("cpu")))
        encoded.encoder_seconds = clock.seconds["encoder"]
        return encoded

    @torch.no_grad()
    def decode_encoded(self, seq: Sequence, encoded: EncodedSequence, progress: bool = False) -> FusionResult:
        """Fuse the stored levels under this estimator's prior, mode and configuration; decode every frame."""
        self._check(seq)
        if self.warm_start is not WarmStart.OFF:
            raise ValueError(f"warm start {self.warm_start!r} decodes frame by frame in order: use run() or "
                             "iter_frames(), not encode() + decode_encoded() (which would decode every frame cold)")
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
            skips = skips_to_device(stack_skips([encoded.store.get_skips(i) for i in range(start, stop)]), self.device)
            if len(self.levels) > 1:
                skips = {**skips, **{name: posteriors[name].mean[start:stop].to(self.device)
                                     for name in self.levels[1:]}}
            return self.decode_codes(latent, skips, encoded.pad)

        batches = list(self._batches(n))
        jobs = ((self._timed, clock, "decoder", decode, start, stop) for start, stop in batches)
        with eval_mode(self.model), NetworkWorkers(self.workers) as workers:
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
        if level_path(self.mode, self.config.noise, self.config.compensate.warps, self.kind.markovian) is Path.DENSE:
            distance = inputs if not self.kind.markovian else gp.pairwise_distance(inputs)
            markov_inputs = inputs if self.kind.markovian else None
            return {name: fuse_dense(y, distance, priors[name], noise=self.config.noise, head=heads.get(name),
                                     inputs=markov_inputs, causal=self.mode.causal)
                    for name, y in levels.items()}
        warps = None
        if self.config.compensate is Compensation.ROTATION:
            warps = self._warps(seq, levels)
        elif self.config.compensate is Compensation.MOTION:
            warps = self._motion_warps(seq, encoded, levels)
        return fuse_offline(levels, inputs, priors, self.mode, lag=self.lag, noise=self.config.noise,
                            heads=heads, warps=warps, allocate=encoded.store.allocate)

    def _motion_warps(self, seq: Sequence, encoded: EncodedSequence, levels: Mapping[str, torch.Tensor]
                      ) -> dict[str, LevelWarps]:
        """compensate "motion": each frame's depth from the network's own disparity (its codes decoded
        without fusion: frame t's warp uses frames t - 1 and t only, so the filter stays causal), then
        every level's warps along the poses (:func:`~mipstereo.fusion.compensation.level_motion_warps`)."""
        disparity = self._decode_unfused(encoded)
        disparity_levels = disparity_levels_of(self.model)
        fx_baseline = seq.calib.fx * seq.calib.baseline_m
        out = {}
        for name, y in levels.items():
            stride, (h, w) = self.available_levels[name], y.shape[-2:]
            depths = np.stack([level_depth(d, fx_baseline, stride, h, w) for d in disparity])
            out[name] = level_motion_warps(depths, seq.poses.R, seq.poses.p, seq.calib.K, stride, y.device, y.dtype,
                                           disparity_axis=name in disparity_levels)
        return out

    def _decode_unfused(self, encoded: EncodedSequence) -> np.ndarray:
        """The network's own disparity [N, H, W] px of every stored frame."""
        n = encoded.store.n
        out = []
        with eval_mode(self.model):
            for start, stop in self._batches(n):
                latent = encoded.store.latents[start:stop].to(self.device).view(stop - start, *encoded.latent_shape)
                skips = skips_to_device(stack_skips([encoded.store.get_skips(i) for i in range(start, stop)]),
                                        self.device)
                out.append(self.decode_codes(latent, skips, encoded.pad))
        return np.concatenate(out)

    def _warps(self, seq: Sequence, levels: Mapping[str, torch.Tensor]) -> dict[str, LevelWarps]:
        rotations = frame_rotations(seq)
        return {name: level_warps(rotations, seq.calib.K, self.available_levels[name], *y.shape[-2:], y.device,
                                  y.dtype) for name, y in levels.items()}


class _Decoding(NamedTuple):
    """A batch of the causal path between fusion and its decoded disparity."""

    start: int  # its first frame
    latent: torch.Tensor  # the encoder's codes [B, ...]
    fused_latent: torch.Tensor  # what the decoder reads [B, ...]
    variance: list[float]  # per frame, the latent level's posterior variance
    noise_var: list[float]  # per frame, its noise variance
    trust: list[dict[str, torch.Tensor]]  # per frame, level -> its trust map [h, w] (per-pixel noise; else {})
    disparity: Future  # of [B, H, W] px
