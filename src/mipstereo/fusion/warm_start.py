"""Warm start of an iterative decoder in the causal path: frame t's iterations start from frame t - 1's result.

A network whose ``decode`` takes ``iters=``, ``init_disparity=`` and ``return_state=`` declares it with
``warm_start_stride`` (the stride s of the init field in input px; RAFT-Stereo's 1/f grid, see
:func:`mipstereo.models.protocol.warm_start_stride_of`). In the causal path (``filter``, or no prior)
frame t's iterations then start from frame t - 1's final state moved into frame t's grid by the camera's
motion between the two frames (:class:`~mipstereo.fusion.config.WarmStart`):

- ``disparity``: the initial disparity is frame t - 1's estimate at 1/s (before upsampling); the GRU
  starts from its own initial state (the fused ``hidden`` level when it is fused);
- ``state``: the GRU's final hidden states of frame t - 1 are carried too, each moved at its level's
  stride, in place of the initial ones (a pixel without a source keeps frame t's own, fused or not). A
  network trained from cold starts with few iterations (the small RAFT's 4) learns a first update that
  jumps from 0; given a good disparity with its cold state it jumps past it; with its final state it stays.

How a field moves (:data:`Motion`):

- *rotation* R = R_{t-1}ᵀ R_t (gyro, else poses): target pixel x_t takes the value at
  x_{t-1} ~ K_s R K_s⁻¹ x_t (the infinite homography at the grid's intrinsics K_s, bilinear,
  :func:`~mipstereo.fusion.compensation.rotation_grid`); a disparity pixel whose source lies outside the
  previous view starts cold (0);
- *full motion* (``compensate="motion"``, camera poses): every previous pixel of disparity d > 0 is the
  point Z K_s⁻¹ x at depth Z = f b / d; it is moved into frame t's camera and written, with its new
  disparity f b / Z_t, onto the grid pixel nearest its projection, the nearest point winning (a
  z-buffer); a pixel that receives no point takes the mean of its 3 x 3 neighbours that did, else starts
  cold (0).
  The GRU states follow by :func:`~mipstereo.fusion.compensation.motion_grid` with the moved disparity as
  frame t's depth (a cold pixel keeps its own state);
- no motion known (neither gyro nor poses): in place.

Frame 0, and a frame after a reset, starts cold; a warm start of zero disparity and unchanged state is
exactly the cold start.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, wait
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from mipstereo.fusion.compensation import level_intrinsics, motion_grid, relative_motion, rotation_grid, warp
from mipstereo.fusion.config import WarmStart
from mipstereo.models.protocol import crop_padding, warm_start_stride_of

if TYPE_CHECKING:
    from mipstereo.data.sequence import Sequence
    from mipstereo.fusion.sequence import SequenceEstimator

__all__ = ["WARM_START_DEFAULT", "WARM_START_ON", "WarmStarter", "checked_warm_start", "move_disparity",
           "rotate_disparity", "sequence_motion"]

# What the causal path does for a network that declares warm_start_stride unless told otherwise, and what
# ``warm_start=True`` (``--warm-start``) means (benchmarks/raft_warm_start.py measures them).
WARM_START_DEFAULT = WarmStart.OFF
WARM_START_ON = WarmStart.STATE

# (R, t) of frame t's camera in frame t-1's: X_prev = R X_t + t (t in m, None: rotation only), or None
Motion = tuple[np.ndarray, np.ndarray | None] | None


def checked_warm_start(model: torch.nn.Module, warm_start: WarmStart | str | bool | None,
                       iters: int | None) -> tuple[WarmStart, int | None]:
    """(warm start, iterations) for ``model``: None takes :data:`WARM_START_DEFAULT` where the network supports
    it (else off), True :data:`WARM_START_ON`, False off; a warm start or ``iters`` for a network that declares
    no ``warm_start_stride`` is a ValueError."""
    name = getattr(model, "name", type(model).__name__)
    supported = warm_start_stride_of(model) is not None
    if iters is not None and (isinstance(iters, bool) or int(iters) != iters or int(iters) < 1):
        raise ValueError(f"iters must be an integer >= 1, got {iters!r}")
    if warm_start is None:
        kind = WARM_START_DEFAULT if supported else WarmStart.OFF
    elif isinstance(warm_start, bool):
        kind = WARM_START_ON if warm_start else WarmStart.OFF
    else:
        kind = WarmStart.parse(warm_start, "warm start")
    if (kind is not WarmStart.OFF or iters is not None) and not supported:
        what = f"a warm start ({kind})" if kind is not WarmStart.OFF else f"iters={iters}"
        raise ValueError(f"network {name!r} has no iterative decoder to give {what}: it declares no "
                         "warm_start_stride (its decode takes no iters= / init_disparity=); "
                         "use --no-warm-start and leave out --iters")
    return kind, (None if iters is None else int(iters))


def rotate_disparity(previous: Tensor, R: np.ndarray, K_s: np.ndarray) -> Tensor:
    """Frame t-1's disparity [h, w] px moved into frame t's grid by the rotation R = R_{t-1}ᵀ R_t (target ray r
    -> source ray R r) at the grid's intrinsics ``K_s``: bilinear at K_s R K_s⁻¹ x, 0 where that leaves the view."""
    if np.array_equal(R, np.eye(3)):
        return previous
    grid, inside = rotation_grid(R, K_s, *previous.shape[-2:], previous.device, previous.dtype)
    return torch.where(inside, warp(previous, grid), torch.zeros((), dtype=previous.dtype, device=previous.device))


def move_disparity(previous: Tensor, R: np.ndarray, t: np.ndarray, K_s: np.ndarray, fx_baseline: float) -> Tensor:
    """Frame t-1's disparity [h, w] px (input px, on the grid of intrinsics ``K_s``) forward-warped into frame t.

    R, t: frame t's camera points in frame t-1's, X_prev = R X_t + t (m); ``fx_baseline``: f b (px m) of
    the input images. Each pixel with d > 0 is splatted onto the grid pixel nearest its projection with its
    new disparity f b / Z_t, the nearest point winning; a pixel that receives none takes the mean of its
    3 x 3 neighbours that did (a magnified view), else 0.
    """
    h, w = previous.shape[-2:]
    d = previous.detach().cpu().numpy().astype(np.float64).ravel()
    ys, xs = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    rays = np.linalg.inv(K_s) @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    known = d > 0
    points = rays[:, known] * (fx_baseline / d[known])
    R = np.asarray(R, dtype=np.float64)
    moved = R.T @ (points - np.asarray(t, dtype=np.float64).reshape(3, 1))  # X_t = Rᵀ (X_prev - t)
    ahead = moved[2] > 1e-6
    moved = moved[:, ahead]
    projected = K_s @ moved
    u, v = projected[0] / projected[2], projected[1] / projected[2]
    disparity = fx_baseline / moved[2]
    out = np.zeros(h * w)
    cu, cv = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
    ok = (cu >= 0) & (cu < w) & (cv >= 0) & (cv < h)
    np.maximum.at(out, cv[ok] * w + cu[ok], disparity[ok])  # the nearest point (largest disparity) wins
    out = torch.as_tensor(out.reshape(1, 1, h, w))
    # a pixel between splatted ones (the view magnified) takes the mean of its splatted 3 x 3 neighbours
    ones = torch.ones(1, 1, 3, 3, dtype=out.dtype)
    total, count = F.conv2d(out, ones, padding=1), F.conv2d((out > 0).to(out.dtype), ones, padding=1)
    out = torch.where(out > 0, out, total / count.clamp(min=1))[0, 0].numpy()
    return torch.as_tensor(out, dtype=previous.dtype, device=previous.device)


def sequence_motion(seq: Sequence, full_motion: bool) -> Callable[[int], Motion]:
    """Frame index i -> the camera's motion from frame i-1 to i for a warm start: the poses' full motion when
    ``full_motion`` (and the sequence has poses), else the rotation (gyro, else poses), else None."""
    from mipstereo.fusion.priors import frame_rotations

    if full_motion and seq.poses is not None:
        R_world, p_world = seq.poses.R, seq.poses.p

        def pose_step(i: int) -> Motion:
            return relative_motion(R_world[i - 1], p_world[i - 1], R_world[i], p_world[i])

        return pose_step
    rotations = frame_rotations(seq)
    if rotations is None:
        return lambda i: None
    return lambda i: (rotations[i - 1], None)


class WarmStarter:
    """The warm start of one causal run: frame t-1's final decoder state, and what it gives frame t.

    kind: :class:`WarmStart` (not off); K: the input images' intrinsics [3, 3] (None: no motion, in place);
    fx_baseline: f b (px m), for full-motion steps.
    """

    def __init__(self, model: torch.nn.Module, kind: WarmStart, K: np.ndarray | None,
                 fx_baseline: float | None = None):
        stride = warm_start_stride_of(model)
        if stride is None:
            raise ValueError(f"network {getattr(model, 'name', type(model).__name__)!r} declares no warm_start_stride")
        self.kind, self.stride = WarmStart.parse(kind, "warm start"), stride
        self.K = None if K is None else np.asarray(K, dtype=np.float64)
        self.fx_baseline = fx_baseline
        self.previous: dict[str, Tensor] | None = None  # "disparity" [h, w] input px; state name -> [C, h', w']

    def reset(self) -> None:
        """Forget the previous frame: the next one starts cold."""
        self.previous = None

    def _K_s(self, shape: tuple[int, ...]) -> np.ndarray:
        """The intrinsics of a state map of ``shape`` [..., h', w'] (its stride from the disparity grid's)."""
        factor = self.previous["disparity"].shape[-2] // shape[-2]
        return level_intrinsics(self.K, self.stride * factor)

    def start(self, motion: Motion, skips: dict[str, Tensor]) -> tuple[Tensor | None, dict[str, Tensor]]:
        """The next frame's init disparity [h, w] px (None: cold) and its skips [1, ...] with the carried state
        in place of the initial one (``state``); ``motion``: its camera's motion from the previous frame."""
        if self.previous is None:
            return None, skips
        moved = {"disparity": self.previous["disparity"]}
        carried = [name for name in self.previous if name != "disparity"] if self.kind.carries_state else []
        if motion is None or self.K is None:
            return moved["disparity"], {**skips, **{name: self.previous[name][None] for name in carried}}
        R, t = motion
        if t is None:
            moved["disparity"] = rotate_disparity(self.previous["disparity"], R, self._K_s(moved["disparity"].shape))
        else:
            if self.fx_baseline is None:
                raise ValueError("a full-motion warm start needs fx_baseline (f b, px m)")
            moved["disparity"] = move_disparity(self.previous["disparity"], R, t, self._K_s(moved["disparity"].shape),
                                                self.fx_baseline)
        out = dict(skips)
        for name in carried:
            out[name] = self._move_state(self.previous[name], skips[name][0], R, t, moved["disparity"])[None]
        return moved["disparity"], out

    def _move_state(self, state: Tensor, own: Tensor, R: np.ndarray, t: np.ndarray | None,
                    disparity: Tensor) -> Tensor:
        """A state map [C, h', w'] moved into the next frame's grid; ``own`` [C, h', w'] where it has no source."""
        K_s = self._K_s(state.shape)
        if t is None:
            if np.array_equal(R, np.eye(3)):
                return state
            grid, inside = rotation_grid(R, K_s, *state.shape[-2:], state.device, state.dtype)
        else:
            factor = self.previous["disparity"].shape[-2] // state.shape[-2]
            depth_tgt = _depth(disparity, factor, self.fx_baseline)
            depth_src = _depth(self.previous["disparity"], factor, self.fx_baseline)
            grid, inside, _ = motion_grid(depth_tgt, depth_src, R, t, K_s, state.device, state.dtype)
            inside &= torch.as_tensor(depth_tgt > 0, device=state.device)  # a cold disparity keeps its own state
        return torch.where(inside, warp(state, grid), own)

    def record(self, state: dict[str, Tensor]) -> None:
        """The frame's final decoder state (batch 1, the network's ``return_state``) becomes the previous."""
        self.previous = {name: value[0].detach() for name, value in state.items()}

    def decode(self, estimator: SequenceEstimator, latent: Tensor, skips: dict, pad: tuple[int, int],
               motions: list[Motion], after: Future | None = None) -> np.ndarray:
        """A batch's (fused) codes [B, ...] -> disparity [B, H, W] px, frame by frame in order, each warm-started
        from the one before; ``motions[j]``: frame j's motion from the frame before it. ``after``: the previous
        batch's decode, waited for first (its last frame is this batch's first's previous)."""
        from mipstereo.fusion.stages import split_skips

        if after is not None:
            wait([after])
            if after.cancelled() or after.exception() is not None:  # the previous decode failed: start cold
                self.reset()
        out = []
        for j, frame_skips in enumerate(split_skips(skips, latent.shape[0])):
            init, frame_skips = self.start(motions[j], frame_skips)
            with estimator._autocast():
                disparity, state = estimator.model.decode(latent[j:j + 1], frame_skips, iters=estimator.iters,
                                                          init_disparity=None if init is None else init[None],
                                                          return_state=True)
            self.record({name: value.to(estimator.dtype) for name, value in state.items()})
            out.append(crop_padding(disparity.to(estimator.dtype), pad).cpu().numpy())
        return np.concatenate(out)


def _depth(disparity: Tensor, factor: int, fx_baseline: float) -> np.ndarray:
    """Depth [h/k, w/k] m of a disparity grid [h, w] px: the mean of the positive values of each k x k block
    (0 where none: unknown)."""
    d = disparity.detach().cpu().numpy().astype(np.float64)
    h, w = d.shape[0] // factor, d.shape[1] // factor
    blocks = d[:h * factor, :w * factor].reshape(h, factor, w, factor)
    count = (blocks > 0).sum(axis=(1, 3))
    mean = np.where(count > 0, np.where(blocks > 0, blocks, 0).sum(axis=(1, 3)) / np.maximum(count, 1), 0.0)
    return np.where(mean > 0, fx_baseline / np.where(mean > 0, mean, 1.0), 0.0)
