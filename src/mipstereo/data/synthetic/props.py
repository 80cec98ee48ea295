"""Props that stand on the ground of the room and street scenes: cuboids, upright cylinders, tables,
shelves with books, car-like boxes and signs on poles, as closed faceted solids (``primitives``).

Ground frame as in ``scene``: y points down and the ground is y = 0, so a prop of height h spans
y from -h to 0; ``yaw_rad`` turns it about the vertical as ``scene.box`` does (local x along
(cos, 0, -sin)). Every face is one-sided (seen from outside) and shaded by Lambert's law under the
scene's light (:class:`Lighting`), as the ``flying`` solids are; faces resting on the ground are
left out (never seen).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mipstereo.data.synthetic.primitives import cuboid_faces, prism_faces, solid_planes
from mipstereo.data.synthetic.scene import Plane

__all__ = ["Lighting", "Look", "yaw_matrix", "cuboid", "cylinder", "table", "shelf", "car", "sign"]


@dataclass(frozen=True)
class Lighting:
    """A directional light plus ambient (``primitives.lambert_gain``).

    Attributes:
        direction: unit vector [3] towards the light (y down: a light above has y < 0); the
            default is ``scene.lambert``'s, so props match the rooms and streets.
        ambient: brightness of a face turned away from the light, in [0, 1].
    """

    direction: tuple[float, float, float] | np.ndarray = (0.3, -0.8, 0.5)
    ambient: float = 0.55

    def __post_init__(self) -> None:
        direction = np.asarray(self.direction, np.float64)
        object.__setattr__(self, "direction", direction / np.linalg.norm(direction))


@dataclass(frozen=True)
class Look:
    """How a surface looks: a texture name, its scale (texels per m) and an RGB tint."""

    texture: str
    texels_per_m: float
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)


def yaw_matrix(yaw_rad: float) -> np.ndarray:
    """Rotation about the vertical (y) [3, 3] taking local x to (cos, 0, -sin) and local z to (sin, 0, cos)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _solid(faces: list[np.ndarray], rotation: np.ndarray, centre: np.ndarray, look: Look, light: Lighting,
           rng: np.random.Generator) -> list[Plane]:
    return solid_planes(faces, rotation, np.asarray(centre, np.float64), look.texture, look.texels_per_m,
                        np.asarray(look.tint), light.direction, light.ambient, rng, closed=True)


def cuboid(centre_bottom: np.ndarray, size_m: tuple[float, float, float], yaw_rad: float, look: Look,
           light: Lighting, rng: np.random.Generator, on_ground: bool = True) -> list[Plane]:
    """A box with its bottom face's centre at ``centre_bottom`` [3] m; ``size_m`` = (width along local
    x, height, depth along local z). ``on_ground``: its bottom face is left out (it is never seen)."""
    width, height, depth = size_m
    centre = np.asarray(centre_bottom, np.float64) - [0.0, height / 2, 0.0]
    faces = cuboid_faces((width / 2, height / 2, depth / 2))
    if on_ground:
        faces = faces[:3] + faces[4:]  # faces[3] is the y = +h/2 face: the bottom (y points down)
    return _solid(faces, yaw_matrix(yaw_rad), centre, look, light, rng)


def cylinder(centre_bottom: np.ndarray, radius_m: float, height_m: float, n_sides: int, look: Look,
             light: Lighting, rng: np.random.Generator) -> list[Plane]:
    """An upright ``n_sides``-gon prism (a faceted cylinder, a pole when thin) standing on the ground:
    its sides and its top cap."""
    sides_and_caps = prism_faces(n_sides, radius_m, height_m / 2)
    faces = sides_and_caps[:n_sides] + sides_and_caps[-1:]  # the bottom cap rests on the ground
    # Prism axis z -> world up (-y): the "top" cap (z = +h/2) is the upper one.
    upright = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    centre = np.asarray(centre_bottom, np.float64) - [0.0, height_m / 2, 0.0]
    return _solid(faces, upright, centre, look, light, rng)


def table(centre_bottom: np.ndarray, size_m: tuple[float, float, float], yaw_rad: float, top: Look, legs: Look,
          light: Lighting, rng: np.random.Generator) -> list[Plane]:
    """A table: a 4 cm slab (its underside shows from a low view) on four square 5 cm legs near its
    corners; ``size_m`` = (width, height, depth) as in :func:`cuboid`."""
    width, height, depth = size_m
    base = np.asarray(centre_bottom, np.float64)
    rotation = yaw_matrix(yaw_rad)
    slab = 0.04
    planes = cuboid(base - [0.0, height - slab, 0.0], (width, slab, depth), yaw_rad, top, light, rng,
                    on_ground=False)
    for sx in (-1, 1):
        for sz in (-1, 1):
            foot = base + rotation @ np.array([sx * (width / 2 - 0.08), 0.0, sz * (depth / 2 - 0.08)])
            planes += cuboid(foot, (0.05, height - slab, 0.05), yaw_rad, legs, light, rng)
    return planes


def shelf(centre_bottom: np.ndarray, size_m: tuple[float, float, float], yaw_rad: float, n_boards: int,
          frame: Look, books: list[Look], light: Lighting, rng: np.random.Generator) -> list[Plane]:
    """An open shelf: two side panels, ``n_boards`` boards from 10 cm up to the top, and rows of books
    (thin boxes of random size, each with a random one of ``books``) on every board but the
    top one. ``size_m`` = (width, height, depth) as in :func:`cuboid`; it is open at the back (stand
    it against a wall)."""
    width, height, depth = size_m
    base = np.asarray(centre_bottom, np.float64)
    rotation = yaw_matrix(yaw_rad)
    panel, board = 0.025, 0.02

    def at(x: float, y_up: float, z: float = 0.0) -> np.ndarray:
        return base + rotation @ np.array([x, -y_up, z])

    planes: list[Plane] = []
    for sx in (-1, 1):
        planes += cuboid(at(sx * (width - panel) / 2, 0.0), (panel, height, depth), yaw_rad, frame, light, rng)
    inner = width - 2 * panel
    levels = np.linspace(0.1, height - board, n_boards)
    for k, level in enumerate(levels):
        planes += cuboid(at(0.0, float(level)), (inner, board, depth), yaw_rad, frame, light, rng,
                         on_ground=False)
        if k + 1 == len(levels):
            break
        room_m = float(levels[k + 1] - level - board)
        x = -inner / 2 + float(rng.uniform(0.0, 0.1))
        while True:
            thick = float(rng.uniform(0.03, 0.08))
            if x + thick > inner / 2 - 0.01:
                break
            look = books[int(rng.integers(len(books)))]
            size = (thick, room_m * float(rng.uniform(0.55, 0.9)), depth * float(rng.uniform(0.6, 0.9)))
            # 1 mm above the board: a book's bottom and the board's top never share a plane.
            planes += cuboid(at(x + thick / 2, float(level) + board + 0.001, depth / 2 - size[2] / 2 - 0.01),
                             size, yaw_rad, look, light, rng, on_ground=False)
            x += thick + (float(rng.uniform(0.1, 0.3)) if rng.random() < 0.15 else 0.0)
    return planes


def car(centre_bottom: np.ndarray, yaw_rad: float, body: Look, cabin: Look, light: Lighting,
        rng: np.random.Generator) -> list[Plane]:
    """A car-like pair of boxes: a 1.8 x 0.9 x 4.2 m body 0.2 m above the ground on a dark skirt,
    and a cabin 0.55 m high set back on it (local z is the car's length)."""
    base = np.asarray(centre_bottom, np.float64)
    rotation = yaw_matrix(yaw_rad)
    skirt = Look("plain", body.texels_per_m, (0.15, 0.15, 0.15))
    planes = cuboid(base, (1.6, 0.2, 3.7), yaw_rad, skirt, light, rng)
    planes += cuboid(base - [0.0, 0.2, 0.0], (1.8, 0.7, 4.2), yaw_rad, body, light, rng, on_ground=False)
    cabin_length = float(rng.uniform(1.8, 2.4))
    planes += cuboid(base + rotation @ np.array([0.0, -0.9, float(rng.uniform(-0.5, 0.2))]),
                     (1.6, 0.55, cabin_length), yaw_rad, cabin, light, rng, on_ground=False)
    return planes


def sign(centre_bottom: np.ndarray, yaw_rad: float, pole: Look, face: Look, light: Lighting,
         rng: np.random.Generator, height_m: float = 2.4, face_m: tuple[float, float] = (0.7, 0.5)
         ) -> list[Plane]:
    """A sign: a 6 cm octagonal pole ``height_m`` high carrying a 3 cm thick panel of ``face_m``
    (width, height) at its top, facing local -z (towards a camera looking along +z at yaw 0)."""
    base = np.asarray(centre_bottom, np.float64)
    rotation = yaw_matrix(yaw_rad)
    planes = cylinder(base, 0.03, height_m, 8, pole, light, rng)
    panel_bottom = base + rotation @ np.array([0.0, -(height_m - face_m[1]), -0.05])
    planes += cuboid(panel_bottom, (face_m[0], face_m[1], 0.03), yaw_rad, face, light, rng, on_ground=False)
    return planes
