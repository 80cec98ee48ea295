"""The training sample stream: an infinite, seeded sequence of stereo samples with ground truth.

Purity. Sample ``i`` of stage ``s`` is a pure function of ``(config.seed, s, i)``: which scene it
comes from, which frames, the crop window and the colour jitter are all drawn from generators
seeded with those numbers. A resumed run, or process ``r`` of ``W`` taking its share of the global
batch, therefore gets exactly the samples an uninterrupted single process would have seen; no
data-loader state needs saving.

Scenes. Rendering is the expensive part, so a scene of ``data.scene_frames`` frames is rendered
once and ``data.samples_per_scene`` samples are drawn from it. Samples are dealt to scenes so that
the ``P`` (= global batch size) samples of one step come from ``P`` different scenes and each scene
serves one batch position for ``samples_per_scene`` consecutive steps::

    block = i // (P * samples_per_scene);  slot = i % P;  scene_id = block * P + slot

so every process renders only the scenes of its own batch positions, and a cache of ``P`` scenes
per process is enough.

Seeds (disjoint by construction, :mod:`mipstereo.training.config`): training scene ``scene_id`` of
stage ``s`` is rendered with seed ``TRAIN_SEED_START + h`` where ``h`` is a 32-bit hash of
``(config.seed, s, scene_id)`` (NumPy ``SeedSequence``), so always >= 1,000,000; its preset is
drawn with the ``data.presets`` weights. Validation sequences use seeds 100,000 + k and test
sequences (``evaluate``, ``demo``) 0--999.

Prefetch (``data.prefetch``, synthetic scenes): a background thread renders the scenes of the
next block while the current one trains, so that rendering overlaps the network's work.

Samples. Stage 1 takes one pair per sample, stage 2 a mini-sequence of ``stage2.frames`` pairs
whose frame intervals are drawn uniformly from ``1..max_gap`` (paper Sec. ``experiments``: random
intervals so that longer length-scales can be learned). The GP's kernel inputs of every stage-2
prior (``fusion.prior_inputs``) are computed once on the *whole* scene and then indexed, so a
mini-sequence with gaps sees the inputs that the same frames have in a full test sequence (time,
cumulative rotation distance and cumulative pose distance all accumulate over the skipped frames).

Augmentations (all but the rectification error keep the stereo geometry exact):

- one random crop window, the same in both views and in every frame of a mini-sequence: a
  horizontal shift of both views leaves the disparity unchanged, and a camera's field of view does
  not move between frames;
- colour jitter (gamma, brightness gain, contrast around mid-grey, saturation), drawn
  once per sample and applied to all its frames; with probability ``data.asymmetric`` the right
  view gets its own draw (two real cameras never respond alike, as RAFT-Stereo's asymmetric
  jitter);
- image degradations that break the synthetic look, each drawn per view (so the two views differ,
  as two real cameras do): Gaussian blur (``data.blur``), sensor noise (``data.noise``, std up to
  ``data.noise_max`` grey levels) and JPEG compression (``data.jpeg``), each the probability that
  a view gets it;
- zoom (``data.zoom``, the probability; factor log-uniform in [1, ``data.zoom_max``]): the frames
  enlarged before the crop and the disparities multiplied alike, so a crop of the training size
  holds the larger disparities and smoother per-pixel texture of a higher-resolution camera;
- rectification error (``data.vertical``, the probability; shift uniform in +-``data.vertical_max_px``):
  the right view of a sample moved up or down by a sub-pixel amount, the same in every frame, as a
  real rig's imperfect rectification leaves it (RAFT-Stereo's "y-jitter"); the disparity, a left-view
  horizontal offset, is unchanged;
- stage 2 only: transient faults (glare, row or whole-frame dropout, ``stage2.fault_prob`` per
  frame, drawn by the renderer's own :func:`~mipstereo.data.synthetic.corruptions.plan_corruptions`),
  so that fusion learns to distrust a bad frame; the ground truth stays the clean scene's;
- stage 2 only, synthetic scenes: near objects crossing the view (``stage2.occluder_prob``, the
  probability that a scene has :data:`OCCLUDER_EVENTS` of them): the renderer's occluder cards,
  part of the scene, so the ground truth stays exact; they teach a per-pixel trust to follow a
  local change of the scene (a disocclusion, a moving edge) rather than smooth it away;
- no horizontal flips: a flipped pair is a valid pair only with the views swapped, which needs the
  right view's disparity (we have the left one's), and it would mirror the gyro and poses too.

For motion compensation a sample also carries the camera rotation between its consecutive frames
(from the integrated gyro, else the poses) and the intrinsics of its crop.
"""

from __future__ import annotations

from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
import torch

from mipstereo import motion
from mipstereo.data.sequence import Sequence
from mipstereo.metrics import luma_tensor
from mipstereo.rectification import shifted_down
from mipstereo.training.config import TRAIN_SEED_START, VALIDATION_SEED_START, TrainConfig

__all__ = ["Batch", "Scene", "SampleStream", "scene_seed", "validation_sequences", "load_folder_sequences"]

_STREAM_SCENE, _STREAM_SAMPLE = 0, 1  # independent generator streams for scene choice and sample draws
# crossings per scene with occluders: each covers 3-6 frames, so in a 16-frame scene about half the frames
# (and most 5-frame mini-sequences) see one
OCCLUDER_EVENTS = 2


@dataclass
class Scene:
    """A source of frames: images [K, H, W, 3] uint8, disparity [K, H, W] px (0/NaN = no GT),
    and the kernel input of each prior for every frame (``{prior: [K] or [K, 2]}``)."""

    name: str
    left: object
    right: object
    disparity: object
    inputs: dict[str, np.ndarray]
    orientations: np.ndarray | None = None  # camera-to-world rotations [K, 3, 3] (gyro or poses)
    K: np.ndarray | None = None  # intrinsics [3, 3] of the full frame

    def __len__(self) -> int:
        return len(self.left)


@dataclass
class Batch:
    """One process's share of a step.

    left, right: RGB in [0, 1] [b, F, 3, h, w]; disparity: [b, F, h, w] px (0 = no GT);
    inputs: prior -> per-sample kernel inputs, each [F] or [F, 2] float64; names: scene per sample;
    rotations: per sample R_{f-1}ᵀ R_f [F-1, 3, 3] between its frames (None without motion data);
    intrinsics: per sample the crop's K [3, 3] (None when unknown).
    """

    left: torch.Tensor
    right: torch.Tensor
    disparity: torch.Tensor
    inputs: dict[str, list[np.ndarray]]
    names: list[str]
    rotations: list[np.ndarray | None] = field(default_factory=list)
    intrinsics: list[np.ndarray | None] = field(default_factory=list)

    def to(self, device: torch.device) -> Batch:
        return Batch(self.left.to(device), self.right.to(device), self.disparity.to(device),
                     self.inputs, self.names, self.rotations, self.intrinsics)


def scene_seed(seed: int, stage: int, scene_id: int) -> int:
    """Render seed of a training scene: >= TRAIN_SEED_START, a hash of (seed, stage, scene_id)."""
    state = np.random.SeedSequence([int(seed), int(stage), int(scene_id)]).generate_state(1, np.uint32)
    return TRAIN_SEED_START + int(state[0])


def _orientations(seq: Sequence) -> np.ndarray | None:
    """Camera-to-world rotations [N, 3, 3] from the gyro (what a live system has), else the poses."""
    if seq.gyro is not None:
        return motion.integrate_gyro(seq.gyro.t, seq.gyro.omega, seq.times)
    return None if seq.poses is None else np.asarray(seq.poses.R)


def _scene(seq: Sequence, priors: list[str], materialise: bool) -> Scene:
    frames = (np.asarray(seq.left), np.asarray(seq.right), np.asarray(seq.disparity)) if materialise else (
        seq.left, seq.right, seq.disparity)
    return Scene(seq.name, *frames, _scene_inputs(seq, priors), _orientations(seq), seq.calib.K)


def _scene_inputs(seq: Sequence, priors: list[str]) -> dict[str, np.ndarray]:
    from mipstereo.fusion.priors import fusing, prior_inputs

    out = {}
    for prior in fusing(priors):
        try:
            out[prior] = np.asarray(prior_inputs(seq, prior), dtype=np.float64)
        except ValueError as error:
            raise ValueError(f"training sequence {seq.name!r} cannot feed stage-2 prior {prior!r}: {error}") from None
    return out


class _SyntheticScenes:
    """Training scenes rendered by mipstereo.data.synthetic.render, cached per process."""

    def __init__(self, config: TrainConfig, priors: list[str]):
        data = config.data
        self.seed, self.priors = config.seed, priors
        names = sorted(data.presets)
        weights = np.array([data.presets[n] for n in names], dtype=np.float64)
        self.presets, self.weights = names, weights / weights.sum()
        self.frames, self.size, self.clean = data.scene_frames, tuple(data.render_size), data.clean
        self.occluder_prob = config.stage2.occluder_prob

    def scene(self, stage: int, scene_id: int) -> Scene:
        from mipstereo.data import synthetic

        rng = np.random.default_rng([self.seed, stage, scene_id, _STREAM_SCENE])
        preset = self.presets[int(rng.choice(len(self.presets), p=self.weights))]
        overrides = self._occluders(rng, stage)
        seq = synthetic.render(preset, self.frames, size=self.size, seed=scene_seed(self.seed, stage, scene_id),
                               clean=self.clean and not overrides, **overrides)
        return _scene(seq, self.priors, materialise=True)

    def _occluders(self, rng: np.random.Generator, stage: int) -> dict:
        """The render overrides of a scene with near objects crossing the view (stage 2, with probability
        stage2.occluder_prob; no draw at all when it is 0, so configurations without it keep their scenes).
        A clean scene stays clean but for the crossings."""
        from mipstereo.data.synthetic import Corruptions, GyroNoise

        if stage != 2 or self.occluder_prob <= 0.0 or rng.random() >= self.occluder_prob:
            return {}
        if self.clean:
            return {"gyro_noise": GyroNoise.off(), "corruptions": replace(Corruptions.off(), occluders=OCCLUDER_EVENTS)}
        return {"corruptions": {"occluders": OCCLUDER_EVENTS}}


def load_folder_sequences(specs: list[str], what: str) -> list[Sequence]:
    """Sequences named by folder specs (``mipstereo.sources`` syntax), each with ground truth."""
    from mipstereo.sources import resolve_sources

    sequences = []
    for name, load in resolve_sources(list(specs)):
        seq = load()
        if seq.disparity is None:
            raise ValueError(f"{what} sequence {name!r} has no ground-truth disparity (disparity/ in the folder)")
        if len(seq) == 0:
            raise ValueError(f"{what} sequence {name!r} has no frames")
        sequences.append(seq)
    return sequences


class _FolderScenes:
    """Training sequences read from folders; a 'scene' is a whole sequence, frames read lazily."""

    def __init__(self, config: TrainConfig, priors: list[str]):
        self.seed = config.seed
        crop = tuple(config.data.crop_size)
        self.scenes = []
        for seq in load_folder_sequences(config.data.folders, "training"):
            if seq.size[0] < crop[0] or seq.size[1] < crop[1]:
                raise ValueError(f"training sequence {seq.name!r} is {seq.size[0]}x{seq.size[1]} px, smaller "
                                 f"than data.crop_size {crop[0]}x{crop[1]}")
            self.scenes.append(_scene(seq, priors, materialise=False))
        lengths = np.array([len(s) for s in self.scenes], dtype=np.float64)
        self.weights = lengths / lengths.sum()  # every frame equally likely

    def scene(self, stage: int, scene_id: int) -> Scene:
        rng = np.random.default_rng([self.seed, stage, scene_id, _STREAM_SCENE])
        return self.scenes[int(rng.choice(len(self.scenes), p=self.weights))]


class SampleStream:
    """Samples and batches of the training stream (see the module docstring)."""

    def __init__(self, config: TrainConfig):
        self.config = config
        from mipstereo.fusion.priors import fusing

        self.priors = fusing(config.stage2.priors) if config.stage2.steps > 0 else []
        synthetic = config.data.source == "synthetic"
        self._source = (_SyntheticScenes if synthetic else _FolderScenes)(config, self.priors)
        self._cache: OrderedDict[tuple[int, int], Scene] = OrderedDict()
        # One background thread renders the next block's scenes while the network trains: NumPy and
        # OpenCV release the GIL, so it uses the core the training threads leave (config.threads).
        # All rendering goes through it, so two renders never run at once.
        background = synthetic and config.data.prefetch
        self._renderer = ThreadPoolExecutor(1, thread_name_prefix="render") if background else None
        self._pending: dict[tuple[int, int], Future] = {}

    def close(self) -> None:
        """Stop the background renderer (scenes not started yet are dropped)."""
        if self._renderer is not None:
            for future in self._pending.values():
                future.cancel()
            self._renderer.shutdown(wait=True)
            self._renderer, self._pending = None, {}

    # -- public ---------------------------------------------------------------------------------

    def batch(self, stage: int, step: int, rank: int = 0, world_size: int = 1, prefetch: bool = True) -> Batch:
        """Process ``rank``'s share of step ``step`` (0-based, within ``stage`` 1 or 2); with ``prefetch``
        the scenes its positions need a block later start rendering in the background."""
        size = self._batch_size(stage)
        if size % world_size:
            raise ValueError(f"stage{stage}.batch_size = {size} does not split over {world_size} processes")
        share = size // world_size
        first = step * size + rank * share
        crop = self.crop_sizes[step % len(self.crop_sizes)]
        samples = [self.sample(stage, first + k, crop) for k in range(share)]
        if prefetch:
            self._prefetch(stage, [first + k + size * self.config.data.samples_per_scene for k in range(share)])
        inputs = {prior: [s[3][prior] for s in samples] for prior in (self.priors if stage == 2 else [])}
        return Batch(torch.stack([s[0] for s in samples]), torch.stack([s[1] for s in samples]),
                     torch.stack([s[2] for s in samples]), inputs, [s[4] for s in samples],
                     [s[5] for s in samples], [s[6] for s in samples])

    @property
    def crop_sizes(self) -> list[tuple[int, int]]:
        """The crop size of each step in turn: data.crop_size, then data.extra_crop_sizes."""
        return [tuple(self.config.data.crop_size), *(tuple(s) for s in self.config.data.extra_crop_sizes)]

    def sample(self, stage: int, index: int, crop: tuple[int, int] | None = None) -> tuple:
        """Sample ``index`` of ``stage``: left, right [F, 3, h, w], disparity [F, h, w], inputs, scene name,
        rotations between its frames [F-1, 3, 3] (or None) and the crop's intrinsics [3, 3] (or None).

        ``crop`` (default data.crop_size): a size smaller than data.crop_size is cut from the frames
        scaled down by crop / crop_size (the larger ratio; disparities scaled alike): a view at lower resolution.
        A zoomed sample (``data.zoom``) multiplies that scale by its zoom factor.
        """
        scene = self._scene(stage, self._scene_id(stage, index))
        rng = np.random.default_rng([self.config.seed, stage, index, _STREAM_SAMPLE])
        frames = self._frames(rng, len(scene), stage, scene.name)
        full = tuple(self.config.data.crop_size)
        crop = full if crop is None else tuple(crop)
        scale = max(crop[0] / full[0], crop[1] / full[1]) * self._zoom(rng)
        (y0, x0), (h, w) = self._crop(rng, scene, scale, crop), crop
        window = (slice(y0, y0 + h), slice(x0, x0 + w))
        resample = cv2.INTER_AREA if scale <= 1.0 else cv2.INTER_LINEAR
        left = np.stack([_scaled(np.asarray(scene.left[i]), scale, resample)[window] for i in frames])
        right = np.stack([_scaled(np.asarray(scene.right[i]), scale, resample)[window] for i in frames])
        disparity = np.stack([scale * _scaled(np.asarray(scene.disparity[i], dtype=np.float32), scale,
                                              cv2.INTER_NEAREST)[window] for i in frames])
        right = self._misrectify(rng, right)
        if stage == 2 and self.config.stage2.fault_prob > 0:
            left, right = _inject_faults(rng, left, right, self.config.stage2.fault_prob)
        left, right = self._degrade(rng, left), self._degrade(rng, right)
        left_t, right_t = (torch.from_numpy(x).permute(0, 3, 1, 2).float().div_(255.0) for x in (left, right))
        left_t, right_t = self._jitter(rng, left_t, right_t)
        inputs = {prior: values[frames] - values[frames[0]] for prior, values in scene.inputs.items()}
        disparity_t = torch.from_numpy(np.nan_to_num(disparity, nan=0.0, posinf=0.0, neginf=0.0))
        rotations = None
        if scene.orientations is not None:
            R = scene.orientations[frames]
            rotations = np.einsum("nji,njk->nik", R[:-1], R[1:])
        K = None
        if scene.K is not None:
            K = scene.K.copy()
            K[:2] *= scale
            K[:2, 2] += 0.5 * scale - 0.5  # pixel centres of the scaled grid
            K[0, 2] -= x0
            K[1, 2] -= y0
        return left_t, right_t, disparity_t, inputs, scene.name, rotations, K

    def _misrectify(self, rng: np.random.Generator, right: np.ndarray) -> np.ndarray:
        """The right view's frames uint8 [F, h, w, 3] shifted down by dy px, uniform in
        +-data.vertical_max_px, with probability data.vertical (no draw at all when it is 0, so
        configurations without it keep their sample stream)."""
        d = self.config.data
        if d.vertical <= 0.0:
            return right
        shifted, dy = rng.random() < d.vertical, float(rng.uniform(-d.vertical_max_px, d.vertical_max_px))
        if not shifted:
            return right
        return np.stack([shifted_down(frame, dy) for frame in right])

    def _degrade(self, rng: np.random.Generator, images: np.ndarray) -> np.ndarray:
        """Blur, noise and JPEG on one view's frames uint8 [F, h, w, 3] (each with its probability)."""
        d = self.config.data
        draws = rng.random(3)  # always drawn, so the stream does not depend on the branches
        sigma, noise_std, quality = rng.uniform(0.4, 1.6), rng.uniform(1.0, d.noise_max), int(rng.integers(25, 90))
        noise_seed = int(rng.integers(2**31))
        if draws[0] >= d.blur and draws[1] >= d.noise and draws[2] >= d.jpeg:
            return images
        out = images.astype(np.float32)
        if draws[0] < d.blur:
            out = np.stack([cv2.GaussianBlur(f, (0, 0), sigma) for f in out])
        if draws[1] < d.noise:
            out = out + np.random.default_rng(noise_seed).normal(0.0, noise_std, out.shape).astype(np.float32)
        out = np.clip(out + 0.5, 0, 255).astype(np.uint8)
        if draws[2] < d.jpeg:
            out = np.stack([_jpeg(f, quality) for f in out])
        return out

    # -- internals ------------------------------------------------------------------------------

    def _batch_size(self, stage: int) -> int:
        return self.config.stage1.batch_size if stage == 1 else self.config.stage2.batch_size

    def _scene_id(self, stage: int, index: int) -> int:
        slots = self._batch_size(stage)
        block = index // (slots * self.config.data.samples_per_scene)
        return block * slots + index % slots

    def _prefetch(self, stage: int, indices: list[int]) -> None:
        """Start rendering the scenes of these future sample indices (a block ahead)."""
        if self._renderer is None:
            return
        for index in indices:
            key = (stage, self._scene_id(stage, index))
            if key not in self._cache and key not in self._pending:
                self._pending[key] = self._renderer.submit(self._source.scene, *key)

    def _scene(self, stage: int, scene_id: int) -> Scene:
        key = (stage, scene_id)
        if key not in self._cache:
            if key not in self._pending and self._renderer is not None:
                self._pending[key] = self._renderer.submit(self._source.scene, stage, scene_id)
            future = self._pending.pop(key, None)
            self._cache[key] = future.result() if future is not None else self._source.scene(stage, scene_id)
            while len(self._cache) > self._batch_size(stage):
                self._cache.popitem(last=False)
        self._cache.move_to_end(key)
        return self._cache[key]

    def _frames(self, rng: np.random.Generator, length: int, stage: int, name: str) -> np.ndarray:
        if stage == 1:
            return np.array([rng.integers(length)])
        count, max_gap = self.config.stage2.frames, self.config.stage2.max_gap
        # the largest gap that still fits, so short folder sequences work (a scene has >= count frames)
        max_gap = min(max_gap, (length - 1) // (count - 1))
        if max_gap < 1:
            raise ValueError(f"training sequence {name!r} has {length} frames, fewer than a mini-sequence of {count}")
        gaps = rng.integers(1, max_gap + 1, size=count - 1)
        start = rng.integers(length - int(gaps.sum()))
        return start + np.concatenate([[0], np.cumsum(gaps)])

    def _zoom(self, rng: np.random.Generator) -> float:
        """This sample's zoom factor: 1, or log-uniform in [1, data.zoom_max] with probability data.zoom
        (no draw at all when data.zoom = 0, so configurations without zoom keep their sample stream)."""
        d = self.config.data
        if d.zoom <= 0.0:
            return 1.0
        zoomed, factor = rng.random() < d.zoom, float(np.exp(rng.uniform(0.0, np.log(d.zoom_max))))
        return factor if zoomed else 1.0

    def _crop(self, rng: np.random.Generator, scene: Scene, scale: float, crop: tuple[int, int]) -> tuple[int, int]:
        height, width = np.asarray(scene.left[0]).shape[:2]
        height, width = _scaled_size(height, scale), _scaled_size(width, scale)
        h, w = crop
        return int(rng.integers(height - h + 1)), int(rng.integers(width - w + 1))

    def _jitter(self, rng: np.random.Generator, left: torch.Tensor, right: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        params = self._jitter_params(rng)
        right_params = self._jitter_params(rng)  # always drawn, so the stream does not depend on the branch
        asymmetric = rng.random() < self.config.data.asymmetric
        return _colour_jitter(left, params), _colour_jitter(right, right_params if asymmetric else params)

    def _jitter_params(self, rng: np.random.Generator) -> tuple[float, float, float, float]:
        d = self.config.data
        return tuple(float(1.0 + rng.uniform(-r, r)) for r in (d.gamma, d.brightness, d.contrast, d.saturation))


def _scaled_size(n: int, scale: float) -> int:
    return n if scale == 1.0 else int(round(n * scale))


def _scaled(image: np.ndarray, scale: float, interpolation: int) -> np.ndarray:
    """``image`` [H, W, ...] resized by ``scale`` (unchanged at 1)."""
    if scale == 1.0:
        return image
    size = (_scaled_size(image.shape[1], scale), _scaled_size(image.shape[0], scale))
    return cv2.resize(image, size, interpolation=interpolation)


def _jpeg(image: np.ndarray, quality: int) -> np.ndarray:
    """Round trip of an RGB uint8 image [h, w, 3] through JPEG at ``quality`` (OpenCV)."""
    ok, encoded = cv2.imencode(".jpg", image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("OpenCV could not JPEG-encode a training image")
    return cv2.imdecode(encoded, cv2.IMREAD_COLOR)[..., ::-1]


def _inject_faults(rng: np.random.Generator, left: np.ndarray, right: np.ndarray, probability: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Glare or dropout on each frame [F, h, w, 3] with ``probability``, as the renderer plans them."""
    from mipstereo.data.synthetic.corruptions import Corruptions, apply_corruptions, plan_corruptions

    options = Corruptions(read_noise=0.0, shot_noise=0.0, flicker_std=0.0, mismatch_std=0.0, exposure_s=0.0,
                          bad_frame_prob=probability)
    plan = plan_corruptions(options, len(left), rng)
    left, right = left.copy(), right.copy()
    for i, frame in enumerate(plan):
        if frame.bad:
            left[i], right[i] = apply_corruptions((left[i].astype(np.float32), right[i].astype(np.float32)),
                                                  frame, None)
    return left, right


def _colour_jitter(images: torch.Tensor, params: tuple[float, float, float, float]) -> torch.Tensor:
    """Gamma, gain, contrast (around mid-grey) and saturation on RGB in [0, 1] [F, 3, h, w].

    Every step is a function of the pixel's own colour (contrast pivots on a fixed 0.5, not on the
    image mean, which differs between the views), so with equal parameters two views that match
    pixel for pixel still match exactly.
    """
    gamma, gain, contrast, saturation = params
    x = images.clamp(0.0, 1.0).pow(gamma) * gain
    x = (x - 0.5) * contrast + 0.5
    grey = luma_tensor(x, channel_dim=-3).unsqueeze(-3)
    x = grey + (x - grey) * saturation
    return x.clamp_(0.0, 1.0)


def validation_sequences(config: TrainConfig) -> list[Sequence]:
    """Held-out sequences for validation: synthetic seeds VALIDATION_SEED_START + k at the crop size,
    one set per preset with a positive weight, or ``validation.folders``."""
    val = config.validation
    if val.sequences == 0:
        return []
    if config.data.source == "folders" or val.folders:
        return load_folder_sequences(val.folders, "validation") if val.folders else []
    from mipstereo.data import synthetic

    presets = [p for p in sorted(config.data.presets) if config.data.presets[p] > 0]
    return [synthetic.render(preset, val.frames, size=tuple(config.data.crop_size), seed=VALIDATION_SEED_START + k,
                             clean=config.data.clean)
            for preset in presets for k in range(val.sequences)]

