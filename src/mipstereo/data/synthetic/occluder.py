"""Near-occluder events: a dark textured card (a hand, a passing object) 0.2-0.5 m from the camera
crosses part of the view for 3-6 frames (``Corruptions.occluders`` events per sequence).

The card is a plane of the scene that moves with the camera (:class:`~mipstereo.data.synthetic.scene.RigidMotion`
defined in the left camera's frame), so disparity, occlusion and everything visible behind it stay
exact. Between its frames it is parked behind the camera, where the ray caster culls it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from mipstereo.data.synthetic.camera_path import CameraPath, euler_to_matrix
from mipstereo.data.synthetic.scene import Plane, RigidMotion, Scene
from mipstereo.data.synthetic.textures import NATURAL, TEXTURE_SIZE

__all__ = ["OccluderEvent", "plan_occluders", "add_occluders"]

_PARKED_M = np.array([0.0, 0.0, -10.0])  # camera-frame position between events: behind the camera


@dataclass(frozen=True)
class OccluderEvent:
    """One crossing. Frames ``first .. first + n_frames - 1``; the card's centre moves in the camera
    frame from ``start_m`` to ``end_m`` [3] m over the event (linearly in time, from half a frame
    before the first frame to half a frame after the last); ``half_size_m`` (along x, y) m;
    ``rotation`` [3, 3] its tilt in the camera frame; ``texture`` and ``gain`` its look."""

    first: int
    n_frames: int
    start_m: np.ndarray
    end_m: np.ndarray
    half_size_m: tuple[float, float]
    rotation: np.ndarray
    texture: str
    gain: tuple[float, float, float]

    @property
    def frames(self) -> range:
        return range(self.first, self.first + self.n_frames)


def plan_occluders(n_events: int, n_frames: int, rng: np.random.Generator) -> list[OccluderEvent]:
    """Draw ``n_events`` crossings in a sequence of ``n_frames`` frames (deterministic given ``rng``)."""
    events = []
    for _ in range(n_events):
        length = int(min(rng.integers(3, 7), n_frames))
        first = int(rng.integers(0, n_frames - length + 1))
        depth = float(rng.uniform(0.2, 0.5))
        side = float(rng.choice([-1.0, 1.0]))
        # The card enters from one side and stops short of the other: it covers part of the view.
        start = np.array([side * rng.uniform(0.6, 0.9), rng.uniform(-0.3, 0.3), 1.0]) * depth
        end = np.array([side * rng.uniform(-0.3, 0.2), rng.uniform(-0.3, 0.3), rng.uniform(0.9, 1.1)]) * depth
        half = (float(depth * rng.uniform(0.15, 0.35)), float(depth * rng.uniform(0.3, 0.6)))
        angles = rng.uniform(-0.4, 0.4, 3) * [1.0, 1.0, 0.5]
        rotation = euler_to_matrix(*(np.array([a]) for a in angles))[0]
        texture = str(rng.choice([*NATURAL, "noise"]))
        gain = tuple(float(v) for v in rng.uniform(0.2, 0.45) * rng.uniform(0.8, 1.2, 3))
        events.append(OccluderEvent(first, length, start, end, half, rotation, texture, gain))
    return events


def _camera_pose(event: OccluderEvent, path: CameraPath, fps: float
                 ) -> Callable[[float], tuple[np.ndarray, np.ndarray]]:
    """t -> (R, shift) taking the card as built (centred at the origin, facing -z) to the world."""
    t0 = (event.first - 0.5) / fps
    t1 = (event.first + event.n_frames - 0.5) / fps

    def pose(t: float) -> tuple[np.ndarray, np.ndarray]:
        position, rotations = path.pose(np.array([t]))
        if t0 <= t <= t1:
            f = (t - t0) / (t1 - t0)
            local, tilt = event.start_m + f * (event.end_m - event.start_m), event.rotation
        else:
            local, tilt = _PARKED_M, np.eye(3)
        return rotations[0] @ tilt, rotations[0] @ local + position[0]

    return pose


def add_occluders(scene: Scene, path: CameraPath, events: list[OccluderEvent], fps: float) -> Scene:
    """The scene with one card per event appended after its planes, in the order of ``events``."""
    planes, motions = list(scene.planes), list(scene.motions)
    for event in events:
        hx, hy = event.half_size_m
        card = Plane(np.array([-hx, -hy, 0.0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]),
                     (2 * hx, 2 * hy), event.texture, TEXTURE_SIZE / (2 * hx), (0.0, 0.0), event.gain, 0)
        motions.append(RigidMotion((len(planes),), _camera_pose(event, path, fps)))
        planes.append(card)
    return replace(scene, planes=tuple(planes), motions=tuple(motions))
