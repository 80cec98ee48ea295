"""What is fused and how: the fusion modes, noise models and compensations, and :class:`FusionConfig`.

Each option is an enum (:class:`mipstereo.options.Option`) whose members are also their command-line
spelling (``Mode("filter")``, ``Noise.PIXEL == "pixel"``) and answer the questions callers ask
(``mode.causal``, ``noise.adaptive``, ``compensation.warps``), so no other module compares option
names. ``Mode`` is :class:`mipstereo.gp.methods.Method`: the posterior's methods are defined once,
in ``gp``, which imports nothing from fusion.
:data:`DEFAULT_FUSION` is ``FusionConfig()``: the library, the command line, the stress suite and
training share one default.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from mipstereo.gp.methods import METHODS, Method
from mipstereo.options import Option

__all__ = ["Mode", "Noise", "Compensation", "WarmStart", "MODES", "NOISE_MODELS", "COMPENSATIONS", "FusionConfig",
           "DEFAULT_FUSION", "PAPER_FUSION"]


# The posterior's modes are defined once, in gp (which imports nothing from fusion).
Mode = Method


class Noise(Option):
    """The trust in each frame's observation (docs/fusion.md, "Noise models")."""

    FIXED = "fixed"  # σ² as trained (the paper)
    ROBUST = "robust"  # a frame's σ² inflated from its standardized innovation, causally
    PIXEL = "pixel"  # per-pixel trust: "robust" on the median pixel, a jump where the frame disagrees locally
    LEARNED = "learned"  # a head predicts log σ²_t from the frame's code
    # a small conv head predicts per-pixel log σ²_t(p) and jumps λ_t(p) from the code, innovation and prior variance
    LEARNED_PIXEL = "learned-pixel"

    @property
    def adaptive(self) -> bool:
        """The causal filter sets the noise from the innovations (needs a Markovian prior, frames in order)."""
        return self in (Noise.ROBUST, Noise.PIXEL, Noise.LEARNED_PIXEL)

    @property
    def needs_heads(self) -> bool:
        """The model must carry trained noise heads (of this noise model's kind)."""
        return self in (Noise.LEARNED, Noise.LEARNED_PIXEL)

    @property
    def per_pixel(self) -> bool:
        """Per-pixel jumps of the value state: each fused frame gets a trust map 1/λ_t(p) in (0, 1] per
        level (``FusionResult.level_trust``, ``StreamedFrame.trust``)."""
        return self in (Noise.PIXEL, Noise.LEARNED_PIXEL)

    @property
    def dense(self) -> bool:
        """The dense reference solve can take it (per-pixel jumps are a state-space model only)."""
        return not self.per_pixel

    @property
    def per_frame(self) -> bool:
        """One noise variance σ²_t per frame for the whole level (no per-pixel term): every pixel of an
        uncompensated level then shares the Kalman gains, and the offline modes take the shared-gain
        smoother (:func:`mipstereo.gp.posterior` with per-frame noise)."""
        return self in (Noise.FIXED, Noise.ROBUST, Noise.LEARNED)


class Compensation(Option):
    """Whether a level's state follows the camera's motion between frames."""

    NONE = "none"  # a pixel's GP runs along a fixed image location
    ROTATION = "rotation"  # along the pixel's track under the camera rotation (gyro, else poses)
    MOTION = "motion"  # along the track of the pixel's 3-D point under the camera's full motion (poses)

    @property
    def needs_depth(self) -> bool:
        """The warps move pixels by their depth (the network's disparity of each frame)."""
        return self is Compensation.MOTION

    @property
    def warps(self) -> bool:
        """The state is resampled between frames."""
        return self is not Compensation.NONE


class WarmStart(Option):
    """How the causal path starts an iterative decoder's iterations (mipstereo.fusion.warm_start)."""

    OFF = "off"  # cold, as the network was trained: disparity 0, the (fused) initial GRU state
    DISPARITY = "disparity"  # from the previous frame's disparity, moved by the camera; the GRU state as OFF
    STATE = "state"  # from the previous frame's disparity and final GRU state, both moved by the camera

    @property
    def carries_state(self) -> bool:
        """The decoder's recurrent state is carried from the previous frame."""
        return self is WarmStart.STATE


MODES = METHODS  # the spellings of Mode, defined with it
NOISE_MODELS = tuple(m.value for m in Noise)
COMPENSATIONS = tuple(m.value for m in Compensation)


@dataclass(frozen=True)
class FusionConfig:
    """What is fused and how; ``FusionConfig()`` is the default everywhere (:data:`DEFAULT_FUSION`).

    Attributes:
        levels: "all" (every level the network declares: it halves the temporal error and repairs
            faulty frames more than the latent alone), "latent" (the paper: the bottleneck only),
            or level names.
        compensate: a :class:`Compensation` or its spelling: "none" by default, "rotation" (the
            gyro's turns) or "motion" (the poses' full motion, through each frame's depth).
        noise: a :class:`Noise` or its spelling; "robust" by default (it repairs glare and dropout
            frames; benchmarks/RESULTS.md says what "pixel" trades against it).
    """

    levels: str | tuple[str, ...] = "all"
    compensate: Compensation = Compensation.NONE
    noise: Noise = Noise.ROBUST

    def __post_init__(self) -> None:
        if isinstance(self.levels, list):
            object.__setattr__(self, "levels", tuple(self.levels))
        if isinstance(self.levels, str) and "," in self.levels:
            object.__setattr__(self, "levels", tuple(s.strip() for s in self.levels.split(",") if s.strip()))
        if not (self.levels in ("latent", "all") or (isinstance(self.levels, tuple) and self.levels)):
            raise ValueError(f"levels must be 'latent', 'all' or a list of level names, got {self.levels!r}")
        object.__setattr__(self, "compensate", Compensation.parse(self.compensate, "compensate"))
        object.__setattr__(self, "noise", Noise.parse(self.noise, "noise model"))

    @classmethod
    def with_defaults(cls, levels: str | tuple[str, ...] | None = None, compensate: Compensation | str | None = None,
                      noise: Noise | str | None = None, *, markovian: bool = True) -> FusionConfig:
        """The options given; each left out (None) :data:`DEFAULT_FUSION`'s — except that a prior without a
        state-space form (``markovian=False``: pose-full) takes the paper's compensation and noise, the
        only ones its dense solve has."""
        fallback = DEFAULT_FUSION if markovian else PAPER_FUSION
        return cls(DEFAULT_FUSION.levels if levels is None else levels,
                   fallback.compensate if compensate is None else compensate,
                   fallback.noise if noise is None else noise)

    def level_names(self, available: Sequence[str]) -> tuple[str, ...]:
        """The fused levels among a network's ``available`` ones (latent first)."""
        if self.levels == "latent":
            return (available[0],)
        if self.levels == "all":
            return tuple(available)
        chosen = tuple(available[0] if name == "latent" else name for name in self.levels)
        unknown = [name for name in chosen if name not in available]
        if unknown:
            raise ValueError(f"unknown level(s) {', '.join(unknown)}; this network declares "
                             f"{', '.join(available)} (or use 'latent' / 'all')")
        if available[0] not in chosen:  # the estimators read the latent's posterior first
            raise ValueError(f"levels {', '.join(chosen)} leave out the latent {available[0]!r}: a fused level set "
                             f"must include it (e.g. {', '.join((available[0], *chosen))})")
        return tuple(dict.fromkeys((available[0], *chosen)))

    @property
    def adaptive_noise(self) -> bool:
        """True when the causal filter sets the noise from the innovations (needs a Markovian prior)."""
        return self.noise.adaptive

    @property
    def is_paper(self) -> bool:
        """The paper's fusion (:data:`PAPER_FUSION`)."""
        return self.levels == "latent" and not self.compensate.warps and self.noise is Noise.FIXED

    def as_dict(self) -> dict[str, str]:
        """The plain spellings: ``{"levels": ..., "compensate": ..., "noise": ...}``."""
        levels = self.levels if isinstance(self.levels, str) else ",".join(self.levels)
        return {"levels": levels, "compensate": self.compensate.value, "noise": self.noise.value}


# What every command, the stress suite and training fuse unless told otherwise.
DEFAULT_FUSION = FusionConfig()
# The paper's: the latent only, no compensation, fixed noise.
PAPER_FUSION = FusionConfig(levels="latent", compensate=Compensation.NONE, noise=Noise.FIXED)
