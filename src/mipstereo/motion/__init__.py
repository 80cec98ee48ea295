"""Camera motion for the movement-induced priors: gyro integration on SO(3), rates, distances.

Pure NumPy/SciPy. Rotations are camera-to-world, angular rates are in the camera (body) frame and
held constant from one gyro sample to the next; see :mod:`mipstereo.motion.gyro` for the exact
convention and how it relates to the paper's.
"""

from mipstereo.motion.distances import (
    cumulative_pose_distance,
    pose_distance_matrix,
    rotation_distance_matrix,
)
from mipstereo.motion.gyro import (
    angular_velocity_from_quaternions,
    angular_velocity_from_rotations,
    cumulative_rotation_distance,
    integrate_gyro,
    relative_rotations,
)
from mipstereo.motion.quaternions import quaternions_to_rotations, rotations_to_quaternions

__all__ = [
    "integrate_gyro",
    "relative_rotations",
    "cumulative_rotation_distance",
    "rotation_distance_matrix",
    "pose_distance_matrix",
    "cumulative_pose_distance",
    "angular_velocity_from_quaternions",
    "angular_velocity_from_rotations",
    "quaternions_to_rotations",
    "rotations_to_quaternions",
]
