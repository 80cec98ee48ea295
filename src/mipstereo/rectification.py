"""How well a stereo pair is rectified: the vertical offset of the right view against the left.

In a rectified pair a scene point lies on the same row in both views. A rig whose calibration is
slightly off leaves a vertical offset, which costs every matcher points of D1: on Middlebury's Aloe
and Motorcycle 1 px raises SGBM's by 3-7, the DispNetC models' (trained on exactly rectified pairs)
by 4-23 and the default model's (trained with the right view jittered vertically) by 1.4-3.5
(benchmarks/RESULTS.md, "Real pairs"). :func:`vertical_offset`
measures it: corners of the left view (Shi-Tomasi) are tracked into the right view by pyramidal
Lucas-Kanade (OpenCV), which follows the large horizontal disparity and gives each track a
sub-pixel vertical component; tracks that do not come back to their corner when tracked from right
to left are dropped, and the offset is the median of the rest.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["VerticalOffset", "vertical_offset", "rectification_warning", "shifted_down", "WARN_OFFSET_PX"]

WARN_OFFSET_PX = 0.5  # |offset| from which infer and evaluate warn: half a pixel costs the DispNetC models up to
# 10 points of D1, the default model up to 1.1
MIN_TRACKS = 20  # fewer consistent tracks than this: no estimate (a textureless or unrelated pair)
_LK = {"winSize": (21, 21), "maxLevel": 5,
       "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 0.01)}


@dataclass(frozen=True)
class VerticalOffset:
    """The right view's vertical offset: ``dy_px`` (px, positive = the right view shows the scene lower),
    the median of ``tracks`` consistent corner tracks, and their spread ``mad_px`` (median absolute
    deviation, px)."""

    dy_px: float
    tracks: int
    mad_px: float


def shifted_down(image: np.ndarray, dy: float) -> np.ndarray:
    """``image`` [H, W, ...] moved down by dy px, a vertical misalignment: output(x, y) = image(x, y - dy)
    (bilinear, edge rows repeated)."""
    h, w = image.shape[:2]
    move = np.float32([[1.0, 0.0, 0.0], [0.0, 1.0, dy]])
    return cv2.warpAffine(image, move, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _grey(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    if image.dtype != np.uint8:
        image = np.clip(image, 0, 255).astype(np.uint8)
    return image


def vertical_offset(left: np.ndarray, right: np.ndarray, max_corners: int = 600) -> VerticalOffset | None:
    """The vertical offset of ``right`` against ``left`` (both [H, W, 3] RGB or [H, W] grey, uint8 0..255),
    or None when fewer than ``MIN_TRACKS`` corners can be tracked both ways to within 0.5 px."""
    a, b = _grey(left), _grey(right)
    if a.shape != b.shape:
        raise ValueError(f"left and right views differ in size: {a.shape} and {b.shape}")
    corners = cv2.goodFeaturesToTrack(a, maxCorners=max_corners, qualityLevel=0.01, minDistance=7, blockSize=7)
    if corners is None or len(corners) < MIN_TRACKS:
        return None
    ahead, found, _ = cv2.calcOpticalFlowPyrLK(a, b, corners, None, **_LK)
    back, found_back, _ = cv2.calcOpticalFlowPyrLK(b, a, ahead, None, **_LK)
    error = np.linalg.norm((back - corners).reshape(-1, 2), axis=1)
    motion = (ahead - corners).reshape(-1, 2)
    keep = (found.ravel() == 1) & (found_back.ravel() == 1) & (error < 0.5) & (motion[:, 0] <= 0.5)
    if keep.sum() < MIN_TRACKS:  # (a right view sees a point at x - d, d >= 0)
        return None
    dy = motion[keep, 1]
    median = float(np.median(dy))
    return VerticalOffset(median, int(keep.sum()), float(np.median(np.abs(dy - median))))


def rectification_warning(left: Sequence[np.ndarray], right: Sequence[np.ndarray], frames: int = 5) -> str | None:
    """A one-line warning when the median vertical offset over the first ``frames`` pairs of a sequence
    (views [N, H, W, 3]) is at least ``WARN_OFFSET_PX``, else None. Frames without an estimate (a
    dropout, glare, a textureless view) are skipped."""
    offsets = [vertical_offset(left[i], right[i]) for i in range(min(frames, len(left)))]
    offsets = [o for o in offsets if o is not None]
    if not offsets:
        return None
    dy = float(np.median([o.dy_px for o in offsets]))
    if abs(dy) < WARN_OFFSET_PX:
        return None
    where = "lower" if dy > 0 else "higher"
    return (f"the pair looks poorly rectified: the right view shows the scene {abs(dy):.2f} px {where} than the "
            f"left (corner tracks in {len(offsets)} frame(s)); stereo networks lose points of D1 to such an "
            "error (the bundled ones 1.4-23 per pixel, benchmarks/RESULTS.md): re-rectify")
