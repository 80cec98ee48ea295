"""Synthetic rectified stereo + gyro sequences with exact ground truth: the embedded data source.

``render(preset, n_frames, size=(H, W), seed=0, clean=False)`` ray-casts textured planar scenes
(rooms, boxes, streets, facades) along smooth 6-DoF camera paths and returns a
:class:`~mipstereo.data.Sequence` with exact disparity, poses, occlusion masks and a gyroscope
stream consistent with the motion. See :data:`PRESETS` for the kinds of sequences.

Modules: ``textures`` (photographs shipped with scikit-image and procedural textures, mip-mapped),
``scene`` (planar primitives), ``primitives`` and ``props`` (faceted solids, furniture and street
objects), ``camera_path`` (trajectories), ``raycast`` (the ray caster),
``imu`` (gyro and its noise), ``corruptions`` (what a real camera adds), ``presets`` and
``generate`` (``render``).
"""

from mipstereo.data.synthetic.camera_path import CameraPath
from mipstereo.data.synthetic.corruptions import Corruptions, FrameCorruption
from mipstereo.data.synthetic.generate import (
    build_world,
    render,
    render_frame,
    resolve_preset,
    stereo_calibration,
)
from mipstereo.data.synthetic.imu import GyroNoise
from mipstereo.data.synthetic.presets import PRESETS, Preset
from mipstereo.data.synthetic.scene import Plane, Scene

__all__ = ["render", "build_world", "PRESETS", "Preset", "GyroNoise", "Corruptions", "FrameCorruption",
           "Scene", "Plane", "CameraPath", "render_frame", "resolve_preset", "stereo_calibration"]
