"""A gyroscope consistent with a camera path, and a MEMS noise model.

The clean rate of sample k is the *mean* body-frame rate over its interval,

    omega_k = Log(R(t_k)^T R(t_{k+1})) / (t_{k+1} - t_k),

which is what a rate-integrating gyroscope reports and exactly what zero-order-hold integration
(:func:`mipstereo.motion.integrate_gyro`) needs: composing Exp(omega_k dt) over the samples
reproduces R(t_{k+1}) = R(t_k) Exp(omega_k dt) to rounding, with no discretisation error. As dt
shrinks it tends to the instantaneous rate vee(R^T dR/dt).

Noise (the usual continuous-time model of a MEMS gyroscope, discretised at the sample rate):
white rate noise of density ``noise_density`` (the angle random walk), a constant turn-on bias per
axis, and a bias random walk of density ``bias_random_walk``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from mipstereo.data.sequence import GyroStream
from mipstereo.data.synthetic.camera_path import CameraPath

__all__ = ["GyroNoise", "imu_times", "clean_rates", "simulate_gyro"]


@dataclass(frozen=True)
class GyroNoise:
    """Gyroscope error model; the defaults are those of a phone-grade MEMS gyro.

    Attributes:
        noise_density: white rate noise, rad/s/sqrt(Hz). Datasheets of phone gyros (e.g. Bosch
            BMI160, InvenSense ICM-20600) give ~1e-4; visual-inertial systems tuned for phones
            inflate it 10-20x for vibration and timing jitter, so 2e-3 (0.11 deg/s/sqrt(Hz)).
        bias_std: standard deviation of the constant turn-on bias per axis, rad/s; 5e-3 (0.3 deg/s)
            is a phone gyro after the factory zero-rate calibration (raw: a few deg/s).
        bias_random_walk: bias drift density, rad/s^2/sqrt(Hz); 1e-4 as phone VIO configurations use.
    """

    noise_density: float = 2.0e-3
    bias_std: float = 5.0e-3
    bias_random_walk: float = 1.0e-4

    def __post_init__(self) -> None:
        for name in ("noise_density", "bias_std", "bias_random_walk"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"GyroNoise.{name} must be a non-negative number, got {value!r}")

    @classmethod
    def off(cls) -> GyroNoise:
        return cls(0.0, 0.0, 0.0)


def imu_times(t_end_s: float, rate_hz: float) -> np.ndarray:
    """Sample times k / rate_hz [M] s from 0 until the first sample at or after ``t_end_s``.

    Computed as k / rate (not by accumulation), so when the rate is a multiple of the frame rate
    every frame time i / fps is bit-identical to a sample time.
    """
    if not np.isfinite(rate_hz) or rate_hz <= 0:
        raise ValueError(f"IMU rate must be a positive number of Hz, got {rate_hz!r}")
    count = int(np.ceil(t_end_s * rate_hz - 1e-9)) + 1
    return np.arange(max(count, 2)) / float(rate_hz)


def clean_rates(path: CameraPath, t: np.ndarray) -> np.ndarray:
    """Mean body-frame rate over each interval [t_k, t_{k+1}) [M, 3] rad/s.

    t [M] s must be strictly increasing; the last sample holds the rate over one more interval of
    the same length, so that the stream is defined up to and past its last timestamp.
    """
    t = np.asarray(t, np.float64)
    dt = np.diff(t)
    if len(t) < 2 or np.any(dt <= 0):
        raise ValueError("IMU times must be at least two strictly increasing values")
    t_ext = np.append(t, t[-1] + dt[-1])
    _, R = path.pose(t_ext)
    rotations = Rotation.from_matrix(R)
    step = (rotations[:-1].inv() * rotations[1:]).as_rotvec()
    return step / np.diff(t_ext)[:, None]


def simulate_gyro(path: CameraPath, t_end_s: float, rate_hz: float, noise: GyroNoise,
                  rng: np.random.Generator) -> GyroStream:
    """Gyro stream from 0 s to at least ``t_end_s`` at ``rate_hz``: clean mean rates plus noise.

    The noise is drawn from ``rng`` in a fixed order (bias, walk, white), so a seed gives one stream.
    """
    t = imu_times(t_end_s, rate_hz)
    omega = clean_rates(path, t)
    dt = 1.0 / rate_hz
    bias = rng.normal(0.0, noise.bias_std, 3)
    walk = np.cumsum(rng.normal(0.0, noise.bias_random_walk * np.sqrt(dt), (len(t), 3)), axis=0)
    white = rng.normal(0.0, noise.noise_density / np.sqrt(dt), (len(t), 3))
    return GyroStream(t, omega + bias + walk + white)
