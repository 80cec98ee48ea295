"""The in-memory stereo sequence every loader returns.

A :class:`Sequence` holds N rectified stereo pairs with their timestamps and calibration, and
optionally ground-truth disparity, a gyroscope stream and camera poses. Images may be loaded
lazily (:class:`LazyFrames`), so a sequence of thousands of frames costs no memory until a frame
is read. ``seq[a:b]`` is a sub-sequence whose gyro stream is cropped to the frames' time span.
"""

from __future__ import annotations

from collections.abc import Callable
from collections.abc import Sequence as AbcSequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

__all__ = ["Calibration", "GyroStream", "Poses", "LazyFrames", "Sequence", "check_stream_covers"]

CALIBRATION_KEYS = ("fx", "fy", "cx", "cy", "baseline_m", "width", "height")


@dataclass(frozen=True)
class Calibration:
    """Pinhole intrinsics of the rectified left camera and the stereo baseline.

    fx, fy, cx, cy are in pixels, ``baseline_m`` in metres, ``width``/``height`` in pixels.
    Depth (m) = fx * baseline_m / disparity (px).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    baseline_m: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "baseline_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"calibration {name} must be a positive finite number, got {value!r}")
        for name in ("width", "height"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"calibration {name} must be a positive integer, got {getattr(self, name)!r}")

    @property
    def K(self) -> np.ndarray:
        """Intrinsic matrix [3, 3]."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def depth_from_disparity(self, disparity_px: np.ndarray) -> np.ndarray:
        """Depth in metres from disparity in pixels; 0 where disparity is invalid (<= 0 or NaN)."""
        d = np.asarray(disparity_px, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = self.fx * self.baseline_m / d
        depth[~(d > 0)] = 0.0
        return depth

    def to_dict(self) -> dict[str, float | int]:
        return {k: getattr(self, k) for k in CALIBRATION_KEYS}


@dataclass(frozen=True)
class GyroStream:
    """A three-axis gyroscope stream: ``t`` [M] s (strictly increasing), ``omega`` [M, 3] rad/s.

    Rates are expressed in the rectified left-camera frame (x right, y down, z forward).
    """

    t: np.ndarray
    omega: np.ndarray

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=np.float64)
        omega = np.asarray(self.omega, dtype=np.float64)
        if t.ndim != 1 or omega.shape != (t.shape[0], 3):
            raise ValueError(f"gyro stream needs t [M] and omega [M, 3], got {t.shape} and {omega.shape}")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "omega", omega)

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def crop(self, t_start: float, t_end: float) -> GyroStream:
        """Samples needed to integrate over [t_start, t_end]: those inside plus one either side.

        Under the piece-wise constant (zero-order hold) model a sample's rate holds until the next
        sample, so the last sample at or before ``t_start`` must be kept.
        """
        lo = max(int(np.searchsorted(self.t, t_start, side="right")) - 1, 0)
        hi = min(int(np.searchsorted(self.t, t_end, side="left")) + 1, len(self))
        return GyroStream(self.t[lo:hi].copy(), self.omega[lo:hi].copy())


def check_stream_covers(t_s: np.ndarray, frame_times_s: np.ndarray, source: object, what: str = "samples",
                        slack_single_frame_s: float = 0.1) -> None:
    """Raise ValueError unless a sensor stream reaches within one frame interval of the first and last frame.

    t_s: sample times [M] s; frame_times_s: frame times [N] s (same clock); source: the file or folder
    named in the message; what: how the message calls the stream ("samples", "OXTS stream").
    The slack is the median frame interval (``slack_single_frame_s`` for a single frame).
    """
    times = np.asarray(frame_times_s, dtype=np.float64)
    t = np.asarray(t_s, dtype=np.float64)
    slack = float(np.median(np.diff(times))) if len(times) > 1 else slack_single_frame_s
    if len(t) == 0 or t[0] > times[0] + slack or t[-1] < times[-1] - slack:
        covered = f"{t[0]:.3f}..{t[-1]:.3f} s" if len(t) else "nothing"
        raise ValueError(f"{source}: {what} cover {covered} but the frames span "
                         f"{times[0]:.3f}..{times[-1]:.3f} s (seconds since the first frame)")


@dataclass(frozen=True)
class Poses:
    """Left-camera-to-world poses: positions ``p`` [N, 3] m and rotations ``R`` [N, 3, 3].

    A world point X maps to camera coordinates as ``R.T @ (X - p)``.
    """

    p: np.ndarray
    R: np.ndarray

    def __post_init__(self) -> None:
        p = np.asarray(self.p, dtype=np.float64)
        R = np.asarray(self.R, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3 or R.shape != (p.shape[0], 3, 3):
            raise ValueError(f"poses need p [N, 3] and R [N, 3, 3], got {p.shape} and {R.shape}")
        object.__setattr__(self, "p", p)
        object.__setattr__(self, "R", R)

    def __len__(self) -> int:
        return int(self.p.shape[0])

    def __getitem__(self, index: slice) -> Poses:
        return Poses(self.p[index], self.R[index])


class LazyFrames(AbcSequence):
    """A read-only array-like of N frames, each produced on demand by ``load(i)``.

    Behaves like an array [N, *frame_shape] for indexing (``frames[i]``, ``frames[a:b]``,
    ``np.asarray(frames)``) without holding the frames in memory.
    """

    def __init__(self, load: Callable[[int], np.ndarray], n: int, frame_shape: tuple[int, ...], dtype: Any):
        self._load = load
        self._indices = np.arange(n)
        self.frame_shape = tuple(frame_shape)
        self.dtype = np.dtype(dtype)

    @classmethod
    def _view(cls, parent: LazyFrames, indices: np.ndarray) -> LazyFrames:
        view = cls.__new__(cls)
        view._load = parent._load
        view._indices = indices
        view.frame_shape = parent.frame_shape
        view.dtype = parent.dtype
        return view

    @property
    def shape(self) -> tuple[int, ...]:
        return (len(self._indices), *self.frame_shape)

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def __len__(self) -> int:
        return len(self._indices)

    def __getitem__(self, index):  # type: ignore[override]
        if isinstance(index, slice):
            return LazyFrames._view(self, self._indices[index])
        i = int(self._indices[index])
        frame = np.asarray(self._load(i))
        if frame.shape != self.frame_shape:
            raise ValueError(f"frame {i} has shape {frame.shape}, expected {self.frame_shape}")
        return frame

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        out = np.empty(self.shape, dtype=self.dtype)
        for k in range(len(self)):
            out[k] = self[k]
        return out if dtype is None else out.astype(dtype)


Frames = np.ndarray | LazyFrames


@dataclass
class Sequence:
    """N rectified stereo pairs with timestamps, calibration and optional ground truth and motion.

    Attributes:
        left, right: images [N, H, W, 3] uint8 (arrays or :class:`LazyFrames`).
        times: frame timestamps [N] s, non-decreasing.
        calib: :class:`Calibration` of the rectified pair.
        disparity: optional ground-truth disparity [N, H, W] float px; 0 or NaN = invalid.
        gyro: optional :class:`GyroStream` in the left-camera frame.
        poses: optional :class:`Poses` (left camera to world), one per frame.
        name: a short identifier used in tables and file names.
        extras: loader-specific arrays (e.g. the renderer's occlusion masks [N, H, W] bool).
    """

    left: Frames
    right: Frames
    times: np.ndarray
    calib: Calibration
    disparity: Frames | None = None
    gyro: GyroStream | None = None
    poses: Poses | None = None
    name: str = "sequence"
    extras: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.times = np.asarray(self.times, dtype=np.float64)
        n = self.times.shape[0]
        if self.times.ndim != 1:
            raise ValueError(f"times must be [N], got shape {self.times.shape}")
        if not np.all(np.isfinite(self.times)):
            raise ValueError("times contain NaN or inf")
        if n > 1 and np.any(np.diff(self.times) < 0):
            k = int(np.argmax(np.diff(self.times) < 0))
            raise ValueError(f"times must not decrease: frame {k + 1} at {self.times[k + 1]} s "
                             f"comes after frame {k} at {self.times[k]} s")
        expected = (n, self.calib.height, self.calib.width, 3)
        for label in ("left", "right"):
            shape = tuple(getattr(self, label).shape)
            if shape != expected:
                raise ValueError(f"{label} images have shape {shape}, expected {expected} "
                                 f"(N frames x calib height x calib width x RGB)")
        if self.disparity is not None and tuple(self.disparity.shape) != expected[:3]:
            raise ValueError(f"disparity has shape {tuple(self.disparity.shape)}, expected {expected[:3]}")
        if self.poses is not None and len(self.poses) != n:
            raise ValueError(f"{len(self.poses)} poses for {n} frames")

    def __len__(self) -> int:
        return int(self.times.shape[0])

    @property
    def size(self) -> tuple[int, int]:
        """(H, W) in pixels."""
        return (self.calib.height, self.calib.width)

    def __getitem__(self, index: slice) -> Sequence:
        if not isinstance(index, slice):
            raise TypeError("index a Sequence with a slice (seq[a:b]); read frames via seq.left[i]")
        times = self.times[index]
        gyro = self.gyro
        if gyro is not None and len(times) > 0:
            gyro = gyro.crop(float(times[0]), float(times[-1]))
        extras = {k: (v[index] if isinstance(v, (np.ndarray, LazyFrames)) and len(v) == len(self) else v)
                  for k, v in self.extras.items()}
        return replace(
            self,
            left=self.left[index],
            right=self.right[index],
            times=times,
            disparity=None if self.disparity is None else self.disparity[index],
            gyro=gyro,
            poses=None if self.poses is None else self.poses[index],
            extras=extras,
        )
