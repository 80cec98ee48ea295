"""The clutter of the ``handheld`` rooms and the ``driving`` streets (``synthetic.props``): the new
objects and the natural photographs are there, per seed and deterministically, and their ground
truth passes the checks of ``test_flying`` (float64 ray/polygon depth from the planes' attributes,
warp PSNR by scikit-image away from creases).

Before the clutter (main at 8f283fb) a room had 29-39 planes, none of them cut (no polygon caps),
and a street of 50 frames 269-303.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import ConvexHull
from test_flying import assert_warp_reproduces_left, check_depth_at_random_pixels

from mipstereo.data.synthetic import build_world, render
from mipstereo.data.synthetic.props import Lighting, Look, cuboid, cylinder
from mipstereo.data.synthetic.textures import NATURAL, POSTERS

SEEDS = range(5)


def area_m2(plane) -> float:
    return plane.size_m[0] * plane.size_m[1]


def natural_names(scene) -> set[str]:
    """The natural photographs tiled on the scene's surfaces (posters, shown once, left out)."""
    return {p.texture for p in scene.planes if p.texture in NATURAL and p.texture not in POSTERS}


def assert_same_scene(a, b) -> None:
    assert len(a) == len(b)
    for p, q in zip(a.planes, b.planes, strict=True):
        assert p.texture == q.texture and p.gain == q.gain and p.cuts == q.cuts
        np.testing.assert_array_equal(p.origin, q.origin)


def test_handheld_rooms_hold_shelves_cylinders_and_natural_photographs():
    natural_room_surfaces = 0
    for seed in SEEDS:
        scene, _ = build_world("handheld", 10, seed=seed)
        assert len(scene) >= 80, f"seed {seed}: {len(scene)} planes"
        # Cut planes are the caps of the bins, stools and lamps (boxes and shelves have none).
        assert sum(bool(p.cuts) for p in scene.planes) >= 2, f"seed {seed}: no cylinder caps"
        # Books: small boxes, many of them on some seeds; small vertical faces at least.
        assert sum(area_m2(p) < 0.05 for p in scene.planes) >= 10, f"seed {seed}: no small parts"
        assert len(natural_names(scene)) >= 3, f"seed {seed}: {natural_names(scene)}"
        # The room's floor and walls are its planes of more than 8 m2; brick was there before.
        natural_room_surfaces += sum(area_m2(p) > 8.0 and p.texture in NATURAL and p.texture != "brick"
                                     for p in scene.planes)
        assert_same_scene(scene, build_world("handheld", 10, seed=seed)[0])
    assert natural_room_surfaces >= 3, "the floor and the walls are never photographs"
    other = build_world("handheld", 10, seed=99)[0]
    assert [p.texture for p in other.planes] != [p.texture for p in scene.planes]


def test_driving_streets_hold_cars_lamps_signs_bins_and_natural_photographs():
    for seed in SEEDS:
        scene, _ = build_world("driving", 50, seed=seed)
        assert len(scene) >= 600, f"seed {seed}: {len(scene)} planes"
        # Lamp posts, sign poles and bins are prisms: their caps are the street's only cut planes.
        assert sum(bool(p.cuts) for p in scene.planes) >= 10, f"seed {seed}: too few lamps, signs and bins"
        # Car cabins and sign panels stand above the ground 0.9 m and 1.4 m or more: faces that
        # end above y = -0.5 m and are small.
        raised = [p for p in scene.planes if p.corners[:, 1].max() < -0.5 and area_m2(p) < 5.0]
        assert len(raised) >= 20, f"seed {seed}: {len(raised)} raised parts"
        facades = [p for p in scene.planes if abs(p.normal[1]) < 1e-9 and p.size_m[1] >= 6.0]
        assert any(p.texture in NATURAL and p.texture != "brick" for p in facades), f"seed {seed}"
        assert len(natural_names(scene)) >= 3, f"seed {seed}: {natural_names(scene)}"
        assert_same_scene(scene, build_world("driving", 50, seed=seed)[0])


@pytest.mark.parametrize(("preset", "seed"), [("handheld", 3), ("driving", 2)])
def test_cluttered_scenes_keep_exact_ground_truth(preset, seed, rng):
    # Seeds with a shelf of books (handheld 3) and the lowest warp PSNR of seeds 1-3 (driving 2).
    seq = render(preset, 2, size=(96, 192), seed=seed, clean=True)
    scene, _ = build_world(preset, 2, seed=seed)
    seen = check_depth_at_random_pixels(seq, scene, rng, n_pixels=60)
    assert len(set(seen)) >= 15, f"only {len(set(seen))} planes hit"
    assert_warp_reproduces_left(seq)


def test_props_span_their_solid_face_outwards_and_leave_out_the_bottom(rng):
    light, look = Lighting(), Look("noise", 300.0)
    base = np.array([0.3, 0.0, 2.0])
    box_planes = cuboid(base, (0.6, 0.8, 0.4), 0.7, look, light, rng)
    prism_planes = cylinder(base, 0.25, 0.9, 12, look, light, rng)
    # Volumes by SciPy's convex hull of the faces' corners (the caps' strips are cut: sides only).
    assert ConvexHull(np.concatenate([p.corners for p in box_planes])).volume == pytest.approx(0.6 * 0.8 * 0.4)
    sides = np.concatenate([p.corners for p in prism_planes if not p.cuts])
    assert ConvexHull(sides).volume == pytest.approx(0.5 * 12 * 0.25**2 * np.sin(2 * np.pi / 12) * 0.9)
    for planes, height in ((box_planes, 0.8), (prism_planes, 0.9)):
        corners = np.concatenate([p.corners for p in planes])
        assert corners[:, 1].max() == pytest.approx(0.0) and corners[:, 1].min() == pytest.approx(-height)
        assert not any(abs(p.normal[1]) > 0.99 and abs(p.origin[1]) < 1e-9 for p in planes), "a bottom face"
        centre = base - [0.0, height / 2, 0.0]
        for p in planes:  # one-sided, seen from outside: the solid's centre is on the hidden side
            assert p.side * float(p.normal @ (p.origin - centre)) > 0
