"""StreamingEstimator: one stereo pair in, its disparity out, constant memory (the causal ``filter``)."""

from __future__ import annotations

from concurrent.futures import CancelledError, Future, ThreadPoolExecutor, wait
from typing import NamedTuple

import numpy as np
import torch

from mipstereo import gp
from mipstereo.fusion.compensation import FrameMotion, relative_motion
from mipstereo.fusion.config import Compensation, FusionConfig, Mode, Noise, WarmStart
from mipstereo.fusion.engine import CausalFusion
from mipstereo.fusion.ordered import OrderedDelivery, Ticket
from mipstereo.fusion.priors import PRIORS, GyroBuffer, get_prior
from mipstereo.fusion.results import StreamedFrame
from mipstereo.fusion.sequence import SequenceEstimator
from mipstereo.fusion.stages import eval_mode
from mipstereo.fusion.warm_start import Motion, WarmStarter
from mipstereo.fusion.workers import NetworkWorkers, set_thread_count
from mipstereo.models.protocol import disparity_levels_of

# A camera-to-world pose as push takes it: a 4 x 4 matrix [[R, p], [0, 0, 0, 1]] or (R [3, 3], p [3] m)
Pose = np.ndarray | tuple[np.ndarray, np.ndarray]

__all__ = ["StreamingEstimator"]


class StreamingEstimator:
    """Live-camera fusion: push one stereo pair at a time, get its disparity back at once.

    Causal (``filter``), so each output depends only on frames pushed so far, and memory does not grow
    with the number of frames. Priors: those whose :attr:`PriorKind.streaming` is true (``none``,
    ``time``, ``gyro``, ``time*gyro``); any levels, compensation and noise model, given as
    ``fusion=FusionConfig(...)`` or as ``levels=``, ``compensate=``, ``noise=`` (not both), as
    :class:`SequenceEstimator` takes them. ``compensate="motion"``
    takes each frame's camera-to-world pose (``push(..., pose=)``, as :class:`~mipstereo.data.sequence.Poses`)
    and the intrinsics ``K`` and baseline ``baseline_m`` at construction; frame t's depth is the network's
    own disparity of frame t (its codes decoded once more without fusion), as in
    :meth:`SequenceEstimator.iter_frames`.

    ``push`` waits for the frame's disparity. ``push_async`` returns at once with a future of the
    frame's :class:`StreamedFrame` (disparity, posterior and noise variance, trust maps): with ``workers`` = 2 on a
    multi-core CPU, frame t + 1 is encoded while frame t is decoded, so the estimator takes more
    frames per second, each a little later (``benchmarks/network_workers.py`` measures the trade);
    the same outputs to float32 rounding.
    Close the estimator (or use it as a context manager) to stop its threads.

    Example::

        est = StreamingEstimator(mipstereo.models.load(mipstereo.models.DEFAULT_MODEL), prior="gyro")
        for left, right, t, (t_gyro, omega) in camera:   # uint8 [H, W, 3], s, gyro samples since last
            disparity = est.push(left, right, t, (t_gyro, omega))   # [H, W] px

        est = StreamingEstimator(model, prior="time", compensate="motion", K=K, baseline_m=0.12)
        for left, right, t, T_world_cam in camera:   # T_world_cam [4, 4]: camera to world, metres
            disparity = est.push(left, right, t, pose=T_world_cam)

        with StreamingEstimator(model, prior="gyro", workers=2) as est:   # in a camera callback:
            if est.in_flight <= 2:   # else drop the frame: the camera is faster than the estimator
                est.push_async(left, right, t, (t_gyro, omega)).add_done_callback(
                    lambda done: publish(done.result().disparity))   # in frame order, on a network thread
    """

    def __init__(self, model: torch.nn.Module, prior: str = "gyro", gp_prior: gp.GPPrior | dict | None = None,
                 device: torch.device | str | None = None, *, levels: str | tuple | None = None,
                 compensate: Compensation | str | None = None, noise: Noise | str | None = None,
                 fusion: FusionConfig | None = None,
                 K: np.ndarray | None = None, baseline_m: float | None = None, workers: int = 1,
                 iters: int | None = None, warm_start: WarmStart | str | bool | None = None):
        kind = get_prior(prior)
        if not kind.streaming:
            streaming = ", ".join(name for name in PRIORS if get_prior(name).streaming)
            raise ValueError(f"streaming supports priors {streaming}; got {prior!r}")
        self._estimator = SequenceEstimator(model, kind, Mode.FILTER, gp_prior, batch_size=1, device=device,
                                            levels=levels, compensate=compensate, noise=noise, fusion=fusion,
                                            workers=workers,
                                            iters=iters, warm_start=warm_start)
        compensate = self._estimator.config.compensate
        if compensate.warps and K is None:
            raise ValueError(f"compensate {compensate!r} needs the camera intrinsics K [3, 3] "
                             "(StreamingEstimator(K=...))")
        self._K = None if K is None else np.asarray(K, dtype=np.float64)
        if self._K is not None and self._K.shape != (3, 3):
            raise ValueError(f"K must be the intrinsics [3, 3], got shape {self._K.shape}")
        self._fx_baseline = None  # f b (px m): depth = f b / disparity, for compensate "motion"
        if compensate.needs_depth:
            if baseline_m is None or not np.isfinite(baseline_m) or baseline_m <= 0:
                raise ValueError(f"compensate {compensate!r} needs the stereo baseline in metres, a positive "
                                 f"number (StreamingEstimator(baseline_m=...), as Calibration.baseline_m); got "
                                 f"{baseline_m!r}")
            self._fx_baseline = float(self._K[0, 0]) * float(baseline_m)
        self.kind = kind
        self.prior = kind.name
        self._workers: NetworkWorkers | None = None  # made by the first push_async
        self._fusion_thread: ThreadPoolExecutor | None = None
        self._delivery = OrderedDelivery()
        self.reset()

    @property
    def variance(self) -> float:
        """The latent level's posterior variance after the last frame fused."""
        return 0.0 if self._fusion is None else self._fusion.variance

    @property
    def noise_var(self) -> float:
        """The latent level's noise variance used for the last frame fused (inflated on a distrusted frame)."""
        return 0.0 if self._fusion is None else self._fusion.noise_var

    @property
    def trust(self) -> dict[str, np.ndarray]:
        """Per fused level, the trust map [h, w] in (0, 1] of the last frame fused, for a per-pixel noise
        model ({} otherwise); :func:`mipstereo.fusion.trust.image_trust` with :attr:`level_strides` turns it
        into one map at the image's size."""
        return self._trust

    @property
    def level_strides(self) -> dict[str, int | None]:
        """The network's levels -> stride in input px (None: not spatial)."""
        return dict(self._estimator.available_levels)

    def reset(self) -> None:
        """Forget all frames pushed so far (e.g. after a cut in the video); waits for frames in flight."""
        self.wait()
        self._fusion = CausalFusion(self._estimator, self._K) if self.kind.fuses else None
        est = self._estimator
        self._motion = (FrameMotion(est.available_levels, disparity_levels_of(est.model), self._K, self._fx_baseline)
                        if self.kind.fuses and est.config.compensate.needs_depth else None)
        self._trust: dict[str, np.ndarray] = {}
        self._frames = 0  # pushed since the last reset
        # warm start (mipstereo.fusion.warm_start): the previous result moved by the poses' full motion
        # (compensate "motion"), else by the gyro's rotation (given K and gyro samples), else in place
        self._warm = (WarmStarter(est.model, est.warm_start, self._K, self._fx_baseline)
                      if est.warm_start is not WarmStart.OFF else None)
        self._last_decode: Future | None = None
        self._delivery = OrderedDelivery()
        self._t0: float | None = None
        self._t_prev: float | None = None
        self._s = 0.0  # cumulative rotation distance (eq. gyrokernel) up to the previous frame
        self._gyro = GyroBuffer()
        self._pose: tuple[np.ndarray, np.ndarray] | None = None  # the previous frame's (R, p), compensate "motion"

    @torch.no_grad()
    def push(self, left: np.ndarray, right: np.ndarray, timestamp: float,
             gyro_since_last: tuple[np.ndarray, np.ndarray] | None = None, *, pose: Pose | None = None
             ) -> np.ndarray:
        """Disparity [H, W] px for one rectified pair (uint8 [H, W, 3]) taken at ``timestamp`` s.

        ``gyro_since_last`` = (t [M] s, omega [M, 3] rad/s, left-camera frame): the gyro samples
        received since the previous push (for the first push: at least one sample at or before it).
        ``pose``: the left camera's pose at the frame, camera to world (the convention of
        :class:`~mipstereo.data.sequence.Poses`: a world point X is R.T @ (X - p) in the camera), as a 4 x 4
        matrix [[R, p], [0, 0, 0, 1]] or (R [3, 3], p [3] m); needed by every frame with
        ``compensate="motion"``, not read otherwise.
        """
        self.wait()  # frames pushed with push_async are fused first
        step = self._advance(timestamp, gyro_since_last, pose)
        est = self._estimator
        with eval_mode(est.model):
            latent, skips, pad = est.encode_pairs(np.asarray(left)[None], np.asarray(right)[None])
            latent, skips = self._fuse(latent, skips, pad, step)
            return self._decode(latent, skips, pad, step.motion)[0]

    def push_async(self, left: np.ndarray, right: np.ndarray, timestamp: float,
                   gyro_since_last: tuple[np.ndarray, np.ndarray] | None = None, *, pose: Pose | None = None
                   ) -> Future[StreamedFrame]:
        """As :meth:`push`, without waiting: a future of the frame's :class:`StreamedFrame` (``index``:
        frames pushed before it since the last reset; ``disparity`` [H, W] px; ``variance``,
        ``noise_var``: the latent level's, as :attr:`variance` after :meth:`push`). Push from one thread.

        The images are copied, so a camera may reuse its buffers. The network runs on the estimator's
        ``workers`` (with one, the encoder runs before this returns), the fusion in frame order on a
        thread of its own; the model is put in eval mode. The futures complete in frame order, their
        callbacks on a network thread (keep them short). A bad timestamp or a missing gyro raises here,
        at once, as does a missing or bad pose; a failure in the network or the fusion is raised by that
        frame's ``result()``.
        """
        left, right = np.array(left)[None], np.array(right)[None]  # copies; a bad array fails before any state changes
        step = self._advance(timestamp, gyro_since_last, pose)
        est = self._estimator
        if self._workers is None:
            self._workers = NetworkWorkers(est.workers)
            # one thread, so frames are fused in the order pushed; with a worker's torch threads
            self._fusion_thread = ThreadPoolExecutor(1, thread_name_prefix="fusion", initializer=set_thread_count,
                                                     initargs=(self._workers.threads_per_worker,))
        est.model.eval()
        delivery = self._delivery.ticket()
        try:
            encoded = self._workers.submit(est.encode_pairs, left, right)
            self._fusion_thread.submit(self._fuse_and_decode, self._frames - 1, encoded, step, delivery)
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

    def _advance(self, timestamp: float, gyro_since_last, pose: Pose | None) -> _Step:
        """Check the frame's time and pose, take its gyro samples: what fusing and decoding it needs."""
        est = self._estimator
        t = float(timestamp)
        if self._t_prev is not None and t < self._t_prev:
            raise ValueError(f"timestamp {t} s is before the previous frame's {self._t_prev} s")
        full_motion = est.config.compensate.needs_depth
        if full_motion and pose is None:
            raise ValueError(f"compensate {est.config.compensate!r} needs the camera pose of every frame, and the "
                             f"frame at timestamp {t} s (frame {self._frames} since the last reset) has none: pass "
                             "push(..., pose=) a camera-to-world 4 x 4 matrix [[R, p], [0, 0, 0, 1]] or (R, p)")
        R_p = _checked_pose(pose, t) if full_motion else None
        uses_gyro = self.kind.needs_gyro or est.config.compensate is Compensation.ROTATION
        warm_turns = self._warm is not None and self._K is not None  # a warm start moved by the gyro, if given
        if (uses_gyro or warm_turns) and gyro_since_last is not None:
            self._gyro.add(*gyro_since_last)
        rotation = None
        if self._t0 is None:
            if uses_gyro and self._gyro.empty:
                raise ValueError(f"prior {self.prior!r} needs gyro samples at or before the first frame; pass "
                                 "gyro_since_last=(t [M] s, omega [M, 3] rad/s)")
            self._t0 = t
        elif uses_gyro or (warm_turns and self._gyro.covers(self._t_prev)):  # the warm turn is optional
            step, rotation = self._gyro.step(self._t_prev, t)
            self._s += step
        self._t_prev = t
        self._frames += 1
        if full_motion:  # the warm start follows the poses' full motion, as iter_frames' (sequence_motion)
            motion = None if self._pose is None else relative_motion(*self._pose, *R_p)
            self._pose = R_p
        else:
            motion = None if rotation is None else (rotation, None)
        return _Step(self.kind.stream_input(t - self._t0, self._s) if self.kind.fuses else None, rotation, R_p,
                     motion)

    def _fuse(self, latent: torch.Tensor, skips: dict, pad, step: _Step) -> tuple[torch.Tensor, dict]:
        """One frame's levels [1, ...] -> their filtered means (unchanged without a prior)."""
        if self._fusion is None:
            return latent, skips
        est = self._estimator
        frame = {name: (latent if k == 0 else skips[name])[0] for k, name in enumerate(est.levels)}
        warps = None
        if self._motion is not None:  # the frame's own disparity (its codes decoded without fusion) gives its depth
            warps = self._motion.warps(est.decode_codes(latent, skips, pad)[0], frame, *step.pose)
        out = self._fusion.update(frame, step.x, -1, step.rotation, warps)
        self._trust = {name: t.cpu().numpy() for name, t in self._fusion.trust(frame).items()}
        if len(est.levels) > 1:
            skips = {**skips, **{name: out[name][None] for name in est.levels[1:]}}
        return out[est.levels[0]][None], skips

    def _decode(self, latent: torch.Tensor, skips: dict, pad, motion: Motion, after: Future | None = None
                ) -> np.ndarray:
        """One frame's (fused) codes -> disparity [1, H, W] px; warm-started (after the previous frame's decode,
        ``after``) from the previous frame moved by ``motion`` when the estimator warm-starts."""
        if self._warm is None:
            return self._estimator.decode_codes(latent, skips, pad)
        return self._warm.decode(self._estimator, latent, skips, pad, [motion], after)

    @torch.no_grad()
    def _fuse_and_decode(self, index: int, encoded: Future, step: _Step, delivery: Ticket) -> None:
        """On the fusion thread: wait for frame ``index``'s codes, fuse them, hand the decode to a
        worker; its result is delivered once every earlier ticket's is."""
        try:
            latent, skips, pad = encoded.result()
            latent, skips = self._fuse(latent, skips, pad, step)
            fusion = self._fusion
            variance, noise_var = (0.0, 0.0) if fusion is None else (fusion.variance, fusion.noise_var)
            trust = self._trust
            decoded = self._workers.submit(self._decode, latent, skips, pad, step.motion, self._last_decode)
            self._last_decode = decoded
        except BaseException as error:  # delivered to the frame's future
            self._delivery.put(delivery, error=error)
            return

        def deliver(done: Future) -> None:
            if done.cancelled():
                self._delivery.put(delivery, error=CancelledError())
            elif done.exception() is not None:
                self._delivery.put(delivery, error=done.exception())
            else:
                frame = StreamedFrame(index, done.result()[0], variance, None, None, noise_var, trust)
                self._delivery.put(delivery, value=frame)

        decoded.add_done_callback(deliver)


class _Step(NamedTuple):
    """What fusing and decoding one pushed frame needs, from :meth:`StreamingEstimator._advance`."""

    x: np.ndarray | float | None  # its kernel input (None for prior none)
    rotation: np.ndarray | None  # R_prevᵀ R_t from the gyro (None on the first frame or without a gyro)
    pose: tuple[np.ndarray, np.ndarray] | None  # (R [3, 3], p [3] m) camera to world (compensate "motion")
    motion: Motion  # the camera's motion from the previous frame, for a warm start


def _checked_pose(pose: Pose, timestamp: float) -> tuple[np.ndarray, np.ndarray]:
    """(R [3, 3], p [3] m) of a camera-to-world pose given as a 4 x 4 matrix or (R, p); a clear error otherwise."""
    where = f"the pose of the frame at timestamp {timestamp} s"
    if isinstance(pose, tuple | list) and len(pose) == 2:
        R, p = np.asarray(pose[0], dtype=np.float64), np.asarray(pose[1], dtype=np.float64).reshape(-1)
        if R.shape != (3, 3) or p.shape != (3,):
            raise ValueError(f"{where} as (R, p) needs R [3, 3] and p [3] m; got shapes {R.shape} and {p.shape}")
    else:
        T = np.asarray(pose, dtype=np.float64)
        if T.shape != (4, 4) or not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
            raise ValueError(f"{where} must be a camera-to-world 4 x 4 matrix [[R, p], [0, 0, 0, 1]] (or (R [3, 3], "
                             f"p [3] m)); got shape {T.shape}" + (f", last row {T[3]}" if T.shape == (4, 4) else ""))
        R, p = T[:3, :3], T[:3, 3]
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(p))):
        raise ValueError(f"{where} is not finite: R {R.tolist()}, p {p.tolist()}")
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) <= 0:
        raise ValueError(f"{where} needs a rotation R (orthonormal, det +1); got R {R.tolist()}")
    return R.copy(), p.copy()
