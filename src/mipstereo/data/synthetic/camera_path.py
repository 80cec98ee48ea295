"""Smooth 6-DoF camera trajectories for the presets, in closed form.

Positions and Euler angles are sums of sinusoids (C-infinity), so the orientation has an exact
derivative everywhere and the gyroscope can be derived from it without approximation
(:mod:`mipstereo.data.synthetic.imu`). Orientations are R = Ry(yaw) Rx(pitch) Rz(roll),
camera to world, in the world frame of :mod:`mipstereo.data.synthetic.scene` (y down): yaw turns
the view about the vertical (yaw 0 looks along +z), positive pitch tilts it up, roll turns it about
the optical axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["Sines", "RotationBursts", "CameraPath", "handheld_path", "driving_path", "orbit_path", "flying_path",
           "with_rotation_bursts"]


@dataclass(frozen=True)
class Sines:
    """f(t) = offset + slope * t + sum_j amplitude[j] * sin(2 pi freq_hz[j] t + phase[j]), per channel.

    Attributes:
        offset, slope: [D]; amplitude, phase: [J, D]; freq_hz: [J, D].
    """

    offset: np.ndarray
    slope: np.ndarray
    amplitude: np.ndarray
    freq_hz: np.ndarray
    phase: np.ndarray

    @classmethod
    def random(cls, rng: np.random.Generator, offset, slope, amplitude_range, freq_range_hz) -> Sines:
        """Components with amplitudes and frequencies drawn uniformly from per-component ranges.

        ``amplitude_range`` and ``freq_range_hz`` are [J, 2] (low, high); offset and slope are [D].
        """
        offset = np.atleast_1d(np.asarray(offset, np.float64))
        d = offset.shape[0]
        amp_range = np.asarray(amplitude_range, np.float64).reshape(-1, 2)
        freq_range = np.asarray(freq_range_hz, np.float64).reshape(-1, 2)
        j = amp_range.shape[0]
        amplitude = rng.uniform(amp_range[:, :1], amp_range[:, 1:], (j, d))
        amplitude *= rng.choice([-1.0, 1.0], (j, d))
        freq = rng.uniform(freq_range[:, :1], freq_range[:, 1:], (j, d))
        phase = rng.uniform(0.0, 2 * np.pi, (j, d))
        slope = np.broadcast_to(np.asarray(slope, np.float64), (d,)).copy()
        return cls(offset, slope, amplitude, freq, phase)

    def __call__(self, t: np.ndarray, derivative: int = 0) -> np.ndarray:
        """Value (or its first or second time derivative) at times t [T] s: [T, D]."""
        t = np.asarray(t, np.float64)[:, None, None]
        omega = 2 * np.pi * self.freq_hz
        arg = omega * t + self.phase
        if derivative == 0:
            waves = self.amplitude * np.sin(arg)
            return self.offset + self.slope * t[:, 0] + waves.sum(axis=1)
        if derivative == 1:
            return self.slope + (self.amplitude * omega * np.cos(arg)).sum(axis=1)
        if derivative == 2:
            return -(self.amplitude * omega**2 * np.sin(arg)).sum(axis=1)
        raise ValueError(f"derivative must be 0, 1 or 2, got {derivative}")

    def bound(self) -> np.ndarray:
        """Largest deviation from offset + slope * t over all times [D]."""
        return np.abs(self.amplitude).sum(axis=0)


def euler_to_matrix(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """R = Ry(yaw) Rx(pitch) Rz(roll) [T, 3, 3]; its forward axis is (cos p sin y, -sin p, cos p cos y),
    so positive pitch looks up in the y-down world."""
    return Rotation.from_euler("YXZ", np.stack([yaw, pitch, roll], axis=-1)).as_matrix()


@dataclass(frozen=True)
class RotationBursts:
    """Short jerks of the hand: the view swings away and back, a[k] sin²(π (t - t0[k]) / T[k]) for
    t in [t0[k], t0[k] + T[k]], added to (yaw, pitch, roll). Smooth (C¹) and zero outside the bursts;
    the peak rate of burst k is π |a[k]| / T[k] rad/s.

    Attributes:
        start_s: burst starts t0 [K] s.
        duration_s: burst lengths T [K] s.
        amplitude_rad: swing per burst and axis a [K, 3] rad (yaw, pitch, roll).
    """

    start_s: np.ndarray
    duration_s: np.ndarray
    amplitude_rad: np.ndarray

    @classmethod
    def random(cls, rng: np.random.Generator, duration_s: float, every_s: float = 1.5,
               swing_rad: tuple[float, float] = (0.12, 0.25), length_s: tuple[float, float] = (0.25, 0.45),
               ) -> RotationBursts:
        """About one burst per ``every_s`` over ``duration_s``, swings (mostly yaw and pitch) and
        lengths drawn uniformly from the ranges: peak rates of about 1-3 rad/s, as a hand's jerks."""
        count = max(1, int(round(duration_s / every_s)))
        slots = np.linspace(0.0, max(duration_s, 1e-3), count + 1)
        length = rng.uniform(*length_s, count)
        start = slots[:-1] + rng.uniform(0.0, 1.0, count) * np.maximum(np.diff(slots) - length, 0.0)
        swing = rng.uniform(*swing_rad, count) * rng.choice([-1.0, 1.0], count)
        direction = rng.normal(0.0, 1.0, (count, 3)) * np.array([1.0, 0.6, 0.25])
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        return cls(start, length, swing[:, None] * direction)

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """Angle offsets [T, 3] rad (yaw, pitch, roll) at times t [T] s."""
        t = np.asarray(t, np.float64)[:, None]
        u = (t - self.start_s[None, :]) / self.duration_s[None, :]
        bump = np.where((u >= 0) & (u <= 1), np.sin(np.pi * np.clip(u, 0.0, 1.0)) ** 2, 0.0)  # [T, K]
        return bump @ self.amplitude_rad

    def peak_rate(self) -> float:
        """The fastest swing's peak angular rate, rad/s (an upper bound per axis combined)."""
        return float(np.max(np.pi * np.linalg.norm(self.amplitude_rad, axis=1) / self.duration_s))


@dataclass(frozen=True)
class CameraPath:
    """A camera trajectory: ``pose(t)`` gives positions [T, 3] m and rotations [T, 3, 3].

    Attributes:
        position: Sines with 3 channels (x, y, z) m, or None when ``position_fn`` is used.
        angles: Sines with 3 channels (yaw, pitch, roll) rad added to the look direction.
        look: "angles" (orientation from ``angles`` alone), "tangent" (yaw follows the horizontal
            velocity, as a car does) or a target point [3] m the camera keeps looking at.
        bursts: optional :class:`RotationBursts` added to the angles (a shaky hand), None = none.
    """

    position: Sines
    angles: Sines
    look: str | tuple[float, float, float] = "angles"
    bursts: RotationBursts | None = None

    def pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions [T, 3] m and camera-to-world rotations [T, 3, 3] at times t [T] s."""
        t = np.asarray(t, np.float64)
        p = self.position(t)
        angles = self.angles(t)
        yaw, pitch, roll = angles[:, 0], angles[:, 1], angles[:, 2]
        if isinstance(self.look, str) and self.look == "tangent":
            v = self.position(t, derivative=1)
            yaw = yaw + np.arctan2(v[:, 0], v[:, 2])
        elif not isinstance(self.look, str):
            d = np.asarray(self.look, np.float64) - p
            yaw = yaw + np.arctan2(d[:, 0], d[:, 2])
            pitch = pitch + np.arctan2(-d[:, 1], np.hypot(d[:, 0], d[:, 2]))
        elif self.look != "angles":
            raise ValueError(f"look must be 'angles', 'tangent' or a point, got {self.look!r}")
        if self.bursts is not None:
            swing = self.bursts(t)
            yaw, pitch, roll = yaw + swing[:, 0], pitch + swing[:, 1], roll + swing[:, 2]
        return p, euler_to_matrix(yaw, pitch, roll)


def handheld_path(rng: np.random.Generator, start: np.ndarray, yaw0: float) -> CameraPath:
    """A person scanning a room with a hand-held rig: slow pans and tilts, hand shake, a little sway.

    Rotation dominates: the centre moves by at most 0.3 m (slow sway) plus millimetres of shake,
    while the view pans by up to about 50 degrees at up to about 0.5 rad/s, with about a degree of
    1-3 Hz tremor.
    """
    position = Sines.random(rng, start, 0.0,
                            [(0.05, 0.12), (0.02, 0.06), (0.002, 0.005), (0.001, 0.003)],
                            [(0.03, 0.08), (0.1, 0.25), (1.0, 2.5), (2.5, 4.0)])
    angles = Sines.random(rng, [yaw0, -0.1, 0.0], 0.0,
                          [(0.3, 0.5), (0.1, 0.25), (0.005, 0.012), (0.003, 0.008)],
                          [(0.03, 0.07), (0.1, 0.2), (0.8, 1.8), (1.8, 3.0)])
    angles.amplitude[:2, 1] *= 0.4  # tilts are smaller than pans
    angles.amplitude[:2, 2] *= 0.15  # and rolls smaller still
    return CameraPath(position, angles, "angles")


def driving_path(rng: np.random.Generator, speed_mps: float, height_m: float, lane_x_m: float) -> CameraPath:
    """A car driving along +z at about ``speed_mps``: lane weaving (gentle turns, the heading follows the
    velocity), speed changes, suspension bounce and pitch/roll vibration."""
    position = Sines.random(rng, [lane_x_m, -height_m, 0.0], [0.0, 0.0, speed_mps],
                            [(0.6, 1.2), (0.2, 0.5), (0.003, 0.008)],
                            [(0.03, 0.06), (0.08, 0.15), (1.2, 2.0)])
    position.amplitude[:, 0] *= [0.6, 0.6, 0.0]  # weaving within about 1 m of the lane centre
    position.amplitude[:, 1] *= [0.0, 0.0, 1.0]  # height only bounces
    position.amplitude[:, 2] *= [3.0, 1.0, 0.0]  # speed changes slowly: dz/dt stays above 0.5 speed
    angles = Sines.random(rng, [0.0, -0.02, 0.0], 0.0, [(0.002, 0.004), (0.001, 0.003)],
                          [(1.0, 2.0), (2.0, 4.0)])
    return CameraPath(position, angles, "tangent")


def orbit_path(rng: np.random.Generator, target: np.ndarray, radius_m: float, height_m: float,
               rate_rad_s: float) -> CameraPath:
    """A camera circling a target at about ``radius_m`` and looking at it, with bob and hand wobble.

    The circle is written with sines and cosines of a linearly growing angle: position channel
    x = r sin(theta), z = -r cos(theta); both are single sinusoids of frequency rate / (2 pi).
    """
    target = np.asarray(target, np.float64)
    theta0 = rng.uniform(0, 2 * np.pi)
    f = rate_rad_s / (2 * np.pi) * rng.choice([-1.0, 1.0])
    circle_amp = np.array([[radius_m, 0.0, radius_m]])
    circle_phase = np.array([[theta0, 0.0, theta0 - np.pi / 2]])
    wobble = Sines.random(rng, [0.0, 0.0, 0.0], 0.0, [(0.05, 0.15), (0.002, 0.005)],
                          [(0.05, 0.12), (1.0, 2.5)])
    position = Sines(
        offset=np.array([target[0], -height_m, target[2]]),
        slope=np.zeros(3),
        amplitude=np.concatenate([circle_amp, wobble.amplitude]),
        freq_hz=np.concatenate([np.full((1, 3), f), wobble.freq_hz]),
        phase=np.concatenate([circle_phase, wobble.phase]),
    )
    angles = Sines.random(rng, [0.0, 0.0, 0.0], 0.0, [(0.03, 0.08), (0.004, 0.01)],
                          [(0.05, 0.15), (1.0, 2.5)])
    return CameraPath(position, angles, tuple(float(v) for v in target))


def flying_path(rng: np.random.Generator) -> CameraPath:
    """A camera drifting in front of flying objects, from the origin looking along +z: up to about
    0.2 m of slow sway, pans and tilts of up to about 0.25 rad, and a little shake."""
    position = Sines.random(rng, [0.0, 0.0, 0.0], 0.0, [(0.05, 0.15), (0.002, 0.005)],
                            [(0.05, 0.2), (1.0, 2.5)])
    angles = Sines.random(rng, [0.0, 0.0, 0.0], 0.0, [(0.05, 0.2), (0.005, 0.012)],
                          [(0.05, 0.2), (0.8, 2.0)])
    angles.amplitude[:, 2] *= 0.3  # rolls are smaller than pans and tilts
    return CameraPath(position, angles, "angles")


def with_rotation_bursts(world, every_s: float = 1.5):
    """A world builder (rng, duration_s) -> (scene, path) like ``world`` whose path gets
    :meth:`RotationBursts.random` bursts, drawn from the same generator after the world (so the
    scene and the smooth path are those of ``world`` for the same seed)."""
    from dataclasses import replace

    def build(rng: np.random.Generator, duration_s: float):
        scene, path = world(rng, duration_s)
        return scene, replace(path, bursts=RotationBursts.random(rng, duration_s, every_s))

    return build
