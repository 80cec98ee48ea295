"""The sequence estimator: encode each frame once, fuse the latent codes with a GP, decode.

This is the one place where the vision side meets the GP (paper Sec. ``gp``, Fig. 1). A fusable
network (``mipstereo.models.protocol``) encodes every rectified pair into a latent code ``y_i``;
the codes of the sequence are treated as noisy observations of ``z(t) ~ GP(0, κ)`` (eq. ``gp``)
and the decoder reads the posterior mean ``E[z_i | y]`` (eq. ``gp-regression``).

Priors (what motion data drives the kernel's input):

=============  =========================================================  ==================
prior          kernel input                                               needs
=============  =========================================================  ==================
``none``       no fusion: the network per frame                           images
``time``       frame time ``t_i`` (eq. ``timekernel``)                    timestamps
``gyro``       cumulative rotation distance ``s_i`` (eq. ``gyrokernel``)  gyroscope stream
``pose``       cumulative consecutive pose distance (Markovian)           poses
``pose-full``  full cross pose distance of Hou et al. (eq. ``pose-distance``), dense only  poses
``time*gyro``  product kernel over ``(t_i, s_i)`` (Table 1)               timestamps + gyro
=============  =========================================================  ==================

Modes: ``smoother`` (offline, exact posterior given the whole sequence, Kalman filter + RTS
smoother in O(N)), ``filter`` (causal and streaming: frame t's disparity depends only on frames
<= t and is produced before frame t+1 is read; memory independent of N), ``fixed-lag`` (frame t
sees frames <= t + lag), ``dense`` (the O(N³) reference). ``pose-full`` is not Markovian, so it
always takes the dense path (causal dense in ``filter`` mode).
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch
from tqdm.auto import tqdm

from mipstereo import gp, motion
from mipstereo.data.sequence import Sequence
from mipstereo.metrics import StageTimer
from mipstereo.models.protocol import crop_padding, pad_to_multiple

__all__ = [
    "PRIORS",
    "MODES",
    "EncodedSequence",
    "FusionResult",
    "SequenceEstimator",
    "StreamedFrame",
    "StreamingEstimator",
    "default_prior",
    "prior_inputs",
]

PRIORS = ("none", "time", "gyro", "pose", "pose-full", "time*gyro")
MODES = ("smoother", "filter", "fixed-lag", "dense")


def default_prior(prior: str) -> gp.GPPrior:
    """The public code's published hyperparameters (γ² = 3.1585, ℓ = 1.1634, σ² = 1.2047).

    For ``time*gyro`` each factor gets ℓ = 1.1634 and magnitude √γ², so that the product's
    magnitude is the published γ².
    """
    published = gp.PUBLISHED_HYPERPARAMETERS
    noise = published["noise_var"]
    if prior == "time*gyro":
        factor = {"magnitude": math.sqrt(published["magnitude"]), "lengthscale": published["lengthscale"]}
        return gp.GPPrior.from_dict({"kernel": "product", "factors": [factor, dict(factor)], "noise_var": noise})
    return gp.GPPrior.from_dict({"kernel": "matern32", **published})


def _require(seq: Sequence, prior: str) -> None:
    if prior in ("gyro", "time*gyro") and seq.gyro is None:
        raise ValueError(f"prior {prior!r} needs a gyroscope stream, and sequence {seq.name!r} has none "
                         "(use prior 'time', or give the folder an imu.csv or poses.csv)")
    if prior in ("pose", "pose-full") and seq.poses is None:
        raise ValueError(f"prior {prior!r} needs camera poses, and sequence {seq.name!r} has none "
                         "(use prior 'gyro' or 'time')")


def prior_inputs(seq: Sequence, prior: str) -> np.ndarray:
    """The kernel input of ``prior`` for each frame of ``seq``.

    Returns [N] for ``time`` (s), ``gyro`` (cumulative rotation distance, eq. ``gyrokernel``) and
    ``pose`` (cumulative pose distance); [N, 2] for ``time*gyro``; the [N, N] distance matrix of
    eq. ``pose-distance`` for ``pose-full``.
    """
    if prior not in PRIORS or prior == "none":
        raise ValueError(f"no kernel input for prior {prior!r}; expected one of {PRIORS[1:]}")
    _require(seq, prior)
    if prior == "time":
        return seq.times - seq.times[0]
    if prior == "pose":
        return motion.cumulative_pose_distance(seq.poses.p, seq.poses.R)
    if prior == "pose-full":
        return motion.pose_distance_matrix(seq.poses.p, seq.poses.R)
    s = motion.cumulative_rotation_distance(seq.gyro.t, seq.gyro.omega, seq.times)
    if prior == "gyro":
        return s
    return np.stack([seq.times - seq.times[0], s], axis=1)


@dataclass
class FusionResult:
    """What :meth:`SequenceEstimator.run` returns.

    Attributes:
        disparity: [N, H, W] px (float32; float64 for a float64 network), at the sequence's image size.
        variance: latent posterior variance per frame [N] (eq. ``gp-regression``, the same for
            every latent dimension); 0 for prior ``none``.
        seconds: wall time per stage, keys ``encoder``, ``fusion``, ``decoder``
            (:func:`mipstereo.metrics.frames_per_second` turns them into rates).
        prior, mode: what produced it.
        latents, fused_latents: the encoder's codes and what the decoder read, [N, D], when the
            estimator was made with ``keep_latents=True``.
    """

    disparity: np.ndarray
    variance: np.ndarray
    seconds: dict[str, float]
    prior: str
    mode: str
    latents: np.ndarray | None = None
    fused_latents: np.ndarray | None = None


def _timer(device: torch.device) -> StageTimer:
    timer = StageTimer(device)
    timer.seconds.update(encoder=0.0, fusion=0.0, decoder=0.0)
    return timer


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
        model: a network implementing the fusable protocol (``encode``/``decode``,
            ``size_multiple``); put in eval mode by the estimator.
        prior: one of :data:`PRIORS`.
        mode: one of :data:`MODES`.
        gp_prior: the kernel hyperparameters and noise variance; a :class:`mipstereo.gp.GPPrior`,
            its ``to_dict()`` form, or None: then the model's own (``model.priors[prior]``, set by
            :func:`mipstereo.models.load` for checkpoints trained with priors), else the published
            values (:func:`default_prior`).
        lag: frames of look-ahead for ``mode="fixed-lag"``.
        batch_size: frames per encoder/decoder batch.
        device: where the network runs (default: the model's device).
        autocast: run the network under ``torch.autocast`` (bfloat16 on CPU, float16 on CUDA);
            latents and the GP stay in the network's float32 (or float64).
        spill_dir: when set, latents and skips of ``smoother``/``fixed-lag``/``dense`` runs are kept
            in a temporary folder there (memory-mapped) instead of RAM, for long sequences.
        keep_latents: return the raw and fused latents [N, D] in the result (for figures).
    """

    def __init__(self, model: torch.nn.Module, prior: str = "gyro", mode: str = "smoother",
                 gp_prior: gp.GPPrior | dict | None = None, lag: int | None = None, batch_size: int = 4,
                 device: torch.device | str | None = None, autocast: bool = False,
                 spill_dir: str | None = None, keep_latents: bool = False):
        if prior not in PRIORS:
            raise ValueError(f"unknown prior {prior!r}; expected one of {', '.join(PRIORS)}")
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; expected one of {', '.join(MODES)}")
        if mode == "fixed-lag" and (lag is None or int(lag) < 0):
            raise ValueError(f"mode 'fixed-lag' needs lag >= 0 frames, got {lag!r}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.model = model.eval()
        self.prior, self.mode, self.lag = prior, mode, (None if lag is None else int(lag))
        if gp_prior is None and prior != "none":
            gp_prior = (getattr(model, "priors", None) or {}).get(prior)  # trained with the network
        if isinstance(gp_prior, dict):
            gp_prior = gp.GPPrior.from_dict(gp_prior)
        self.gp_prior = gp_prior if gp_prior is not None or prior == "none" else default_prior(prior)
        self.batch_size = int(batch_size)
        self.device = torch.device(device) if device is not None else next(model.parameters()).device
        self.model.to(self.device)
        self.autocast = autocast
        self.spill_dir = spill_dir
        self.keep_latents = keep_latents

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

    # -- public API -----------------------------------------------------------------------------

    @torch.no_grad()
    def run(self, seq: Sequence, progress: bool = False) -> FusionResult:
        """Disparity [N, H, W] px for every frame of ``seq``, fused under the estimator's prior/mode."""
        if len(seq) == 0:
            raise ValueError(f"sequence {seq.name!r} has no frames")
        if self.prior != "none":
            _require(seq, self.prior)
        if self.prior == "none" or self.mode == "filter":
            return self._run_streaming(seq, progress)
        return self._run_offline(seq, progress)

    def _kernel_inputs(self, seq: Sequence) -> torch.Tensor:
        return torch.as_tensor(prior_inputs(seq, self.prior), dtype=self.dtype)

    @property
    def is_causal(self) -> bool:
        """True when frame t's output depends only on frames <= t (mode filter, or no prior)."""
        return self.prior == "none" or self.mode == "filter"

    @torch.no_grad()
    def iter_frames(self, seq: Sequence, clock: StageTimer | None = None) -> Iterator[StreamedFrame]:
        """Causal modes only: yield each frame's result as soon as it is estimated.

        One pass: encode a batch of frames, fuse each causally, decode; memory independent of N.
        """
        if not self.is_causal:
            raise ValueError(f"mode {self.mode!r} needs the whole sequence; iter_frames is for mode 'filter'")
        if self.prior != "none":
            _require(seq, self.prior)
        clock = clock or _timer(self.device)
        fuse = None
        if self.prior != "none":
            fuse = _CausalFusion(self.gp_prior, self.prior, self._kernel_inputs(seq).to(self.device), self.device)
        for start, stop in self._batches(len(seq)):
            with clock.stage("encoder"):
                latent, skips, pad = self._encode(*self._pairs(seq, start, stop))
            flat = latent.reshape(latent.shape[0], -1)
            fused, variance = flat, [0.0] * flat.shape[0]
            if fuse is not None:
                with clock.stage("fusion"):
                    fused = torch.empty_like(flat)
                    for j in range(flat.shape[0]):
                        fused[j], variance[j] = fuse.update(flat[j], start + j)
            with clock.stage("decoder"):
                disparity = self._decode(fused.view(latent.shape), skips, pad)
            for j in range(stop - start):
                yield StreamedFrame(start + j, disparity[j], variance[j],
                                    flat[j].cpu().numpy() if self.keep_latents else None,
                                    fused[j].cpu().numpy() if self.keep_latents else None)

    def _run_streaming(self, seq: Sequence, progress: bool) -> FusionResult:
        n = len(seq)
        clock = _timer(self.device)
        disparity = np.empty((n, *seq.size), dtype=self._numpy_dtype)
        variance = np.zeros(n, dtype=self._numpy_dtype)
        raw, fused = [], []
        for frame in tqdm(self.iter_frames(seq, clock), total=n, desc=f"{self.prior}/{self.mode}", unit="frame",
                          disable=not progress, leave=False):
            disparity[frame.index], variance[frame.index] = frame.disparity, frame.variance
            raw.append(frame.latent)
            fused.append(frame.fused_latent)
        keep = self.keep_latents
        return FusionResult(disparity, variance, clock.seconds, self.prior, self.mode,
                            latents=np.stack(raw) if keep else None,
                            fused_latents=np.stack(fused) if keep else None)

    @torch.no_grad()
    def encode(self, seq: Sequence, progress: bool = False) -> EncodedSequence:
        """Run the encoder once over every frame; keep latents [N, D] and skips for any prior.

        The result can be decoded under several priors and modes (:meth:`decode_encoded`), which
        is how evaluation compares priors without re-running the encoder. Close it when done.
        """
        n = len(seq)
        clock = _timer(self.device)
        encoded = None
        for start, stop in tqdm(list(self._batches(n)), desc="encode", unit="batch",
                                disable=not progress, leave=False):
            with clock.stage("encoder"):
                latent, skips, pad = self._encode(*self._pairs(seq, start, stop))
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
        """Fuse the stored latents under this estimator's prior and mode, then decode every frame."""
        n = len(seq)
        clock = _timer(self.device)
        clock.seconds["encoder"] = encoded.encoder_seconds
        y = encoded.store.latents
        if self.prior == "none":
            mean, variance = y, torch.zeros(n, dtype=y.dtype)
        else:
            with clock.stage("fusion"):
                if self.mode == "filter":
                    mean, variance = self._fuse_causal(seq, y)
                else:
                    mean, variance = self._fuse_offline(seq, y, encoded.store.allocate)
        disparity = np.empty((n, *seq.size), dtype=self._numpy_dtype)
        for start, stop in tqdm(list(self._batches(n)), desc=f"{self.prior}/{self.mode}", unit="batch",
                                disable=not progress, leave=False):
            with clock.stage("decoder"):
                latent = mean[start:stop].to(self.device).view(stop - start, *encoded.latent_shape)
                skips = [encoded.store.get_skips(i) for i in range(start, stop)]
                skips = _to_device(_stack_skips(skips), self.device)
                disparity[start:stop] = self._decode(latent, skips, encoded.pad)
        keep = self.keep_latents
        return FusionResult(disparity, variance.cpu().numpy().astype(self._numpy_dtype), clock.seconds,
                            self.prior, self.mode,
                            latents=y.numpy().copy() if keep else None,
                            fused_latents=mean.cpu().numpy().copy() if keep else None)

    def _run_offline(self, seq: Sequence, progress: bool) -> FusionResult:
        encoded = self.encode(seq, progress)
        try:
            return self.decode_encoded(seq, encoded, progress)
        finally:
            encoded.close()

    def _fuse_causal(self, seq: Sequence, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        inputs = self._kernel_inputs(seq)
        fuse = _CausalFusion(self.gp_prior, self.prior, inputs, torch.device("cpu"))
        mean = torch.empty_like(y)
        variance = torch.empty(y.shape[0], dtype=y.dtype)
        for i in range(y.shape[0]):
            mean[i], variance[i] = fuse.update(y[i], i)
        return mean, variance

    def _fuse_offline(self, seq: Sequence, y: torch.Tensor, allocate) -> tuple[torch.Tensor, torch.Tensor]:
        kernel, noise = self.gp_prior.kernel, self.gp_prior.noise_var
        inputs = self._kernel_inputs(seq)
        if self.prior == "pose-full" or self.mode == "dense":
            if self.prior == "pose-full":
                distance = inputs
            elif inputs.ndim == 1:
                distance = (inputs[:, None] - inputs[None, :]).abs()
            else:
                distance = (inputs[:, None, :] - inputs[None, :, :]).abs()
            return gp.dense_posterior(y, distance, kernel, noise)
        if self.mode == "fixed-lag":
            return gp.posterior(y, inputs, kernel, noise, method="fixed-lag", lag=self.lag, allocate=allocate)
        return gp.posterior(y, inputs, kernel, noise, method="smoother", allocate=allocate)


@dataclass
class StreamedFrame:
    """One frame from :meth:`SequenceEstimator.iter_frames`."""

    index: int
    disparity: np.ndarray  # [H, W] px
    variance: float  # latent posterior variance (0 without a prior)
    latent: np.ndarray | None  # [D] encoder output, when keep_latents
    fused_latent: np.ndarray | None  # [D] what the decoder read, when keep_latents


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
    """Frame-by-frame causal fusion: the state-space filter, or a causal dense solve for pose-full."""

    def __init__(self, gp_prior: gp.GPPrior, prior: str, inputs: torch.Tensor, device: torch.device):
        self.prior, self.inputs = prior, inputs
        self.gp_prior = gp_prior.to(device)
        if prior == "pose-full":
            self._history: list[torch.Tensor] = []
        else:
            self._filter = gp.StreamingFilter(self.gp_prior.kernel, self.gp_prior.noise_var)

    def update(self, y_t: torch.Tensor, i: int) -> tuple[torch.Tensor, float]:
        if self.prior != "pose-full":
            mean = self._filter.update(y_t, self.inputs[i])
            return mean, float(self._filter.variance)
        # Not Markovian: E[z_i | y_1..i] needs all past codes (O(i) memory, O(i³) time), as dense.
        self._history.append(y_t)
        y = torch.stack(self._history)
        mean, var = gp.dense_posterior(y, self.inputs[: i + 1, : i + 1], self.gp_prior.kernel,
                                       self.gp_prior.noise_var)
        return mean[-1], float(var[-1])


class StreamingEstimator:
    """Live-camera fusion: push one stereo pair at a time, get its disparity back at once.

    Uses the causal ``filter`` mode, so each output depends only on frames pushed so far, and
    memory does not grow with the number of frames. Priors: ``none``, ``time``, ``gyro``,
    ``time*gyro``.

    Example::

        est = StreamingEstimator(mipstereo.models.load("dispnetc-small-synthetic"), prior="gyro")
        for left, right, t, (t_gyro, omega) in camera:   # uint8 [H, W, 3], s, gyro samples since last
            disparity = est.push(left, right, t, (t_gyro, omega))   # [H, W] px
    """

    def __init__(self, model: torch.nn.Module, prior: str = "gyro", gp_prior: gp.GPPrior | dict | None = None,
                 device: torch.device | str | None = None):
        if prior not in ("none", "time", "gyro", "time*gyro"):
            raise ValueError(f"streaming supports priors none, time, gyro, time*gyro; got {prior!r}")
        self._estimator = SequenceEstimator(model, prior, "filter", gp_prior, batch_size=1, device=device)
        self.prior = prior
        self.reset()

    def reset(self) -> None:
        """Forget all frames pushed so far (e.g. after a cut in the video)."""
        est = self._estimator
        self._filter = (None if self.prior == "none"
                        else gp.StreamingFilter(est.gp_prior.kernel.to(est.device), est.gp_prior.noise_var))
        self._t0: float | None = None
        self._t_prev: float | None = None
        self._s = 0.0  # cumulative rotation distance (eq. gyrokernel) up to the previous frame
        self._gyro_t = np.empty(0)  # buffered samples: the one holding at t_prev, and any later ones
        self._gyro_w = np.empty((0, 3))

    def _buffer_gyro(self, gyro) -> None:
        if gyro is None:
            return
        t_g = np.asarray(gyro[0], dtype=np.float64).reshape(-1)
        omega = np.asarray(gyro[1], dtype=np.float64).reshape(-1, 3)
        if t_g.shape[0] != omega.shape[0]:
            raise ValueError(f"gyro_since_last has {t_g.shape[0]} times but {omega.shape[0]} rates")
        self._gyro_t = np.concatenate([self._gyro_t, t_g])
        self._gyro_w = np.concatenate([self._gyro_w, omega])

    def _rotation_step(self, t: float) -> float:
        """d_rot between the previous frame and ``t`` from the buffered gyro (zero-order hold)."""
        bt, bw = self._gyro_t, self._gyro_w
        if bt.size == 0 or bt[0] > self._t_prev:
            raise ValueError(f"prior {self.prior!r} needs gyro samples at or before the previous frame "
                             f"({self._t_prev} s) and since; pass gyro_since_last=(t [M] s, omega [M, 3] rad/s)")
        upto = int(np.searchsorted(bt, t, side="right"))
        seg_t, seg_w = bt[:upto], bw[:upto]
        if seg_t[-1] < t:  # the last rate holds until the frame time
            seg_t, seg_w = np.append(seg_t, t), np.vstack([seg_w, seg_w[-1:]])
        rotations = motion.integrate_gyro(seg_t, seg_w, np.array([self._t_prev, t]))
        # Keep the sample that holds at t, plus any samples after it, for the next frame.
        self._gyro_t = np.concatenate([[t], bt[upto:]])
        self._gyro_w = np.vstack([bw[upto - 1:upto], bw[upto:]])
        trace = np.trace(np.eye(3) - rotations[0].T @ rotations[1])
        return float(np.sqrt(max(trace, 0.0)))

    @torch.no_grad()
    def push(self, left: np.ndarray, right: np.ndarray, timestamp: float,
             gyro_since_last: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Disparity [H, W] px for one rectified pair (uint8 [H, W, 3]) taken at ``timestamp`` s.

        ``gyro_since_last`` = (t [M] s, omega [M, 3] rad/s, left-camera frame): the gyro samples
        received since the previous push (for the first push: at least one sample at or before it).
        """
        est = self._estimator
        t = float(timestamp)
        if self._t_prev is not None and t < self._t_prev:
            raise ValueError(f"timestamp {t} s is before the previous frame's {self._t_prev} s")
        uses_gyro = self.prior in ("gyro", "time*gyro")
        if uses_gyro:
            self._buffer_gyro(gyro_since_last)
        if self._t0 is None:
            self._t0 = t
        elif uses_gyro:
            self._s += self._rotation_step(t)
        self._t_prev = t
        latent, skips, pad = est._encode(np.asarray(left)[None], np.asarray(right)[None])
        if self._filter is not None:
            x = {"time": t - self._t0, "gyro": self._s}.get(self.prior)
            x = torch.tensor([t - self._t0, self._s]) if x is None else torch.tensor(x)
            latent = self._filter.update(latent.reshape(-1), x.to(latent)).view(latent.shape)
        return est._decode(latent, skips, pad)[0]
