"""Typed training configuration, read from TOML: one dataclass per table, every default explained.

A config file holds top-level keys (``seed``, ``out``, ...) and the tables ``[model]``, ``[data]``,
``[stage1]``, ``[stage2]``, ``[validation]``; anything not given keeps the default below. An unknown
key or a value of the wrong type is an error that names the file and the key, e.g.
``configs/x.toml: unknown key 'stage1.stepz' (known in [stage1]: batch_size, ...)``.

Overrides from the command line (``--set stage1.steps=200``) are parsed as TOML values, so
``--set stage2.priors='["gyro"]'`` and ``--set data.presets.driving=0`` work as they read; a value
that is not valid TOML is taken as a string (``--set out=runs/a``).

Seed ranges, so that training never sees a test sequence (see :mod:`mipstereo.training.data`):
held-out test sequences (``evaluate``, ``demo``) use synthetic seeds 0--999, validation during
training uses :data:`VALIDATION_SEED_START` + 0..999, training scenes use seeds >=
:data:`TRAIN_SEED_START`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mipstereo.fusion.config import DEFAULT_FUSION
from mipstereo.models.registry import ArchitectureOptions, model_entry, trainable_architectures

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = [
    "TEST_SEEDS",
    "TRAIN_SEED_START",
    "VALIDATION_SEED_START",
    "DataConfig",
    "ModelConfig",
    "Stage1Config",
    "Stage2Config",
    "TrainConfig",
    "ValidationConfig",
    "apply_overrides",
    "config_from_dict",
    "config_to_dict",
    "dump_toml",
    "load_config",
]

TEST_SEEDS = range(0, 1000)  # what evaluate/demo render as held-out test sequences
VALIDATION_SEED_START = 100_000  # validation sequences: 100_000 + k, k < 1000
TRAIN_SEED_START = 1_000_000  # every training scene seed is >= this

STAGE2_PRIORS = ("none", "time", "gyro", "pose", "time*gyro")  # pose-full is dense-only: not trained


@dataclass
class ModelConfig:
    """The network to train: ``[model] name`` and that architecture's own options.

    The table's other keys are the options of the registered network (its
    :class:`~mipstereo.models.registry.ArchitectureOptions` dataclass, each default explained there, e.g.
    :class:`mipstereo.models.stereonet.StereoNetOptions`); they read as attributes
    (``config.model.width``). Which architectures train, and with which options, is what the networks
    registered (:func:`mipstereo.models.registry.register_model`): nothing here names one.
    """

    name: str = "dispnetc"  # the paper's cheaper architecture; any registered one with options trains
    init: str = ""  # a mipstereo checkpoint or bundled model to fine-tune (weights and priors); "" = from scratch
    options: ArchitectureOptions | None = None  # None = the defaults of ``name``'s options

    def __post_init__(self) -> None:
        if self.options is None and self.name in trainable_architectures():
            self.options = model_entry(self.name).options()

    def __getattr__(self, key: str) -> Any:
        # the architecture's options read as attributes of the [model] table (only for names not found here)
        if key.startswith("__") or key == "options":
            raise AttributeError(key)
        options = self.__dict__.get("options")
        if options is not None and hasattr(options, key):
            return getattr(options, key)
        raise AttributeError(f"[model] of {self.__dict__.get('name')!r} has no option {key!r}")

    @property
    def resolved_width(self) -> float:
        """The resolved ``width`` option (0 = the architecture's training default); for reports."""
        return float(getattr(self.options.resolved(), "width", 1.0))

    def build_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of ``models.build`` for this architecture (from its registered options)."""
        return self.options.build_kwargs()

    def to_dict(self) -> dict[str, Any]:
        """The flat ``[model]`` table: name, the options' fields, init."""
        options = dataclasses.asdict(self.options) if self.options is not None else {}
        return {"name": self.name, **options, "init": self.init}


@dataclass
class DataConfig:
    """Where training samples come from and how they are augmented (see :mod:`mipstereo.training.data`)."""

    source: str = "synthetic"  # "synthetic": scenes rendered on the fly; "folders": sequence folders with GT
    # the demo's two motion regimes, equally often
    presets: dict[str, float] = field(default_factory=lambda: {"handheld": 0.5, "driving": 0.5})
    folders: list[str] = field(default_factory=list)  # source "folders": sequence folders (or folders of them)
    render_size: list[int] = field(default_factory=lambda: [128, 256])  # H, W rendered: the test size
    crop_size: list[int] = field(default_factory=lambda: [128, 256])  # H, W fed to the net; multiple of 64
    # more sizes, step by step in turn (each smaller one a downscaled view of the render): a network
    # that must work at any size a user brings sees several scales; [] = crop_size only
    extra_crop_sizes: list[list[int]] = field(default_factory=list)
    scene_frames: int = 16  # frames per rendered scene: fits 3 frames with gaps up to 7
    samples_per_scene: int = 16  # draws per rendered scene: about one rendered frame per sample
    prefetch: bool = True  # render the next scenes in a background thread while the network trains
    clean: bool = False  # False: the presets' blur, noise and glare, as test sequences have them
    brightness: float = 0.2  # gain range 1 +- 0.2: exposure differences of real cameras
    contrast: float = 0.2  # contrast range 1 +- 0.2 around mid-grey
    saturation: float = 0.2  # saturation range 1 +- 0.2 (mix with the grey image)
    gamma: float = 0.15  # gamma range 1 +- 0.15: different response curves
    asymmetric: float = 0.2  # probability that the right view gets its own jitter (as RAFT-Stereo)
    blur: float = 0.0  # probability per view of a Gaussian blur (sigma 0.4-1.6 px): lens and focus
    noise: float = 0.0  # probability per view of Gaussian sensor noise (std uniform in [1, noise_max])
    noise_max: float = 6.0  # grey levels (of 255): the largest noise std; a dim scene's sensor reaches ~12
    jpeg: float = 0.0  # probability per view of a JPEG round trip (quality 25-90): compressed streams
    # probability that a sample is a zoomed-in view (factor log-uniform in [1, zoom_max], disparities
    # scaled alike): larger disparities and smoother texture per pixel, as a higher-resolution camera sees
    zoom: float = 0.0
    zoom_max: float = 2.0
    # probability that a sample's right view is shifted vertically (uniform in +-vertical_max_px, the
    # same in all its frames): the rectification error of a real rig, to which a network trained on
    # perfect pairs is sensitive (benchmarks/RESULTS.md, "Real pairs")
    vertical: float = 0.0
    vertical_max_px: float = 1.0


@dataclass
class Stage1Config:
    """Per-frame training of the network (DispNetC multi-scale L1, PSMNet smooth L1)."""

    steps: int = 1000  # optimiser steps; set by the recipe to what the machine allows
    batch_size: int = 4  # global batch (split over processes): 4 pairs fit a CPU step in seconds
    lr: float = 4e-4  # Adam; higher than DispNet's 1e-4 because we train from scratch for few steps
    final_lr_ratio: float = 0.1  # cosine decay to 10 % of lr by the last step of the stage
    warmup_steps: int = 50  # linear warm-up: Adam's first steps are large on a fresh network
    weight_decay: float = 0.0  # DispNet and PSMNet train without it
    grad_clip: float = 10.0  # max gradient norm; guards against the rare large early gradients
    # "auto" = the loss the network registered (dispnetc l1, psmnet smooth_l1: their papers); or "l1", "smooth_l1"
    loss: str = "auto"


@dataclass
class Stage2Config:
    """Joint training of network and GP hyperparameters on mini-sequences (paper Sec. ``experiments``)."""

    steps: int = 500  # optimiser steps; one prior kind per step, round robin
    batch_size: int = 2  # global batch of mini-sequences: 2 x 3 = 6 pairs per step
    # every kind the demo compares; "none" keeps the per-frame path (the ablation's baseline) trained
    priors: list[str] = field(default_factory=lambda: ["none", "time", "gyro", "time*gyro", "pose"])
    frames: int = 3  # pairs per mini-sequence, as the paper
    max_gap: int = 4  # frame intervals drawn from 1..max_gap so longer length-scales can be learned
    lr: float = 1e-4  # fine-tuning: a quarter of stage 1's
    final_lr_ratio: float = 0.1  # cosine decay to 10 % by the end
    warmup_steps: int = 20  # short: the network is already trained
    weight_decay: float = 0.0  # as stage 1
    grad_clip: float = 10.0  # as stage 1 (the GP parameters are clipped with the network)
    gp_lr: float = 0.02  # Adam on the raw (softplus) hyperparameters: ~2 % change per step of a prior
    # "auto": model.init's trained prior of a kind if it has one, else "latents" (γ², σ² from the latents'
    # mean square, ℓ from the input spacing: our latent scale is not the published one); or "published"
    init: str = "auto"
    lengthscale_spacings: float = 3.0  # "latents" init: ℓ = this x the median kernel-input gap between frames
    # the fusion configuration trained (mipstereo.fusion.FusionConfig): by default the one every command
    # fuses with (DEFAULT_FUSION), so a model is trained as it is used; levels ["latent"] is the paper's
    levels: list[str] = field(default_factory=lambda: [DEFAULT_FUSION.as_dict()["levels"]])  # or level names
    compensate: str = DEFAULT_FUSION.compensate.value  # "rotation": warp each level's state by the gyro rotation
    noise: str = DEFAULT_FUSION.noise.value  # "fixed", "robust", "pixel", "learned" or "learned-pixel" (heads)
    fault_prob: float = 0.0  # probability per frame of an injected glare/dropout: teaches distrust of bad frames
    # probability that a stage-2 synthetic scene has near objects crossing the view (real geometry, exact
    # GT): teaches a per-pixel trust (noise "learned-pixel") to follow a local change; 0 keeps the stream
    occluder_prob: float = 0.0
    # False: the network is frozen (and in eval mode) in stage 2; only the priors and noise heads learn,
    # so the per-frame accuracy of stage 1 is kept
    train_network: bool = True
    # False: the GP hyperparameters are frozen too (as model.init or stage2.init set them); only the noise
    # heads learn, so a trained trust head is compared with the hand rules on the very same GP prior
    train_priors: bool = True

    def fusion(self):
        """The :class:`mipstereo.fusion.FusionConfig` trained."""
        from mipstereo.fusion import FusionConfig

        levels = self.levels[0] if len(self.levels) == 1 and self.levels[0] in ("latent", "all") else tuple(self.levels)
        return FusionConfig(levels, self.compensate, self.noise)


@dataclass
class ValidationConfig:
    """Held-out sequences scored with mipstereo.metrics (D1-all, EPE) during training."""

    every: int = 250  # steps between validations (also after the last step); 0 = only at the end
    sequences: int = 1  # per preset (seeds VALIDATION_SEED_START + k)
    frames: int = 12  # frames per validation sequence: enough for the smoother to matter
    folders: list[str] = field(default_factory=list)  # used instead when data.source = "folders"


@dataclass
class TrainConfig:
    """A whole training run: ``mipstereo.training.train(config)``."""

    seed: int = 0  # network initialisation and the sample stream are functions of it
    out: str = "runs/train"  # run folder: config.toml, log.csv, checkpoints/, model.pt
    device: str = "auto"  # "auto" = cuda if available (cuda:LOCAL_RANK under torchrun), else cpu
    threads: int = 0  # torch threads per process; 0 = CPU cores / processes on this node
    checkpoint_every: int = 100  # steps between checkpoints: a few minutes of CPU work at most
    keep_checkpoints: int = 2  # the last and the previous, so one corrupt file never loses the run
    progress: bool = True  # tqdm bar on rank 0 (loss, it/s, ETA)
    tensorboard: bool = False  # also write TensorBoard events (only if tensorboard is installed)
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    stage1: Stage1Config = field(default_factory=Stage1Config)
    stage2: Stage2Config = field(default_factory=Stage2Config)
    validation: ValidationConfig = field(default_factory=ValidationConfig)

    @property
    def total_steps(self) -> int:
        return self.stage1.steps + self.stage2.steps


_TABLES = {"model": ModelConfig, "data": DataConfig, "stage1": Stage1Config, "stage2": Stage2Config,
           "validation": ValidationConfig}


def load_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> TrainConfig:
    """Read a TOML config (and ``key=value`` overrides) into a checked :class:`TrainConfig`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file not found: {path}")
    try:
        with path.open("rb") as stream:
            data = tomllib.load(stream)
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"{path}: not valid TOML: {error}") from error
    data = apply_overrides(data, overrides)
    return config_from_dict(data, source=str(path))


def apply_overrides(data: dict[str, Any], overrides: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """A copy of ``data`` with each ``dotted.key=value`` set (value parsed as TOML, else a string).

    A key inside a table-valued field merges into what the file (or else the default) has there:
    ``--set data.presets.orbit=0.5`` adds orbit to the presets.
    """
    out = _deep_copy(data)
    defaults = config_to_dict(TrainConfig())
    _drop_other_architectures_options(out, overrides)
    for item in overrides:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--set expects key=value (e.g. stage1.steps=100), got {item!r}")
        try:
            value = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()
        node, default = out, defaults
        parts = key.split(".")
        for part in parts[:-1]:
            default = default.get(part, {}) if isinstance(default, dict) else {}
            child = node.setdefault(part, _deep_copy(default) if isinstance(default, dict) else {})
            if not isinstance(child, dict):
                raise ValueError(f"--set {item!r}: {part!r} is a value, not a table")
            node = child
        node[parts[-1]] = value
    return out


def _drop_other_architectures_options(data: dict[str, Any], overrides: list[str] | tuple[str, ...]) -> None:
    """An override of ``model.name`` switches the architecture: the file's ``[model]`` keys that are not
    options of the new one are dropped (in place), so that ``--set model.name='stereonet'`` works on a
    dispnetc config; keys the new architecture shares (``width``) and ``init`` are kept."""
    names = [item.partition("=")[2].strip() for item in overrides if item.partition("=")[0].strip() == "model.name"]
    if not names or not isinstance(data.get("model"), dict):
        return
    try:
        name = tomllib.loads(f"v = {names[-1]}")["v"]
    except tomllib.TOMLDecodeError:
        name = names[-1]
    if name == data["model"].get("name", ModelConfig.name) or name not in trainable_architectures():
        return
    own = {f.name for f in dataclasses.fields(model_entry(name).options)} | {"name", "init"}
    data["model"] = {key: value for key, value in data["model"].items() if key in own}


def config_from_dict(data: dict[str, Any], source: str = "<dict>") -> TrainConfig:
    """Build and check a :class:`TrainConfig` from plain data (as read from TOML)."""
    top = {}
    tables = {}
    for key, value in data.items():
        if key in _TABLES:
            if not isinstance(value, dict):
                raise ValueError(f"{source}: {key!r} must be a table [{key}], got {value!r}")
            tables[key] = _build_model(value, source) if key == "model" else _build(_TABLES[key], value, source, key)
        else:
            top[key] = value
    config = _build(TrainConfig, top, source, "", skip=set(_TABLES))
    for key, value in tables.items():
        setattr(config, key, value)
    check_config(config, source)
    return config


def config_to_dict(config: TrainConfig) -> dict[str, Any]:
    """Plain data (the TOML structure) of a config; ``config_from_dict`` reads it back."""
    out = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    return {key: value.to_dict() if key == "model" else dataclasses.asdict(value) if dataclasses.is_dataclass(value)
            else _deep_copy(value) for key, value in out.items()}


def _build_model(values: dict[str, Any], source: str) -> ModelConfig:
    """The ``[model]`` table -> :class:`ModelConfig`: ``name``, ``init``, and the rest read into the registered
    options of ``name``.

    A key of *another* registered architecture at that architecture's default is ignored: configs and run
    states written while ``[model]`` was one flat table list every architecture's options at their
    defaults. Any other key is an error naming the file and the key.
    """
    name = values.get("name", ModelConfig.name)
    if not isinstance(name, str):
        raise ValueError(f"{source}: model.name must be a string, got {name!r}")
    trainable = trainable_architectures()
    if name not in trainable:
        raise ValueError(f"{source}: model.name must be one of {', '.join(trainable)} (the architectures training "
                         f"supports), got {name!r}")
    init = _coerce(values.get("init", ""), str, f"{source}: model.init")
    options_type = model_entry(name).options
    hints = typing.get_type_hints(options_type)
    own = {f.name for f in dataclasses.fields(options_type)}
    kwargs = {}
    for key, value in values.items():
        if key in ("name", "init"):
            continue
        if key in own:
            kwargs[key] = _coerce(value, hints[key], f"{source}: model.{key}")
            continue
        owners = [other for other in trainable if other != name and _is_default_option(other, key, value) is not None]
        if owners and all(_is_default_option(other, key, value) for other in owners):
            continue  # a flat table's entry for another architecture, at its default
        if owners:
            raise ValueError(f"{source}: model.{key} is a {', '.join(owners)} option; model.name is {name!r}")
        raise ValueError(f"{source}: unknown key 'model.{key}' (known in [model] for {name}: "
                         f"{', '.join(['name', *sorted(own), 'init'])})")
    options = options_type(**kwargs)
    try:
        options.check()
    except ValueError as error:
        raise ValueError(f"{source}: model.{error}") from None
    return ModelConfig(name=name, init=init, options=options)


def _is_default_option(architecture: str, key: str, value: Any) -> bool | None:
    """None if ``key`` is not an option of ``architecture``; else whether ``value`` is its default."""
    fields = {f.name: f for f in dataclasses.fields(model_entry(architecture).options)}
    if key not in fields:
        return None
    f = fields[key]
    default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
    return value == default


def _deep_copy(data: Any) -> Any:
    if isinstance(data, dict):
        return {k: _deep_copy(v) for k, v in data.items()}
    if isinstance(data, list):
        return [_deep_copy(v) for v in data]
    return data


def _build(cls: type, values: dict[str, Any], source: str, table: str, skip: set[str] = frozenset()) -> Any:
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.name not in skip]
    kwargs = {}
    for key, value in values.items():
        where = f"{table}.{key}" if table else key
        if key not in names:
            known = ", ".join(names)
            place = f"[{table}]" if table else "the top level"
            raise ValueError(f"{source}: unknown key {where!r} (known in {place}: {known}"
                             f"{'' if table else '; tables: ' + ', '.join(_TABLES)})")
        kwargs[key] = _coerce(value, hints[key], f"{source}: {where}")
    return cls(**kwargs)


def _coerce(value: Any, hint: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    if hint is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{where} must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where} must be an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ValueError(f"{where} must be a finite number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ValueError(f"{where} must be a string, got {value!r}")
        return value
    if origin is list:
        (item,) = typing.get_args(hint)
        if not isinstance(value, list):
            raise ValueError(f"{where} must be a list, got {value!r}")
        return [_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        _, item = typing.get_args(hint)
        if not isinstance(value, dict):
            raise ValueError(f"{where} must be a table of name = value, got {value!r}")
        return {str(k): _coerce(v, item, f"{where}.{k}") for k, v in value.items()}
    raise TypeError(f"{where}: unsupported config type {hint!r}")  # a bug in this module, not in the file


def check_config(config: TrainConfig, source: str = "<config>") -> None:
    """Raise ValueError (naming ``source`` and the key) for values that cannot work together."""

    def fail(key: str, message: str) -> None:
        raise ValueError(f"{source}: {key} {message}")

    for key in ("checkpoint_every", "keep_checkpoints"):
        if getattr(config, key) < 1:
            fail(key, f"must be >= 1, got {getattr(config, key)}")
    if config.device != "auto" and not config.device.startswith(("cpu", "cuda")):
        fail("device", f"must be auto, cpu or cuda[:N], got {config.device!r}")
    if config.threads < 0:
        fail("threads", f"must be >= 0, got {config.threads}")
    if config.model.name not in trainable_architectures():
        fail("model.name", f"must be one of {', '.join(trainable_architectures())} (the architectures training "
             f"supports), got {config.model.name!r}")
    try:
        config.model.options.check()
    except ValueError as error:
        fail("model", f"option {error}")
    data = config.data
    if data.source not in ("synthetic", "folders"):
        fail("data.source", f"must be 'synthetic' or 'folders', got {data.source!r}")
    if data.source == "synthetic":
        if not data.presets or any(w < 0 for w in data.presets.values()) or sum(data.presets.values()) <= 0:
            fail("data.presets", f"needs preset = weight entries with weights >= 0 summing to > 0, got {data.presets}")
    elif not data.folders:
        fail("data.folders", "must list sequence folders when data.source = 'folders'")
    for key in ("render_size", "crop_size"):
        size = getattr(data, key)
        if len(size) != 2 or min(size) < 1:
            fail(f"data.{key}", f"must be [H, W] with positive entries, got {size}")
    if data.source == "synthetic" and any(c > r for c, r in zip(data.crop_size, data.render_size, strict=True)):
        fail("data.crop_size", f"{data.crop_size} is larger than data.render_size {data.render_size}")
    for size in data.extra_crop_sizes:
        if len(size) != 2 or min(size) < 1 or any(c > r for c, r in zip(size, data.crop_size, strict=True)):
            fail("data.extra_crop_sizes", f"entries must be [H, W] no larger than data.crop_size, got {size}")
    if not 1.0 <= data.zoom_max <= 4.0:
        fail("data.zoom_max", f"must be in [1, 4], got {data.zoom_max}")
    if not 1.0 <= data.noise_max <= 64.0:
        fail("data.noise_max", f"must be in [1, 64] grey levels, got {data.noise_max}")
    if not 0.0 <= data.vertical_max_px <= 8.0:
        fail("data.vertical_max_px", f"must be in [0, 8] px, got {data.vertical_max_px}")
    for key in ("scene_frames", "samples_per_scene"):
        if getattr(data, key) < 1:
            fail(f"data.{key}", f"must be >= 1, got {getattr(data, key)}")
    for key in ("brightness", "contrast", "saturation", "gamma"):
        if not 0.0 <= getattr(data, key) < 1.0:
            fail(f"data.{key}", f"must be in [0, 1), got {getattr(data, key)}")
    for key in ("asymmetric", "blur", "noise", "jpeg", "zoom", "vertical"):
        if not 0.0 <= getattr(data, key) <= 1.0:
            fail(f"data.{key}", f"must be a probability in [0, 1], got {getattr(data, key)}")
    for name in ("stage1", "stage2"):
        stage = getattr(config, name)
        if stage.steps < 0:
            fail(f"{name}.steps", f"must be >= 0, got {stage.steps}")
        if stage.batch_size < 1:
            fail(f"{name}.batch_size", f"must be >= 1, got {stage.batch_size}")
        if stage.lr <= 0 or not 0 < stage.final_lr_ratio <= 1:
            fail(f"{name}.lr", f"must be > 0 with final_lr_ratio in (0, 1], got {stage.lr}, {stage.final_lr_ratio}")
        if stage.warmup_steps < 0 or stage.weight_decay < 0 or stage.grad_clip < 0:
            fail(name, "warmup_steps, weight_decay and grad_clip must be >= 0")
    if config.stage1.loss not in ("auto", "l1", "smooth_l1"):
        fail("stage1.loss", f"must be auto, l1 or smooth_l1, got {config.stage1.loss!r}")
    if config.total_steps < 1:
        fail("stage1.steps + stage2.steps", "must be >= 1")
    stage2 = config.stage2
    if stage2.steps > 0:
        if not stage2.priors:
            fail("stage2.priors", "must name at least one prior kind")
        for prior in stage2.priors:
            if prior not in STAGE2_PRIORS:
                fail("stage2.priors", f"has {prior!r}; trainable kinds are {', '.join(STAGE2_PRIORS)} "
                                      "(pose-full is dense-only and not trained)")
        if len(set(stage2.priors)) != len(stage2.priors):
            fail("stage2.priors", f"lists a kind twice: {stage2.priors}")
    if stage2.frames < 2:
        fail("stage2.frames", f"must be >= 2 (a mini-sequence), got {stage2.frames}")
    if stage2.max_gap < 1:
        fail("stage2.max_gap", f"must be >= 1, got {stage2.max_gap}")
    if stage2.steps > 0 and data.source == "synthetic" and 1 + (stage2.frames - 1) * stage2.max_gap > data.scene_frames:
        fail("data.scene_frames", f"= {data.scene_frames} cannot hold {stage2.frames} frames with gaps up to "
                                  f"{stage2.max_gap}: needs >= {1 + (stage2.frames - 1) * stage2.max_gap}")
    if stage2.gp_lr <= 0 or stage2.lengthscale_spacings <= 0:
        fail("stage2.gp_lr", "and stage2.lengthscale_spacings must be > 0")
    try:
        trained = stage2.fusion()
    except ValueError as error:
        fail("stage2", f"fusion configuration: {error}")
    if trained.compensate.needs_depth:
        fail("stage2.compensate", f"{trained.compensate!r} is not trained yet; use 'none' or 'rotation'")
    if not 0.0 <= stage2.fault_prob <= 1.0:
        fail("stage2.fault_prob", f"must be a probability in [0, 1], got {stage2.fault_prob}")
    if not stage2.train_priors and not stage2.train_network and not trained.noise.needs_heads:
        fail("stage2.train_priors", "= false with stage2.train_network = false leaves nothing to learn unless "
                                    "stage2.noise has heads ('learned' or 'learned-pixel')")
    if not 0.0 <= stage2.occluder_prob <= 1.0:
        fail("stage2.occluder_prob", f"must be a probability in [0, 1], got {stage2.occluder_prob}")
    from mipstereo.fusion.priors import fusing

    if not stage2.train_network and len(fusing(stage2.priors)) < len(stage2.priors):
        fail("stage2.priors", "cannot hold 'none' with stage2.train_network = false: a frozen network "
                              "without a prior has nothing to learn")
    if stage2.init not in ("auto", "latents", "published"):
        fail("stage2.init", f"must be 'auto', 'latents' or 'published', got {stage2.init!r}")
    if config.validation.every < 0 or config.validation.sequences < 0 or config.validation.frames < 1:
        fail("validation", "every and sequences must be >= 0 and frames >= 1")


def dump_toml(config: TrainConfig) -> str:
    """The config as TOML text (every field, defaults included), readable by :func:`load_config`."""
    data = config_to_dict(config)
    lines = [f"{key} = {_toml_value(value)}" for key, value in data.items() if key not in _TABLES]
    for table in _TABLES:
        lines.append(f"\n[{table}]")
        for key, value in data[table].items():
            lines.append(f"{key} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)  # shortest round-trip form; finite by construction
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)  # JSON's escapes are valid in TOML basic strings
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + " }"
    raise TypeError(f"cannot write {type(value).__name__} as TOML")


def _toml_key(key: str) -> str:
    bare = key.replace("_", "").replace("-", "").isalnum()
    return key if bare else _toml_value(key)
