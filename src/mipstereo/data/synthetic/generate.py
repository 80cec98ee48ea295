"""``render``: a synthetic stereo + gyro sequence with exact ground truth, from a preset."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from tqdm import tqdm

from mipstereo.data.sequence import Calibration, LazyFrames, Poses, Sequence
from mipstereo.data.synthetic.camera_path import CameraPath
from mipstereo.data.synthetic.corruptions import (
    Corruptions,
    FrameCorruption,
    apply_corruptions,
    plan_corruptions,
)
from mipstereo.data.synthetic.imu import GyroNoise, simulate_gyro
from mipstereo.data.synthetic.occluder import add_occluders, plan_occluders
from mipstereo.data.synthetic.presets import PRESETS, Preset
from mipstereo.data.synthetic.raycast import RenderedView, Surfaces, cast_points, render_view
from mipstereo.data.synthetic.scene import Scene
from mipstereo.data.synthetic.textures import texture_atlas

__all__ = ["render", "build_world", "resolve_preset", "stereo_calibration", "occlusion_mask", "StereoFrame",
           "render_frame", "exposure_flows"]

# Relative inverse-depth margin of the occlusion test: float32 rounding is ~1e-7, while a poster
# 2 cm in front of a wall 10 m away still differs by 2e-3.
OCCLUSION_TOLERANCE = 1e-4
# Seeds of the independent random streams of a sequence: changing one part (e.g. the noise) does
# not change the others (e.g. the scene).
_STREAM_WORLD, _STREAM_IMU, _STREAM_CORRUPTIONS, _STREAM_OCCLUDERS = 0, 1, 2, 3


def resolve_preset(preset: str | Preset, clean: bool = False, **overrides: Any) -> Preset:
    """The preset (by name or as given) with fields replaced by ``overrides``.

    Nested options may be given as dicts of their fields, e.g.
    ``corruptions={"bad_frame_prob": 0.2}`` or ``gyro_noise={"bias_std": 0.0}``; ``corruptions``
    may also be a per-frame list of :class:`FrameCorruption` (one per frame, used as given).
    ``clean`` turns every image corruption and all gyro noise off (after the overrides).
    """
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
        preset = PRESETS[preset]
    fields = {f.name for f in dataclasses.fields(Preset)} - {"name"}
    unknown = set(overrides) - fields
    if unknown:
        raise ValueError(f"unknown option(s) {', '.join(sorted(unknown))} for preset {preset.name!r}; "
                         f"valid: {', '.join(sorted(fields))}")
    if isinstance(overrides.get("corruptions"), (list, tuple)):
        plan = tuple(overrides["corruptions"])
        if not all(isinstance(frame, FrameCorruption) for frame in plan):
            raise ValueError("a per-frame corruptions list must hold FrameCorruption entries")
        overrides["corruptions"] = plan
    for name, cls in (("gyro_noise", GyroNoise), ("corruptions", Corruptions)):
        if name == "corruptions" and isinstance(overrides.get(name), tuple):
            continue
        if isinstance(overrides.get(name), dict):
            known = {f.name for f in dataclasses.fields(cls)}
            unknown_fields = sorted(set(overrides[name]) - known)
            if unknown_fields:
                raise ValueError(f"unknown {name} option(s) {', '.join(unknown_fields)}; "
                                 f"valid: {', '.join(sorted(known))}")
            overrides[name] = dataclasses.replace(getattr(preset, name), **overrides[name])
        elif name in overrides and not isinstance(overrides[name], cls):
            raise ValueError(f"{name} must be a {cls.__name__} or a dict of its fields, "
                             f"got {overrides[name]!r}")
    preset = dataclasses.replace(preset, **overrides)
    if clean:
        preset = dataclasses.replace(preset, gyro_noise=GyroNoise.off(), corruptions=Corruptions.off())
    return preset


def stereo_calibration(preset: Preset, size: tuple[int, int]) -> Calibration:
    """Rectified pinhole intrinsics for an image of ``size`` = (H, W) px, principal point at the centre."""
    h, w = _check_size(size)
    fx = preset.focal_ratio * w
    return Calibration(fx=fx, fy=fx, cx=(w - 1) / 2.0, cy=(h - 1) / 2.0, baseline_m=preset.baseline_m,
                       width=w, height=h)


def _check_size(size: tuple[int, int]) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"size must be (height, width) in pixels, got {size!r}") from None
    if h < 8 or w < 8 or h > 8192 or w > 8192:
        raise ValueError(f"size must be between 8 and 8192 pixels per side, got {h}x{w}")
    return h, w


def occlusion_mask(left: RenderedView, right: RenderedView, disparity: np.ndarray) -> np.ndarray:
    """Left pixels whose surface point is hidden in the right view or outside it [H, W] bool.

    The point of left pixel (x, y) lies on the right camera's ray through (x - d, y). Where the
    right view shows the same surface at both pixel centres around x - d, the point is visible
    (up to an occluder thinner than a pixel between them); elsewhere that ray is cast against the
    surfaces seen there and at the left pixel, and the point is hidden when a nearer one is hit.
    """
    h, w = disparity.shape
    x_right = np.arange(w, dtype=np.float32)[None, :] - disparity
    outside = x_right < -0.5
    lo = np.clip(np.floor(x_right).astype(np.int64), 0, w - 1)
    hi = np.minimum(lo + 1, w - 1)
    rows = np.arange(h)[:, None]
    seen_lo, seen_hi = right.plane[rows, lo], right.plane[rows, hi]
    check = ~outside & ((seen_lo != left.plane) | (seen_hi != left.plane))
    hidden = np.zeros((h, w), bool)
    if check.any():
        planes = np.stack([left.plane[check], seen_lo[check], seen_hi[check]], axis=1)
        y = np.broadcast_to(rows.astype(np.float32), (h, w))[check]
        nearest = cast_points(right.geometry, x_right[check][None, :], y[None, :], planes)
        hidden[check] = nearest.w[0] > left.inverse_depth[check] * (1.0 + OCCLUSION_TOLERANCE)
    return hidden | outside


def exposure_flows(calib: Calibration, view: RenderedView, path: CameraPath, t: float, exposure_s: float,
                   baseline_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Image motion [H, W, 2] px of each pixel's scene point to the opening and closing of the shutter
    (times t -/+ exposure_s / 2) of the camera ``baseline_m`` to the right of the path (0: the left).

    A point seen at pixel x with inverse depth w is, in homogeneous camera coordinates,
    [K^-1 x; w]; at another pose (R', c') it projects through R'^T R K^-1 x + w R'^T (c - c'),
    which also holds for the sky (w = 0, pure rotation).
    """
    cols = np.arange(calib.width, dtype=np.float64)
    rows = np.arange(calib.height, dtype=np.float64)
    ray_x = ((cols - calib.cx) / calib.fx).astype(np.float32)[None, :]  # K^-1 x, one row and one column
    ray_y = ((rows - calib.cy) / calib.fy).astype(np.float32)[:, None]
    p, R = path.pose(np.array([t - exposure_s / 2, t + exposure_s / 2]))
    centres = p + R[:, :, 0] * baseline_m  # the right camera sits a baseline along the x axis
    out = []
    for k in range(2):
        rotation = (R[k].T @ view.geometry.R).astype(np.float32)
        shift = (R[k].T @ (view.geometry.c - centres[k])).astype(np.float32)
        moved = [(m[0] * ray_x + m[2]) + m[1] * ray_y + s * view.inverse_depth
                 for m, s in zip(rotation, shift, strict=True)]
        inv_z = 1.0 / np.maximum(moved[2], np.float32(1e-6))
        flow = np.empty((calib.height, calib.width, 2), np.float32)
        flow[..., 0] = moved[0] * inv_z * np.float32(calib.fx) + (calib.cx - cols).astype(np.float32)
        flow[..., 1] = moved[1] * inv_z * np.float32(calib.fy) + (calib.cy - rows).astype(np.float32)[:, None]
        out.append(flow)
    return out[0], out[1]


@dataclasses.dataclass(frozen=True)
class StereoFrame:
    """One clean rendered stereo frame with its ground truth (see :func:`render_frame`)."""

    left: RenderedView
    right: RenderedView
    disparity: np.ndarray  # [H, W] float32 px, 0 where no surface (sky)
    occlusion: np.ndarray  # [H, W] bool


def render_frame(scene: Scene, calib: Calibration, R: np.ndarray, p: np.ndarray,
                 surfaces: Surfaces | None = None) -> StereoFrame:
    """Render the left camera at (R [3, 3] camera to world, p [3] m) and the right one a baseline to
    its right, with exact disparity (fx * baseline / depth) and occlusion."""
    atlas = texture_atlas()
    surfaces = surfaces or Surfaces.of(scene, atlas)
    left = render_view(scene, atlas, calib, R, p, surfaces)
    right = render_view(scene, atlas, calib, R, p + R[:, 0] * calib.baseline_m, surfaces)
    disparity = (calib.fx * calib.baseline_m) * left.inverse_depth
    return StereoFrame(left, right, disparity, occlusion_mask(left, right, disparity))


def build_world(preset: str | Preset, n_frames: int, seed: int = 0, **overrides: Any
                ) -> tuple[Scene, CameraPath]:
    """The scene and camera path that :func:`render` uses for these arguments (no images rendered).

    With ``Corruptions.occluders`` events, their cards are the scene's last planes, one per event.
    """
    config = resolve_preset(preset, **overrides)
    n_frames = _check_frames(n_frames)
    duration_s = (n_frames - 1) / float(config.fps)
    scene, path = config.world(np.random.default_rng([int(seed), _STREAM_WORLD]), duration_s)
    n_cards = _n_occluders(config)
    if n_cards:
        events = plan_occluders(n_cards, n_frames, np.random.default_rng([int(seed), _STREAM_OCCLUDERS]))
        scene = add_occluders(scene, path, events, float(config.fps))
    return scene, path


def _n_occluders(config: Preset) -> int:
    return config.corruptions.occluders if isinstance(config.corruptions, Corruptions) else 0


def _check_frames(n_frames: int) -> int:
    if isinstance(n_frames, bool) or int(n_frames) != n_frames or n_frames < 1:
        raise ValueError(f"n_frames must be a positive integer, got {n_frames!r}")
    return int(n_frames)


def render(preset: str | Preset, n_frames: int, size: tuple[int, int] = (256, 512), seed: int = 0,
           clean: bool = False, progress: bool = False, lazy: bool = False, **overrides: Any) -> Sequence:
    """Render a synthetic rectified stereo sequence with exact ground truth and a gyro stream.

    Args:
        preset: "handheld", "driving", "orbit" (see :data:`PRESETS`) or a :class:`Preset`.
        n_frames: number of frames N (frame i at i / fps s).
        size: (H, W) px.
        seed: the scene, path, gyro noise and corruptions are deterministic functions of it.
        clean: no image corruptions and a noise-free gyro.
        progress: show a progress bar over frames.
        lazy: render each frame when it is read (images, disparity and occlusion as
            :class:`~mipstereo.data.sequence.LazyFrames`): constant memory for any N, for a caller
            that reads frames in order. A frame read twice is rendered twice (but its left, right
            and disparity once), and "bad_kind" holds the planned glare/dropout only: whether an
            occluder card is in view is known once a frame is rendered.
        **overrides: fields of :class:`Preset` (fps, imu_rate_hz, focal_ratio, baseline_m,
            gyro_noise, corruptions, world), see :func:`resolve_preset`.

    Returns:
        A :class:`Sequence` named "<preset>-s<seed>" with left/right uint8 [N, H, W, 3], times [N] s,
        disparity [N, H, W] float32 px (exact; 0 = no surface, i.e. sky at infinity), gyro at
        ``imu_rate_hz`` in the left-camera frame from 0 s to the last frame, exact poses (left
        camera to world; world y points down), and extras: "occlusion" [N, H, W] bool (left pixels
        hidden in or outside the right view), "bad_frames" [N] bool (glare, dropout or a near
        occluder in view), "bad_kind" [N] str ("", "glare", "dropout", "occluder"; a frame both
        corrupted and occluded keeps its corruption's kind), "exposure_gain" [N, 2] (left, right).

    Objects that move on their own (``Scene.motions``) are rendered at each frame's time; motion
    blur (``Corruptions.exposure_s``) follows the camera's motion only.
    """
    n_frames = _check_frames(n_frames)
    config = resolve_preset(preset, clean, **overrides)
    calib = stereo_calibration(config, size)
    times = np.arange(n_frames) / float(config.fps)
    scene, path = build_world(config, n_frames, seed)
    positions, rotations = path.pose(times)
    gyro = simulate_gyro(path, float(times[-1]), config.imu_rate_hz, config.gyro_noise,
                         np.random.default_rng([int(seed), _STREAM_IMU]))
    if isinstance(config.corruptions, tuple):
        if len(config.corruptions) != n_frames:
            raise ValueError(f"{len(config.corruptions)} per-frame corruptions for {n_frames} frames")
        plan = list(config.corruptions)
    else:
        plan = plan_corruptions(config.corruptions, n_frames,
                                np.random.default_rng([int(seed), _STREAM_CORRUPTIONS]))
    cards = list(range(len(scene) - _n_occluders(config), len(scene)))
    kinds = [f.kind for f in plan]
    surfaces = Surfaces.of(scene, texture_atlas())

    def render_one(i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
        """Frame i: left, right, disparity, occlusion, and whether an occluder card is in view."""
        frame = render_frame(scene.at(float(times[i])), calib, rotations[i], positions[i], surfaces)
        views = (frame.left, frame.right)
        card_in_view = bool(cards) and any(np.isin(view.plane, cards).any() for view in views)

        def flows(view: int, exposure_s: float, t: float = float(times[i]), views=views):
            return exposure_flows(calib, views[view], path, t, exposure_s, calib.baseline_m if view else 0.0)

        left_i, right_i = apply_corruptions((frame.left.image, frame.right.image), plan[i], flows)
        return left_i, right_i, frame.disparity, frame.occlusion, card_in_view

    h, w = calib.height, calib.width
    extras = {"exposure_gain": np.array([f.gains for f in plan], np.float64).reshape(n_frames, 2)}
    if lazy:
        left, right, disparity, extras["occlusion"] = _lazy_frames(render_one, n_frames, (h, w))
    else:
        left = np.empty((n_frames, h, w, 3), np.uint8)
        right = np.empty_like(left)
        disparity = np.empty((n_frames, h, w), np.float32)
        extras["occlusion"] = np.empty((n_frames, h, w), bool)
        for i in tqdm(range(n_frames), desc=f"rendering {config.name}", unit="frame", disable=not progress):
            left[i], right[i], disparity[i], extras["occlusion"][i], card_in_view = render_one(i)
            if card_in_view and not kinds[i]:
                kinds[i] = "occluder"
    extras["bad_frames"] = np.array([kind != "" for kind in kinds], bool)
    extras["bad_kind"] = np.array(kinds, dtype="<U8")
    return Sequence(left=left, right=right, times=times, calib=calib, disparity=disparity, gyro=gyro,
                    poses=Poses(positions, rotations), name=f"{config.name}-s{int(seed)}", extras=extras)


def _lazy_frames(render_one, n_frames: int, size: tuple[int, int]) -> tuple[LazyFrames, ...]:
    """left, right, disparity, occlusion as :class:`LazyFrames` over ``render_one(i)``; the last frame
    rendered is kept, so reading its left image, right image and disparity renders it once."""
    last: dict[int, tuple] = {}

    def part(k: int):
        def load(i: int) -> np.ndarray:
            if i not in last:
                last.clear()
                last[i] = render_one(i)
            return last[i][k]
        return load

    h, w = size
    return (LazyFrames(part(0), n_frames, (h, w, 3), np.uint8), LazyFrames(part(1), n_frames, (h, w, 3), np.uint8),
            LazyFrames(part(2), n_frames, (h, w), np.float32), LazyFrames(part(3), n_frames, (h, w), bool))
