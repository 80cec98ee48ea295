"""The texture library of the synthetic scenes and its mip-mapped atlas.

Every texture is a square, seamlessly tiling RGB image of ``TEXTURE_SIZE`` texels. Photographs come
from the images scikit-image ships (offline); the others are procedural: fractal noise, regular
tiles and window grids (repetitive on purpose: they make stereo matching ambiguous) and plain paint
(texture-less on purpose). All are built from fixed seeds, so the library is the same in every
process and is built once (``texture_library``); scenes vary by which texture a surface gets, its
scale, offset and tint.

The atlas stores each texture's mip pyramid (box filter over a light Gaussian, centred, with
wrap-around borders) with a wrap-around pad around every level, so that one ``cv2.remap`` bilinear
lookup serves every surface of a view and tiling needs no special case.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
import skimage.data

__all__ = ["TEXTURE_SIZE", "texture_library", "TextureAtlas", "texture_atlas", "NATURAL"]

TEXTURE_SIZE = 512  # texels per side; skimage's brick/grass/gravel photographs are 512 x 512
ATLAS_PAD = 2  # wrapped texels around every level: bilinear lookups never leave their tile

# (name, loader): real photographs that scikit-image ships with the package (no download).
_PHOTOS = {
    "brick": skimage.data.brick,
    "grass": skimage.data.grass,
    "gravel": skimage.data.gravel,
    "moon": skimage.data.moon,
    "astronaut": skimage.data.astronaut,
    "coffee": skimage.data.coffee,
    "chelsea": skimage.data.chelsea,
    "rocket": skimage.data.rocket,
    "camera": skimage.data.camera,
    "hubble": skimage.data.hubble_deep_field,
    "cells": skimage.data.immunohistochemistry,
    "coins": skimage.data.coins,
    "retina": skimage.data.retina,
    "clock": skimage.data.clock,
}
# Natural photographs for the ``flying`` scenes. Never an image of a stereo pair used for
# evaluation (skimage.data.stereo_motorcycle, Middlebury's Aloe): those would leak into training.
NATURAL = ("brick", "grass", "gravel", "moon", "astronaut", "coffee", "chelsea", "rocket", "camera", "hubble",
           "cells", "coins", "retina", "clock")
# Photographs shown once on a bounded rectangle (posters); the others tile over large surfaces.
POSTERS = ("astronaut", "coffee", "chelsea", "rocket")
# Surfaces with (almost) no texture: the case where stereo needs a prior.
TEXTURELESS = ("plain",)
REPETITIVE = ("tiles", "windows", "stripes")


def _square_rgb(image: np.ndarray, size: int) -> np.ndarray:
    """Centre square crop, resized to ``size``: uint8 [size, size, 3]."""
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    image = image[..., :3]
    h, w = image.shape[:2]
    side = min(h, w)
    y0, x0 = (h - side) // 2, (w - side) // 2
    crop = np.ascontiguousarray(image[y0:y0 + side, x0:x0 + side])
    return cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA)


def _make_tileable(image: np.ndarray) -> np.ndarray:
    """Cross-fade an image with its half-period roll so that it wraps without a seam.

    At the borders the rolled copy shows (continuous across the wrap), at the centre the original.
    """
    size = image.shape[0]
    ramp = 1.0 - np.abs(np.linspace(-1.0, 1.0, size, dtype=np.float32))
    weight = np.clip(np.minimum(ramp[:, None], ramp[None, :]) * 3.0, 0.0, 1.0)[..., None]
    rolled = np.roll(image, (size // 2, size // 2), axis=(0, 1)).astype(np.float32)
    mixed = weight * image.astype(np.float32) + (1.0 - weight) * rolled
    return np.clip(mixed + 0.5, 0, 255).astype(np.uint8)


def _fractal_noise(size: int, beta: float, seed: int) -> np.ndarray:
    """Periodic noise with a 1/f^beta amplitude spectrum, scaled to [0, 1]: float32 [size, size]."""
    rng = np.random.default_rng(seed)
    f = np.fft.fftfreq(size)
    radius = np.sqrt(f[:, None] ** 2 + f[None, :] ** 2)
    radius[0, 0] = 1.0
    spectrum = (rng.standard_normal((size, size)) + 1j * rng.standard_normal((size, size))) / radius**beta
    spectrum[0, 0] = 0.0
    noise = np.real(np.fft.ifft2(spectrum))
    noise = (noise - noise.min()) / (noise.max() - noise.min())
    return noise.astype(np.float32)


def _colourise(value: np.ndarray, dark: tuple[float, float, float], light: tuple[float, float, float]
               ) -> np.ndarray:
    """Blend two RGB colours (0..255) by ``value`` in [0, 1]: uint8 [H, W, 3]."""
    dark_a, light_a = np.asarray(dark, np.float32), np.asarray(light, np.float32)
    rgb = dark_a + value[..., None] * (light_a - dark_a)
    return np.clip(rgb + 0.5, 0, 255).astype(np.uint8)


def _smooth_step(distance: np.ndarray, width: float) -> np.ndarray:
    """0 inside a line of half-width ``width`` texels, 1 outside, with a one-texel soft edge."""
    return np.clip(distance - width + 0.5, 0.0, 1.0)


def _tiles(size: int, n: int) -> np.ndarray:
    """Square floor tiles with grout lines and faint per-tile variation (repetitive)."""
    period = size / n
    coord = (np.arange(size, dtype=np.float32) + 0.5) % period
    dist = np.minimum(coord, period - coord)
    grout = np.minimum(_smooth_step(dist[:, None], 1.5), _smooth_step(dist[None, :], 1.5))
    noise = _fractal_noise(size, 1.2, seed=11)
    value = grout * (0.75 + 0.25 * noise)
    return _colourise(value, (70, 65, 60), (215, 205, 190))


def _windows(size: int, n: int) -> np.ndarray:
    """A facade: a regular grid of dark window panes in a light wall (repetitive)."""
    period = size / n
    coord = (np.arange(size, dtype=np.float32) + 0.5) % period
    dist_x = np.abs(coord - period / 2)
    inside = (1.0 - _smooth_step(dist_x[None, :], period * 0.28)) * (1.0 - _smooth_step(dist_x[:, None],
                                                                                           period * 0.32))
    noise = _fractal_noise(size, 1.5, seed=12)
    value = (1.0 - 0.8 * inside) * (0.8 + 0.2 * noise)
    return _colourise(value, (30, 35, 45), (205, 190, 165))


def _stripes(size: int, n: int) -> np.ndarray:
    """Vertical stripes like blinds or shelving (strongly repetitive along one axis)."""
    phase = (np.arange(size, dtype=np.float32) + 0.5) * (2 * np.pi * n / size)
    value = 0.5 + 0.5 * np.tanh(3.0 * np.sin(phase))[None, :].repeat(size, axis=0)
    return _colourise(value, (60, 60, 70), (200, 200, 210))


def _dashes(size: int) -> np.ndarray:
    """A road marking: a white dash over the first third of the rows, asphalt grey below."""
    rows = (np.arange(size, dtype=np.float32) + 0.5) / size
    dash = np.clip(np.minimum(rows * size - 0.5, (1 / 3 - rows) * size + 0.5), 0.0, 1.0)
    value = np.broadcast_to(dash[:, None], (size, size)) * 0.85 + 0.1 * _fractal_noise(size, 1.5, seed=14)
    return _colourise(value, (55, 55, 58), (245, 245, 235))


def _plain(size: int) -> np.ndarray:
    """Plain paint: about one grey level of low-frequency variation (texture-less)."""
    value = _fractal_noise(size, 2.0, seed=13)
    return _colourise(value, (186, 186, 186), (189, 189, 189))


@lru_cache(maxsize=2)
def texture_library(size: int = TEXTURE_SIZE) -> dict[str, np.ndarray]:
    """All textures by name: uint8 [size, size, 3], tiling seamlessly (posters excepted).

    Photographs are scikit-image's sample images; procedural ones use fixed seeds.
    """
    textures: dict[str, np.ndarray] = {}
    for name, load in _PHOTOS.items():
        image = _square_rgb(load(), size)
        textures[name] = image if name in POSTERS else _make_tileable(image)
    textures["noise"] = _colourise(_fractal_noise(size, 1.0, seed=10), (40, 40, 40), (220, 220, 220))
    textures["tiles"] = _tiles(size, 8)
    textures["windows"] = _windows(size, 4)
    textures["stripes"] = _stripes(size, 16)
    textures["plain"] = _plain(size)
    textures["dashes"] = _dashes(size)
    for image in textures.values():
        image.setflags(write=False)
    return textures


def _downsample_wrapped(level: np.ndarray) -> np.ndarray:
    """Next mip level: light Gaussian then 2x2 box average, with wrap-around borders.

    The box average is centred on the parent's texel pairs, so texel j of level l+1 covers texels
    2j, 2j+1 of level l and every level addresses the same continuous coordinates.
    """
    pad = 4
    padded = np.pad(level, ((pad, pad), (pad, pad), (0, 0)), mode="wrap")
    blurred = cv2.GaussianBlur(padded, (0, 0), 0.6)[pad:-pad, pad:-pad]
    size = level.shape[0] // 2
    return cv2.resize(blurred, (size, size), interpolation=cv2.INTER_AREA)


@dataclass(frozen=True)
class TextureAtlas:
    """Mip pyramids of all textures packed in one image for ``cv2.remap``.

    Attributes:
        image: uint8 [Ha, Wa, 3] atlas.
        names: texture names; a surface refers to a texture by its index in ``names``.
        origin: [n_textures, n_levels, 2] float32 atlas (x, y) of texel (0, 0) of each level
            (the pad excluded). Levels of a texture share a row, textures share each level's
            column, so x depends on the level alone and y on the texture alone.
        size: texels per side of level 0.
        n_levels: levels per texture (level l has size / 2**l texels per side).
    """

    image: np.ndarray
    names: tuple[str, ...]
    origin: np.ndarray
    size: int
    n_levels: int

    @property
    def level_x(self) -> np.ndarray:
        """Atlas x of texel (0, 0) of each level [n_levels] float32 (the same for every texture)."""
        return np.ascontiguousarray(self.origin[0, :, 0])

    @property
    def texture_y(self) -> np.ndarray:
        """Atlas y of texel (0, 0) of each texture [n_textures] float32 (the same at every level)."""
        return np.ascontiguousarray(self.origin[:, 0, 1])

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise ValueError(f"unknown texture {name!r}; known: {', '.join(self.names)}") from None


@lru_cache(maxsize=2)
def texture_atlas(size: int = TEXTURE_SIZE, n_levels: int = 8) -> TextureAtlas:
    """The atlas of :func:`texture_library`, built once per process (about 20 MB at size 512)."""
    library = texture_library(size)
    names = tuple(library)
    pad = ATLAS_PAD
    band = size + 2 * pad
    width = sum((size >> level) + 2 * pad for level in range(n_levels))
    atlas = np.zeros((band * len(names), width, 3), np.uint8)
    origin = np.zeros((len(names), n_levels, 2), np.float32)
    for k, name in enumerate(names):
        level_image = library[name]
        x0 = 0
        for level in range(n_levels):
            side = size >> level
            tile = np.pad(level_image, ((pad, pad), (pad, pad), (0, 0)), mode="wrap")
            atlas[k * band:k * band + side + 2 * pad, x0:x0 + side + 2 * pad] = tile
            origin[k, level] = (x0 + pad, k * band + pad)
            x0 += side + 2 * pad
            if level + 1 < n_levels:
                level_image = _downsample_wrapped(level_image)
    atlas.setflags(write=False)
    origin.setflags(write=False)
    return TextureAtlas(atlas, names, origin, size, n_levels)
