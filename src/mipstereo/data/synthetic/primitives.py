"""Faceted solids for the ``flying`` scenes: boxes, prisms (cylinders, poles), UV spheres (ellipsoids)
and cards, as convex planar faces turned into :class:`~mipstereo.data.synthetic.scene.Plane` strips.

Curved shapes are polyhedral approximations: a cylinder is an n-gon prism, a sphere or ellipsoid a
UV polyhedron (quadrilateral faces between rings of latitude, triangles at the poles; an affine
image of a sphere's rings keeps each face planar). The ground truth is exact for the polyhedron
that is rendered, not for the smooth shape it approximates.

Shading is Lambertian under one directional light plus ambient, baked into each face's gain (view
independent, so both views of a face agree; no specular highlights, which would need per-pixel,
per-view shading).
"""

from __future__ import annotations

import numpy as np

from mipstereo.data.synthetic.scene import Plane, polygon

__all__ = ["Solid", "cuboid_faces", "prism_faces", "uv_sphere_faces", "solid_planes", "lambert_gain"]

# A solid: its convex faces, each [N_k, 3] m vertices in order around the face.
Solid = list[np.ndarray]


def cuboid_faces(half_m: tuple[float, float, float]) -> Solid:
    """The 6 faces of a box centred at the origin with half sizes (x, y, z) m."""
    hx, hy, hz = half_m
    corners = np.array([[sx * hx, sy * hy, sz * hz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    quads = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
    return [corners[list(q)] for q in quads]


def prism_faces(n_sides: int, radius_m: float, half_length_m: float) -> Solid:
    """A regular ``n_sides``-gon prism along z (a faceted cylinder), centred at the origin: sides and caps."""
    angle = 2 * np.pi * np.arange(n_sides) / n_sides
    ring = np.stack([radius_m * np.cos(angle), radius_m * np.sin(angle), np.zeros(n_sides)], axis=1)
    bottom, top = ring - [0, 0, half_length_m], ring + [0, 0, half_length_m]
    sides = [np.stack([bottom[k], bottom[(k + 1) % n_sides], top[(k + 1) % n_sides], top[k]])
             for k in range(n_sides)]
    return [*sides, bottom, top]


def uv_sphere_faces(n_lon: int, n_lat: int, radii_m: tuple[float, float, float]) -> Solid:
    """A UV polyhedron inscribed in the ellipsoid with semi-axes ``radii_m`` (x, y, z), at the origin.

    ``n_lon`` meridians, ``n_lat`` bands of latitude; the bands at the poles are triangle fans.
    """
    lon = 2 * np.pi * np.arange(n_lon) / n_lon
    lat = np.linspace(-np.pi / 2, np.pi / 2, n_lat + 1)

    def point(i: int, j: int) -> np.ndarray:
        return np.array([np.cos(lat[i]) * np.cos(lon[j % n_lon]), np.sin(lat[i]),
                         np.cos(lat[i]) * np.sin(lon[j % n_lon])]) * radii_m

    faces = []
    for i in range(n_lat):
        for j in range(n_lon):
            quad = [point(i, j), point(i, j + 1), point(i + 1, j + 1), point(i + 1, j)]
            if i == 0:
                quad = quad[1:]  # point(0, .) is the south pole, twice
            elif i == n_lat - 1:
                quad = quad[:3]  # point(n_lat, .) is the north pole, twice
            faces.append(np.array(quad))
    return faces


def lambert_gain(normal: np.ndarray, light: np.ndarray, ambient: float, tint: np.ndarray,
                 two_sided: bool) -> tuple[float, float, float]:
    """RGB gain of a face: tint * (ambient + (1 - ambient) * max(0, n . l)) (|n . l| when two-sided)."""
    cosine = float(normal @ light)
    cosine = abs(cosine) if two_sided else max(cosine, 0.0)
    shade = ambient + (1.0 - ambient) * cosine
    return tuple(float(shade * c) for c in tint)


def solid_planes(faces: Solid, rotation: np.ndarray, centre: np.ndarray, texture: str, texels_per_m: float,
                 tint: np.ndarray, light: np.ndarray, ambient: float, rng: np.random.Generator,
                 closed: bool = True) -> list[Plane]:
    """The planes of a solid (faces around the origin) rotated [3, 3] and moved to ``centre`` [3] m.

    ``closed``: a convex closed solid, whose faces are seen only from outside (the origin is
    inside); otherwise every face is two-sided (cards).
    """
    planes: list[Plane] = []
    for face in faces:
        world = face @ rotation.T + centre
        middle = world.mean(axis=0)
        normal = np.cross(world[1] - world[0], world[2] - world[0])
        normal /= np.linalg.norm(normal)
        if closed and normal @ (middle - centre) < 0:
            normal = -normal  # outward
        gain = lambert_gain(normal, light, ambient, tint, two_sided=not closed)
        offset = (float(rng.uniform(0, 512)), float(rng.uniform(0, 512)))
        planes += polygon(world, texture, texels_per_m, gain, offset,
                          seen_from=middle + normal if closed else None)
    return planes
