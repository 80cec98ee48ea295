"""Single rectified stereo pairs in the Middlebury layouts, loaded as a one-frame :class:`Sequence`.

Three layouts are recognised (see docs/datasets.md)::

    PAIR/im0.png  PAIR/im1.png        Middlebury 2014: left and right view (8-bit RGB or grey)
    PAIR/disp0.pfm                    optional: left-view disparity px, float PFM, inf = unknown
    PAIR/calib.txt                    optional: cam0=[f 0 cx; 0 f cy; 0 0 1], baseline (mm), doffs, ...

    PAIR/NAMEL.jpg  PAIR/NAMER.jpg    OpenCV's sample names (e.g. aloeL/aloeR/aloeGT; .png also read)
    PAIR/NAMEGT.png                   optional: left-view disparity px, 8-bit, 0 = unknown

    PAIR/left.png   PAIR/right.png    plain names (.jpg, .jpeg, .ppm also read); optional calib.txt

Without a ``calib.txt`` the calibration is that of the Middlebury 2005/2006 rig at full size
(f = 3740 px, baseline 160 mm, principal point at the image centre), scaled with the images; depths
are then only as metric as that guess.

``scale`` resizes the pair on load (images by area averaging, disparity by nearest neighbour with
its values multiplied by ``scale``, unknown pixels kept unknown), so that a 1282x1110 pair can be
run at 1/4 size. ``calib.txt``'s ``doffs`` (the x offset between the principal points, px) is kept
in ``extras["doffs_px"]`` (scaled); :meth:`Calibration.depth_from_disparity` ignores it, so depth
from a 2014 pair with doffs != 0 is Z = f b / d rather than Middlebury's Z = f b / (d + doffs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mipstereo.data.sequence import Calibration, Sequence

__all__ = ["MIDDLEBURY_2006_FOCAL_PX", "MIDDLEBURY_2006_BASELINE_M", "PAIR_NAMES", "PairFiles", "find_pair", "load",
           "read_calib_txt", "read_pfm"]

# The Middlebury 2005/2006 rig at full size (vision.middlebury.edu/stereo/data/scenes2006).
MIDDLEBURY_2006_FOCAL_PX = 3740.0
MIDDLEBURY_2006_BASELINE_M = 0.160
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm")


@dataclass(frozen=True)
class PairFiles:
    """The files of one pair folder: left, right, and optional disparity and calib.txt."""

    left: Path
    right: Path
    disparity: Path | None
    calib: Path | None


def find_pair(folder: str | Path) -> PairFiles | None:
    """The pair files of ``folder`` in one of the layouts, or None when it holds none."""
    folder = Path(folder)
    if (folder / "im0.png").is_file() and (folder / "im1.png").is_file():
        disparity, calib = folder / "disp0.pfm", folder / "calib.txt"
        return PairFiles(folder / "im0.png", folder / "im1.png", disparity if disparity.is_file() else None,
                         calib if calib.is_file() else None)
    if not folder.is_dir():
        return None
    for left in sorted(folder.iterdir()):
        stem = left.stem
        if left.suffix.lower() not in _IMAGE_SUFFIXES or not stem.endswith("L") or len(stem) < 2:
            continue
        right = next((left.with_name(stem[:-1] + "R" + s) for s in (left.suffix, *_IMAGE_SUFFIXES)
                      if left.with_name(stem[:-1] + "R" + s).is_file()), None)
        if right is not None:
            gt = left.with_name(stem[:-1] + "GT.png")
            return PairFiles(left, right, gt if gt.is_file() else None, None)
    for suffix in _IMAGE_SUFFIXES:
        left, right = folder / f"left{suffix}", folder / f"right{suffix}"
        if left.is_file() and right.is_file():
            calib = folder / "calib.txt"
            return PairFiles(left, right, None, calib if calib.is_file() else None)
    return None


# What find_pair recognises, for error messages.
PAIR_NAMES = "im0.png + im1.png, left.png + right.png, or NAMEL.jpg + NAMER.jpg"


def load(folder: str | Path, scale: float = 1.0) -> Sequence:
    """The pair in ``folder`` as a one-frame Sequence at ``scale`` (0 < scale <= 1 typical).

    Returns a Sequence with left/right [1, H, W, 3] uint8 RGB, times [0.0], the calibration (from
    calib.txt or the Middlebury 2006 rig), and disparity [1, H, W] float32 px (0 = unknown) when the
    folder has ground truth; no gyro stream and no poses. Raises FileNotFoundError when the folder
    holds no pair, ValueError naming the file for a file that cannot be read.
    """
    folder = Path(folder)
    if not (math.isfinite(scale) and 0 < scale <= 8):
        raise ValueError(f"scale must be a number in (0, 8], got {scale!r}")
    files = find_pair(folder)
    if files is None:
        raise FileNotFoundError(f"{folder}: no stereo pair (expected {PAIR_NAMES})")
    left, right = _read_rgb(files.left), _read_rgb(files.right)
    if left.shape != right.shape:
        raise ValueError(f"{files.right} is {right.shape[0]}x{right.shape[1]} (HxW) but {files.left} is "
                         f"{left.shape[0]}x{left.shape[1]}; a rectified pair has one size")
    height, width = left.shape[:2]
    disparity = None if files.disparity is None else _read_disparity(files.disparity, (height, width))
    if files.calib is not None:
        calib, doffs = _calibration_from_file(files.calib, (height, width))
    else:
        calib, doffs = _middlebury_2006_calibration(width, height), 0.0
    size = (max(1, round(height * scale)), max(1, round(width * scale)))
    if scale != 1.0:
        left, right = _resize_image(left, size), _resize_image(right, size)
        disparity = None if disparity is None else _resize_disparity(disparity, size, scale)
        calib = _scale_calibration(calib, size, scale)
    name = folder.resolve().name + (f"@{scale:g}" if scale != 1.0 else "")
    return Sequence(left=left[None], right=right[None], times=np.zeros(1), calib=calib,
                    disparity=None if disparity is None else disparity[None], name=name,
                    extras={"doffs_px": doffs * scale})


# ----------------------------------------------------------------------------------------- files


def read_pfm(path: str | Path) -> np.ndarray:
    """A PFM file as float32 [H, W] ("Pf") or [H, W, 3] ("PF"), top row first.

    PFM: a text header ``Pf|PF``, ``W H``, a scale whose sign gives the byte order (< 0: little
    endian), each separated by one whitespace character, then rows of float32 from the bottom up.
    """
    path = Path(path)
    data = path.read_bytes()
    tokens, offset = [], 0
    for _ in range(4):  # magic, width, height, scale
        while offset < len(data) and data[offset:offset + 1].isspace():
            offset += 1
        start = offset
        while offset < len(data) and not data[offset:offset + 1].isspace():
            offset += 1
        tokens.append(data[start:offset].decode("ascii", errors="replace"))
    offset += 1  # the single whitespace character that ends the header
    magic = tokens[0]
    if magic not in ("Pf", "PF"):
        raise ValueError(f"{path}: not a PFM file (header starts {magic[:8]!r}, expected 'Pf' or 'PF')")
    try:
        width, height, scale = int(tokens[1]), int(tokens[2]), float(tokens[3])
    except ValueError:
        raise ValueError(f"{path}: bad PFM header {' '.join(tokens)!r}; expected 'Pf W H SCALE'") from None
    if width <= 0 or height <= 0 or scale == 0 or not math.isfinite(scale):
        raise ValueError(f"{path}: bad PFM header {' '.join(tokens)!r}; expected positive W, H and a non-zero scale")
    channels = 3 if magic == "PF" else 1
    expected = width * height * channels * 4
    if len(data) - offset < expected:
        raise ValueError(f"{path}: truncated PFM: {len(data) - offset} bytes of data for {width}x{height}x"
                         f"{channels} float32 ({expected} bytes)")
    values = np.frombuffer(data, dtype="<f4" if scale < 0 else ">f4", count=width * height * channels, offset=offset)
    shape = (height, width, channels) if channels == 3 else (height, width)
    return np.ascontiguousarray(values.reshape(shape)[::-1]).astype(np.float32)


def read_calib_txt(path: str | Path) -> dict[str, float | list[float]]:
    """Middlebury 2014 ``calib.txt``: ``key=value`` per line; cam0/cam1 as ``[fx, cx, fy, cy]``.

    Baseline stays in mm as in the file. A line that is not ``key=value``, a non-numeric value or a
    camera matrix not of the form ``[f 0 cx; 0 f cy; 0 0 1]`` raises ValueError naming the line.
    """
    path = Path(path)
    values: dict[str, float | list[float]] = {}
    for number, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, value = (part.strip() for part in line.partition("="))
        if not sep or not key:
            raise ValueError(f"{path} line {number}: {line.strip()!r} is not key=value")
        if key in ("cam0", "cam1"):
            values[key] = _camera_matrix(path, number, key, value)
        else:
            values[key] = _number(path, number, key, value)
    return values


def _camera_matrix(path: Path, line: int, key: str, text: str) -> list[float]:
    """``[f 0 cx; 0 f cy; 0 0 1]`` -> [fx, cx, fy, cy]."""
    rows = text.strip().removeprefix("[").removesuffix("]").split(";")
    cells = [row.split() for row in rows]
    numbers = [[float(c) if _is_finite(c) else math.nan for c in row] for row in cells]
    if (not text.strip().startswith("[") or [len(row) for row in numbers] != [3, 3, 3]
            or any(math.isnan(v) for row in numbers for v in row)
            or (numbers[0][1], numbers[1][0], numbers[2][0], numbers[2][1], numbers[2][2]) != (0, 0, 0, 0, 1)):
        raise ValueError(f"{path} line {line}: {key} = {text.strip()!r}; expected [f 0 cx; 0 f cy; 0 0 1]")
    return [numbers[0][0], numbers[0][2], numbers[1][1], numbers[1][2]]


def _is_finite(text: str) -> bool:
    try:
        return math.isfinite(float(text))
    except ValueError:
        return False


def _number(path: Path, line: int, key: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise ValueError(f"{path} line {line}: {key} = {text!r} is not a finite number")
    return value


def _read_rgb(path: Path) -> np.ndarray:
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"{path}: cannot be decoded as an image")
    if raw.dtype != np.uint8:
        raise ValueError(f"{path} has dtype {raw.dtype}, expected an 8-bit image")
    if raw.ndim == 2:
        return np.repeat(raw[:, :, None], 3, axis=2)
    return cv2.cvtColor(raw, cv2.COLOR_BGRA2RGB if raw.shape[2] == 4 else cv2.COLOR_BGR2RGB)


def _read_disparity(path: Path, size: tuple[int, int]) -> np.ndarray:
    """Disparity [H, W] float32 px, 0 where unknown (PFM: inf or NaN; 8-bit PNG: 0)."""
    if path.suffix.lower() == ".pfm":
        disparity = read_pfm(path)
        if disparity.ndim != 2:
            raise ValueError(f"{path} is a colour PFM ({disparity.shape[2]} channels); expected a disparity map (Pf)")
    else:
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise ValueError(f"{path}: cannot be decoded as an image")
        if raw.dtype != np.uint8 or raw.ndim != 2:
            raise ValueError(f"{path} is {raw.dtype} with shape {raw.shape}; expected a single-channel 8-bit PNG "
                             "(disparity px, 0 = unknown)")
        disparity = raw.astype(np.float32)
    if disparity.shape != size:
        raise ValueError(f"{path} is {disparity.shape[0]}x{disparity.shape[1]} (HxW) but the images are "
                         f"{size[0]}x{size[1]}")
    return np.where(np.isfinite(disparity) & (disparity > 0), disparity, 0.0).astype(np.float32)


def _calibration_from_file(path: Path, size: tuple[int, int]) -> tuple[Calibration, float]:
    values = read_calib_txt(path)
    for key in ("cam0", "baseline"):
        if key not in values:
            raise ValueError(f"{path}: no {key}= line; Middlebury calib.txt needs cam0 and baseline (mm)")
    fx, cx, fy, cy = values["cam0"]  # type: ignore[misc]
    height, width = size
    for key, actual in (("width", width), ("height", height)):
        if key in values and int(values[key]) != actual:
            raise ValueError(f"{path}: {key}={int(values[key])} but the images are {height}x{width} (HxW)")
    try:
        calib = Calibration(fx=fx, fy=fy, cx=cx, cy=cy, baseline_m=float(values["baseline"]) / 1000.0,
                            width=width, height=height)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None
    return calib, float(values.get("doffs", 0.0))


def _middlebury_2006_calibration(width: int, height: int) -> Calibration:
    return Calibration(fx=MIDDLEBURY_2006_FOCAL_PX, fy=MIDDLEBURY_2006_FOCAL_PX, cx=(width - 1) / 2,
                       cy=(height - 1) / 2, baseline_m=MIDDLEBURY_2006_BASELINE_M, width=width, height=height)


# --------------------------------------------------------------------------------------- scaling


def _resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    shrink = size[0] < image.shape[0]
    return cv2.resize(image, (size[1], size[0]), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def _resize_disparity(disparity: np.ndarray, size: tuple[int, int], scale: float) -> np.ndarray:
    """Nearest neighbour, so that no value mixes foreground and background; 0 (unknown) stays 0."""
    resized = cv2.resize(disparity, (size[1], size[0]), interpolation=cv2.INTER_NEAREST)
    return (resized * np.float32(scale)).astype(np.float32)


def _scale_calibration(calib: Calibration, size: tuple[int, int], scale: float) -> Calibration:
    # pixel centres: x' + 0.5 = scale (x + 0.5)
    return Calibration(fx=calib.fx * scale, fy=calib.fy * scale, cx=(calib.cx + 0.5) * scale - 0.5,
                       cy=(calib.cy + 0.5) * scale - 0.5, baseline_m=calib.baseline_m, width=size[1],
                       height=size[0])
