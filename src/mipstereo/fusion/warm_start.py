"""Warm start of an iterative decoder in the causal path: frame t's iterations start from the prior's prediction.

A network whose ``decode`` takes ``iters=`` and ``init_disparity=`` declares it with
``warm_start_stride`` (the stride s of the init field in input px; RAFT-Stereo's 1/f grid, see
:func:`mipstereo.models.protocol.warm_start_stride_of`). In the causal path (``filter``, or no prior)
frame t's initial disparity is then frame t - 1's output, averaged over s x s blocks to the 1/s grid,
moved into frame t's grid by the camera's motion between the two frames:

- *rotation* R = R_{t-1}ᵀ R_t (gyro, else poses): target pixel x_t takes the value at
  x_{t-1} ~ K_s R K_s⁻¹ x_t (the infinite homography at the grid's intrinsics K_s, bilinear,
  :func:`~mipstereo.fusion.compensation.rotation_grid`); a pixel whose source lies outside the
  previous view starts cold (0);
- *full motion* (``compensate="motion"``, camera poses): every previous pixel of disparity d > 0 is
  the point Z K_s⁻¹ x at depth Z = f b / d; it is moved into frame t's camera and written, with its
  new disparity f b / Z_t, onto the four grid pixels around its projection, the nearest point winning
  (a z-buffer); a pixel that receives no point starts cold (0);
- no motion known (neither gyro nor poses): the previous output in place.

The GRU's hidden state needs nothing here: when the ``hidden`` levels are fused, the decoder already
starts from their fused (filtered) value. Frame 0, and a frame after :meth:`WarmStart.reset`, starts cold.
A warm start of zeros is exactly the cold start (RAFT-Stereo's flow starts at 0).
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from mipstereo.fusion.compensation import level_intrinsics, rotation_grid, warp
from mipstereo.models.protocol import crop_padding, warm_start_stride_of

if TYPE_CHECKING:
    from mipstereo.data.sequence import Sequence
    from mipstereo.fusion.sequence import SequenceEstimator

__all__ = ["WARM_START_DEFAULT", "WarmStart", "checked_warm_start", "coarse_disparity", "move_disparity",
           "rotate_disparity", "sequence_motion"]

# Whether the causal path warm-starts a network that declares warm_start_stride unless told otherwise
# (benchmarks/raft_warm_start.py measures it).
WARM_START_DEFAULT = False

# (R, t) of frame t's camera in frame t-1's: X_prev = R X_t + t (t in m, None: rotation only), or None
Motion = tuple[np.ndarray, np.ndarray | None] | None


def checked_warm_start(model: torch.nn.Module, warm_start: bool | None, iters: int | None) -> tuple[bool, int | None]:
    """(warm start on, iterations) for ``model``: None takes :data:`WARM_START_DEFAULT` where the network
    supports it; True, or ``iters``, for a network that declares no ``warm_start_stride`` is a ValueError."""
    name = getattr(model, "name", type(model).__name__)
    supported = warm_start_stride_of(model) is not None
    if iters is not None and (isinstance(iters, bool) or int(iters) != iters or int(iters) < 1):
        raise ValueError(f"iters must be an integer >= 1, got {iters!r}")
    if (warm_start or iters is not None) and not supported:
        what = "a warm start" if warm_start else f"iters={iters}"
        raise ValueError(f"network {name!r} has no iterative decoder to give {what} (it declares no "
                         "warm_start_stride: its decode takes no iters= / init_disparity=); "
                         "use --no-warm-start and leave out --iters")
    on = (WARM_START_DEFAULT if warm_start is None else bool(warm_start)) and supported
    return on, (None if iters is None else int(iters))


def coarse_disparity(disparity: Tensor, stride: int) -> Tensor:
    """Disparity [B, H, W] px (H, W multiples of ``stride``) -> its mean over s x s blocks [B, H/s, W/s] px."""
    return F.avg_pool2d(disparity[:, None], stride)[:, 0]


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
    the input images. Each pixel with d > 0 is splatted onto the four grid pixels around its projection
    with its new disparity f b / Z_t, the nearest point winning; pixels that receive none are 0.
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
    for du in (0, 1):
        for dv in (0, 1):
            cu, cv = np.floor(u).astype(np.int64) + du, np.floor(v).astype(np.int64) + dv
            ok = (cu >= 0) & (cu < w) & (cv >= 0) & (cv < h)
            np.maximum.at(out, cv[ok] * w + cu[ok], disparity[ok])  # the nearest point (largest disparity) wins
    return torch.as_tensor(out.reshape(h, w), dtype=previous.dtype, device=previous.device)


def sequence_motion(seq: Sequence, full_motion: bool) -> Callable[[int], Motion]:
    """Frame index i -> the camera's motion from frame i-1 to i for a warm start: the poses' full motion when
    ``full_motion`` (and the sequence has poses), else the rotation (gyro, else poses), else None."""
    from mipstereo.fusion.priors import frame_rotations

    if full_motion and seq.poses is not None:
        R_world, p_world = seq.poses.R, seq.poses.p

        def pose_step(i: int) -> Motion:
            return R_world[i - 1].T @ R_world[i], R_world[i - 1].T @ (p_world[i] - p_world[i - 1])

        return pose_step
    rotations = frame_rotations(seq)
    if rotations is None:
        return lambda i: None
    return lambda i: (rotations[i - 1], None)


class WarmStart:
    """The warm start of one causal run: frame t-1's output at the 1/s grid, and the init it gives frame t.

    K: the input images' intrinsics [3, 3] (None: no motion, the previous output in place);
    fx_baseline: f b (px m), for full-motion steps.
    """

    def __init__(self, model: torch.nn.Module, K: np.ndarray | None, fx_baseline: float | None = None):
        stride = warm_start_stride_of(model)
        if stride is None:
            raise ValueError(f"network {getattr(model, 'name', type(model).__name__)!r} declares no warm_start_stride")
        self.stride = stride
        self.K_s = None if K is None else level_intrinsics(np.asarray(K, dtype=np.float64), stride)
        self.fx_baseline = fx_baseline
        self.previous: Tensor | None = None  # [h, w] input px

    def reset(self) -> None:
        """Forget the previous frame: the next one starts cold."""
        self.previous = None

    def init(self, motion: Motion) -> Tensor | None:
        """The next frame's init disparity [h, w] px (None: cold, the first frame); ``motion``: its camera's
        motion from the previous frame (:data:`Motion`; None: unknown, no move)."""
        if self.previous is None or motion is None or self.K_s is None:
            return self.previous
        R, t = motion
        if t is None:
            return rotate_disparity(self.previous, R, self.K_s)
        if self.fx_baseline is None:
            raise ValueError("a full-motion warm start needs fx_baseline (f b, px m)")
        return move_disparity(self.previous, R, t, self.K_s, self.fx_baseline)

    def record(self, disparity: Tensor) -> None:
        """The frame's output [H, W] px on the padded grid (H, W multiples of the stride) becomes the previous."""
        self.previous = coarse_disparity(disparity[None].detach(), self.stride)[0]

    def decode(self, estimator: SequenceEstimator, latent: Tensor, skips: dict, pad: tuple[int, int],
               motions: list[Motion], after: Future | None = None) -> np.ndarray:
        """A batch's (fused) codes [B, ...] -> disparity [B, H, W] px, frame by frame in order, each warm-started
        from the one before; ``motions[j]``: frame j's motion from the frame before it. ``after``: the previous
        batch's decode, waited for first (its last frame is this batch's first's previous)."""
        from mipstereo.fusion.stages import split_skips

        if after is not None:
            after.result()
        out = []
        for j, frame_skips in enumerate(split_skips(skips, latent.shape[0])):
            init = self.init(motions[j])
            with estimator._autocast():
                disparity = estimator.model.decode(latent[j:j + 1], frame_skips, iters=estimator.iters,
                                                   init_disparity=None if init is None else init[None])
            disparity = disparity.to(estimator.dtype)
            self.record(disparity[0])
            out.append(crop_padding(disparity, pad).cpu().numpy())
        return np.concatenate(out)
