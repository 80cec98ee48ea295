"""Evaluation metrics of the paper, plus temporal consistency.

Every metric takes numpy arrays, torch tensors (any device) or :class:`~mipstereo.data.sequence.LazyFrames`
and returns plain Python floats (or a numpy array per frame). Definitions (full text in docs/metrics.md):

* ``d1_all`` (paper: D1-all) -- % of valid ground-truth pixels whose error is > 3 px **and** > 5 % of the
  ground truth (the KITTI definition; both comparisons strict).
* ``epe`` (paper: Avg-all) -- mean absolute disparity error in px over valid ground-truth pixels.
  Both pool pixels over the whole sequence by default ("averaged over all ground truth pixels", Sec.
  "Evaluation on KITTI"); the tables use the pooled numbers.
* ``photometric_ssim`` / ``photometric_psnr`` (Sec. "Evaluation on ZED") -- warp the right image into
  the left view with the predicted disparity and compare it with the left image, on BT.601 luma 0--255.
* ``tepe`` -- temporal end-point error as DynamicStereo defines it; ``flicker`` -- frame-to-frame change
  of the prediction on static-looking pixels, for data without ground truth.

Work runs on the device of the prediction, a few frames at a time, so a sequence of any length (lazily
loaded or not) costs memory for a handful of frames only. Arithmetic is float64 when a disparity input
(prediction or ground truth) is float64 and float32 otherwise (SSIM then agrees with the float64 value
to ~1e-6); per-frame sums are combined across frames in float64. All metrics of a 256 x 512 frame cost
about 5 ms on two CPU cores (benchmarks/metrics_overhead.py).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

# Re-exported until fusion.py (the lead's) imports them from mipstereo.timing, their home.

__all__ = [
    "check_finite_prediction",
    "valid_mask",
    "d1_all",
    "epe",
    "warp_right_to_left",
    "luma",
    "luma_tensor",
    "photometric_ssim",
    "photometric_psnr",
    "tepe",
    "flicker",
    "evaluate_sequence",
    "D1_ABS_THRESHOLD_PX",
    "D1_REL_THRESHOLD",
    "SSIM_C1",
    "SSIM_C2",
    "PSNR_PEAK",
    "LUMA_WEIGHTS",
    "FLICKER_INTENSITY_THRESHOLD",
]

D1_ABS_THRESHOLD_PX = 3.0  # KITTI devkit tau(1): an outlier's error exceeds 3 px ...
D1_REL_THRESHOLD = 0.05  # ... and (tau(2)) exceeds 5 % of the ground-truth disparity
SSIM_C1 = (0.01 * 255.0) ** 2  # the paper's c1 = 0.01^2 on [0, 1] images, rescaled to 0--255
SSIM_C2 = (0.03 * 255.0) ** 2  # the paper's c2 = 0.03^2 on [0, 1] images, rescaled to 0--255
PSNR_PEAK = 255.0  # the paper's MAXI: 8-bit images
SSIM_WINDOW = 3  # the paper's 3x3 mean windows
# ITU-R BT.601 luma, as OpenCV's RGB2GRAY and PIL's "L": one grey image per frame makes SSIM 3x cheaper
# than per-channel SSIM and is the grey scale most image tools agree on.
LUMA_WEIGHTS = (0.299, 0.587, 0.114)
# Luma change (0--255) up to which flicker counts a pixel as static: a little above the noise of an
# 8-bit camera (sigma ~ 1-2 levels), so sensor noise alone rarely disqualifies a static pixel.
FLICKER_INTENSITY_THRESHOLD = 4.0
# Pixels processed at once (2**20 = 8 frames of 256 x 512): bounds memory, keeps the work vectorised.
_CHUNK_PIXELS = 1 << 20
_GREY_MID = 127.5  # SSIM moments are taken of (image - 127.5): 4x less float32 cancellation in variances


# ----------------------------------------------------------------------------------------------------
# input handling


def _device_of(x: Any) -> torch.device:
    return x.device if isinstance(x, torch.Tensor) else torch.device("cpu")


def _compute_dtype(*arrays: Any) -> torch.dtype:
    """float64 if any of ``arrays`` (numpy, torch or LazyFrames) is float64, else float32."""
    for x in arrays:
        dtype = getattr(x, "dtype", None)
        if dtype is torch.float64 or (isinstance(dtype, np.dtype) and dtype == np.float64):
            return torch.float64
    return torch.float32


def _to_tensor(x: Any, device: torch.device, dtype: torch.dtype | None) -> torch.Tensor:
    """``x`` as a tensor on ``device``; ``dtype=None`` keeps its dtype (used for masks)."""
    t = x.detach() if isinstance(x, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(np.asarray(x)))
    return t.to(device=device, dtype=dtype) if dtype is not None else t.to(device)


def _batched(x: Any, single: bool) -> Any:
    """Add a leading frame axis to a single frame; sequences pass through untouched."""
    if not single:
        return x
    return x[None] if isinstance(x, torch.Tensor) else np.asarray(x)[None]


def _disparity_frames(disparity: Any, name: str) -> tuple[Any, bool]:
    """(``disparity`` as [N, H, W], whether the input was a single [H, W] frame)."""
    ndim = len(disparity.shape)
    if ndim not in (2, 3):
        raise ValueError(f"{name} must be a disparity map [H, W] or a sequence [N, H, W], got shape "
                         f"{tuple(disparity.shape)}")
    return _batched(disparity, ndim == 2), ndim == 2


def _same_shape(x: Any, single: bool, reference: Any, name: str, ref_name: str) -> Any:
    x = _batched(x, single)
    if tuple(x.shape) != tuple(reference.shape):
        got, expected = tuple(x.shape)[single:], tuple(reference.shape)[single:]
        raise ValueError(f"{name} has shape {got}, expected {expected} (the shape of {ref_name})")
    return x


def _image_frames(image: Any, disparity: Any, single: bool, name: str) -> Any:
    """``image`` as [N, H, W] or [N, H, W, C] (C = 1 or 3) matching disparity [N, H, W]."""
    image = _batched(image, single)
    shape = tuple(image.shape)
    n, h, w = tuple(disparity.shape)
    ok = (len(shape) == 3 or (len(shape) == 4 and shape[3] in (1, 3))) and shape[:3] == (n, h, w)
    if not ok:
        if single:
            raise ValueError(f"{name} image must be [H, W] or [H, W, 1 or 3] with (H, W) = {(h, w)} of the "
                             f"disparity, got shape {shape[1:]}")
        raise ValueError(f"{name} images must be [N, H, W] or [N, H, W, 1 or 3] with (N, H, W) = "
                         f"{(n, h, w)} of the disparity, got shape {shape}")
    return image


def _image_tensor(
    image: Any, device: torch.device, dtype: torch.dtype, name: str, start: int
) -> torch.Tensor:
    """Images [n, H, W(, C)] on the 0--255 scale -> [n, H, W, C]; floats outside [0, 255] fail."""
    t = _to_tensor(image, device, None)
    if t.is_floating_point():
        lo, hi = float(t.min()), float(t.max())
        if not (np.isfinite(lo) and np.isfinite(hi)) or lo < 0.0 or hi > 255.0:
            raise ValueError(f"{name} images (frames {start}..{start + t.shape[0] - 1}) must be finite and "
                             f"on the 0-255 scale, got values in [{lo}, {hi}]")
    t = t.to(dtype)
    return t.unsqueeze(-1) if t.ndim == 3 else t


def _chunks(n: int, height: int, width: int) -> Iterator[tuple[int, int]]:
    step = max(1, _CHUNK_PIXELS // max(1, height * width))
    for start in range(0, n, step):
        yield start, min(n, start + step)


def _frame_sums(x: torch.Tensor) -> np.ndarray:
    """Sum over all but the leading axis: [n, ...] -> float64 numpy [n].

    Summed in the compute dtype (torch's cascade summation keeps float32 sums of a frame accurate to
    ~1e-7 and 0/1 counts exact below 2**24 px); frames are combined in float64 afterwards.
    """
    return x.flatten(1).sum(1).double().cpu().numpy()


def check_finite_prediction(disparity: torch.Tensor | np.ndarray, start: int = 0) -> None:
    """Raise ValueError naming the first frame of ``disparity`` ([n, H, W] or one [H, W] frame, frame
    index ``start`` onwards) with a NaN/inf pixel: ``evaluate`` and ``infer`` refuse such a prediction."""
    tensor = torch.as_tensor(np.asarray(disparity) if not isinstance(disparity, torch.Tensor) else disparity)
    _check_finite(tensor.reshape(1, *tensor.shape) if tensor.ndim == 2 else tensor, start)


def _check_finite(disparity: torch.Tensor, start: int) -> None:
    # one cheap reduction first: any NaN/inf makes the sum non-finite (the exact test runs only then)
    if bool(torch.isfinite(disparity.sum())):
        return
    bad = (~torch.isfinite(disparity)).flatten(1).sum(1)
    if bool(bad.any()):
        k = int(torch.nonzero(bad)[0, 0])
        raise ValueError(f"predicted disparity of frame {start + k} has {int(bad[k])} NaN/inf pixels; "
                         "a prediction must be finite everywhere")


def _ratio(total: np.ndarray, count: np.ndarray, reduction: str) -> float | np.ndarray:
    """Pooled total/count over the sequence, or per-frame ratios [N]; nan where the count is 0."""
    if reduction == "pooled":
        n = count.sum()
        return float(total.sum() / n) if n > 0 else float("nan")
    if reduction == "per_frame":
        return np.divide(total, count, out=np.full(total.shape, np.nan), where=count > 0)
    raise ValueError(f"reduction must be 'pooled' or 'per_frame', got {reduction!r}")


def _mean_or_per_frame(per_frame: np.ndarray, reduction: str) -> float | np.ndarray:
    if reduction == "mean":
        return float(np.mean(per_frame))
    if reduction == "per_frame":
        return per_frame
    raise ValueError(f"reduction must be 'mean' or 'per_frame', got {reduction!r}")


# ----------------------------------------------------------------------------------------------------
# building blocks on tensors


def valid_mask(gt: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
    """Pixels with ground truth: ``gt > 0`` and finite (0 or NaN mark missing GT, KITTI convention).

    Args:
        gt: ground-truth disparity [..., H, W] px (numpy array or tensor).
    Returns:
        bool mask of the same shape and kind.
    """
    # NaN fails both comparisons, so this is "finite and positive" at the cost of two comparisons
    if isinstance(gt, torch.Tensor):
        return (gt > 0) & (gt < float("inf"))
    gt = np.asarray(gt)
    with np.errstate(invalid="ignore"):
        return (gt > 0) & (gt < np.inf)


def warp_to_left(right: torch.Tensor, disparity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """right [n, C, H, W], finite disparity [n, H, W] px -> warped [n, C, H, W] (0 where invalid) and
    the valid mask [n, H, W] as 0/1 in the disparity's dtype."""
    n, _, h, w = right.shape
    x = torch.arange(w, dtype=disparity.dtype, device=disparity.device)
    y = torch.arange(h, dtype=disparity.dtype, device=disparity.device)
    x_src = x - disparity  # left pixel x shows the scene point that the right camera has at x - d
    valid = ((x_src >= 0) & (x_src <= w - 1)).to(disparity.dtype)
    # align_corners=True: -1 and +1 are the centres of the first and last pixel
    grid = torch.empty((n, h, w, 2), dtype=right.dtype, device=right.device)
    grid[..., 0] = x_src * (2.0 / max(w - 1, 1)) - 1.0
    grid[..., 1] = (y * (2.0 / max(h - 1, 1)) - 1.0).view(1, h, 1)
    warped = F.grid_sample(right, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return warped.mul_(valid.unsqueeze(1)), valid


def box_mean3(x: torch.Tensor) -> torch.Tensor:
    """Mean over each full 3x3 window: [..., H, W] -> [..., H - 2, W - 2].

    Separable sums of shifted views: several times faster on CPU than avg_pool2d.
    """
    rows = x[..., :-2, :] + x[..., 1:-1, :]
    rows += x[..., 2:, :]
    out = rows[..., :-2] + rows[..., 1:-1]
    out += rows[..., 2:]
    return out.div_(9.0)


def _all3(mask: torch.Tensor) -> torch.Tensor:
    """1 where all of a full 3x3 window is 1: 0/1 mask [..., H, W] -> [..., H - 2, W - 2]."""
    rows = mask[..., :-2, :] * mask[..., 1:-1, :] * mask[..., 2:, :]
    return rows[..., :-2] * rows[..., 1:-1] * rows[..., 2:]


def _ssim_map(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """SSIM of 3x3 mean windows with population (co)variances: [..., H, W] -> [..., H - 2, W - 2].

    Output (i, j) belongs to input pixel (i + 1, j + 1), the centre of its window.
    """
    xc, yc = x - _GREY_MID, y - _GREY_MID  # (co)variances are shift-invariant; centring keeps them precise
    mx, my = box_mean3(xc), box_mean3(yc)  # centred means
    # var_x + var_y (only their sum is used) and cov; addcmul fuses a product into each subtraction
    var_sum = box_mean3(torch.addcmul(xc * xc, yc, yc)).addcmul_(mx, mx, value=-1).addcmul_(my, my, value=-1)
    cov = box_mean3(xc * yc).addcmul_(mx, my, value=-1)
    mx += _GREY_MID
    my += _GREY_MID
    c1 = torch.tensor(SSIM_C1, dtype=x.dtype, device=x.device)
    num = torch.addcmul(c1, mx, my, value=2.0).mul_(cov.mul_(2.0).add_(SSIM_C2))
    den = torch.addcmul(c1, mx, mx).addcmul_(my, my).mul_(var_sum.add_(SSIM_C2))
    return num.div_(den)


def luma_tensor(images: torch.Tensor, channel_dim: int = -1) -> torch.Tensor:
    """BT.601 luma along ``channel_dim``, which is dropped: [..., 3 (RGB) or 1 (grey), ...] -> [..., ...].

    The one luma of the project (metrics, training's colour jitter, :func:`luma`); any value range.
    """
    if images.shape[channel_dim] == 1:
        return images.select(channel_dim, 0)
    if images.shape[channel_dim] != 3:
        raise ValueError(f"luma needs 3 (RGB) or 1 (grey) channels on axis {channel_dim}, got {tuple(images.shape)}")
    weights = torch.tensor(LUMA_WEIGHTS, dtype=images.dtype, device=images.device)
    return images.movedim(channel_dim, -1) @ weights


def luma(image: Any) -> np.ndarray:
    """BT.601 luma of RGB images: [..., H, W, 3] (0--255) -> float [..., H, W]; grey [..., H, W] passes.

    The grey scale every photometric metric here is computed on.
    """
    a = np.asarray(image, dtype=np.float64)
    if a.ndim >= 3 and a.shape[-1] == 3:
        return luma_tensor(torch.from_numpy(a)).numpy()
    return a


# ----------------------------------------------------------------------------------------------------
# the one pass over a sequence that every metric uses


def _sequence_counts(
    pred: Any,
    *,
    gt: Any | None = None,
    valid: Any | None = None,
    left: Any | None = None,
    right: Any | None = None,
    ssim: bool = False,
    pairs: bool = False,
    intensity_threshold: float = FLICKER_INTENSITY_THRESHOLD,
) -> dict[str, np.ndarray]:
    """Per-frame [N] and per-pair [N - 1] sums and counts of every metric the inputs allow.

    Frames are visited once, in chunks; the last frame of a chunk is carried over for the pair (t, t+1)
    that straddles two chunks. Keys: count/outliers/abs_err (with gt); sq_err/photo_count and
    ssim_sum/ssim_count (with left and right; SSIM only if ``ssim``); tepe_sum/tepe_count (pairs and gt);
    flicker_sum/flicker_count (pairs).
    """
    pred, single = _disparity_frames(pred, "pred")
    n, h, w = tuple(pred.shape)
    if gt is not None:
        gt = _same_shape(gt, single, pred, "gt", "pred")
    if valid is not None:
        valid = _same_shape(valid, single, pred, "valid", "pred")
    if left is not None:
        left = _image_frames(left, pred, single, "left")
    if right is not None:
        right = _image_frames(right, pred, single, "right")
    photometric = left is not None and right is not None
    if photometric and ssim and (h < SSIM_WINDOW or w < SSIM_WINDOW):
        raise ValueError(f"SSIM needs images of at least {SSIM_WINDOW}x{SSIM_WINDOW} px, got {h}x{w}")
    if pairs and n < 2:
        raise ValueError(f"temporal metrics need a sequence [N, H, W] of N >= 2 frames, got shape "
                         f"{tuple(pred.shape)[single:]}")
    device, dtype = _device_of(pred), _compute_dtype(pred, gt)
    keys = ["count", "outliers", "abs_err"] if gt is not None else []
    keys += ["sq_err", "photo_count", "ssim_sum", "ssim_count"] if photometric else []
    out = {k: np.zeros(n) for k in keys}
    pair_keys = ("tepe_sum", "tepe_count", "flicker_sum", "flicker_count")
    out.update({k: np.zeros(max(n - 1, 0)) for k in pair_keys})
    carry: dict[str, torch.Tensor] = {}
    for a, b in _chunks(n, h, w):
        cur = {"p": _to_tensor(pred[a:b], device, dtype)}
        _check_finite(cur["p"], a)
        if gt is not None:
            cur.update(_gt_frame_stats(cur["p"], gt[a:b], None if valid is None else valid[a:b], out, a,
                                       keep=pairs))
        if left is not None:
            cur["luma"] = luma_tensor(_image_tensor(left[a:b], device, dtype, "left", a))
        if photometric:
            right_luma = luma_tensor(_image_tensor(right[a:b], device, dtype, "right", a))
            _photometric_frame_stats(cur["luma"], right_luma, cur["p"], ssim, out, a)
        if pairs:
            if carry:  # the pair (a - 1, a) straddles two chunks
                straddle = {k: torch.cat((carry[k], v[:1])) for k, v in cur.items()}
                _pair_stats(straddle, intensity_threshold, out, a - 1)
            _pair_stats(cur, intensity_threshold, out, a)
            carry = {k: v[-1:] for k, v in cur.items()}
    return out


def _gt_frame_stats(
    p: torch.Tensor, gt: Any, valid: Any | None, out: dict[str, np.ndarray], a: int, keep: bool
) -> dict[str, torch.Tensor]:
    """D1/EPE sums of frames a.. into ``out``; with ``keep``, returns the GT (0 where invalid) and its
    0/1 mask for the pair statistics."""
    g = _to_tensor(gt, p.device, p.dtype)
    # missing GT (0, NaN, inf, negative) becomes 0, so that the mask is sign(g) and no NaN leaks
    g = torch.nan_to_num(g, nan=0.0, posinf=0.0, neginf=0.0).clamp_(min=0.0)
    if valid is not None:
        g *= _to_tensor(valid, p.device, None).bool().to(p.dtype)
    mask = torch.sign(g)  # 0/1 floats: cheaper than bool masks on CPU
    err = (p - g).abs_().mul_(mask)
    # KITTI devkit: E > tau(1) & E ./ |D_gt| > tau(2), both strict, i.e. E > max(3, 0.05 gt);
    # err = 0 where GT is missing, never above 3
    outlier = err > (g * D1_REL_THRESHOLD).clamp_(min=D1_ABS_THRESHOLD_PX)
    b = a + p.shape[0]
    out["count"][a:b] = _frame_sums(mask)
    out["outliers"][a:b] = _frame_sums(outlier)
    out["abs_err"][a:b] = _frame_sums(err)
    return {"g": g, "mask": mask} if keep else {}


def _photometric_frame_stats(
    left: torch.Tensor, right: torch.Tensor, p: torch.Tensor, ssim: bool, out: dict[str, np.ndarray], a: int
) -> None:
    """Squared-error and SSIM sums of frames a.. (luma [n, H, W], disparity [n, H, W]) into ``out``."""
    warped, valid = warp_to_left(right.unsqueeze(1), p)
    warped = warped[:, 0]
    b = a + p.shape[0]
    diff = warped - left
    out["sq_err"][a:b] = _frame_sums(diff.mul_(diff).mul_(valid))
    out["photo_count"][a:b] = _frame_sums(valid)
    if ssim:
        window_ok = _all3(valid)  # all 9 pixels of the window were filled by the warp
        out["ssim_sum"][a:b] = _frame_sums(_ssim_map(warped, left).mul_(window_ok))
        out["ssim_count"][a:b] = _frame_sums(window_ok)


def _pair_stats(frames: dict[str, torch.Tensor], intensity_threshold: float, out: dict[str, np.ndarray],
                first: int) -> None:
    """TEPE and flicker sums of the pairs (first + k, first + k + 1) of ``frames`` [m, ...] into ``out``."""
    p = frames["p"]
    if p.shape[0] < 2:
        return
    end = first + p.shape[0] - 1
    dp = p[:-1] - p[1:]
    if "g" in frames:
        g, mask = frames["g"], frames["mask"]
        both = mask[:-1] * mask[1:]
        out["tepe_sum"][first:end] = _frame_sums((dp - (g[:-1] - g[1:])).abs_().mul_(both))
        out["tepe_count"][first:end] = _frame_sums(both)
    change = dp.abs_()
    if "luma" in frames:
        lum = frames["luma"]
        static = (lum[1:] - lum[:-1]).abs_() <= intensity_threshold
        out["flicker_sum"][first:end] = _frame_sums(change.mul_(static))
        out["flicker_count"][first:end] = _frame_sums(static)
    else:
        out["flicker_sum"][first:end] = _frame_sums(change)
        out["flicker_count"][first:end] = float(change[0].numel())


def _psnr(counts: dict[str, np.ndarray]) -> np.ndarray:
    mse = _ratio(counts["sq_err"], counts["photo_count"], "per_frame")
    with np.errstate(divide="ignore"):
        return 10.0 * np.log10(PSNR_PEAK**2 / mse)


# ----------------------------------------------------------------------------------------------------
# public metrics


def d1_all(pred: Any, gt: Any, valid: Any | None = None, reduction: str = "pooled") -> float | np.ndarray:
    """D1-all: percentage (0--100) of valid GT pixels with error > 3 px **and** > 5 % of the GT.

    An error of exactly 3 px (or exactly 5 %) is not an outlier. A pixel counts if ``valid_mask(gt)``
    holds and, when given, ``valid``.

    Args:
        pred: predicted disparity [H, W] or [N, H, W] px; must be finite.
        gt: ground-truth disparity, same shape; 0 / NaN = no ground truth.
        valid: optional extra bool mask, same shape (e.g. non-occluded pixels).
        reduction: ``"pooled"`` -- outliers over all valid pixels of the sequence, as the KITTI devkit
            and the paper's tables count; ``"per_frame"`` -- an array [N] (nan for a frame without GT).
    Returns:
        percent: a float (pooled; nan if no pixel is valid) or an array [N].
    """
    counts = _sequence_counts(pred, gt=gt, valid=valid)
    return _ratio(100.0 * counts["outliers"], counts["count"], reduction)


def epe(pred: Any, gt: Any, valid: Any | None = None, reduction: str = "pooled") -> float | np.ndarray:
    """Avg-all end-point error: mean |pred - gt| in px over valid GT pixels.

    Arguments and reductions as :func:`d1_all`; returns px (a float, or an array [N] per frame).
    """
    counts = _sequence_counts(pred, gt=gt, valid=valid)
    return _ratio(counts["abs_err"], counts["count"], reduction)


def warp_right_to_left(right: Any, disparity: Any) -> tuple[Any, Any]:
    """Synthesise the left view by sampling the right image at (x - d, y), bilinearly.

    Pixels whose source ``x - d`` falls outside ``[0, W - 1]`` (the warp left them empty) or whose
    disparity is not finite are invalid and set to 0.

    Args:
        right: right image [H, W], [H, W, C], [N, H, W] or [N, H, W, C] (C = 1 or 3, any numeric dtype).
        disparity: left-view disparity [H, W] or [N, H, W] px.
    Returns:
        (warped, valid): warped image in the layout of ``right`` (float64 if ``right`` or ``disparity``
        is float64, else float32) and valid bool [(N,) H, W]; numpy arrays, or tensors on the
        disparity's device when an input is a tensor.
    """
    disparity_b, single = _disparity_frames(disparity, "disparity")
    right_b = _image_frames(right, disparity_b, single, "right")
    device, dtype = _device_of(disparity_b), _compute_dtype(disparity_b, right_b)
    r = _to_tensor(right_b, device, dtype)
    r = (r.unsqueeze(-1) if r.ndim == 3 else r).permute(0, 3, 1, 2)  # grid_sample wants [n, C, H, W]
    d = _to_tensor(disparity_b, device, dtype)
    finite = torch.isfinite(d)
    warped, valid = warp_to_left(r, torch.where(finite, d, 0.0))
    valid = (valid > 0) & finite
    warped = warped.permute(0, 2, 3, 1).mul_(valid.unsqueeze(-1))
    if len(right_b.shape) == 3:
        warped = warped[..., 0]
    if single:
        warped, valid = warped[0], valid[0]
    if isinstance(disparity, torch.Tensor) or isinstance(right, torch.Tensor):
        return warped, valid
    return warped.cpu().numpy(), valid.cpu().numpy()


def photometric_ssim(left: Any, right: Any, disparity: Any, reduction: str = "mean") -> float | np.ndarray:
    """SSIM between the left image and the right image warped by ``disparity`` (paper, Sec. ZED).

    Both images are reduced to BT.601 luma (0--255, :func:`luma`). SSIM at a pixel uses its 3x3 window:
    mean, population variance and covariance (weights 1/9), C1 = (0.01 * 255)^2, C2 = (0.03 * 255)^2.
    A frame's score is the mean over the pixels whose whole 3x3 window is valid after the warp (so the
    image border never counts); with every pixel valid this equals ``skimage.metrics.
    structural_similarity(luma_l, luma_r, win_size=3, gaussian_weights=False,
    use_sample_covariance=False, data_range=255)``.

    Args:
        left, right: images [H, W, 3] / [H, W] or [N, H, W, 3] / [N, H, W] on the 0--255 scale.
        disparity: left-view disparity [H, W] or [N, H, W] px.
        reduction: ``"mean"`` -- mean of the per-frame scores; ``"per_frame"`` -- an array [N] (nan for
            a frame without a valid window).
    """
    counts = _sequence_counts(disparity, left=left, right=right, ssim=True)
    return _mean_or_per_frame(_ratio(counts["ssim_sum"], counts["ssim_count"], "per_frame"), reduction)


def photometric_psnr(left: Any, right: Any, disparity: Any, reduction: str = "mean") -> float | np.ndarray:
    """PSNR = 10 log10(255^2 / MSE) in dB between the left image and the warped right image.

    On BT.601 luma like :func:`photometric_ssim`; the MSE runs over the pixels valid after the warp. A
    frame whose valid pixels match exactly scores inf. Arguments as :func:`photometric_ssim`.
    """
    counts = _sequence_counts(disparity, left=left, right=right)
    return _mean_or_per_frame(_psnr(counts), reduction)


def tepe(pred: Any, gt: Any, valid: Any | None = None, reduction: str = "pooled") -> float | np.ndarray:
    """Temporal end-point error: mean |(d̂_t - d̂_{t+1}) - (d_t - d_{t+1})| in px.

    Differences are taken at the same pixel of consecutive frames (no motion compensation, as in
    DynamicStereo) over pixels with valid GT in both frames (and ``valid`` in both, when given).

    Args:
        pred, gt: predicted / ground-truth disparity [N, H, W] px, N >= 2.
        valid: optional extra bool mask [N, H, W].
        reduction: ``"pooled"`` -- over all counted pixels of all pairs, as DynamicStereo pools a
            sequence; ``"per_frame"`` -- an array [N - 1], entry t for the pair (t, t + 1).
    """
    counts = _sequence_counts(pred, gt=gt, valid=valid, pairs=True)
    return _ratio(counts["tepe_sum"], counts["tepe_count"], reduction)


def flicker(
    pred: Any,
    left: Any | None = None,
    intensity_threshold: float = FLICKER_INTENSITY_THRESHOLD,
    reduction: str = "pooled",
) -> float | np.ndarray:
    """Flicker: mean |d̂_{t+1} - d̂_t| in px over pixels whose left image barely changed.

    With ``left``, a pixel of the pair (t, t + 1) counts when its luma (0--255) changed by at most
    ``intensity_threshold``: where the image did not change, most likely the scene seen there did not
    move either, so a change of the prediction is flicker. Without ``left`` every pixel counts, which
    also measures true disparity change from motion -- then compare only methods on the same data.

    Limits: it measures stability, not accuracy (a constant, wrong prediction scores 0; read it beside
    D1/EPE or SSIM/PSNR); a camera moving over a textureless surface passes the luma test although the
    true disparity there changes a little; lighting changes (auto-exposure) shrink the static set.

    Args:
        pred: predicted disparity [N, H, W] px, N >= 2.
        left: optional left images [N, H, W, 3] or [N, H, W] on the 0--255 scale.
        intensity_threshold: luma change (0--255) up to which a pixel counts as static.
        reduction: ``"pooled"`` (all counted pixels of all pairs) or ``"per_frame"`` ([N - 1], nan for
            a pair without a static pixel).
    """
    counts = _sequence_counts(pred, left=left, pairs=True, intensity_threshold=intensity_threshold)
    return _ratio(counts["flicker_sum"], counts["flicker_count"], reduction)


def evaluate_sequence(
    pred: Any,
    left: Any | None = None,
    right: Any | None = None,
    gt: Any | None = None,
    valid: Any | None = None,
) -> dict[str, float | None]:
    """All metrics of one sequence in one pass: ``{"d1_all", "epe", "ssim", "psnr", "tepe", "flicker"}``.

    d1_all (%) and epe (px) pooled over the sequence; ssim and psnr (dB) means of per-frame scores;
    tepe and flicker (px) pooled over consecutive pairs, flicker restricted to static-looking pixels
    when ``left`` is given. A metric is None where its data are absent: d1_all/epe/tepe need ``gt``,
    ssim/psnr need ``left`` and ``right``, tepe/flicker need N >= 2.

    Args:
        pred: predicted disparity [N, H, W] (or [H, W]) px.
        left, right: images [N, H, W, 3] or [N, H, W] on the 0--255 scale, or None.
        gt: ground-truth disparity [N, H, W] px (0 / NaN = missing), or None.
        valid: optional extra bool mask [N, H, W] for the GT metrics.
    """
    n_frames = pred.shape[0] if len(pred.shape) == 3 else 1
    photometric = left is not None and right is not None
    counts = _sequence_counts(pred, gt=gt, valid=valid, left=left, right=right, ssim=photometric,
                              pairs=n_frames >= 2)
    result: dict[str, float | None] = dict.fromkeys(("d1_all", "epe", "ssim", "psnr", "tepe", "flicker"))
    if gt is not None:
        result["d1_all"] = _ratio(100.0 * counts["outliers"], counts["count"], "pooled")
        result["epe"] = _ratio(counts["abs_err"], counts["count"], "pooled")
    if photometric:
        result["ssim"] = float(np.mean(_ratio(counts["ssim_sum"], counts["ssim_count"], "per_frame")))
        result["psnr"] = float(np.mean(_psnr(counts)))
    if n_frames >= 2:
        if gt is not None:
            result["tepe"] = _ratio(counts["tepe_sum"], counts["tepe_count"], "pooled")
        result["flicker"] = _ratio(counts["flicker_sum"], counts["flicker_count"], "pooled")
    return result
