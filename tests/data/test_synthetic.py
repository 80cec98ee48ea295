"""The synthetic renderer, checked against references that do not use it.

* Photometric ground truth: the right image warped by the GT disparity with ``cv2.remap``
  reproduces the left one (PSNR by scikit-image).
* Geometric ground truth: depth from disparity equals the ray/rectangle intersection computed
  here from the pose, the calibration and the scene description.
* Occlusions: a box in front of a wall hides a band of the wall as wide as the disparity jump.
* Gyro: integrated with ``mipstereo.motion.integrate_gyro`` it reproduces the poses; rates are in
  the camera frame (hand-derived case); the noise has the stated densities.
* ``mipstereo synth`` writes a folder that ``mipstereo.data.folder.load`` reads back.
"""

from __future__ import annotations

import dataclasses

import cv2
import imageio.v3 as iio
import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation
from skimage.metrics import peak_signal_noise_ratio

from mipstereo import cli
from mipstereo.data import folder
from mipstereo.data.synthetic import (
    PRESETS,
    CameraPath,
    Corruptions,
    FrameCorruption,
    GyroNoise,
    Scene,
    build_world,
    raycast,
    render,
)
from mipstereo.data.synthetic.camera_path import Sines
from mipstereo.data.synthetic.corruptions import motion_blur, standard_normal
from mipstereo.data.synthetic.generate import exposure_flows, render_frame, stereo_calibration
from mipstereo.data.synthetic.imu import clean_rates, simulate_gyro
from mipstereo.data.synthetic.scene import box, rectangle
from mipstereo.data.synthetic.textures import ATLAS_PAD, texture_atlas
from mipstereo.motion import integrate_gyro

SMALL = (64, 128)


# ----------------------------------------------------------------------------------------- helpers


def static_path(position, yaw_rate: float = 0.0, pitch: float = 0.0) -> CameraPath:
    """A camera at ``position`` turning about the vertical at ``yaw_rate`` rad/s, pitched by ``pitch``."""
    zeros = np.zeros((1, 3))
    return CameraPath(Sines(np.asarray(position, float), np.zeros(3), zeros, zeros, zeros),
                      Sines(np.array([0.0, pitch, 0.0]), np.array([yaw_rate, 0.0, 0.0]), zeros, zeros, zeros))


def wall_and_box_world(rng, duration_s):
    """A textured wall 4 m ahead of the camera and a 0.8 m wide box whose front face is 2 m ahead."""
    ex, ey, _ = np.eye(3)
    wall = rectangle((-4.0, -3.0, 4.0), ex, ey, (8.0, 4.0), "noise", 150.0)
    crate = box((0.0, 0.0, 2.3), (0.8, 1.6, 0.6), 0.0, ("brick", "plain"), 300.0)
    return Scene((wall, *crate)), static_path((0.0, -1.0, 0.0))


def textured(image: np.ndarray) -> np.ndarray:
    """Pixels with local contrast (the photometric check means nothing on flat paint)."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32)
    gradient = cv2.magnitude(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1))
    return cv2.blur(gradient, (5, 5)) > 8.0


def warp_right_to_left(right: np.ndarray, disparity: np.ndarray) -> np.ndarray:
    """The right image sampled at (x - d, y): the left image wherever the GT is right."""
    h, w = disparity.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return cv2.remap(right, xs - disparity.astype(np.float32), ys, cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


def nearest_depths(scene: Scene, centre: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Ray/rectangle intersections written from the planes' attributes alone, in float64: for each
    ray centre + t * directions[n] ([N, 3]) the smallest t > 0 inside a rectangle and its cuts, on a
    side it can be seen from, or inf [N]."""
    best = np.full(len(directions), np.inf)
    for plane in scene.planes:
        origin, u, v = (np.asarray(a, float) for a in (plane.origin, plane.u, plane.v))
        normal = np.cross(u, v)
        h = normal @ (origin - centre)
        if plane.side * h > 0 or h == 0.0:
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            t = h / (directions @ normal)
        point = centre + t[:, None] * directions - origin
        a, b = point @ u, point @ v
        inside = (t > 0) & (a >= 0) & (a <= plane.size_m[0]) & (b >= 0) & (b <= plane.size_m[1])
        for p, q, r in plane.cuts:
            inside &= p * a + q * b + r >= 0
        best = np.where(inside & (t < best), t, best)
    return best


# ----------------------------------------------------------------------------- ground truth


@pytest.mark.parametrize("preset", ["handheld", "driving", "orbit"])
def test_warping_right_with_gt_disparity_reproduces_left(preset):
    seq = render(preset, 3, size=(96, 192), seed=1, clean=True)
    for i in range(len(seq)):
        left, occluded = seq.left[i], seq.extras["occlusion"][i]
        warped = warp_right_to_left(seq.right[i], seq.disparity[i])
        mask = textured(left) & ~occluded
        assert mask.mean() > 0.2, "too few textured pixels for a meaningful check"
        psnr = peak_signal_noise_ratio(left[mask], warped[mask], data_range=255)
        assert psnr > 35.0, f"{preset} frame {i}: PSNR {psnr:.1f} dB"


@pytest.mark.parametrize("preset", ["handheld", "driving"])
def test_depth_from_disparity_is_the_distance_along_the_ray(preset, rng):
    n_frames = 4
    seq = render(preset, n_frames, size=SMALL, seed=2, clean=True)
    scene, _ = build_world(preset, n_frames, seed=2)
    calib = seq.calib
    k_inv = np.linalg.inv(calib.K)
    for i in range(n_frames):
        R, c = seq.poses.R[i], seq.poses.p[i]
        y, x = rng.integers(0, calib.height, 40), rng.integers(0, calib.width, 40)
        rays = np.stack([x, y, np.ones(40)], axis=1) @ (R @ k_inv).T  # camera-frame z = 1: t is the depth
        depth = nearest_depths(scene, c, rays)
        d = seq.disparity[i][y, x].astype(float)
        sky = np.isinf(depth)
        assert (d[sky] == 0.0).all(), f"frame {i}: pixels that see the sky have a disparity"
        np.testing.assert_allclose(calib.fx * calib.baseline_m / d[~sky], depth[~sky], rtol=1e-4,
                                   err_msg=f"frame {i}, pixels (x, y) {list(zip(x[~sky], y[~sky], strict=True))}")


def _view_of(preset: str, size, seed: int, t: float):
    """The scene of ``preset`` as it stands at time t (s), its calibration and the left camera (R, c)."""
    scene, path = build_world(preset, 20, seed=seed)
    calib = stereo_calibration(PRESETS[preset], size)
    p, R = path.pose(np.array([t]))
    return scene.at(t), calib, R[0], p[0]


@pytest.mark.parametrize("preset", ["flying", "driving"])
def test_cast_grid_inverse_depth_is_the_nearest_ray_intersection_at_every_pixel(preset):
    """The compiled depth test at every pixel centre against the float64 ray/rectangle intersection."""
    scene, calib, R, c = _view_of(preset, (48, 96), seed=3, t=0.0)
    geom = raycast.view_geometry(scene, calib, R, c)
    buf = raycast.cast_grid(geom)
    k_inv = np.linalg.inv(calib.K)
    ys, xs = np.mgrid[0:calib.height, 0:calib.width]
    rays = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)], axis=1) @ (R @ k_inv).T  # camera z = 1
    expected = (1.0 / nearest_depths(scene, c, rays)).reshape(xs.shape)
    # A pixel centre within float32 rounding of a silhouette may go either way.
    agree = np.isclose(buf.w, expected, rtol=1e-4, atol=1e-7)
    assert agree.mean() > 0.999, f"{(~agree).sum()} of {agree.size} pixels disagree"
    assert (buf.plane >= 0).sum() > 0.5 * buf.plane.size, "too little of the view is covered to tell"
    # What the buffer keeps of the winner: its texture numerators and footprint, by the plane formulas.
    hit = buf.plane >= 0
    at = raycast.surface_at(geom, buf.plane[hit], xs[hit].astype(np.float32), ys[hit].astype(np.float32))
    for name in ("w", "s", "t", "footprint"):
        np.testing.assert_array_equal(getattr(buf, name)[hit], getattr(at, name), err_msg=name)


def _subpixel_samples(rng, shape):
    """A `flying` view, its geometry, and sample positions x, y [S, K] px uniform over the image."""
    scene, calib, R, c = _view_of("flying", (48, 96), seed=4, t=0.0)
    x = rng.uniform(-0.5, calib.width - 0.5, shape).astype(np.float32)
    y = rng.uniform(-0.5, calib.height - 0.5, shape).astype(np.float32)
    return scene, calib, R, c, raycast.view_geometry(scene, calib, R, c), x, y


def test_cast_points_at_subpixel_positions_is_the_nearest_ray_intersection(rng):
    scene, calib, R, c, geom, x, y = _subpixel_samples(rng, (3, 200))
    buf = raycast.cast_points(geom, x, y)
    k_inv = np.linalg.inv(calib.K)
    rays = np.stack([x.ravel(), y.ravel(), np.ones(x.size)], axis=1).astype(float) @ (R @ k_inv).T
    expected = 1.0 / nearest_depths(scene, c, rays)
    agree = np.isclose(buf.w.ravel(), expected, rtol=1e-4, atol=1e-7)
    assert agree.mean() > 0.99, f"{(~agree).sum()} of {agree.size} samples disagree"


def test_cast_points_with_plane_lists_in_any_order_equals_testing_every_plane(rng):
    """``planes`` [K, C]: each point's candidates shuffled and padded with -1 give the full test's buffer."""
    *_, geom, x, y = _subpixel_samples(rng, (2, 150))
    every = raycast.cast_points(geom, x, y)
    lists = np.full((150, len(geom.candidates) + 3), -1, np.int64)
    for k in range(150):
        lists[k, rng.permutation(lists.shape[1])[:len(geom.candidates)]] = rng.permutation(geom.candidates)
    listed = raycast.cast_points(geom, x, y, lists)
    for name in ("w", "plane", "s", "t", "footprint"):
        np.testing.assert_array_equal(getattr(listed, name), getattr(every, name), err_msg=name)
    with pytest.raises(ValueError, match=r"planes must be \[K=150, C\], got shape \(149, 3\)"):
        raycast.cast_points(geom, x, y, lists[:149, :3])


def test_box_in_front_of_wall_occludes_a_band_as_wide_as_the_disparity_jump():
    size = (96, 192)
    seq = render("handheld", 1, size=size, clean=True, world=wall_and_box_world, baseline_m=0.3)
    calib = seq.calib
    occluded, d = seq.extras["occlusion"][0], seq.disparity[0]
    d_box, d_wall = calib.fx * calib.baseline_m / 2.0, calib.fx * calib.baseline_m / 4.0
    box_left = calib.cx + calib.fx * (-0.4) / 2.0  # the box's left edge in the left image
    box_right = calib.cx + calib.fx * 0.4 / 2.0
    row = int(calib.cy) + 10  # through the box's front face (y from -1.6 to 0 m, camera at -1)
    np.testing.assert_allclose(d[row, int(box_left) + 2], d_box, rtol=1e-5)
    np.testing.assert_allclose(d[row, int(box_left) - 20], d_wall, rtol=1e-5)
    band = np.flatnonzero(occluded[row, int(d_wall) + 2:int(np.ceil(box_left))]) + int(d_wall) + 2
    assert abs(len(band) - (d_box - d_wall)) <= 1.0
    assert band.min() >= box_left - (d_box - d_wall) - 1 and band.max() < box_left
    assert not occluded[row, int(box_right) + 1:].any(), "no hidden wall right of the box in the left view"
    assert occluded[row, :int(d_wall - 0.5)].all(), "wall columns that leave the right view are occluded"
    # Consistency with the images: hidden pixels cannot be warped, visible ones can.
    error = np.abs(warp_right_to_left(seq.right[0], d).astype(float) - seq.left[0]).mean(axis=-1)
    visible = ~occluded & (d > 0)
    assert error[occluded].mean() > 4 * error[visible].mean()


def test_disparities_stay_within_the_small_networks_range():
    # ``flying`` is wide-range on purpose (up to a quarter of the width; tests/data/test_flying.py).
    for preset in sorted(set(PRESETS) - {"flying", "flying-near"}):
        seq = render(preset, 12, size=(16, 64), seed=3, clean=True, fps=0.5)  # 24 s of motion
        max_at_512 = float(seq.disparity.max()) * 512 / 64
        assert 3.0 < max_at_512 <= 120.0, f"{preset}: max disparity {max_at_512:.0f} px at 512 wide"


# ------------------------------------------------------------------------------------------ gyro


def relative_rotation_error_deg(seq_gyro, times: np.ndarray, R_poses: np.ndarray) -> np.ndarray:
    """Angle between R_0^T R_i from the integrated gyro and from the poses, per frame [N] degrees."""
    R = integrate_gyro(seq_gyro.t, seq_gyro.omega, times, R0=R_poses[0])
    relative_gyro = Rotation.from_matrix(R[0].T @ R)
    relative_poses = Rotation.from_matrix(R_poses[0].T @ R_poses)
    assert np.degrees(relative_poses.magnitude()).max() > 1.0, "the path should actually rotate"
    return np.degrees((relative_gyro.inv() * relative_poses).magnitude())


def test_integrated_clean_gyro_of_a_rendered_sequence_reproduces_its_poses():
    seq = render("handheld", 100, size=(8, 12), seed=4, clean=True)  # the images do not matter here
    assert relative_rotation_error_deg(seq.gyro, seq.times, seq.poses.R).max() < 0.05


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_integrated_clean_gyro_reproduces_the_path(preset):
    # What render does for its gyro and poses, without the images (the driving street is slow to draw).
    config = PRESETS[preset]
    _, path = build_world(preset, 100, seed=4)
    times = np.arange(100) / config.fps
    _, R = path.pose(times)
    gyro = simulate_gyro(path, times[-1], config.imu_rate_hz, GyroNoise.off(), np.random.default_rng(0))
    assert relative_rotation_error_deg(gyro, times, R).max() < 0.05
    short = render(preset, 3, size=(8, 12), seed=4, clean=True)
    np.testing.assert_allclose(short.poses.R, R[:3], atol=1e-12)
    np.testing.assert_allclose(short.gyro.omega, gyro.omega[:len(short.gyro)], atol=1e-9)


def test_gyro_rates_are_in_the_camera_frame():
    # R = Ry(psi t) Rx(theta): the body rate is psi * Rx(theta)^T e_y = psi (0, cos theta, -sin theta).
    rate, pitch = 0.7, 0.3
    t = np.arange(0, 1.0, 0.005)
    omega = clean_rates(static_path((0.0, 0.0, 0.0), yaw_rate=rate, pitch=pitch), t)
    expected = np.tile([0.0, rate * np.cos(pitch), -rate * np.sin(pitch)], (len(t), 1))
    np.testing.assert_allclose(omega, expected, atol=1e-9)


def test_gyro_noise_has_the_stated_densities():
    rate_hz, path = 200.0, static_path((0.0, 0.0, 0.0))
    white = simulate_gyro(path, 50.0, rate_hz, GyroNoise(0.01, 0.0, 0.0), np.random.default_rng(0))
    np.testing.assert_allclose(white.omega.std(axis=0), 0.01 * np.sqrt(rate_hz), rtol=0.05)
    bias = simulate_gyro(path, 1.0, rate_hz, GyroNoise(0.0, 0.02, 0.0), np.random.default_rng(1))
    assert np.ptp(bias.omega, axis=0).max() == 0.0 and np.abs(bias.omega[0]).max() > 0.0
    walk = simulate_gyro(path, 50.0, rate_hz, GyroNoise(0.0, 0.0, 1e-3), np.random.default_rng(2))
    np.testing.assert_allclose(np.diff(walk.omega, axis=0).std(axis=0), 1e-3 / np.sqrt(rate_hz), rtol=0.05)


def test_frame_times_are_gyro_sample_times():
    seq = render("handheld", 12, size=(16, 24), clean=True)
    assert np.isin(seq.times, seq.gyro.t).all()
    assert seq.gyro.t[-1] >= seq.times[-1]
    np.testing.assert_allclose(np.diff(seq.gyro.t), 1 / 200.0)


# ----------------------------------------------------------------------- seeds, noise, corruptions


def test_same_seed_same_sequence_other_seed_other_sequence():
    a = render("orbit", 3, size=(32, 64), seed=5)
    b = render("orbit", 3, size=(32, 64), seed=5)
    c = render("orbit", 3, size=(32, 64), seed=6)
    for name in ("left", "right", "disparity"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(a.gyro.omega, b.gyro.omega)
    assert a.name == "orbit-s5" and c.name == "orbit-s6"
    assert not np.array_equal(a.left, c.left) and not np.array_equal(a.gyro.omega, c.gyro.omega)


def test_clean_turns_gyro_noise_and_image_corruptions_off():
    noisy = render("handheld", 4, size=(32, 64), seed=7, corruptions={"bad_frames": (2,)})
    clean = render("handheld", 4, size=(32, 64), seed=7, clean=True, corruptions={"bad_frames": (2,)})
    _, path = build_world("handheld", 4, seed=7)
    np.testing.assert_array_equal(clean.gyro.omega, clean_rates(path, clean.gyro.t))
    assert np.abs(noisy.gyro.omega - clean.gyro.omega).max() > 1e-3
    assert not clean.extras["bad_frames"].any() and noisy.extras["bad_frames"][2]
    np.testing.assert_array_equal(clean.extras["exposure_gain"], 1.0)
    assert not np.array_equal(noisy.left, clean.left)
    np.testing.assert_array_equal(noisy.disparity, clean.disparity)  # ground truth is never corrupted


def test_sensor_noise_has_the_stated_level():
    options = {"read_noise": 3.0, "shot_noise": 0.0, "flicker_std": 0.0, "mismatch_std": 0.0,
               "exposure_s": 0.0, "bad_frame_prob": 0.0}
    noisy = render("handheld", 2, size=SMALL, seed=8, corruptions=options)
    clean = render("handheld", 2, size=SMALL, seed=8, clean=True)
    diff = noisy.left.astype(float) - clean.left
    inside = (clean.left > 20) & (clean.left < 235)  # away from clipping
    np.testing.assert_allclose(diff[inside].std(), np.sqrt(3.0**2 + 2 / 12), rtol=0.1)  # + rounding twice


@pytest.mark.parametrize("kind", ["dropout", "glare"])
def test_bad_frames_are_recorded_and_visibly_bad(kind):
    options = {"bad_frames": (1,), "bad_kinds": (kind,)}
    seq = render("handheld", 3, size=SMALL, seed=9, corruptions=options)
    clean = render("handheld", 3, size=SMALL, seed=9, clean=True)
    np.testing.assert_array_equal(seq.extras["bad_frames"], [False, True, False])
    assert list(seq.extras["bad_kind"]) == ["", kind, ""]
    views = [np.asarray(seq.left[1]), np.asarray(seq.right[1])]
    if kind == "dropout":
        assert any((v.reshape(v.shape[0], -1) == 0).all(axis=1).any() for v in views)
        assert not (seq.left[0].reshape(SMALL[0], -1) == 0).all(axis=1).any()
    else:
        references = (clean.left[1], clean.right[1])
        brightening = [v.mean() - c.mean() for v, c in zip(views, references, strict=True)]
        assert max(brightening) > 50
    assert np.abs(seq.left[0].astype(float) - clean.left[0]).mean() < 10  # good frames stay good


def test_sensor_noise_sampler_is_standard_normal():
    samples = standard_normal(np.random.default_rng(0), (200_000,)).astype(np.float64)
    assert stats.kstest(samples, "norm").pvalue > 0.01
    assert abs(samples.mean()) < 0.01 and abs(samples.std() - 1.0) < 0.01


def test_corruptions_can_be_set_frame_by_frame():
    plan = [FrameCorruption(), FrameCorruption(gains=(1.5, 1.5)),
            FrameCorruption(kind="dropout", views=(False, True), size=1.0)]
    seq = render("handheld", 3, size=SMALL, seed=10, corruptions=plan)
    clean = render("handheld", 3, size=SMALL, seed=10, clean=True)
    np.testing.assert_array_equal(seq.left[0], clean.left[0])
    np.testing.assert_allclose(seq.left[1].astype(float), np.clip(1.5 * clean.left[1].astype(float), 0, 255),
                               atol=1.0)
    assert (seq.right[2] == 0).all() and np.array_equal(seq.left[2], clean.left[2])
    np.testing.assert_array_equal(seq.extras["bad_frames"], [False, False, True])
    with pytest.raises(ValueError, match="2 per-frame corruptions for 3 frames"):
        render("handheld", 3, size=SMALL, corruptions=plan[:2])


def test_motion_blur_with_constant_flow_is_a_box_filter_along_it():
    image = np.random.default_rng(0).uniform(0, 255, (20, 40, 3)).astype(np.float32)
    length = 4
    start = np.zeros((20, 40, 2), np.float32)
    start[..., 0] = -length / 2
    end = -start
    blurred = motion_blur(image, start, end)
    kernel = np.ones((1, length + 1), np.float32) / (length + 1)
    reference = cv2.filter2D(image, -1, kernel, borderType=cv2.BORDER_REFLECT)
    np.testing.assert_allclose(blurred[:, 4:-4], reference[:, 4:-4], atol=1e-3)


def test_exposure_flow_of_a_pure_yaw_is_horizontal():
    rate, exposure = 1.0, 0.02
    path = static_path((0.0, -1.0, 0.0), yaw_rate=rate)
    scene, _ = wall_and_box_world(None, 0.0)
    calib = stereo_calibration(PRESETS["handheld"], (32, 64))
    p, R = path.pose(np.array([0.5]))
    frame = render_frame(scene, calib, R[0], p[0])
    start, end = exposure_flows(calib, frame.left, path, 0.5, exposure, 0.0)
    cy, cx = 15, 31  # a pixel next to the principal point (31.5, 15.5)
    expected = calib.fx * np.tan(rate * exposure / 2)  # turning to +x moves the scene to -x
    np.testing.assert_allclose(end[cy, cx], [-expected, 0.0], atol=0.02 * expected)
    np.testing.assert_allclose(start[cy, cx], [expected, 0.0], atol=0.02 * expected)


# ------------------------------------------------------------------------------- inputs, textures


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="unknown preset 'kitchen'"):
        render("kitchen", 2)
    with pytest.raises(ValueError, match="size"):
        render("handheld", 2, size=(0, 64))
    with pytest.raises(ValueError, match="n_frames"):
        render("handheld", 0)
    with pytest.raises(ValueError, match="unknown option.*colour"):
        render("handheld", 2, colour="red")
    with pytest.raises(ValueError, match="unknown corruptions option.*glare_level"):
        render("handheld", 2, corruptions={"glare_level": 1.0})
    with pytest.raises(ValueError, match="bad frame 5 is outside"):
        render("handheld", 2, size=(16, 24), corruptions=Corruptions(bad_frames=(5,)))


def test_texture_atlas_levels_wrap_and_keep_the_mean():
    atlas = texture_atlas()
    pad, size = ATLAS_PAD, atlas.size
    for k in range(len(atlas.names)):
        for level in (0, 3):
            x0, y0 = (int(v) for v in atlas.origin[k, level])
            side = size >> level
            tile = atlas.image[y0 - pad:y0 + side + pad, x0 - pad:x0 + side + pad].astype(float)
            np.testing.assert_array_equal(tile[:, :pad], tile[:, side:side + pad])  # wrapped border
            np.testing.assert_array_equal(tile[pad:pad + 1], tile[side + pad:side + pad + 1])
        x1, y1 = (int(v) for v in atlas.origin[k, 1])
        x0, y0 = (int(v) for v in atlas.origin[k, 0])
        mean0 = atlas.image[y0:y0 + size, x0:x0 + size].mean()
        mean1 = atlas.image[y1:y1 + size // 2, x1:x1 + size // 2].mean()
        assert abs(mean0 - mean1) < 1.0, atlas.names[k]


def test_preset_fields_are_overridable():
    seq = render("driving", 2, size=(16, 32), clean=True, fps=5.0, baseline_m=0.3)
    assert seq.calib.baseline_m == 0.3 and seq.times[1] == pytest.approx(0.2)
    assert dataclasses.replace(PRESETS["driving"], fps=5.0).fps == 5.0  # presets stay frozen dataclasses


# ------------------------------------------------------------------------------------------- CLI


def test_synth_writes_a_folder_that_loads_back(tmp_path, capsys):
    out = tmp_path / "seq"
    argv = ["synth", "--preset", "handheld", "--frames", "2", "--size", "32x64", "--seed", "1",
            "--out", str(out), "--preview"]
    assert cli.main(argv) == 0
    loaded = folder.load(out)
    expected = render("handheld", 2, size=(32, 64), seed=1)
    np.testing.assert_array_equal(np.asarray(loaded.left), expected.left)
    np.testing.assert_array_equal(np.asarray(loaded.right), expected.right)
    np.testing.assert_allclose(np.asarray(loaded.disparity), expected.disparity, atol=1 / 512 + 1e-6)
    np.testing.assert_array_equal(np.asarray(loaded.extras["occlusion"]), expected.extras["occlusion"])
    np.testing.assert_allclose(loaded.gyro.omega, expected.gyro.omega, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(loaded.poses.R, expected.poses.R, atol=1e-12)
    preview = iio.imread(out / "preview.png")
    assert preview.ndim == 3 and preview.shape[0] > 100

    assert cli.main(argv) == 2  # refuses to overwrite
    assert "not empty" in capsys.readouterr().err
    assert cli.main([*argv, "--force", "--clean"]) == 0
    clean = render("handheld", 2, (32, 64), seed=1, clean=True)
    np.testing.assert_array_equal(np.asarray(folder.load(out).left), clean.left)


def test_synth_rejects_a_bad_size(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["synth", "--size", "64", "--out", str(tmp_path / "x")])
    assert exit_info.value.code == 2
    assert "HxW" in capsys.readouterr().err


def test_a_lazy_render_renders_no_frame_until_one_is_read_and_then_the_eager_frames(monkeypatch):
    """Defect: ``infer synthetic:handheld:0:100000:64x128`` rendered the whole sequence first. Lazily, building
    the sequence renders nothing, a frame is rendered when read (left, right and disparity once), and
    its pixels are the eager render's."""
    from mipstereo.data.sequence import LazyFrames
    from mipstereo.data.synthetic import generate

    eager = render("handheld", 6, size=(32, 64), seed=3)
    calls = []
    real = generate.render_frame
    monkeypatch.setattr(generate, "render_frame", lambda *a, **k: calls.append(1) or real(*a, **k))
    long = render("handheld", 100_000, size=(32, 64), seed=3, lazy=True)
    assert isinstance(long.left, LazyFrames) and len(long) == 100_000 and not calls
    lazy = render("handheld", 6, size=(32, 64), seed=3, lazy=True)
    for i in (4, 0):
        np.testing.assert_array_equal(lazy.left[i], eager.left[i])
        np.testing.assert_array_equal(lazy.right[i], eager.right[i])
        np.testing.assert_array_equal(lazy.disparity[i], eager.disparity[i])
    assert len(calls) == 2
    np.testing.assert_array_equal(long.left[99_999].shape, (32, 64, 3))


def test_infer_streams_a_synthetic_source_frame_by_frame(tmp_path, monkeypatch):
    from mipstereo import sources

    (name, load), = sources.resolve_sources(["synthetic:handheld:3:5:32x64"], streamed=True)
    from mipstereo.data.sequence import LazyFrames

    assert isinstance(load().left, LazyFrames)
    (name, load), = sources.resolve_sources(["synthetic:handheld:3:5:32x64"])
    assert isinstance(load().left, np.ndarray)  # evaluate and bench keep every frame
    out = tmp_path / "out"
    assert cli.main(["infer", "synthetic:handheld:3:5:32x64", "--prior", "time", "--out", str(out), "--no-video",
                     "--no-previews", "--device", "cpu"]) == 0
    assert len(list((out / "disparity").glob("*.png"))) == 5
