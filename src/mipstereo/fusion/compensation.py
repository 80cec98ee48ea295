"""Motion compensation: move a fused level's state from one frame's pixel grid into the next.

A camera that only rotates (``compensate="rotation"``) by R = R_{t-1}ᵀ R_t maps the ray through
pixel x_t of frame t to pixel x_{t-1} ~ K R K⁻¹ x_t of frame t-1 (the infinite homography; exact
for points at infinity and for pure rotation). For a level of stride s the same map holds with the
level's intrinsics K_s, whose pixel (i, j) is centred on image pixel ((j + ½)s − ½, (i + ½)s − ½).

:func:`rotation_grid` gives, for every pixel of the target grid, where to sample the source grid
(``grid_sample`` coordinates) and whether that point lies inside the source image; :func:`warp`
samples bilinearly. A camera that also translates (``compensate="motion"``) moves a pixel by its
depth: target pixel x with depth Z is the point X = Z K_s⁻¹ x̃, seen by the source camera at
R X + t (:func:`motion_grid`); a point the source frame saw hidden behind a nearer surface
(a disocclusion) restarts from the prior, as does one outside the view. What the engine does with
them is written down in docs/fusion.md.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["LevelWarps", "FrameMotion", "level_intrinsics", "level_warps", "rotation_grid", "motion_grid",
           "level_motion_warps", "level_depth", "relative_motion", "warp", "OCCLUSION_TOLERANCE"]

# compensate "motion": a target pixel whose point lies this much (relative) behind the surface the source
# frame saw at its projection was hidden there (a disocclusion) and restarts from the prior.
OCCLUSION_TOLERANCE = 0.1


@dataclass
class LevelWarps:
    """Per-frame warps of one level for motion compensation.

    forward[t]: (grid [1, h, w, 2], inside [h, w]) sampling frame t-1's grid at frame t's pixels
    (t = 1..N-1; index 0 unused). backward[t]: sampling frame t+1's grid at frame t's pixels
    (t = 0..N-2), for the smoother. A third element, a disparity scale [h, w], resamples the
    channels of a level whose channels are a disparity axis (:func:`level_motion_warps`).
    """

    forward: list[tuple[Tensor, Tensor] | None]
    backward: list[tuple[Tensor, Tensor] | None]


def level_intrinsics(K: np.ndarray, stride: int) -> np.ndarray:
    """Intrinsics [3, 3] of a feature map of stride ``stride`` px over an image with intrinsics ``K``."""
    s = float(stride)
    K_s = np.array(K, dtype=np.float64, copy=True)
    K_s[0, 0] /= s
    K_s[1, 1] /= s
    K_s[0, 2] = (K[0, 2] + 0.5) / s - 0.5
    K_s[1, 2] = (K[1, 2] + 0.5) / s - 0.5
    return K_s


def rotation_grid(R: np.ndarray, K_s: np.ndarray, height: int, width: int, device: torch.device,
                  dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """Where each pixel of the target grid samples the source grid, for a camera rotation.

    Args:
        R: rotation [3, 3] from the target camera to the source camera (R_srcᵀ R_tgt for
            camera-to-world orientations): a target ray r maps to the source ray R r.
        K_s: the level's intrinsics [3, 3]; height, width: the level's size in pixels.

    Returns:
        grid [1, h, w, 2] in ``grid_sample`` coordinates (align_corners=False) and inside [h, w] bool:
        the sample point lies within the source image (the area of its pixels, [-½, w-½] x [-½, h-½]).
    """
    H = K_s @ np.asarray(R, dtype=np.float64) @ np.linalg.inv(K_s)
    ys, xs = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    points = H @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = points[0] / points[2], points[1] / points[2]
    ahead = points[2] > 0
    # inside the source image's extent: pixel centres 0..w-1 cover [-0.5, w - 0.5]
    inside = ahead & (u >= -0.5) & (u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5)
    u, v = np.where(ahead, u, -10.0), np.where(ahead, v, -10.0)
    grid = np.stack([(2.0 * u + 1.0) / width - 1.0, (2.0 * v + 1.0) / height - 1.0], axis=-1)
    grid = torch.as_tensor(grid.reshape(1, height, width, 2), device=device, dtype=dtype)
    return grid, torch.as_tensor(inside.reshape(height, width), device=device)


def warp(field: Tensor, grid: Tensor) -> Tensor:
    """Sample ``field`` [..., h, w] bilinearly at ``grid`` [1, h', w', 2] -> [..., h', w'].

    Points within half a pixel outside the outermost pixel centres take the edge value (border
    padding); points further out are outside the view and masked by the caller.
    """
    lead = field.shape[:-2]
    flat = field.reshape(1, -1, *field.shape[-2:])
    out = F.grid_sample(flat, grid.to(flat.dtype), mode="bilinear", padding_mode="border", align_corners=False)
    return out.reshape(*lead, *out.shape[-2:])


def level_warps(rotations: np.ndarray, K: np.ndarray, stride: int, height: int, width: int,
                device: torch.device, dtype: torch.dtype) -> LevelWarps:
    """The warps of a level of ``stride`` px and size (height, width) over a sequence whose
    consecutive frames are related by ``rotations`` R_{t-1}ᵀ R_t [N-1, 3, 3]; ``K``: the image's
    intrinsics [3, 3]. A rotation that is exactly the identity gives no warp (None)."""
    K_s = level_intrinsics(K, stride)

    def grid(R: np.ndarray) -> tuple[Tensor, Tensor] | None:
        if np.array_equal(R, np.eye(3)):
            return None
        return rotation_grid(R, K_s, height, width, device, dtype)

    rotations = np.asarray(rotations, dtype=np.float64)
    return LevelWarps([None, *(grid(R) for R in rotations)], [*(grid(R.T) for R in rotations), None])


def _pixel_rays(K_s: np.ndarray, height: int, width: int) -> np.ndarray:
    """K_s⁻¹ x̃ for every pixel, [3, h·w] (row-major)."""
    ys, xs = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    return np.linalg.inv(K_s) @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])


def motion_grid(depth_tgt: np.ndarray, depth_src: np.ndarray, R: np.ndarray, t: np.ndarray, K_s: np.ndarray,
                device: torch.device, dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor]:
    """Where each pixel of the target grid samples the source grid, for a camera that moved.

    Args:
        depth_tgt, depth_src: depth [h, w] m of the target and source frames at the level's
            resolution; 0 = unknown or at infinity (the pixel then moves by the rotation alone).
        R, t: the target camera's points in the source camera: X_src = R X_tgt + t (R [3, 3],
            t [3] m; for camera-to-world poses R = R_srcᵀ R_tgt, t = R_srcᵀ (p_tgt − p_src)).
        K_s: the level's intrinsics [3, 3].

    Returns:
        grid [1, h, w, 2] (``grid_sample`` coordinates, align_corners=False); inside [h, w] bool: the
        point is in front of the source camera, within its image, and was not hidden there behind a
        surface nearer by more than :data:`OCCLUSION_TOLERANCE` of its depth; and disparity_scale
        [h, w]: the point's depth in the target over its depth in the source (its disparity in the
        source is its target disparity times this; 1 where the depth is unknown).
    """
    height, width = depth_tgt.shape
    rays = _pixel_rays(K_s, height, width)
    z = np.asarray(depth_tgt, dtype=np.float64).ravel()
    finite = z > 0
    R, t = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64).reshape(3, 1)
    points = np.where(finite, R @ (rays * np.where(finite, z, 1.0)) + t, R @ rays)  # a direction at infinity
    projected = K_s @ points
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = projected[0] / projected[2], projected[1] / projected[2]
    ahead = points[2] > 0
    inside = ahead & (u >= -0.5) & (u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5)
    nearest_v = np.clip(np.rint(np.where(inside, v, 0)), 0, height - 1).astype(int)
    nearest_u = np.clip(np.rint(np.where(inside, u, 0)), 0, width - 1).astype(int)
    seen = np.asarray(depth_src, dtype=np.float64)[nearest_v, nearest_u]
    hidden = finite & (seen > 0) & (seen < (1.0 - OCCLUSION_TOLERANCE) * points[2])
    inside &= ~hidden
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(finite & ahead, z / np.where(ahead, points[2], 1.0), 1.0)
    u, v = np.where(ahead, u, -10.0), np.where(ahead, v, -10.0)
    grid = np.stack([(2.0 * u + 1.0) / width - 1.0, (2.0 * v + 1.0) / height - 1.0], axis=-1)
    grid = torch.as_tensor(grid.reshape(1, height, width, 2), device=device, dtype=dtype)
    return (grid, torch.as_tensor(inside.reshape(height, width), device=device),
            torch.as_tensor(scale.reshape(height, width), device=device, dtype=dtype))


def level_depth(disparity_px: np.ndarray, fx_baseline: float, stride: int, height: int, width: int) -> np.ndarray:
    """Depth [h, w] m of a level of ``stride`` px and size (h, w) from a frame's disparity [H, W] px
    (the image, before padding: the padded rows and columns repeat the last ones, as the images'
    padding does): each level pixel averages the disparity of the s x s image pixels it covers;
    0 where that is not positive (unknown)."""
    d = np.asarray(disparity_px, dtype=np.float64)
    padded = np.pad(d, ((0, max(0, height * stride - d.shape[0])), (0, max(0, width * stride - d.shape[1]))),
                    mode="edge")[:height * stride, :width * stride]
    mean = padded.reshape(height, stride, width, stride).mean(axis=(1, 3))
    with np.errstate(divide="ignore"):
        return np.where(mean > 0, fx_baseline / np.where(mean > 0, mean, 1.0), 0.0)


def relative_motion(R_src: np.ndarray, p_src: np.ndarray, R_tgt: np.ndarray, p_tgt: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(R [3, 3], t [3] m) with X_src = R X_tgt + t, from two camera-to-world poses (rotation [3, 3],
    position [3] m): R = R_srcᵀ R_tgt, t = R_srcᵀ (p_tgt − p_src)."""
    R_src = np.asarray(R_src, dtype=np.float64)
    return R_src.T @ np.asarray(R_tgt, dtype=np.float64), R_src.T @ (np.asarray(p_tgt, dtype=np.float64)
                                                                    - np.asarray(p_src, dtype=np.float64))


def level_motion_warps(depths: np.ndarray, R_world: np.ndarray, p_world: np.ndarray, K: np.ndarray, stride: int,
                       device: torch.device, dtype: torch.dtype, disparity_axis: bool = False) -> LevelWarps:
    """The warps of a level over a sequence whose frame t has depth ``depths[t]`` [h, w] m (at the level's
    resolution, see :func:`level_depth`) and camera-to-world pose (``R_world[t]`` [3, 3], ``p_world[t]``
    [3] m); ``K``: the image's intrinsics. Frames that did not move give no warp (None).

    ``disparity_axis``: the level's channels are disparity hypotheses (a cost volume's, channel c at
    disparity proportional to c): each warp then also carries the disparity scale of
    :func:`motion_grid`, by which the engine resamples the channels of a moved state."""
    K_s = level_intrinsics(K, stride)

    def grid(tgt: int, src: int) -> tuple[Tensor, Tensor] | None:
        if np.array_equal(R_world[src], R_world[tgt]) and np.array_equal(p_world[src], p_world[tgt]):
            return None  # the same pose (R_srcᵀ R_tgt need not round to the identity exactly)
        R, t = relative_motion(R_world[src], p_world[src], R_world[tgt], p_world[tgt])
        if np.array_equal(R, np.eye(3)) and not np.any(t):
            return None
        grid, inside, scale = motion_grid(depths[tgt], depths[src], R, t, K_s, device, dtype)
        return (grid, inside, scale) if disparity_axis else (grid, inside)

    n = len(depths)
    return LevelWarps([None, *(grid(i, i - 1) for i in range(1, n))], [*(grid(i, i + 1) for i in range(n - 1)), None])


class FrameMotion:
    """compensate "motion" one frame at a time (``SequenceEstimator.iter_frames``, ``StreamingEstimator``): each
    level's depth from the frame's own disparity (:func:`level_depth`) and its warp from the previous frame
    (:func:`level_motion_warps`), the previous frame's depths and pose remembered.

    strides: level name -> stride px; disparity_levels: the levels whose channels are a disparity axis;
    K: the image's intrinsics [3, 3]; fx_baseline: f b (px m) of the rectified pair.
    """

    def __init__(self, strides: Mapping[str, int], disparity_levels: Collection[str], K: np.ndarray,
                 fx_baseline: float):
        self.strides, self.disparity_levels = dict(strides), tuple(disparity_levels)
        self.K, self.fx_baseline = np.asarray(K, dtype=np.float64), float(fx_baseline)
        self.reset()

    def reset(self) -> None:
        """Forget the previous frame: the next one has no warp."""
        self.previous: dict[str, np.ndarray] = {}  # level name -> depth [h, w] m
        self.pose: tuple[np.ndarray, np.ndarray] | None = None  # (R [3, 3], p [3] m), camera to world

    def warps(self, disparity: np.ndarray, frame: Mapping[str, Tensor], R: np.ndarray, p: np.ndarray
              ) -> dict[str, tuple]:
        """The frame's warp from the previous frame per level (none for the first frame, nor where the camera
        did not move). ``disparity``: the frame's own (unfused) disparity [H, W] px; ``frame``: level name ->
        its observation [C, h, w]; R [3, 3], p [3] m: its camera-to-world pose."""
        pose = (np.asarray(R, dtype=np.float64), np.asarray(p, dtype=np.float64))
        out = {}
        for name, y in frame.items():
            stride, (h, w) = self.strides[name], y.shape[-2:]
            depth = level_depth(disparity, self.fx_baseline, stride, h, w)
            if self.pose is not None and name in self.previous:
                grid = level_motion_warps(np.stack([self.previous[name], depth]), np.stack([self.pose[0], pose[0]]),
                                          np.stack([self.pose[1], pose[1]]), self.K, stride, y.device, y.dtype,
                                          disparity_axis=name in self.disparity_levels).forward[1]
                if grid is not None:
                    out[name] = grid
            self.previous[name] = depth
        self.pose = pose
        return out
