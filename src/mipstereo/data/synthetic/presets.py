"""The presets: a scene, a camera path, a camera and its sensors for each kind of sequence.

* ``handheld``: a furnished, cluttered room (cabinet, boxes, shelves of books, a table, bins and
  floor lamps, posters and pictures; natural photographs on half of the props and on some walls)
  scanned by a hand-held stereo camera with a phone-grade gyro, rotation dominant, 10 fps, a
  ZED-like rig (as the paper's own ZED sequences). Everything stands 1.6 m or more (horizontally)
  from the camera's start, so the disparities stay those of the room.
* ``driving``: a street with facades (some natural photographs, with shop signs), parked cars,
  poles, lamp posts, signs, bins and cabinets seen from a car, forward motion with gentle turns,
  10 fps, a KITTI-like rig (0.54 m baseline). Roadside objects stay on the parking lane and the
  sidewalk, as far from the camera as the parked cars.
* ``orbit``: a camera circling a stack of crates in a courtyard and looking at it: rotation and
  translation tied together, as in an object scan.
* ``flying``: in the spirit of FlyingThings3D, 10-40 random faceted solids and cards (boxes, UV
  spheres and ellipsoids, 12-gon cylinders, thin poles and bars, slanted cards) with natural
  photographs and procedural textures, flying in front of a far textured wall, half of them moving
  on their own (rigid motions the gyro cannot explain); disparity from a few px (the wall) up to
  about a quarter of the width; a drifting, panning camera with a wider (0.25 m) baseline.
* ``flying-near``: ``flying`` with the wall 1.1-6 m away (log-uniform) and always a natural
  photograph, so the background itself spans 2-12 % of the width in disparity, as a close-up (a
  table-top scene, a Middlebury pair) has:
  ``flying``'s wall sits at 1-2 %, so it teaches nothing about large disparities over wide areas.

Every room, street and courtyard holds texture-less surfaces (plain paint, car bodies) and
repetitive ones (tiles, window grids, stripes) on purpose, beside photographic textures.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial

import numpy as np

from mipstereo.data.synthetic.camera_path import (
    CameraPath,
    Sines,
    driving_path,
    euler_to_matrix,
    flying_path,
    handheld_path,
    orbit_path,
)
from mipstereo.data.synthetic.corruptions import Corruptions, FrameCorruption
from mipstereo.data.synthetic.imu import GyroNoise
from mipstereo.data.synthetic.primitives import (
    Solid,
    cuboid_faces,
    lambert_gain,
    prism_faces,
    solid_planes,
    uv_sphere_faces,
)
from mipstereo.data.synthetic.props import Lighting, Look, car, cuboid, cylinder, shelf, sign, table
from mipstereo.data.synthetic.scene import Plane, RigidMotion, Scene, box, polygon, rectangle, room
from mipstereo.data.synthetic.textures import NATURAL, POSTERS, TEXTURE_SIZE

__all__ = ["Preset", "PRESETS", "handheld_world", "driving_world", "orbit_world", "flying_world"]

# A world builder: (generator, duration in s) -> the scene and the camera path through it.
WorldBuilder = Callable[[np.random.Generator, float], tuple[Scene, CameraPath]]


@dataclass(frozen=True)
class Preset:
    """Everything but the size, length and seed of a synthetic sequence.

    Attributes:
        name: the preset's name; sequences are named "<name>-s<seed>".
        world: builds the scene and the camera path from a generator and the duration (s).
        fps: frame rate; 10 as the paper's ZED and KITTI sequences.
        imu_rate_hz: gyro rate; 200 Hz is a phone's default fast rate. A multiple of ``fps`` puts
            every frame on a gyro sample, which makes integration exact (otherwise the zero-order hold
            over split intervals is off by ~1e-3 degrees over 100 frames).
        focal_ratio: fx / width (fy = fx): 0.55 is a ZED at its default lens (fx ~ 350 px at
            672 px wide), 0.58 is KITTI's (721 px at 1242).
        baseline_m: stereo baseline; 0.12 m is a ZED, 0.54 m KITTI.
        gyro_noise: the gyro's error model.
        corruptions: the image corruptions: options drawn per frame (:class:`Corruptions`) or a
            per-frame list of :class:`FrameCorruption`, one per frame, used as given.
    """

    name: str
    world: WorldBuilder
    fps: float = 10.0
    imu_rate_hz: float = 200.0
    focal_ratio: float = 0.55
    baseline_m: float = 0.12
    gyro_noise: GyroNoise = field(default_factory=GyroNoise)
    corruptions: Corruptions | tuple[FrameCorruption, ...] = field(default_factory=Corruptions)

    def __post_init__(self) -> None:
        for name in ("fps", "imu_rate_hz", "focal_ratio", "baseline_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"preset {self.name!r}: {name} must be a positive number, got {value!r}")


def _tint(rng: np.random.Generator, spread: float = 0.15, brightness: float = 1.0) -> tuple[float, float, float]:
    """A random colour tint around grey (RGB gains), times ``brightness`` (dark paint below 1)."""
    return tuple(brightness * float(v) for v in np.clip(1.0 + rng.uniform(-spread, spread, 3), 0.5, 1.4))


def _offsets(rng: np.random.Generator) -> tuple[float, float]:
    return (float(rng.uniform(0, TEXTURE_SIZE)), float(rng.uniform(0, TEXTURE_SIZE)))


def _poster(rng: np.random.Generator, wall: Plane, name: str, inward_m: float = 0.02) -> Plane:
    """A photograph hung on a wall, ``inward_m`` in front of it, shown once (no tiling)."""
    side = float(rng.uniform(0.6, 1.1))
    a = float(rng.uniform(0.3, wall.size_m[0] - side - 0.3))
    b = float(rng.uniform(0.3, min(1.0, wall.size_m[1] - side - 0.3)))
    inward = wall.normal * (inward_m if wall.normal @ (-wall.origin) > 0 else -inward_m)
    origin = wall.origin + a * wall.u + b * wall.v + inward
    return rectangle(origin, wall.u, wall.v, (side, side), name, TEXTURE_SIZE / side)


def handheld_world(rng: np.random.Generator, duration_s: float) -> tuple[Scene, CameraPath]:
    """A room 4.5-6.5 m by 5-7 m with furniture, posters, a texture-less wall and a repetitive one, and
    clutter (``_room_clutter``): shelves of books, boxes, a table, bins and lamps, pictures; half of
    the other walls and the floor are photographs."""
    del duration_s  # the camera stays near the room's centre whatever the length
    size = (float(rng.uniform(4.5, 6.5)), float(rng.uniform(2.5, 3.0)), float(rng.uniform(5.0, 7.0)))
    walls = ["front", "back", "left", "right"]
    rng.shuffle(walls)
    textures = {"floor": str(rng.choice(["tiles", "noise", "grass"])), "ceiling": "plain",
                walls[0]: "plain", walls[1]: "brick", walls[2]: str(rng.choice(["stripes", "tiles"])),
                walls[3]: str(rng.choice(["noise", "moon", "plain"]))}
    scales = {"floor": 180.0, "ceiling": 100.0, **{w: float(rng.uniform(150, 300)) for w in walls}}
    tints = {name: _tint(rng) for name in textures}
    tints["ceiling"] = (1.1, 1.1, 1.1)
    planes = room(size, textures, scales, tints, rng)
    by_name = dict(zip(["floor", "ceiling", "front", "back", "left", "right"], planes, strict=True))
    for wall, poster in zip(walls[1:], rng.permutation(POSTERS)[: int(rng.integers(1, 4))], strict=False):
        planes.append(_poster(rng, by_name[wall], str(poster)))
    half_x, half_z = size[0] / 2, size[2] / 2
    # A cabinet against a wall guarantees occlusions; more furniture stands anywhere that keeps
    # 1.3 m from the camera's start at the centre (the camera sways by at most 0.25 m).
    pieces = [(float(rng.uniform(-half_x + 1.0, half_x - 1.0)), half_z - 0.6)]
    for _ in range(int(rng.integers(3, 6))):
        for _attempt in range(20):
            x, z = rng.uniform(-half_x + 0.6, half_x - 0.6), rng.uniform(-half_z + 0.6, half_z - 0.6)
            if np.hypot(x, z) > 1.6 and all(np.hypot(x - px, z - pz) > 1.2 for px, pz in pieces):
                pieces.append((float(x), float(z)))
                break
    for k, (x, z) in enumerate(pieces):
        dims = (float(rng.uniform(0.5, 1.2)), float(rng.uniform(0.4, 1.2 if k else 1.6)),
                float(rng.uniform(0.4, 0.8)))
        sides = str(rng.choice(["noise", "plain", "stripes", "gravel", "moon"]))
        top = str(rng.choice(["plain", "tiles", "noise"]))
        yaw = 0.0 if k == 0 else float(rng.uniform(-0.6, 0.6))
        planes += box((x, 0.0, z), dims, yaw, (sides, top), float(rng.uniform(250, 450)), _tint(rng), rng)
    start = np.array([rng.uniform(-0.3, 0.3), -rng.uniform(1.4, 1.6), rng.uniform(-0.3, 0.3)])
    path = handheld_path(rng, start, yaw0=float(rng.uniform(-np.pi, np.pi)))
    # The clutter is drawn after the path, so that every seed keeps the camera path it had before it.
    for name in (walls[2], walls[3], "floor"):  # the texture-less and the brick wall stay as they are
        if rng.random() < 0.5:
            index = list(by_name).index(name)
            planes[index] = replace(planes[index], texture=str(rng.choice(_TILING_NATURAL)))
    for wall in rng.permutation(walls)[: int(rng.integers(1, 4))]:  # pictures, 1 cm before the posters
        planes.append(_poster(rng, by_name[str(wall)], str(rng.choice(NATURAL)), inward_m=0.03))
    planes += _room_clutter(rng, size, pieces)
    return Scene(tuple(planes)), path


# Photographs that tile over large surfaces (posters are shown once).
_TILING_NATURAL = tuple(name for name in NATURAL if name not in POSTERS)
_ROOM_PROCEDURAL = ("noise", "plain", "stripes", "tiles")


def _mixed_look(rng: np.random.Generator, texels_per_m: tuple[float, float], spread: float = 0.2) -> Look:
    """A natural photograph half of the time, else a procedural texture; a random scale and tint."""
    texture = rng.choice(_TILING_NATURAL) if rng.random() < 0.5 else rng.choice(_ROOM_PROCEDURAL)
    return Look(str(texture), float(rng.uniform(*texels_per_m)), _tint(rng, spread))


def _free_spot(rng: np.random.Generator, half_x: float, half_z: float, taken: list[tuple[float, float]],
               radius_m: float, apart_m: float) -> tuple[float, float] | None:
    """A floor point for a prop of footprint radius ``radius_m``: inside the walls, its footprint 1 m
    or more from the camera's start (the room's centre; its centre 1.6 m or more, as the
    furniture's) and ``apart_m`` from every point of ``taken`` (appended to it); None after 20 tries."""
    margin = radius_m + 0.05
    for _attempt in range(20):
        x = float(rng.uniform(-half_x + margin, half_x - margin))
        z = float(rng.uniform(-half_z + margin, half_z - margin))
        if np.hypot(x, z) > max(1.6, 1.0 + radius_m) and all(np.hypot(x - px, z - pz) > apart_m
                                                                for px, pz in taken):
            taken.append((x, z))
            return x, z
    return None


def _room_clutter(rng: np.random.Generator, size: tuple[float, float, float],
                  taken: list[tuple[float, float]]) -> list[Plane]:
    """Shelves of books against the walls, more boxes, a table, bins, stools and floor lamps
    (cylinders and poles), half of them natural photographs; every footprint 1 m or more
    (horizontally) from the camera's start, as the furniture's, so the disparities stay the room's."""
    light = Lighting()
    half_x, half_z = size[0] / 2, size[2] / 2
    planes: list[Plane] = []
    # The cabinet stands against the +z wall: shelves go against the others, facing the room
    # (yaw turns local +z, the shelf's open front, to the wall's inward direction).
    for wall in rng.permutation(["back", "left", "right"])[: int(rng.integers(1, 3))]:
        width, height, depth = float(rng.uniform(0.8, 1.5)), float(rng.uniform(1.2, 2.0)), float(rng.uniform(0.28, 0.4))
        half_wall = half_x if wall == "back" else half_z
        along = float(rng.uniform(-half_wall + width / 2 + 0.3, half_wall - width / 2 - 0.3))
        gap = depth / 2 + 0.01
        x, z, yaw = {"back": (along, -half_z + gap, 0.0), "left": (-half_x + gap, along, np.pi / 2),
                     "right": (half_x - gap, along, -np.pi / 2)}[str(wall)]
        if not all(np.hypot(x - px, z - pz) > 1.0 for px, pz in taken):
            continue
        taken.append((x, z))
        books = [_mixed_look(rng, (400.0, 900.0), 0.35) for _ in range(4)]
        planes += shelf(np.array([x, 0.0, z]), (width, height, depth), yaw, int(rng.integers(3, 6)),
                        _mixed_look(rng, (300.0, 500.0)), books, light, rng)
    for _ in range(int(rng.integers(2, 5))):  # boxes, crates
        dims = (float(rng.uniform(0.3, 0.9)), float(rng.uniform(0.3, 1.0)), float(rng.uniform(0.3, 0.8)))
        spot = _free_spot(rng, half_x, half_z, taken, float(np.hypot(dims[0], dims[2])) / 2, 1.0)
        if spot is not None:
            planes += cuboid(np.array([spot[0], 0.0, spot[1]]), dims, float(rng.uniform(-np.pi, np.pi)),
                             _mixed_look(rng, (250.0, 450.0)), light, rng)
    if rng.random() < 0.7:
        dims = (float(rng.uniform(0.8, 1.4)), float(rng.uniform(0.7, 0.8)), float(rng.uniform(0.6, 0.9)))
        spot = _free_spot(rng, half_x, half_z, taken, float(np.hypot(dims[0], dims[2])) / 2, 1.4)
        if spot is not None:
            planes += table(np.array([spot[0], 0.0, spot[1]]), dims, float(rng.uniform(-np.pi, np.pi)),
                            _mixed_look(rng, (300.0, 500.0)), Look("plain", 300.0, _tint(rng, 0.4)), light, rng)
    for _ in range(int(rng.integers(2, 5))):  # bins and stools (12-gons), floor lamps (thin octagons)
        lamp = rng.random() < 0.5
        radius = float(rng.uniform(0.015, 0.035) if lamp else rng.uniform(0.15, 0.3))
        spot = _free_spot(rng, half_x, half_z, taken, radius, 0.7)
        if spot is None:
            continue
        base = np.array([spot[0], 0.0, spot[1]])
        if lamp:
            planes += cylinder(base, radius, float(rng.uniform(1.3, 1.9)), 8, _mixed_look(rng, (600.0, 900.0)),
                               light, rng)
        else:
            planes += cylinder(base, radius, float(rng.uniform(0.4, 0.9)), 12, _mixed_look(rng, (300.0, 600.0)),
                               light, rng)
    return planes


def _lengthwise(origin, u, v, size_m: tuple[float, float], axis: int, texture: str, texels_per_m: float,
                tint: tuple[float, float, float], offset: tuple[float, float], piece_m: float = 30.0
                ) -> list[Plane]:
    """A long rectangle cut along ``axis`` (0: u, 1: v) into pieces of ``piece_m`` with one continuous
    texture. Long thin surfaces (kerbs, lane marks) seen along a street have huge screen bounding
    boxes; pieces have small ones, which is what the ray caster's cost grows with."""
    direction = np.asarray(u if axis == 0 else v, np.float64)
    length = size_m[axis]
    pieces = []
    for start in np.arange(0.0, length, piece_m):
        extent = list(size_m)
        extent[axis] = float(min(piece_m, length - start))
        shift = list(offset)
        shift[axis] += float(start * texels_per_m)
        pieces.append(rectangle(np.asarray(origin, np.float64) + start * direction, u, v, tuple(extent),
                                texture, texels_per_m, tint, tuple(shift)))
    return pieces


def driving_world(rng: np.random.Generator, duration_s: float) -> tuple[Scene, CameraPath]:
    """A straight street: road with lane marks, kerbs, sidewalks (tiles or photographs), building
    blocks of varying setback (their side walls make occlusions; a third of them photographs) with
    shop signs, parked cars (body and cabin), poles, lamp posts, signs, bins and cabinets, and a
    building closing the view. The camera path is drawn first: the scene never changes it."""
    speed = float(rng.uniform(6.0, 9.0))
    path = driving_path(rng, speed, height_m=1.65, lane_x_m=1.5)
    length = 1.6 * speed * duration_s + 120.0  # the path's speed stays below 1.6 x nominal
    z0, z1 = -30.0, length
    ex, ey, ez = np.eye(3)
    planes: list[Plane] = []
    light = Lighting()
    road_half, walk = 6.5, 3.5
    planes += _lengthwise((-road_half, 0.0, z0), ex, ez, (2 * road_half, z1 - z0), 1, "gravel", 220.0,
                          (0.45, 0.45, 0.48), _offsets(rng))
    # The dashed centre line, 1 cm above the asphalt: its texture is a 3 m dash every 9 m.
    planes += _lengthwise((-0.08, -0.01, z0), ex, ez, (0.16, z1 - z0), 1, "dashes", TEXTURE_SIZE / 9.0,
                          (1.0, 1.0, 1.0), (0.0, 0.0))
    for side in (-1.0, 1.0):
        kerb_x = side * road_half
        planes += _lengthwise((kerb_x, -0.15, z0), ez, ey, (z1 - z0, 0.15), 0, "noise", 300.0,
                              (0.7, 0.7, 0.7), _offsets(rng))
        walk_x0 = kerb_x if side > 0 else kerb_x - walk
        paving = "tiles" if rng.random() < 0.5 else str(rng.choice(["brick", "gravel", "coins"]))
        planes += _lengthwise((walk_x0, -0.15, z0), ex, ez, (walk, z1 - z0), 1, paving, 256.0,
                              _tint(rng, 0.1), _offsets(rng))
        z = z0
        while z < z1:  # building blocks
            width = float(rng.uniform(8.0, 20.0))
            setback = road_half + walk + float(rng.uniform(0.0, 3.0))
            height = float(rng.uniform(6.0, 18.0))
            if rng.random() < 1 / 3:
                texture = str(rng.choice(_TILING_NATURAL))
            else:
                texture = str(rng.choice(["windows", "brick", "plain", "noise", "stripes", "windows"]))
            scale = 512.0 / rng.uniform(4.0, 8.0) if texture == "windows" else float(rng.uniform(60, 150))
            planes += box((side * (setback + 6.0), 0.0, z + width / 2), (12.0, height, width), 0.0,
                          (texture, "plain"), scale, _tint(rng), rng)[:4]  # roofs are never seen
            if rng.random() < 0.6:  # a shop sign or a billboard: a photograph shown once, 5 cm out
                sign_w, sign_h = float(rng.uniform(1.5, min(4.0, width - 1.0))), float(rng.uniform(0.8, 2.0))
                corner = (side * (setback - 0.05), -float(rng.uniform(2.6, 4.0)) - sign_h,
                          z + float(rng.uniform(0.5, width - sign_w - 0.5)))
                planes.append(rectangle(corner, ez, ey, (sign_w, sign_h), str(rng.choice(NATURAL)),
                                        TEXTURE_SIZE / sign_w, _tint(rng, 0.1)))
            z += width + float(rng.choice([0.0, 0.0, rng.uniform(2.0, 5.0)]))
        z = z0 + float(rng.uniform(0, 10))
        while z < z1 - 20:  # parked cars; yaw pi on the left: cars face the way they drive
            if rng.random() < 0.6:
                body = Look("plain", 200.0, _tint(rng, 0.4))
                cabin = Look(str(rng.choice(["noise", "plain"])), 300.0, _tint(rng, 0.15, 0.35))
                planes += car(np.array([side * (road_half - 1.1), 0.0, z]), 0.0 if side > 0 else np.pi, body,
                              cabin, light, rng)
            z += float(rng.uniform(5.5, 14.0))
        z = z0 + float(rng.uniform(0, 6))
        while z < z1 - 20:  # poles, lamp posts, signs, bins and cabinets on the sidewalk
            planes += _street_prop(rng, side, z, road_half, walk, light)
            z += float(rng.uniform(4.0, 12.0))
    planes.append(rectangle((-40.0, -25.0, z1), ex, ey, (80.0, 25.0), "windows", 512.0 / 6.0, _tint(rng)))
    return Scene(tuple(planes)), path


def _street_prop(rng: np.random.Generator, side: float, z: float, road_half: float, walk: float,
                 light: Lighting) -> list[Plane]:
    """One object on the sidewalk of ``side`` (-1 left, +1 right) at ``z`` m: a square pole, a lamp
    post, a sign facing the traffic, a bin or a street cabinet (natural photographs half of the time)."""
    kind = str(rng.choice(["pole", "lamp", "sign", "bin", "cabinet"], p=[0.25, 0.2, 0.25, 0.15, 0.15]))
    x = side * (road_half + float(rng.uniform(0.4, 0.8) if kind in ("pole", "lamp", "sign")
                                  else rng.uniform(0.6, walk - 0.6)))
    base = np.array([x, -0.15, z])
    if kind == "pole":
        return box(base, (0.25, 4.0, 0.25), 0.0, ("noise", "plain"), 400.0, _tint(rng, 0.1), rng)[:4]
    if kind == "lamp":
        return cylinder(base, 0.08, float(rng.uniform(4.5, 6.0)), 8, Look("noise", 400.0, _tint(rng, 0.1, 0.6)),
                        light, rng)
    if kind == "sign":
        size = (float(rng.uniform(0.5, 1.0)), float(rng.uniform(0.4, 0.8)))
        # The picture shown about once across the panel.
        face = Look(str(rng.choice(NATURAL + _PROCEDURAL)), TEXTURE_SIZE / size[0], _tint(rng, 0.2))
        return sign(base, 0.0, Look("plain", 300.0, _tint(rng, 0.1, 0.5)), face, light, rng,
                    height_m=float(rng.uniform(2.2, 2.8)), face_m=size)
    if kind == "bin":
        return cylinder(base, float(rng.uniform(0.25, 0.4)), float(rng.uniform(0.8, 1.1)), 12,
                        _mixed_look(rng, (300.0, 500.0)), light, rng)
    dims = (float(rng.uniform(0.4, 0.8)), float(rng.uniform(0.8, 1.6)), float(rng.uniform(0.4, 1.2)))
    return cuboid(base, dims, 0.0, _mixed_look(rng, (200.0, 400.0)), light, rng)


def orbit_world(rng: np.random.Generator, duration_s: float) -> tuple[Scene, CameraPath]:
    """A courtyard (gravel, four facades) with a stack of crates in the middle; the camera circles it."""
    del duration_s
    ex, ey, ez = np.eye(3)
    half = float(rng.uniform(10.0, 14.0))
    planes = [rectangle((-half, 0.0, -half), ex, ez, (2 * half, 2 * half), "gravel", 200.0, _tint(rng, 0.1),
                        _offsets(rng))]
    for k in range(4):
        angle = k * np.pi / 2
        u = np.array([np.cos(angle), 0.0, -np.sin(angle)])
        inward = np.array([np.sin(angle), 0.0, np.cos(angle)])
        height = float(rng.uniform(6.0, 10.0))
        corner = -half * inward - half * u - np.array([0.0, height, 0.0])
        texture = str(rng.choice(["windows", "brick", "plain", "stripes"]))
        planes.append(rectangle(corner, u, ey, (2 * half, height), texture,
                                512.0 / 5.0 if texture == "windows" else 120.0, _tint(rng), _offsets(rng)))
    crates = []
    for _ in range(int(rng.integers(3, 6))):
        x, z = rng.uniform(-0.8, 0.8, 2)
        dims = tuple(float(v) for v in rng.uniform(0.5, 1.1, 3))
        crates.append((float(x), float(z), dims))
    for k, (x, z, dims) in enumerate(crates):
        sides = str(rng.choice(["brick", "noise", "plain", "tiles", "moon"]))
        planes += box((x, 0.0, z), dims, float(rng.uniform(-0.8, 0.8)), (sides, "plain"),
                      float(rng.uniform(250, 450)), _tint(rng), rng)
        if k == 0:  # one crate on top of another
            planes += box((x, -dims[1], z), (0.4, 0.4, 0.4), float(rng.uniform(-0.8, 0.8)),
                          ("grass", "plain"), 300.0, _tint(rng), rng)
    path = orbit_path(rng, target=np.array([0.0, -0.5, 0.0]), radius_m=float(rng.uniform(2.6, 3.4)),
                      height_m=float(rng.uniform(1.3, 1.8)), rate_rad_s=float(rng.uniform(0.25, 0.45)))
    return Scene(tuple(planes)), path


_PROCEDURAL = ("noise", "tiles", "stripes", "windows", "plain")
_FLYING_KINDS = ("box", "card", "pole", "sphere", "cylinder")
_FLYING_KIND_P = (0.25, 0.2, 0.15, 0.2, 0.2)


def _flying_texture(rng: np.random.Generator) -> str:
    """A natural photograph two times in three, else a procedural texture."""
    return str(rng.choice(NATURAL)) if rng.random() < 2 / 3 else str(rng.choice(_PROCEDURAL))


def _flying_solid(rng: np.random.Generator, kind: str, radius_m: float) -> tuple[Solid, bool]:
    """The faces of one flying object of about ``radius_m`` and whether it is a closed solid."""
    r = radius_m
    if kind == "box":
        return cuboid_faces(tuple(float(v) for v in r * rng.uniform(0.3, 1.0, 3))), True
    if kind == "card":
        a, b = r * rng.uniform(0.5, 1.0), r * rng.uniform(0.3, 1.0)
        if rng.random() < 0.3:  # a triangle
            return [np.array([[-a, -b, 0.0], [a, -b, 0.0], [float(rng.uniform(-a, a)), b, 0.0]])], False
        return [np.array([[-a, -b, 0.0], [a, -b, 0.0], [a, b, 0.0], [-a, b, 0.0]])], False
    if kind == "pole":
        thick = r * rng.uniform(0.04, 0.12)
        if rng.random() < 0.5:
            return prism_faces(6, thick, r * rng.uniform(1.0, 2.5)), True
        return cuboid_faces((thick, thick * rng.uniform(0.5, 2.0), r * rng.uniform(1.0, 2.5))), True
    if kind == "sphere":
        radii = (r, r, r) if rng.random() < 0.5 else tuple(float(v) for v in r * rng.uniform(0.4, 1.0, 3))
        return uv_sphere_faces(10, 6, radii), True
    return prism_faces(12, r * rng.uniform(0.3, 0.8), r * rng.uniform(0.4, 1.5)), True


def _rigid_motion(rng: np.random.Generator, centre: np.ndarray, depth_m: float
                  ) -> Callable[[float], tuple[np.ndarray, np.ndarray]]:
    """A smooth random rigid motion about ``centre`` [3] m: t -> (R [3, 3], shift [3] m)."""
    drift = Sines.random(rng, [0.0, 0.0, 0.0], 0.0, [(0.03 * depth_m, 0.1 * depth_m)], [(0.05, 0.3)])
    spin = Sines.random(rng, [0.0, 0.0, 0.0], 0.0, [(0.1, 0.6)], [(0.03, 0.2)])

    def pose(t: float) -> tuple[np.ndarray, np.ndarray]:
        times = np.array([t])
        angles = spin(times)[0]
        rotation = euler_to_matrix(angles[:1], angles[1:2], angles[2:])[0]
        return rotation, centre + drift(times)[0] - rotation @ centre

    return pose


def flying_world(rng: np.random.Generator, duration_s: float, near_wall: bool = False
                 ) -> tuple[Scene, CameraPath]:
    """Random faceted objects at 0.45 m to ~0.7 x the wall's depth in front of a textured wall 8-15 m
    away, or 1.1-6 m (log-uniform) with ``near_wall`` (see the module docstring); the camera starts at
    the origin looking along +z."""
    del duration_s  # the camera stays near the origin
    light = np.array([rng.uniform(-1, 1), -rng.uniform(0.3, 1.0), -rng.uniform(0.0, 1.0)])
    light /= np.linalg.norm(light)
    ambient = float(rng.uniform(0.3, 0.6))
    wall_z = float(np.exp(rng.uniform(np.log(1.1), np.log(6.0))) if near_wall else rng.uniform(8.0, 15.0))
    nearest = min(0.6, 0.5 * wall_z)  # objects stay in front of a near wall
    tilt = euler_to_matrix(*(np.array([v]) for v in rng.uniform(-0.3, 0.3, 2)), np.zeros(1))[0]
    wall = np.array([[-2.0, -1.3, 0.0], [2.0, -1.3, 0.0], [2.0, 1.3, 0.0], [-2.0, 1.3, 0.0]]) * wall_z
    wall = wall @ tilt.T + [0.0, 0.0, wall_z]
    wall_tint = np.asarray(_tint(rng, 0.3))
    # a near wall is always a photograph: a plain one would be a wide area at a large disparity that
    # can only be guessed (part D of the default model learned to over-estimate such areas)
    texture = str(rng.choice(NATURAL)) if near_wall else _flying_texture(rng)
    planes: list[Plane] = polygon(wall, texture, TEXTURE_SIZE / (wall_z * rng.uniform(0.25, 0.8)),
                                  lambert_gain(tilt[:, 2], light, ambient, wall_tint, two_sided=True),
                                  _offsets(rng))
    motions = []
    n_objects = int(rng.integers(10, 41))
    for k in range(n_objects):
        # Depth log-uniform; the first object is near, so that the disparity range is wide.
        depth = 0.45 + 0.35 * rng.random() if k == 0 else float(
            np.exp(rng.uniform(np.log(nearest), np.log(0.7 * wall_z))))
        centre = np.array([depth * rng.uniform(-0.8, 0.8), depth * rng.uniform(-0.45, 0.45), depth])
        radius = depth * float(rng.uniform(0.06, 0.25))
        kind = str(rng.choice(_FLYING_KINDS, p=_FLYING_KIND_P))
        faces, closed = _flying_solid(rng, kind, radius)
        rotation = euler_to_matrix(*(np.array([v]) for v in rng.uniform(-np.pi, np.pi, 3)))[0]
        texture = _flying_texture(rng)
        first = len(planes)
        planes += solid_planes(faces, rotation, centre, texture, TEXTURE_SIZE / (radius * rng.uniform(1.0, 4.0)),
                               np.asarray(_tint(rng, 0.4)), light, ambient, rng, closed)
        if rng.random() < 0.5:
            motions.append(RigidMotion(tuple(range(first, len(planes))), _rigid_motion(rng, centre, depth)))
    return Scene(tuple(planes), motions=tuple(motions)), flying_path(rng)


PRESETS: dict[str, Preset] = {
    "handheld": Preset("handheld", handheld_world, focal_ratio=0.55, baseline_m=0.12),
    "driving": Preset("driving", driving_world, focal_ratio=0.58, baseline_m=0.54,
                      gyro_noise=GyroNoise(noise_density=1.0e-3, bias_std=3.0e-3, bias_random_walk=5.0e-5),
                      corruptions=Corruptions(exposure_s=0.003, flicker_std=0.02)),
    "orbit": Preset("orbit", orbit_world, focal_ratio=0.55, baseline_m=0.12),
    # A wider baseline than a ZED's: at 0.55 x width focal length, 0.25 m puts ~0.5 m at a quarter of
    # the width in disparity and the wall (8-15 m) at 1-2 % of it.
    "flying": Preset("flying", flying_world, focal_ratio=0.55, baseline_m=0.25),
    # The same rig; the wall at 1.1-6 m puts it at 2-12 % of the width.
    "flying-near": Preset("flying-near", partial(flying_world, near_wall=True), focal_ratio=0.55, baseline_m=0.25),
}
