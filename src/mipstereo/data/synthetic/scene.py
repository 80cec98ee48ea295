"""Scenes made of textured planar rectangles: rooms, boxes, ground, facades.

World frame: x and z horizontal, y points down (along gravity), metres. A camera with identity
rotation looks along +z with x right and y down, like the rectified left camera.

Planes are enough for the purpose and keep the ground truth exact: along a pixel's ray the inverse
depth of a plane is affine in the pixel coordinates, so disparity is known in closed form. A
rectangle may be cut by up to two straight lines (``Plane.cuts``), which makes triangles and
trapezoids, hence any convex polygon (``polygon``) and faceted solids (``primitives``).

Objects may move on their own: a :class:`RigidMotion` moves some planes rigidly over time and
``Scene.at(t)`` gives the scene at time t.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace

import numpy as np

__all__ = ["Plane", "Scene", "RigidMotion", "box", "room", "rectangle", "polygon", "MAX_CUTS"]

MAX_CUTS = 2  # straight cuts per rectangle: enough for triangles and trapezoids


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
        cuts: at most ``MAX_CUTS`` half-planes (p, q, r) in metres that also bound the surface: a
            point (a, b) of the rectangle belongs to it where p * a + q * b + r >= 0.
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
    cuts: tuple[tuple[float, float, float], ...] = ()

    def __post_init__(self) -> None:
        u, v = _unit(self.u), _unit(self.v)
        if abs(float(u @ v)) > 1e-9:
            raise ValueError(f"plane axes must be orthogonal, got u.v = {float(u @ v):.3g}")
        if min(self.size_m) <= 0 or self.texels_per_m <= 0:
            raise ValueError(f"plane size {self.size_m} and texels_per_m {self.texels_per_m} "
                             f"must be positive")
        if self.side not in (-1, 0, 1):
            raise ValueError(f"plane side must be -1, 0 or 1, got {self.side!r}")
        if len(self.cuts) > MAX_CUTS or any(len(cut) != 3 for cut in self.cuts):
            raise ValueError(f"plane cuts must be at most {MAX_CUTS} (p, q, r) triples, got {self.cuts!r}")
        object.__setattr__(self, "cuts", tuple(tuple(float(v) for v in cut) for cut in self.cuts))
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

    def cut_texels(self) -> np.ndarray:
        """The cuts as coefficients of (s, t, 1) in texels [MAX_CUTS, 3]; unused rows are (0, 0, 1)."""
        out = np.tile(np.array([0.0, 0.0, 1.0]), (MAX_CUTS, 1))
        for k, (p, q, r) in enumerate(self.cuts):
            out[k] = (p / self.texels_per_m, q / self.texels_per_m, r)
        return out

    def moved(self, rotation: np.ndarray, shift: np.ndarray) -> Plane:
        """The plane after the rigid motion x -> rotation @ x + shift (rotation [3, 3], shift [3] m)."""
        # A rotation keeps the axes orthonormal: skip __post_init__'s checks (this runs per plane
        # and per frame for moving objects).
        plane = object.__new__(Plane)
        plane.__dict__.update(self.__dict__, origin=rotation @ self.origin + shift, u=rotation @ self.u,
                              v=rotation @ self.v)
        return plane


@dataclass(frozen=True)
class RigidMotion:
    """Planes that move together: at time t (s) each point x of them is at ``R(t) @ x + shift(t)``.

    Attributes:
        planes: indices of the planes it moves.
        pose: t -> (R [3, 3], shift [3] m), the motion from the planes as built.
    """

    planes: tuple[int, ...]
    pose: Callable[[float], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class Scene:
    """The planes of a scene and the sky seen where no plane is hit.

    Attributes:
        planes: the rectangles.
        sky_zenith, sky_horizon: RGB (0..255) of the sky gradient, by ray elevation; closed scenes
            (rooms) never show it.
        motions: planes that move on their own (none: a static scene); see :meth:`at`.
    """

    planes: tuple[Plane, ...]
    sky_zenith: tuple[float, float, float] = (70.0, 120.0, 200.0)
    sky_horizon: tuple[float, float, float] = (200.0, 215.0, 230.0)
    motions: tuple[RigidMotion, ...] = ()
    arrays: dict[str, np.ndarray] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.planes:
            raise ValueError("a scene needs at least one plane")
        object.__setattr__(self, "planes", tuple(self.planes))
        origin = np.stack([p.origin for p in self.planes])
        u, v = np.stack([p.u for p in self.planes]), np.stack([p.v for p in self.planes])
        size = np.array([p.size_m for p in self.planes], np.float64)
        a, b = size[:, :1] * u, size[:, 1:] * v
        object.__setattr__(self, "arrays", {
            "origin": origin,
            "u": u,
            "v": v,
            "normal": np.cross(u, v),
            "size_m": size,
            "texels_per_m": np.array([p.texels_per_m for p in self.planes], np.float64),
            "offset_texels": np.array([p.offset_texels for p in self.planes], np.float64),
            "gain": np.array([p.gain for p in self.planes], np.float32),
            "side": np.array([p.side for p in self.planes], np.float64),
            "corners": np.stack([origin, origin + a, origin + a + b, origin + b], axis=1),  # as Plane.corners
            "cut": np.stack([p.cut_texels() for p in self.planes]),
        })
        object.__setattr__(self, "motions", tuple(self.motions))

    def __len__(self) -> int:
        return len(self.planes)

    def at(self, t: float) -> Scene:
        """The scene at time t (s): every :class:`RigidMotion` applied; the same scene if none.

        Plane indices, textures and gains do not change, so shading tables built for this scene
        (``raycast.Surfaces``) serve every time.
        """
        if not self.motions:
            return self
        planes = list(self.planes)
        for motion in self.motions:
            rotation, shift = motion.pose(float(t))
            rotation, shift = np.asarray(rotation, np.float64), np.asarray(shift, np.float64)
            for index in motion.planes:
                planes[index] = self.planes[index].moved(rotation, shift)
        return replace(self, planes=tuple(planes))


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


def _interval(a: np.ndarray, b: np.ndarray, level: float, tol: float = 1e-9) -> tuple[float, float]:
    """The span (a_lo, a_hi) of a convex polygon with vertices (a, b) [N] along the line b = level."""
    hits = []
    for i in range(len(a)):
        j = (i + 1) % len(a)
        if abs(b[j] - b[i]) <= tol:
            if abs(b[i] - level) <= tol:
                hits += [a[i], a[j]]
        elif min(b[i], b[j]) - tol <= level <= max(b[i], b[j]) + tol:
            f = min(max((level - b[i]) / (b[j] - b[i]), 0.0), 1.0)
            hits.append(a[i] + f * (a[j] - a[i]))
    return min(hits), max(hits)


def polygon(vertices: np.ndarray, texture: str, texels_per_m: float, gain: tuple[float, float, float],
            offset_texels: tuple[float, float] = (0.0, 0.0), seen_from: Iterable[float] | None = None
            ) -> list[Plane]:
    """A convex planar polygon as strips (trapezoids or triangles) with one continuous texture.

    The strips run along the first edge's direction u, cut at each vertex's height along v (the
    in-plane normal to u); each is its bounding rectangle with its two slanted sides as ``cuts``.
    So the union is the polygon exactly (up to float rounding at the shared sides).

    Args:
        vertices: [N, 3] m, N >= 3, coplanar, in order around a convex polygon.
        texture, texels_per_m, offset_texels: as in :class:`Plane`, for the whole polygon.
        gain: RGB gain of every strip.
        seen_from: a point on the side it can be seen from; None = both sides.
    """
    points = np.asarray(vertices, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 3:
        raise ValueError(f"polygon vertices must be [N >= 3, 3], got shape {points.shape}")
    u = _unit(points[1] - points[0])
    # Newell's normal: robust for any convex polygon whatever its first three vertices.
    normal = _unit(np.sum(np.cross(points, np.roll(points, -1, axis=0)), axis=0))
    v = np.cross(normal, u)
    a, b = (points - points[0]) @ u, (points - points[0]) @ v
    levels = np.unique(np.round(b, 12))
    side = 0
    if seen_from is not None:
        side = int(np.sign(normal @ (np.asarray(seen_from, np.float64) - points[0])))
    planes = []
    for b0, b1 in zip(levels[:-1], levels[1:], strict=True):
        height = float(b1 - b0)
        if height <= 1e-9:
            continue
        (l0, r0), (l1, r1) = _interval(a, b, b0), _interval(a, b, b1)
        a_min, a_max = min(l0, l1), max(r0, r1)
        if a_max - a_min <= 1e-9:
            continue
        l0, l1, r0, r1 = l0 - a_min, l1 - a_min, r0 - a_min, r1 - a_min
        cuts = []
        if max(l0, l1) > 1e-12:  # left side slanted: keep (a, b) right of it
            cuts.append((height, -(l1 - l0), -l0 * height))
        if min(r0, r1) < a_max - a_min - 1e-12:  # right side slanted: keep left of it
            cuts.append((-height, r1 - r0, r0 * height))
        cuts = [tuple(float(c) / float(np.hypot(cut[0], cut[1])) for c in cut) for cut in cuts]
        origin = points[0] + a_min * u + b0 * v
        offset = (offset_texels[0] + a_min * texels_per_m, offset_texels[1] + b0 * texels_per_m)
        planes.append(Plane(origin, u, v, (float(a_max - a_min), height), texture, texels_per_m, offset,
                            gain, side, tuple(cuts)))
    return planes
