"""Scenes made of textured planar rectangles: rooms, boxes, ground, facades.

World frame: x and z horizontal, y points down (along gravity), metres. A camera with identity
rotation looks along +z with x right and y down, like the rectified left camera.

Planes are enough for the purpose and keep the ground truth exact: along a pixel's ray the inverse
depth of a plane is affine in the pixel coordinates, so disparity is known in closed form.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Plane", "Scene", "box", "room", "rectangle"]


def _unit(vector: np.ndarray) -> np.ndarray:
    norm = float(np.linalg.norm(vector))
    if norm == 0.0:
        raise ValueError("zero-length axis")
    return np.asarray(vector, np.float64) / norm


@dataclass(frozen=True)
class Plane:
    """A textured rectangle ``origin + a*u + b*v`` for ``0 <= a <= size_m[0]``, ``0 <= b <= size_m[1]``.

    Attributes:
        origin: world position of the corner (a, b) = (0, 0) [3] m.
        u, v: orthonormal in-plane axes [3]; the texture's x runs along u and its y along v.
        size_m: extent along u and v (m).
        texture: a name from :func:`mipstereo.data.synthetic.textures.texture_library`.
        texels_per_m: texture scale; the texture repeats every ``TEXTURE_SIZE / texels_per_m`` m.
        offset_texels: texture coordinates (x, y) at the corner, so tiled surfaces do not all start
            with the same texel.
        gain: RGB multiplier applied to the texture (tint times Lambertian shading).
        side: the side it can be seen from: +1 the side the normal u x v points to, -1 the other,
            0 both. The faces of closed solids are one-sided (a face seen from behind is always
            hidden by the solid's other faces), which lets the ray caster skip them.
    """

    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    size_m: tuple[float, float]
    texture: str
    texels_per_m: float = 256.0
    offset_texels: tuple[float, float] = (0.0, 0.0)
    gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    side: int = 0

    def __post_init__(self) -> None:
        u, v = _unit(self.u), _unit(self.v)
        if abs(float(u @ v)) > 1e-9:
            raise ValueError(f"plane axes must be orthogonal, got u.v = {float(u @ v):.3g}")
        if min(self.size_m) <= 0 or self.texels_per_m <= 0:
            raise ValueError(f"plane size {self.size_m} and texels_per_m {self.texels_per_m} "
                             f"must be positive")
        if self.side not in (-1, 0, 1):
            raise ValueError(f"plane side must be -1, 0 or 1, got {self.side!r}")
        object.__setattr__(self, "origin", np.asarray(self.origin, np.float64).reshape(3))
        object.__setattr__(self, "u", u)
        object.__setattr__(self, "v", v)

    @property
    def normal(self) -> np.ndarray:
        """Unit normal u x v [3]."""
        return np.cross(self.u, self.v)

    @property
    def corners(self) -> np.ndarray:
        """The four corners [4, 3] m, in order around the rectangle."""
        a, b = self.size_m
        o, u, v = self.origin, self.u, self.v
        return np.stack([o, o + a * u, o + a * u + b * v, o + b * v])


@dataclass(frozen=True)
class Scene:
    """The planes of a scene and the sky seen where no plane is hit.

    Attributes:
        planes: the rectangles.
        sky_zenith, sky_horizon: RGB (0..255) of the sky gradient, by ray elevation; closed scenes
            (rooms) never show it.
    """

    planes: tuple[Plane, ...]
    sky_zenith: tuple[float, float, float] = (70.0, 120.0, 200.0)
    sky_horizon: tuple[float, float, float] = (200.0, 215.0, 230.0)
    arrays: dict[str, np.ndarray] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.planes:
            raise ValueError("a scene needs at least one plane")
        object.__setattr__(self, "planes", tuple(self.planes))
        object.__setattr__(self, "arrays", {
            "origin": np.stack([p.origin for p in self.planes]),
            "u": np.stack([p.u for p in self.planes]),
            "v": np.stack([p.v for p in self.planes]),
            "normal": np.stack([p.normal for p in self.planes]),
            "size_m": np.array([p.size_m for p in self.planes], np.float64),
            "texels_per_m": np.array([p.texels_per_m for p in self.planes], np.float64),
            "offset_texels": np.array([p.offset_texels for p in self.planes], np.float64),
            "gain": np.array([p.gain for p in self.planes], np.float32),
            "side": np.array([p.side for p in self.planes], np.float64),
            "corners": np.stack([p.corners for p in self.planes]),
        })

    def __len__(self) -> int:
        return len(self.planes)


def lambert(normal: np.ndarray, ambient: float = 0.55, light: tuple[float, float, float] = (0.3, -0.8, 0.5)
            ) -> float:
    """Brightness of a double-sided surface under a fixed directional light (view independent)."""
    direction = _unit(np.asarray(light, np.float64))
    return ambient + (1.0 - ambient) * abs(float(normal @ direction))


def rectangle(origin: Iterable[float], u: Iterable[float], v: Iterable[float], size_m: tuple[float, float],
              texture: str, texels_per_m: float, tint: tuple[float, float, float] = (1.0, 1.0, 1.0),
              offset_texels: tuple[float, float] = (0.0, 0.0), seen_from: Iterable[float] | None = None
              ) -> Plane:
    """A :class:`Plane` whose gain is ``tint`` times its Lambertian shading.

    ``seen_from``: a point on the side the rectangle can be seen from (e.g. inside a room, outside
    a box); None = both sides.
    """
    u_a, v_a = _unit(np.asarray(u, np.float64)), _unit(np.asarray(v, np.float64))
    normal = np.cross(u_a, v_a)
    shade = lambert(normal)
    gain = tuple(float(shade * c) for c in tint)
    origin_a = np.asarray(origin, np.float64)
    side = 0
    if seen_from is not None:
        side = int(np.sign(normal @ (np.asarray(seen_from, np.float64) - origin_a)))
    return Plane(origin_a, u_a, v_a, size_m, texture, texels_per_m, offset_texels, gain, side)


def box(centre_bottom: Iterable[float], size_m: tuple[float, float, float], yaw_rad: float,
        textures: tuple[str, str], texels_per_m: float, tint: tuple[float, float, float] = (1.0, 1.0, 1.0),
        rng: np.random.Generator | None = None) -> list[Plane]:
    """The four sides and the top of a box standing on the ground (its bottom is never seen).

    ``centre_bottom`` is the centre of the bottom face (y is down, so the top is at y - height);
    ``size_m`` = (width along x, height, depth along z) before the rotation by ``yaw_rad`` about y;
    ``textures`` = (sides, top).
    """
    cb = np.asarray(centre_bottom, np.float64)
    wx, hy, dz = size_m
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    ex, ez, down = np.array([c, 0.0, -s]), np.array([s, 0.0, c]), np.array([0.0, 1.0, 0.0])
    top_corner = cb - 0.5 * wx * ex - 0.5 * dz * ez - hy * down
    rng = rng or np.random.default_rng(0)

    def offset() -> tuple[float, float]:
        return (float(rng.uniform(0, 512)), float(rng.uniform(0, 512)))

    sides, top = textures
    faces = [
        (top_corner, ex, down, (wx, hy), sides, -ez),  # front (-z)
        (top_corner + dz * ez, ex, down, (wx, hy), sides, ez),  # back
        (top_corner, ez, down, (dz, hy), sides, -ex),  # left (-x)
        (top_corner + wx * ex, ez, down, (dz, hy), sides, ex),  # right
        (top_corner, ex, ez, (wx, dz), top, -down),  # top
    ]
    # Each face is seen only from outside: from a point beyond it along its outward direction.
    return [rectangle(o, u, v, extent, texture, texels_per_m, tint, offset(), seen_from=o + outward)
            for o, u, v, extent, texture, outward in faces]


def room(size_m: tuple[float, float, float], textures: dict[str, str], texels_per_m: dict[str, float],
         tints: dict[str, tuple[float, float, float]], rng: np.random.Generator) -> list[Plane]:
    """The inside of a room centred on x = z = 0 with its floor at y = 0 (ceiling at y = -height).

    ``size_m`` = (width along x, height, depth along z); ``textures``, ``texels_per_m`` and ``tints``
    are keyed by surface: "floor", "ceiling", "front" (+z), "back" (-z), "left" (-x), "right" (+x).
    """
    wx, hy, dz = size_m
    x0, x1, z0, z1, top = -wx / 2, wx / 2, -dz / 2, dz / 2, -hy
    ex, ey, ez = np.eye(3)
    geometry = {
        "floor": ((x0, 0.0, z0), ex, ez, (wx, dz)),
        "ceiling": ((x0, top, z0), ex, ez, (wx, dz)),
        "front": ((x0, top, z1), ex, ey, (wx, hy)),
        "back": ((x1, top, z0), -ex, ey, (wx, hy)),
        "left": ((x0, top, z0), ez, ey, (dz, hy)),
        "right": ((x1, top, z1), -ez, ey, (dz, hy)),
    }
    planes = []
    for name, (origin, u, v, extent) in geometry.items():
        offset = (float(rng.uniform(0, 512)), float(rng.uniform(0, 512)))
        planes.append(rectangle(origin, u, v, extent, textures[name], texels_per_m[name],
                                tints.get(name, (1.0, 1.0, 1.0)), offset, seen_from=(0.0, -hy / 2, 0.0)))
    return planes
