"""The ``flying`` preset, cut planes (convex polygons) and near-occluder events, checked against
references that do not use the renderer.

* Polygons: the strips of ``scene.polygon`` cover a random convex polygon exactly once
  (membership by matplotlib's ``Path.contains_points``).
* Photometric ground truth: the right image warped by the GT disparity (``cv2.remap``) reproduces
  the left one (PSNR by scikit-image) at 128x256 and 256x512.
* Geometric ground truth: depth from disparity equals the ray/polygon intersection computed here
  in float64 from the planes' attributes (origin, axes, size and cuts) of the scene at each frame's
  time (objects move on their own).
* Occluders: their frames are marked in ``extras["bad_frames"]`` (kind "occluder"), the card is
  0.2-0.55 m away where it is seen, and its GT passes the same two checks.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import skimage.data
from matplotlib.path import Path
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation
from skimage.metrics import peak_signal_noise_ratio
from test_synthetic import textured, warp_right_to_left  # one copy of the photometric helpers

from mipstereo import cli
from mipstereo.data import folder
from mipstereo.data.synthetic import Corruptions, build_world, render
from mipstereo.data.synthetic.scene import Scene, polygon
from mipstereo.data.synthetic.textures import NATURAL, texture_library


def nearest_hit(scene: Scene, centre: np.ndarray, direction: np.ndarray) -> tuple[float, int]:
    """Smallest t > 0 with centre + t * direction on a plane (inside its rectangle and its cuts, seen
    from the side it can be seen from), and that plane; (inf, -1) if none. Float64, from the planes'
    attributes alone."""
    best, index = np.inf, -1
    for k, plane in enumerate(scene.planes):
        normal = np.cross(plane.u, plane.v)
        denom = float(normal @ direction)
        h = float(normal @ (plane.origin - centre))
        if denom == 0.0 or (plane.side != 0 and plane.side * h > 0):
            continue
        t = h / denom
        if not 0.0 < t < best:
            continue
        point = centre + t * direction - plane.origin
        a, b = float(point @ plane.u), float(point @ plane.v)
        inside = 0 <= a <= plane.size_m[0] and 0 <= b <= plane.size_m[1]
        inside = inside and all(p * a + q * b + r >= 0 for p, q, r in plane.cuts)
        if inside:
            best, index = t, k
    return best, index


def check_depth_at_random_pixels(seq, scene: Scene, rng: np.random.Generator, n_pixels: int = 30,
                                 frames=None) -> list[int]:
    """Depth from disparity against ``nearest_hit`` at random pixels of the frames (default: all);
    returns the planes hit."""
    calib = seq.calib
    k_inv = np.linalg.inv(calib.K)
    seen = []
    for i in range(len(seq)) if frames is None else frames:
        at_t = scene.at(float(seq.times[i]))
        R, c = seq.poses.R[i], seq.poses.p[i]
        for y, x in zip(rng.integers(0, calib.height, n_pixels), rng.integers(0, calib.width, n_pixels),
                        strict=True):
            depth, plane = nearest_hit(at_t, c, R @ (k_inv @ np.array([x, y, 1.0])))
            d = float(seq.disparity[i][y, x])
            if np.isinf(depth):
                assert d == 0.0, f"frame {i} pixel ({x}, {y}) sees nothing but has disparity {d}"
            else:
                np.testing.assert_allclose(calib.fx * calib.baseline_m / d, depth, rtol=1e-4,
                                           err_msg=f"frame {i} pixel ({x}, {y})")
            seen.append(plane)
    return seen


def affine_disparity(disparity: np.ndarray) -> np.ndarray:
    """Pixels whose 3x3 neighbourhood lies on one plane (disparity affine there): away from the
    silhouettes and creases of the faceted objects, where a bilinear warp mixes two surfaces."""
    k = np.array([[1.0, -2.0, 1.0]], np.float32)
    curvature = np.maximum(np.abs(cv2.filter2D(disparity, -1, k)), np.abs(cv2.filter2D(disparity, -1, k.T)))
    return cv2.dilate((curvature > 0.02).astype(np.uint8), np.ones((3, 3), np.uint8)) == 0


def assert_warp_reproduces_left(seq, min_psnr: float = 35.0, frames=None) -> None:
    for i in range(len(seq)) if frames is None else frames:
        left = seq.left[i]
        mask = textured(left) & ~seq.extras["occlusion"][i] & affine_disparity(seq.disparity[i])
        assert mask.mean() > 0.15, "too few textured pixels for a meaningful check"
        psnr = peak_signal_noise_ratio(left[mask], warp_right_to_left(seq.right[i], seq.disparity[i])[mask],
                                       data_range=255)
        assert psnr > min_psnr, f"frame {i}: PSNR {psnr:.1f} dB"


# ----------------------------------------------------------------------------------------- polygons


def test_polygon_strips_cover_a_convex_polygon_exactly_once(rng):
    for _ in range(5):
        hull = ConvexHull(rng.uniform(-1.0, 1.0, (12, 2)))
        flat = hull.points[hull.vertices]  # counter-clockwise
        rotation = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
        shift = rng.uniform(-3, 3, 3)
        vertices = np.c_[flat, np.zeros(len(flat))] @ rotation.T + shift
        strips = polygon(vertices, "noise", 100.0, (1.0, 1.0, 1.0))
        assert all(len(p.cuts) <= 2 for p in strips)
        samples = rng.uniform(-1.1, 1.1, (4000, 2))
        inside = Path(flat).contains_points(samples)
        # Distance to the boundary: skip samples within rounding of an edge.
        a, b = flat, np.roll(flat, -1, axis=0)
        edge = b - a
        f = np.clip(np.einsum("kni,ni->kn", samples[:, None] - a, edge) / (edge**2).sum(1), 0, 1)
        distance = np.linalg.norm(samples[:, None] - (a + f[..., None] * edge), axis=2).min(axis=1)
        clear = distance > 1e-6
        points = np.c_[samples, np.zeros(len(samples))] @ rotation.T + shift
        count = np.zeros(len(samples), int)
        for plane in strips:
            rel = points - plane.origin
            s, t = rel @ plane.u, rel @ plane.v
            hit = (s >= 0) & (s <= plane.size_m[0]) & (t >= 0) & (t <= plane.size_m[1])
            for p, q, r in plane.cuts:
                hit &= p * s + q * t + r >= 0
            count += hit
        np.testing.assert_array_equal((count > 0)[clear], inside[clear])
        assert count[clear & inside].max() <= 2  # 2 only on a shared side between strips
        np.testing.assert_allclose(np.abs(rel @ np.cross(plane.u, plane.v)), 0.0, atol=1e-9)


# ------------------------------------------------------------------------------------ flying scenes


@pytest.mark.parametrize("size, n_frames", [((128, 256), 3), ((256, 512), 1)])
def test_flying_warp_and_depth_match_the_geometry(size, n_frames, rng):
    seq = render("flying", n_frames, size=size, seed=5, clean=True)
    assert_warp_reproduces_left(seq)
    scene, _ = build_world("flying", n_frames, seed=5)
    assert scene.motions, "half the objects move on their own"
    seen = check_depth_at_random_pixels(seq, scene, rng)
    assert len(set(seen)) > 5, "the sampled pixels should see several surfaces"


def test_flying_objects_move_on_their_own():
    scene, path = build_world("flying", 20, seed=1)
    assert len(scene.motions) >= 3
    moved = scene.at(1.5)
    index = scene.motions[0].planes[0]
    assert np.linalg.norm(moved.planes[index].origin - scene.planes[index].origin) > 1e-3
    still = set(range(len(scene))) - {k for m in scene.motions for k in m.planes}
    k = min(still)
    np.testing.assert_array_equal(moved.planes[k].origin, scene.planes[k].origin)


def test_flying_disparity_range_is_wide():
    width = 64
    wide = 0
    for seed in range(10):
        seq = render("flying", 1, size=(32, width), seed=seed, clean=True)
        d = seq.disparity[0]
        wide += d.max() >= width / 6
        assert d.max() <= width / 2, f"seed {seed}: disparity {d.max():.1f} px at {width} wide"
        background = np.percentile(d[d > 0], 2) * 512 / width
        assert background >= 2.0, f"seed {seed}: far disparity {background:.1f} px at 512 wide"
    assert wide >= 8, f"only {wide} of 10 seeds reach W/6"


def test_flying_near_puts_the_wall_at_a_large_disparity():
    # disparity = fx * baseline / z = 0.55 W * 0.25 m / z: the wall at 1.1-6 m is 2.3-12.5 % of W (tilted
    # by up to 0.3 rad, so its far edge a little less), flying's at 8-15 m 0.9-1.7 %.
    width = 64
    near, far = [], []
    for seed in range(12):
        for preset, walls in (("flying-near", near), ("flying", far)):
            d = render(preset, 1, size=(32, width), seed=seed, clean=True).disparity[0]
            assert d.max() <= width / 2, f"{preset} seed {seed}: disparity {d.max():.1f} px at {width} wide"
            walls.append(np.percentile(d[d > 0], 2) / width)
    assert max(far) < 0.025 and min(near) > 0.015 and np.median(near) > 0.035, (np.round(near, 3), np.round(far, 3))


def test_flying_textures_include_natural_photographs_and_no_evaluation_stereo_pair():
    for seed in range(3):
        scene, _ = build_world("flying", 2, seed=seed)
        names = {p.texture for p in scene.planes}
        assert names & set(NATURAL), f"seed {seed}: no natural photograph among {sorted(names)}"
        assert names - set(NATURAL), f"seed {seed}: no procedural texture"
    library = texture_library()
    for view in skimage.data.stereo_motorcycle()[:2]:
        for name, image in library.items():
            crop = cv2.resize(view[:, :view.shape[0]], image.shape[:2][::-1], interpolation=cv2.INTER_AREA)
            assert np.abs(crop.astype(float) - image).mean() > 20.0, f"{name} looks like a stereo pair view"


def test_synth_flying_writes_a_folder(tmp_path, capsys):
    out = tmp_path / "seq"
    assert cli.main(["synth", "--preset", "flying", "--frames", "2", "--size", "32x64", "--out", str(out)]) == 0
    loaded = folder.load(out)
    expected = render("flying", 2, size=(32, 64), seed=0)
    np.testing.assert_array_equal(np.asarray(loaded.left), expected.left)
    np.testing.assert_allclose(np.asarray(loaded.disparity), expected.disparity, atol=1 / 512 + 1e-6)
    assert expected.disparity.max() > 64 / 8


# ---------------------------------------------------------------------------------------- occluders


def test_occluder_frames_are_marked_near_and_exact(rng):
    options = {"occluders": 1, "bad_frame_prob": 0.0}
    seq = render("handheld", 10, size=(64, 128), seed=2, corruptions=options)
    kinds = seq.extras["bad_kind"]
    marked = np.flatnonzero(seq.extras["bad_frames"])
    assert 3 <= len(marked) <= 6 and np.all(np.diff(marked) == 1), f"occluder frames {marked}"
    assert set(kinds[marked]) == {"occluder"} and set(kinds[~seq.extras["bad_frames"]]) == {""}
    calib = seq.calib
    for i in marked:
        near = seq.disparity[i] >= calib.fx * calib.baseline_m / 0.55
        assert near.mean() > 0.02, f"frame {i}: the card covers only {near.mean():.1%} of the view"
    # Exact GT for the card and what it leaves visible; images without sensor noise or blur for the
    # photometric check (the events depend on the seed alone, not on the other corruptions).
    off = {name: 0.0 for name in ("read_noise", "shot_noise", "flicker_std", "mismatch_std", "exposure_s")}
    quiet = render("handheld", 10, size=(64, 128), seed=2, corruptions={**options, **off})
    np.testing.assert_array_equal(quiet.extras["bad_frames"], seq.extras["bad_frames"])
    np.testing.assert_array_equal(quiet.disparity, seq.disparity)
    scene, _ = build_world("handheld", 10, seed=2, corruptions=options)
    seen = check_depth_at_random_pixels(quiet, scene, rng, 60, frames=marked)
    assert len(scene) - 1 in seen, "some sampled pixels should see the card (the last plane)"
    assert_warp_reproduces_left(quiet, frames=marked)


def test_occluders_are_deterministic_and_off_by_default():
    a = render("handheld", 8, size=(16, 32), seed=7, corruptions={"occluders": 1})
    b = render("handheld", 8, size=(16, 32), seed=7, corruptions={"occluders": 1})
    np.testing.assert_array_equal(a.left, b.left)
    np.testing.assert_array_equal(a.extras["bad_kind"], b.extras["bad_kind"])
    assert Corruptions().occluders == 0
    plain = render("handheld", 8, size=(16, 32), seed=7)
    assert "occluder" not in set(plain.extras["bad_kind"])
    with pytest.raises(ValueError, match="occluders"):
        Corruptions(occluders=-1)
