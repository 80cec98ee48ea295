"""Prior kinds as objects: what each needs from a sequence and what it feeds the kernel.

A prior kind answers the questions every caller asks — does this sequence have what I need, what is
my kernel input for each frame (offline) or for the next frame (streaming), am I Markovian, what are
my default hyperparameters — so adding a prior touches this file only.

=============  =========================================================  ==================
kind           kernel input                                               needs
=============  =========================================================  ==================
``none``       no fusion: the network per frame                           images
``time``       frame time ``t_i`` (eq. ``timekernel``)                    timestamps
``gyro``       cumulative rotation distance ``s_i`` (eq. ``gyrokernel``)  gyroscope stream
``pose``       cumulative consecutive pose distance (Markovian)           poses
``pose-full``  full cross pose distance of Hou et al. (eq. ``pose-distance``), dense only  poses
``time*gyro``  product kernel over ``(t_i, s_i)`` (Table 1)               timestamps + gyro
=============  =========================================================  ==================
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from mipstereo import gp, motion
from mipstereo.data.sequence import Sequence

__all__ = ["PRIORS", "NO_PRIOR", "PriorKind", "fusing", "GyroBuffer", "default_prior", "get_prior", "prior_inputs",
           "frame_rotations"]


@dataclass(frozen=True)
class PriorKind:
    """One prior kind: what it needs and how it makes its kernel input.

    Attributes:
        name: its name on the command line and in checkpoints.
        needs: what the sequence must carry besides images and times: "gyro" and/or "poses".
        markovian: the kernel has a state-space form (filter/smoother in O(N)); else only dense.
        columns: kernel input columns (1, or 2 for a product kernel); 0 for a distance matrix.
        kernel_input: sequence -> the kernel input of every frame (None: the kind does not fuse).
        stream: (elapsed s since the first frame, cumulative rotation distance) -> the newest
            frame's kernel input while streaming (None: the kind cannot be streamed).
        figure_rank: order in which evaluation's figures prefer a fused kind (lower first; None: never).
    """

    name: str
    needs: tuple[str, ...] = ()
    markovian: bool = True
    columns: int = 1
    kernel_input: Callable[[Sequence], np.ndarray] | None = None
    stream: Callable[[float, float], float | np.ndarray] | None = None
    figure_rank: int | None = None

    @property
    def needs_gyro(self) -> bool:
        """The kernel input is made from the gyroscope stream."""
        return "gyro" in self.needs

    @property
    def needs_poses(self) -> bool:
        """The kernel input is made from the camera poses."""
        return "poses" in self.needs

    @property
    def fuses(self) -> bool:
        """False for ``none``: the network per frame."""
        return self.kernel_input is not None

    @property
    def streaming(self) -> bool:
        """:class:`mipstereo.fusion.StreamingEstimator` can run it frame by frame (``none`` trivially)."""
        return self.stream is not None or not self.fuses

    def missing(self, seq: Sequence) -> str | None:
        """Why ``seq`` cannot drive this prior (one sentence naming a fallback), or None."""
        if self.needs_gyro and seq.gyro is None:
            return (f"prior {self.name!r} needs a gyroscope stream, and sequence {seq.name!r} has none "
                    "(use prior 'time', or give the folder an imu.csv or poses.csv)")
        if self.needs_gyro and len(seq.times):
            t, frames = seq.gyro.t, seq.times
            if len(t) == 0 or t[0] > frames[0] or t[-1] < frames[-1]:
                covered = f"[{t[0]:.6g}, {t[-1]:.6g}] s" if len(t) else "nothing"
                source = seq.extras.get("gyro_source", "imu.csv")  # the file or folder the loader read it from
                return (f"prior {self.name!r}: the gyroscope stream of sequence {seq.name!r} ({source}) covers "
                        f"{covered} but the frames span [{frames[0]:.6g}, {frames[-1]:.6g}] s (use prior 'time')")
        if self.needs_poses and seq.poses is None:
            return (f"prior {self.name!r} needs camera poses, and sequence {seq.name!r} has none "
                    "(use prior 'gyro' or 'time')")
        return None

    def check(self, seq: Sequence) -> None:
        reason = self.missing(seq)
        if reason is not None:
            raise ValueError(reason)

    def inputs(self, seq: Sequence) -> np.ndarray:
        """The kernel input of every frame: [N] (s, or rad-like path length), [N, 2] for ``time*gyro``,
        the [N, N] distance matrix for ``pose-full``."""
        if not self.fuses:
            raise ValueError(f"prior {self.name!r} has no kernel input")
        self.check(seq)
        return self.kernel_input(seq)

    def stream_input(self, elapsed_s: float, rotation_distance: float) -> float | np.ndarray:
        """The kernel input of the newest frame while streaming, from the time since the first frame
        and the cumulative rotation distance (eq. ``gyrokernel``) up to it."""
        if self.stream is None:
            raise ValueError(f"prior {self.name!r} has no streamed kernel input; streaming priors: "
                             f"{', '.join(k for k, p in _KINDS.items() if p.stream is not None)}")
        return self.stream(float(elapsed_s), float(rotation_distance))

    def default_gp_prior(self) -> gp.GPPrior:
        """The public code's published hyperparameters (γ² = 3.1585, ℓ = 1.1634, σ² = 1.2047).

        For ``time*gyro`` each factor gets ℓ = 1.1634 and magnitude √γ², so that the product's
        magnitude is the published γ².
        """
        published = gp.PUBLISHED_HYPERPARAMETERS
        if self.columns == 2:
            factor = {"magnitude": math.sqrt(published["magnitude"]), "lengthscale": published["lengthscale"]}
            return gp.GPPrior.from_dict({"kernel": "product", "factors": [factor, dict(factor)],
                                         "noise_var": published["noise_var"]})
        return gp.GPPrior.from_dict({"kernel": "matern32", **published})


def _times(seq: Sequence) -> np.ndarray:
    return seq.times - seq.times[0]


def _rotation_distance(seq: Sequence) -> np.ndarray:
    return motion.cumulative_rotation_distance(seq.gyro.t, seq.gyro.omega, seq.times)


_KINDS = {kind.name: kind for kind in (
    PriorKind("none"),
    PriorKind("time", kernel_input=_times, stream=lambda elapsed, rotation: elapsed, figure_rank=2),
    PriorKind("gyro", needs=("gyro",), kernel_input=_rotation_distance, stream=lambda elapsed, rotation: rotation,
              figure_rank=0),
    PriorKind("pose", needs=("poses",), kernel_input=lambda seq: motion.cumulative_pose_distance(seq.poses.p,
                                                                                                 seq.poses.R),
              figure_rank=1),
    PriorKind("pose-full", needs=("poses",), markovian=False, columns=0,
              kernel_input=lambda seq: motion.pose_distance_matrix(seq.poses.p, seq.poses.R)),
    PriorKind("time*gyro", needs=("gyro",), columns=2,
              kernel_input=lambda seq: np.stack([_times(seq), _rotation_distance(seq)], axis=1),
              stream=lambda elapsed, rotation: np.array([elapsed, rotation])),
)}
PRIORS = tuple(_KINDS)
NO_PRIOR = _KINDS["none"]  # the network alone: the baseline every fused row is compared with


def get_prior(name: str | PriorKind) -> PriorKind:
    """The prior kind called ``name``; ValueError listing the kinds otherwise."""
    if isinstance(name, PriorKind):
        return name
    if name not in _KINDS:
        raise ValueError(f"unknown prior {name!r}; expected one of {', '.join(PRIORS)}")
    return _KINDS[name]


def fusing(names: Iterable[str]) -> list[str]:
    """The names among ``names`` whose kinds fuse (every kind but ``none``), in order."""
    return [name for name in names if get_prior(name).fuses]


def default_prior(prior: str) -> gp.GPPrior:
    """The published hyperparameters for prior kind ``prior`` (see :meth:`PriorKind.default_gp_prior`)."""
    return get_prior(prior).default_gp_prior()


def prior_inputs(seq: Sequence, prior: str) -> np.ndarray:
    """The kernel input of ``prior`` for each frame of ``seq`` (see :meth:`PriorKind.inputs`)."""
    return get_prior(prior).inputs(seq)


def frame_rotations(seq: Sequence) -> np.ndarray | None:
    """Relative rotations R_{i-1}ᵀ R_i [N-1, 3, 3] between consecutive frames (camera frame i-1).

    From the gyro when the sequence has one (what a live system has), else from its poses; None
    when it has neither.
    """
    if seq.gyro is not None:
        return motion.relative_rotations(seq.gyro.t, seq.gyro.omega, seq.times)
    if seq.poses is not None:
        R = seq.poses.R
        return np.einsum("nji,njk->nik", R[:-1], R[1:])
    return None


class GyroBuffer:
    """Gyro samples received while streaming -> the rotation between consecutive frames.

    Keeps only the sample that holds at the previous frame and any later ones, so memory stays
    constant. The step of eq. ``gyrokernel`` comes from the same zero-order-hold integration as
    :func:`mipstereo.motion.cumulative_rotation_distance`.
    """

    def __init__(self) -> None:
        self._t = np.empty(0)
        self._omega = np.empty((0, 3))

    @property
    def empty(self) -> bool:
        """No sample buffered yet."""
        return self._t.size == 0

    def add(self, t_s: np.ndarray, omega: np.ndarray) -> None:
        """Append samples: t [M] s, omega [M, 3] rad/s (left-camera frame)."""
        t_s = np.asarray(t_s, dtype=np.float64).reshape(-1)
        omega = np.asarray(omega, dtype=np.float64).reshape(-1, 3)
        if t_s.shape[0] != omega.shape[0]:
            raise ValueError(f"gyro_since_last has {t_s.shape[0]} times but {omega.shape[0]} rates")
        self._t = np.concatenate([self._t, t_s])
        self._omega = np.concatenate([self._omega, omega])

    def covers(self, t_prev: float) -> bool:
        """A sample is buffered at or before ``t_prev`` s, so :meth:`step` from it can integrate."""
        return self._t.size > 0 and self._t[0] <= t_prev

    def step(self, t_prev: float, t: float) -> tuple[float, np.ndarray]:
        """(rotation distance d_gyro(t_prev, t), relative rotation R_prevᵀ R_t [3, 3])."""
        bt, bw = self._t, self._omega
        if not self.covers(t_prev):
            raise ValueError(f"the gyro stream needs samples at or before the previous frame ({t_prev} s) "
                             "and since; pass gyro_since_last=(t [M] s, omega [M, 3] rad/s)")
        upto = int(np.searchsorted(bt, t, side="right"))
        seg_t, seg_w = bt[:upto], bw[:upto]
        if seg_t[-1] < t:  # the last rate holds until the frame time
            seg_t, seg_w = np.append(seg_t, t), np.vstack([seg_w, seg_w[-1:]])
        if seg_t.size == 1:  # a single sample exactly at t_prev == t
            return 0.0, np.eye(3)
        frames = np.array([t_prev, t])
        distance = float(motion.cumulative_rotation_distance(seg_t, seg_w, frames)[-1])
        rotation = motion.relative_rotations(seg_t, seg_w, frames)[0]
        self._t = np.concatenate([[t], bt[upto:]])
        self._omega = np.vstack([bw[upto - 1:upto], bw[upto:]])
        return distance, rotation
