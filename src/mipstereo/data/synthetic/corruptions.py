"""Image corruptions of a real stereo camera, and frames that go bad for a moment.

Per frame, in the order a camera produces them: motion blur along the image motion during the
exposure, an exposure gain (flicker shared by the rig plus a small left/right mismatch), occasional
glare (a bright veil and blob, like the sun in the lens), sensor noise (shot + read) and 8-bit
quantisation, and occasional dropouts (rows or the whole image lost). Glare and dropouts are the
failures a temporal prior should repair; the frames they hit are reported.

:func:`plan_corruptions` draws every frame's corruptions up front from one generator, so a
plan can be inspected or edited (it is a list of :class:`FrameCorruption`) before
:func:`apply_corruptions` uses it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from scipy.special import ndtri

__all__ = ["Corruptions", "FrameCorruption", "plan_corruptions", "apply_corruptions", "motion_blur",
           "standard_normal", "BAD_KINDS"]

BAD_KINDS = ("glare", "dropout")


@dataclass(frozen=True)
class Corruptions:
    """How images are corrupted; ``Corruptions.off()`` renders clean images.

    Attributes:
        read_noise: std of the additive sensor noise, grey levels (of 255); 1.5 is a decent
            small-pixel CMOS sensor in indoor light.
        shot_noise: photon noise, variance per grey level of signal (variance = shot_noise * I);
            0.05 gives about 3.5 grey levels of noise on mid grey.
        flicker_std: std of the per-frame log exposure gain shared by both views (auto exposure
            hunting, mains flicker); 0.03 is visible but mild.
        mismatch_std: std of the per-frame log gain difference between the views (unsynchronised
            auto exposure); 0.01 is a well-matched rig.
        exposure_s: shutter time, s: images are blurred along the image motion during it. 8 ms
            is indoor hand-held; a car's camera in daylight uses less.
        bad_frame_prob: chance that a frame goes bad (glare or dropout); 0.05 is one in twenty.
        bad_frames: frames forced bad (indices), replacing the random draw; None = draw.
        bad_kinds: the kinds a bad frame is drawn from ("glare", "dropout").
        occluders: near-occluder events per sequence (0: none): a dark textured card 0.2-0.5 m
            from the camera (a hand, a passing object) crosses part of the view for 3-6 frames; it
            is part of the scene, so the ground truth of what is visible stays exact. Its frames
            are bad frames of kind "occluder" (see ``generate.render``).
    """

    read_noise: float = 1.5
    shot_noise: float = 0.05
    flicker_std: float = 0.03
    mismatch_std: float = 0.01
    exposure_s: float = 0.008
    bad_frame_prob: float = 0.05
    bad_frames: tuple[int, ...] | None = None
    bad_kinds: tuple[str, ...] = BAD_KINDS
    occluders: int = 0

    def __post_init__(self) -> None:
        for name in ("read_noise", "shot_noise", "flicker_std", "mismatch_std", "exposure_s"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"Corruptions.{name} must be a non-negative number, got {value!r}")
        if not 0.0 <= self.bad_frame_prob <= 1.0:
            raise ValueError(f"Corruptions.bad_frame_prob must be in [0, 1], got {self.bad_frame_prob!r}")
        unknown = set(self.bad_kinds) - set(BAD_KINDS)
        if unknown or not self.bad_kinds:
            raise ValueError(f"Corruptions.bad_kinds must be a non-empty subset of {BAD_KINDS}, "
                             f"got {self.bad_kinds!r}")
        if isinstance(self.occluders, bool) or int(self.occluders) != self.occluders or self.occluders < 0:
            raise ValueError(f"Corruptions.occluders must be a non-negative integer, got {self.occluders!r}")
        if self.bad_frames is not None:
            object.__setattr__(self, "bad_frames", tuple(int(i) for i in self.bad_frames))

    @classmethod
    def off(cls) -> Corruptions:
        return cls(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class FrameCorruption:
    """The corruptions of one frame.

    Attributes:
        gains: exposure gain of (left, right).
        exposure_s: shutter time for the motion blur, s.
        read_noise, shot_noise: as in :class:`Corruptions`.
        kind: "" (a good frame), "glare", "dropout" or "occluder" (set by ``generate.render``).
        views: which views the bad event hits: (left, right) booleans.
        centre: glare centre (x, y) as fractions of the width and height.
        size: glare radius as a fraction of the width; for a dropout, the fraction of rows lost.
        start: first lost row of a dropout as a fraction of the height.
        seed: seed of this frame's sensor noise.
    """

    gains: tuple[float, float] = (1.0, 1.0)
    exposure_s: float = 0.0
    read_noise: float = 0.0
    shot_noise: float = 0.0
    kind: str = ""
    views: tuple[bool, bool] = (False, False)
    centre: tuple[float, float] = (0.5, 0.5)
    size: float = 0.0
    start: float = 0.0
    seed: int = 0

    @property
    def bad(self) -> bool:
        return self.kind != ""


def plan_corruptions(options: Corruptions, n_frames: int, rng: np.random.Generator) -> list[FrameCorruption]:
    """Draw the corruptions of ``n_frames`` frames [N] (deterministic given ``rng``)."""
    if options.bad_frames is not None:
        bad = np.zeros(n_frames, bool)
        for i in options.bad_frames:
            if not 0 <= i < n_frames:
                raise ValueError(f"bad frame {i} is outside the sequence of {n_frames} frames")
            bad[i] = True
    else:
        bad = rng.random(n_frames) < options.bad_frame_prob
    plan = []
    for i in range(n_frames):
        log_gain = rng.normal(0.0, options.flicker_std)
        half_mismatch = 0.5 * rng.normal(0.0, options.mismatch_std)
        gains = (float(np.exp(log_gain + half_mismatch)), float(np.exp(log_gain - half_mismatch)))
        frame = dict(gains=gains, exposure_s=options.exposure_s, read_noise=options.read_noise,
                     shot_noise=options.shot_noise, seed=int(rng.integers(2**31)))
        draws = rng.random(6)  # always drawn, so a forced bad frame does not shift later frames
        if bad[i]:
            kind = options.bad_kinds[int(draws[0] * len(options.bad_kinds))]
            which = int(draws[1] * 3)  # left, right or both
            frame.update(kind=kind, views=(which != 1, which != 0),
                         centre=(float(draws[2]), float(draws[3])))
            if kind == "glare":
                frame.update(size=0.15 + 0.25 * float(draws[4]))
            else:  # a band of rows, or now and then the whole image
                lost = 1.0 if draws[4] < 0.25 else 0.2 + 0.5 * float(draws[5])
                frame.update(size=lost, start=float(draws[5]) * (1.0 - lost))
        plan.append(FrameCorruption(**frame))
    return plan


def motion_blur(image: np.ndarray, flow_start: np.ndarray, flow_end: np.ndarray) -> np.ndarray:
    """Average the image along each pixel's motion during the exposure [H, W, 3] float32.

    ``flow_start``/``flow_end`` [H, W, 2] px: where the scene point seen at a pixel centre (mid
    exposure) was at the shutter's opening and closing, relative to that pixel. A pixel then
    collects, over the exposure, the sharp mid-exposure image at itself minus the flow (the flow
    field is smooth almost everywhere). The path between the two ends is taken as straight
    (exposures are short) and sampled at most a pixel apart.
    """
    length = float(np.abs(flow_end - flow_start).max(initial=0.0))
    n = int(min(max(np.ceil(length), 1), 16)) + 1
    if length < 0.05:
        return image
    h, w = image.shape[:2]
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    out = np.zeros_like(image, dtype=np.float32)
    for a in np.linspace(0.0, 1.0, n, dtype=np.float32):
        offset = (1.0 - a) * flow_start + a * flow_end
        out += cv2.remap(image, xs - offset[..., 0], ys - offset[..., 1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REFLECT)
    return out / n


def _glare(image: np.ndarray, frame: FrameCorruption) -> np.ndarray:
    h, w = image.shape[:2]
    cx, cy = frame.centre[0] * w, frame.centre[1] * h
    radius = frame.size * w
    ys, xs = np.ogrid[:h, :w]
    blob = np.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2.0 * radius**2)).astype(np.float32)
    veil = 0.35 + 1.5 * blob  # a washed-out frame with a saturated core
    return image * (1.0 - 0.3 * blob[..., None]) + 255.0 * veil[..., None] * np.array([1.0, 0.95, 0.85],
                                                                                     np.float32)


@lru_cache(maxsize=1)
def _normal_quantiles() -> np.ndarray:
    """Standard normal quantiles at the centres of 2**16 equal-probability bins [65536] float32."""
    return ndtri((np.arange(1 << 16) + 0.5) / (1 << 16)).astype(np.float32)


def standard_normal(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Standard normal samples [shape] float32 by inverse-CDF lookup of 16-bit uniform integers.

    Exact up to the 2**-16 probability grid (tails cut at 4.4 sigma); several times faster than
    ``rng.standard_normal`` for float32 here, which matters at a million samples per frame.
    """
    return np.take(_normal_quantiles(), rng.integers(0, 1 << 16, shape, dtype=np.uint16))


def _sensor(image: np.ndarray, frame: FrameCorruption, rng: np.random.Generator) -> np.ndarray:
    """Shot and read noise, then clipping and rounding to 8 bits: uint8 [H, W, 3]."""
    if frame.read_noise > 0 or frame.shot_noise > 0:
        std = np.sqrt(frame.read_noise**2 + frame.shot_noise * np.clip(image, 0.0, 255.0))
        image = image + std * standard_normal(rng, image.shape)
    return np.clip(image + 0.5, 0, 255).astype(np.uint8)


def apply_corruptions(images: tuple[np.ndarray, np.ndarray], frame: FrameCorruption,
                      flows: Callable[[int, float], tuple[np.ndarray, np.ndarray]] | None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Corrupt one stereo pair (float32 [H, W, 3] 0..255 each) into uint8 images.

    ``flows(view, exposure_s)`` gives the motion-blur flows of a view (0 left, 1 right) for
    :func:`motion_blur`; it is only called when the frame has an exposure time.
    """
    rng = np.random.default_rng(frame.seed)
    out = []
    for view, image in enumerate(images):
        if frame.exposure_s > 0 and flows is not None:
            image = motion_blur(image, *flows(view, frame.exposure_s))
        image = image * np.float32(frame.gains[view])
        hit = frame.views[view]
        if frame.kind == "glare" and hit:
            image = _glare(image, frame)
        image = _sensor(image, frame, rng)
        if frame.kind == "dropout" and hit:
            h = image.shape[0]
            y0 = int(round(frame.start * h))
            y1 = max(y0 + 1, int(round((frame.start + frame.size) * h)))
            image[y0:y1] = 0
        out.append(image)
    return out[0], out[1]
