"""The mipstereo sequence folder format: a plain, documented layout read and written here.

Layout (the public interface; see docs/folder-format.md)::

    SEQ/calib.yaml        fx, fy, cx, cy, baseline_m, width, height
    SEQ/frames.csv        index,timestamp_s,left,right[,disparity][,MASK...][,bad_frame]   paths relative to SEQ
    SEQ/left/000000.png   SEQ/right/000000.png                 8-bit RGB (or grey) PNG
    SEQ/disparity/000000.png   uint16 PNG, disparity_px * 256, 0 = invalid (KITTI convention)
    SEQ/MASK/000000.png   optional boolean masks (e.g. ``occlusion``), 0 = False, else True
    SEQ/imu.csv           timestamp_s,wx,wy,wz[,ax,ay,az]   rad/s, m/s^2, left-camera frame (optional)
    SEQ/poses.csv         timestamp_s,tx,ty,tz,qw,qx,qy,qz  left camera to world, one per frame (optional)

:func:`load` checks everything it can cheaply at once (calibration, tables, that every listed file
exists, the first frame's images) and reads images lazily; :func:`save` writes a complete folder
under a temporary sibling name and renames it into place, so a crash never leaves a half-written
folder that looks valid.
"""

from __future__ import annotations

import csv
import math
import os
import re
import shutil
import uuid
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml
from tqdm import tqdm

from mipstereo.data.disparity_png import decode_disparity, encode_disparity
from mipstereo.data.sequence import CALIBRATION_KEYS, Calibration, GyroStream, LazyFrames, Poses, Sequence
from mipstereo.motion import (
    angular_velocity_from_quaternions,
    quaternions_to_rotations,
    rotations_to_quaternions,
)
from mipstereo.motion.quaternions import NORM_TOLERANCE

__all__ = ["load", "save"]

CALIB_FILE = "calib.yaml"
FRAMES_FILE = "frames.csv"
IMU_FILE = "imu.csv"
POSES_FILE = "poses.csv"
FRAME_COLUMNS = ("index", "timestamp_s", "left", "right")
IMU_COLUMNS = ("timestamp_s", "wx", "wy", "wz")
ACCEL_COLUMNS = ("ax", "ay", "az")
POSE_COLUMNS = ("timestamp_s", "tx", "ty", "tz", "qw", "qx", "qy", "qz")
# Far above any MEMS gyro's range (2000 deg/s = 35 rad/s), far below what overflows the integration.
MAX_GYRO_RATE_RAD_S = 1000.0
# poses.csv timestamps are written with full precision, so a mismatch beyond rounding means the
# rows do not belong to the frames.
POSE_TIME_TOLERANCE_S = 1e-6
# Duplicate frame times must carry the same orientation to within this angle to derive rates.
DUPLICATE_POSE_TOLERANCE_RAD = 1e-9
_MASK_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
# frames.csv column of per-frame 0/1 flags: 1 = a frame the source knows is corrupted (the renderer's
# glare and dropouts); loaded as extras["bad_frames"] [N] bool.
BAD_FRAME_COLUMN = "bad_frame"


# ----------------------------------------------------------------------------------------- load


@dataclass
class _FrameTable:
    """frames.csv parsed: times [N] s, per column the relative paths ('' = none), line numbers, and
    the ``bad_frame`` flags [N] bool when the column is there."""

    times: np.ndarray
    paths: dict[str, list[str]]
    lines: list[int]
    bad_frames: np.ndarray | None = None


def load(path: str | os.PathLike, report: Callable[[str], None] | None = None) -> Sequence:
    """Read a sequence folder into a :class:`Sequence` (images read lazily, on access).

    A frame whose left or right image is not on disk is skipped, with one warning that counts them
    (``report(line)``, default :func:`warnings.warn`); a poses.csv without rows loads no poses, with a
    warning. Raises FileNotFoundError for a missing folder, table, listed disparity or mask (or when
    no frame has both images), and ValueError naming
    the file (and line) for malformed content. Images whose size differs from calib.yaml, and
    disparity PNGs that are not uint16, are detected for frame 0 at load and for other frames
    when they are read. When poses.csv exists without imu.csv, the gyro stream is derived from the
    poses (supplementary "Conversion of orientations to angular rates"), one sample per frame.
    """
    root = Path(path)
    if not root.is_dir():
        raise FileNotFoundError(f"sequence folder not found: {root}")
    calib = _read_calib(root / CALIB_FILE)
    full_table = _read_frames(root / FRAMES_FILE)
    table = _drop_frames_without_images(root, full_table, report)
    _check_listed_files_exist(root, table)
    n = len(table.times)
    shape = (calib.height, calib.width)
    left = _lazy(root, table, "left", _image_reader(calib), (*shape, 3), np.uint8)
    right = _lazy(root, table, "right", _image_reader(calib), (*shape, 3), np.uint8)
    disparity = None
    if "disparity" in table.paths:
        disparity = _lazy(root, table, "disparity", _disparity_reader(calib), shape, np.float32)
    extras = {name: _lazy(root, table, name, _mask_reader(calib), shape, np.bool_)
              for name in table.paths if name not in ("left", "right", "disparity")}
    if table.bad_frames is not None:
        extras["bad_frames"] = table.bad_frames
    if n:
        for frames in (left, right, disparity, *extras.values()):
            if frames is not None:
                frames[0]  # noqa: B018 -- decode frame 0 now so a size or type mismatch shows at load
    poses, quaternions = (None, None)
    if (root / POSES_FILE).exists() and not _has_data_rows(root / POSES_FILE):
        extras["poses_missing"] = f"{root / POSES_FILE} has no data rows"
        _warn(report, f"{extras['poses_missing']}: loading without poses")
    elif (root / POSES_FILE).exists():
        poses, quaternions = _read_poses(root / POSES_FILE, full_table)  # one row per listed frame
    gyro = _read_imu(root / IMU_FILE) if (root / IMU_FILE).exists() else None
    if gyro is None and quaternions is not None and n:
        gyro = _gyro_from_poses(root / POSES_FILE, full_table.times, quaternions)
    if poses is not None:
        poses = poses[np.flatnonzero(np.isin(full_table.lines, table.lines))]
    return Sequence(left=left, right=right, times=table.times, calib=calib, disparity=disparity, gyro=gyro,
                    poses=poses, name=root.resolve().name, extras=extras)


def _drop_frames_without_images(root: Path, table: _FrameTable, report: Callable[[str], None] | None,
                                ) -> _FrameTable:
    """The table without the frames whose left or right image is not on disk, with one warning that
    counts them (its first line named); the table itself when all are there."""
    missing = [k for k in range(len(table.times))
               if any(not (root / table.paths[side][k]).is_file() for side in ("left", "right"))]
    if not missing:
        return table
    if len(missing) == len(table.times):
        _check_listed_files_exist(root, table)  # not one frame: the error names the first missing file
    _warn(report, f"{root / FRAMES_FILE}: {len(missing)} listed frames have a missing left or right image and "
                  f"are skipped (first on line {table.lines[missing[0]]})")
    keep = np.setdiff1d(np.arange(len(table.times)), missing)
    return _FrameTable(table.times[keep], {name: [cells[k] for k in keep] for name, cells in table.paths.items()},
                       [table.lines[k] for k in keep], None if table.bad_frames is None else table.bad_frames[keep])


def _has_data_rows(file: Path) -> bool:
    """Whether a csv holds a line after its header that is not blank."""
    with open(file, encoding="utf-8-sig", errors="replace") as stream:
        return any(line.strip() for line in list(stream)[1:])


def _warn(report: Callable[[str], None] | None, line: str) -> None:
    if report is None:
        warnings.warn(line, stacklevel=3)
    else:
        report(f"warning: {line}")


def _read_calib(file: Path) -> Calibration:
    if not file.is_file():
        raise FileNotFoundError(f"calibration missing: {file}")
    try:
        data = yaml.safe_load(file.read_text())
    except yaml.YAMLError as error:
        from mipstereo.data.yaml_errors import yaml_error_line

        raise ValueError(yaml_error_line(file, error)) from None
    if not isinstance(data, dict):
        raise ValueError(f"{file}: expected a mapping with keys {', '.join(CALIBRATION_KEYS)}")
    missing = [key for key in CALIBRATION_KEYS if key not in data]
    if missing:
        raise ValueError(f"{file}: missing key {', '.join(map(repr, missing))} "
                         f"(expected {', '.join(CALIBRATION_KEYS)})")
    values: dict[str, float | int] = {}
    for key in CALIBRATION_KEYS:
        value = _yaml_number(data[key])
        integer = key in ("width", "height")
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if not number or (integer and not float(value).is_integer()):
            raise ValueError(f"{file}: {key} = {value!r} is not {'an integer' if integer else 'a number'}")
        values[key] = int(value) if integer else float(value)
    try:
        return Calibration(**values)
    except ValueError as error:
        raise ValueError(f"{file}: {error}") from error


def _yaml_number(value: object) -> object:
    """A YAML scalar as a number where it spells one: YAML 1.1 (PyYAML) reads 7.04e1 and 12e-2 as strings."""
    if isinstance(value, str):
        number = _parse_float(value.strip())
        if number is not None:
            return number
    return value


def _read_frames(file: Path) -> _FrameTable:
    if not file.is_file():
        raise FileNotFoundError(f"frame table missing: {file}")
    # utf-8-sig: a byte-order mark (spreadsheet exports) is not part of the first column's name
    with open(file, newline="", encoding="utf-8-sig") as handle:
        reader = csv.reader(handle)
        header = [name.strip() for name in next(reader, [])]
        if tuple(header[:4]) != FRAME_COLUMNS:
            raise ValueError(f"{file} line 1: header {','.join(header)!r} must start with "
                             f"{','.join(FRAME_COLUMNS)} (then optionally disparity and mask columns)")
        for name in header[4:]:
            if not _MASK_NAME.match(name) or name in FRAME_COLUMNS or header.count(name) > 1:
                raise ValueError(f"{file} line 1: column {name!r} is not a valid extra column "
                                 f"(a unique name of letters, digits and _)")
        times: list[float] = []
        lines: list[int] = []
        paths: dict[str, list[str]] = {name: [] for name in header[2:] if name != BAD_FRAME_COLUMN}
        flags: list[bool] = []
        for row in reader:
            if not any(cell.strip() for cell in row):
                continue
            line = reader.line_num
            if len(row) != len(header):
                raise ValueError(f"{file} line {line}: {len(row)} fields, expected {len(header)} "
                                 f"({','.join(header)})")
            cells = [cell.strip() for cell in row]
            if not re.fullmatch(r"-?\d+", cells[0]):
                raise ValueError(f"{file} line {line}: bad index {cells[0]!r} (expected an integer)")
            t = _parse_float(cells[1])
            if t is None:
                raise ValueError(f"{file} line {line}: bad timestamp {cells[1]!r} (expected seconds "
                                 f"as a finite number)")
            if times and t < times[-1]:
                raise ValueError(f"{file} line {line}: timestamp {t!r} s is before {times[-1]!r} s on "
                                 f"line {lines[-1]}; timestamps must not decrease")
            for name, cell in zip(header[2:], cells[2:], strict=True):
                if name == BAD_FRAME_COLUMN:
                    if cell not in ("0", "1"):
                        raise ValueError(f"{file} line {line}: {BAD_FRAME_COLUMN} is {cell!r}, expected 0 or 1")
                    flags.append(cell == "1")
                    continue
                if not cell and name != "disparity":
                    raise ValueError(f"{file} line {line}: empty {name} path")
                paths[name].append(cell)
            times.append(t)
            lines.append(line)
    if not times:
        raise ValueError(f"{file}: no frame rows after the header; a sequence needs at least one frame")
    bad = np.asarray(flags, bool) if BAD_FRAME_COLUMN in header else None
    return _FrameTable(np.asarray(times, dtype=np.float64), paths, lines, bad)


def _describe(column: str) -> str:
    names = {"left": "left image", "right": "right image", "disparity": "disparity"}
    return names.get(column, f"{column} mask")


def _check_listed_files_exist(root: Path, table: _FrameTable) -> None:
    for name, cells in table.paths.items():
        for cell, line in zip(cells, table.lines, strict=True):
            if cell and not (root / cell).is_file():
                raise FileNotFoundError(f"{_describe(name)} missing: {root / cell} "
                                        f"({FRAMES_FILE} line {line})")


# A reader gets the file (None for an empty cell), what it is ("left image") and where it is
# listed ("(frames.csv line 43)"), and returns the decoded frame.
_Reader = Callable[[Path | None, str, str], np.ndarray]


def _lazy(root: Path, table: _FrameTable, column: str, reader: _Reader, shape: tuple[int, ...],
          dtype: type) -> LazyFrames:
    cells, lines = table.paths[column], table.lines

    def load_frame(i: int) -> np.ndarray:
        file = root / cells[i] if cells[i] else None
        return reader(file, _describe(column), f"({FRAMES_FILE} line {lines[i]})")

    return LazyFrames(load_frame, len(cells), shape, dtype)


def _decode(file: Path, what: str, note: str) -> np.ndarray:
    raw = cv2.imread(str(file), cv2.IMREAD_UNCHANGED)
    if raw is None:
        if not file.is_file():
            raise FileNotFoundError(f"{what} missing: {file} {note}")
        raise ValueError(f"{what} {file} {note} cannot be decoded as an image")
    return raw


def _check_size(image: np.ndarray, calib: Calibration, where: str) -> None:
    if image.shape[:2] != (calib.height, calib.width):
        raise ValueError(f"{where} is {image.shape[0]}x{image.shape[1]} (HxW) but {CALIB_FILE} says "
                         f"{calib.height}x{calib.width}")


def _image_reader(calib: Calibration) -> _Reader:
    def read(file: Path | None, what: str, note: str) -> np.ndarray:
        assert file is not None  # left/right paths are never empty (checked in _read_frames)
        raw, where = _decode(file, what, note), f"{what} {file} {note}"
        if raw.dtype != np.uint8:
            raise ValueError(f"{where} has dtype {raw.dtype}, expected an 8-bit image")
        _check_size(raw, calib, where)
        if raw.ndim == 2:
            return np.repeat(raw[:, :, None], 3, axis=2)
        code = cv2.COLOR_BGRA2RGB if raw.shape[2] == 4 else cv2.COLOR_BGR2RGB
        return cv2.cvtColor(raw, code)

    return read


def _disparity_reader(calib: Calibration) -> _Reader:
    def read(file: Path | None, what: str, note: str) -> np.ndarray:
        if file is None:  # an empty disparity cell: no ground truth for this frame
            return np.zeros((calib.height, calib.width), dtype=np.float32)
        raw, where = _decode(file, what, note), f"{what} {file} {note}"
        disparity = decode_disparity(raw, where)
        _check_size(raw, calib, where)
        return disparity

    return read


def _mask_reader(calib: Calibration) -> _Reader:
    def read(file: Path | None, what: str, note: str) -> np.ndarray:
        assert file is not None  # mask paths are never empty (checked in _read_frames)
        raw, where = _decode(file, what, note), f"{what} {file} {note}"
        if raw.ndim != 2:
            raise ValueError(f"{where} has shape {raw.shape}; expected a single-channel mask PNG")
        _check_size(raw, calib, where)
        return raw > 0

    return read


def _read_imu(file: Path) -> GyroStream:
    data, line_of = _read_numeric_csv(file, IMU_COLUMNS, ACCEL_COLUMNS)
    t = data[:, 0]
    steps = np.diff(t)
    if np.any(steps <= 0):
        k = int(np.argmax(steps <= 0)) + 1
        raise ValueError(f"{file} line {line_of(k)}: timestamp {float(t[k])!r} s is not after "
                         f"{float(t[k - 1])!r} s on line {line_of(k - 1)}; timestamps must increase strictly")
    too_fast = np.abs(data[:, 1:4]) > MAX_GYRO_RATE_RAD_S
    if too_fast.any():
        k, axis = (int(v) for v in np.argwhere(too_fast)[0])
        raise ValueError(f"{file} line {line_of(k)}: {IMU_COLUMNS[1 + axis]} = {float(data[k, 1 + axis])!r} rad/s "
                         f"is not a plausible angular rate (at most {MAX_GYRO_RATE_RAD_S:g} rad/s)")
    # Accelerometer columns, when present, are validated above but not kept: the priors use rates only.
    return GyroStream(t.copy(), data[:, 1:4].copy())


def _read_poses(file: Path, table: _FrameTable) -> tuple[Poses, np.ndarray]:
    data, line_of = _read_numeric_csv(file, POSE_COLUMNS, ())
    if len(data) != len(table.times):
        raise ValueError(f"{file}: {len(data)} poses for {len(table.times)} frames in {FRAMES_FILE}; "
                         f"poses.csv needs one row per frame, in frame order")
    mismatch = np.abs(data[:, 0] - table.times) > POSE_TIME_TOLERANCE_S
    if mismatch.any():
        k = int(np.argmax(mismatch))
        raise ValueError(f"{file} line {line_of(k)}: timestamp {float(data[k, 0])!r} s does not match "
                         f"frame {k} at {float(table.times[k])!r} s ({FRAMES_FILE} line {table.lines[k]}); "
                         f"poses.csv needs one row per frame, in frame order")
    q = data[:, 4:8]
    bad = np.abs(np.linalg.norm(q, axis=1) - 1.0) > NORM_TOLERANCE
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(f"{file} line {line_of(k)}: quaternion (qw, qx, qy, qz) = {q[k].tolist()} has norm "
                         f"{np.linalg.norm(q[k]):.6g}, expected a unit quaternion")
    return Poses(data[:, 1:4].copy(), quaternions_to_rotations(q)), q


def _gyro_from_poses(file: Path, times: np.ndarray, q: np.ndarray) -> GyroStream:
    """One gyro sample per distinct frame time, from the pose orientations."""
    unique, first = np.unique(times, return_index=True)
    R = quaternions_to_rotations(q)
    same_time = np.searchsorted(unique, times)
    angle = np.linalg.norm(rotations_to_quaternions(R[first[same_time]].transpose(0, 2, 1) @ R)[:, 1:],
                           axis=1) * 2
    if np.any(angle > DUPLICATE_POSE_TOLERANCE_RAD):
        k = int(np.argmax(angle > DUPLICATE_POSE_TOLERANCE_RAD))
        raise ValueError(f"{file}: frames {first[same_time[k]]} and {k} share timestamp "
                         f"{float(times[k])!r} s but have different orientations, so no angular rate can "
                         f"be derived")
    return GyroStream(unique, angular_velocity_from_quaternions(unique, q[first]))


def _read_numeric_csv(file: Path, required: tuple[str, ...],
                      optional: tuple[str, ...]) -> tuple[np.ndarray, Callable[[int], int]]:
    """A CSV of finite numbers with a fixed header: (data [R, C], line number of data row k).

    NumPy's parser reads the file (a long IMU log has millions of rows); only when it fails does a
    row-by-row pass run, to name the offending line.
    """
    with open(file, newline="", encoding="utf-8-sig") as handle:
        header = [name.strip() for name in next(csv.reader(handle), [])]
    if tuple(header) not in (required, required + optional):
        allowed = ",".join(required) + (f"[,{','.join(optional)}]" if optional else "")
        raise ValueError(f"{file} line 1: header {','.join(header)!r}, expected {allowed}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data" for a header-only file
            data = np.loadtxt(file, delimiter=",", skiprows=1, ndmin=2, comments=None, dtype=np.float64)
    except ValueError:
        data = None
    if data is None or (data.size and data.shape[1] != len(header)) or not np.isfinite(data).all():
        _raise_first_bad_row(file, header)
        raise ValueError(f"{file}: could not be read as a table of numbers")
    return data.reshape(-1, len(header)), lambda k: _line_of_row(file, k)


def _raise_first_bad_row(file: Path, header: list[str]) -> None:
    with open(file, newline="") as handle:
        reader = csv.reader(handle)
        next(reader)
        for row in reader:
            if not any(cell.strip() for cell in row):
                continue
            if len(row) != len(header):
                raise ValueError(f"{file} line {reader.line_num}: {len(row)} fields, expected {len(header)} "
                                 f"({','.join(header)})")
            for name, cell in zip(header, row, strict=True):
                if _parse_float(cell) is None:
                    raise ValueError(f"{file} line {reader.line_num}: {name} = {cell.strip()!r} is not a "
                                     f"finite number")


def _line_of_row(file: Path, k: int) -> int:
    """1-based line number of data row k (blank lines skipped, as the parser skips them)."""
    with open(file) as handle:
        next(handle)
        row = -1
        for number, text in enumerate(handle, start=2):
            row += bool(text.strip())
            if row == k:
                return number
    raise IndexError(f"{file} has no data row {k}")


def _parse_float(text: str) -> float | None:
    try:
        value = float(text)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


# ----------------------------------------------------------------------------------------- save


def save(seq: Sequence, path: str | os.PathLike, *, overwrite: bool = False, progress: bool = False) -> Path:
    """Write ``seq`` as a sequence folder at ``path``; returns the folder's path.

    Everything is written into a temporary sibling folder first and renamed into place at the end,
    so ``path`` is either absent/unchanged or complete. Saving over the folder a sequence was
    loaded from works (frames are read before the old folder is replaced).

    Args:
        seq: the sequence; images must be uint8 [N, H, W, 3]. Disparity is stored as uint16 PNG at
            1/256 px (values clipped to [0, 255.996], NaN/inf/<= 0 stored as 0 = invalid, valid
            values below 1/512 px kept valid as 1/256). Extras that are boolean masks [N, H, W]
            with a plain name (e.g. ``occlusion``) are saved as SEQ/<name>/NNNNNN.png, and
            ``extras["bad_frames"]`` [N] bool as the ``bad_frame`` column of frames.csv; other
            extras are not written. Poses are written as quaternions (w >= 0).
        path: the folder to create.
        overwrite: replace an existing non-empty folder (otherwise FileExistsError).
        progress: show a progress bar over frames.
    """
    target = Path(path)
    if target.exists() and not target.is_dir():
        raise FileExistsError(f"{target} exists and is not a folder")
    if target.is_dir() and any(target.iterdir()) and not overwrite:
        raise FileExistsError(f"{target} is not empty; pass overwrite=True to replace it")
    target.parent.mkdir(parents=True, exist_ok=True)
    partial = target.parent / f".{target.name}.partial-{uuid.uuid4().hex[:8]}"
    partial.mkdir()
    try:
        _write_folder(seq, partial, progress)
        _move_into_place(partial, target)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    return target


def _move_into_place(partial: Path, target: Path) -> None:
    if not target.exists():
        os.replace(partial, target)
        return
    old = target.parent / f".{target.name}.old-{uuid.uuid4().hex[:8]}"
    os.replace(target, old)
    os.replace(partial, target)
    shutil.rmtree(old, ignore_errors=True)


def _write_folder(seq: Sequence, root: Path, progress: bool) -> None:
    n, (h, w) = len(seq), seq.size
    masks = _mask_extras(seq)
    columns = ["left", "right"] + (["disparity"] if seq.disparity is not None else []) + list(masks)
    bad = _bad_frames(seq)
    for name in columns:
        (root / name).mkdir()
    rows = []
    for i in tqdm(range(n), desc=f"writing {seq.name}", unit="frame", disable=not progress):
        file = f"{i:06d}.png"
        _write_png(root / "left" / file, _rgb_to_bgr(seq.left[i], (h, w), f"left image {i}"))
        _write_png(root / "right" / file, _rgb_to_bgr(seq.right[i], (h, w), f"right image {i}"))
        if seq.disparity is not None:
            _write_png(root / "disparity" / file, encode_disparity(seq.disparity[i]))
        for name, frames in masks.items():
            _write_png(root / name / file, np.where(np.asarray(frames[i]), 255, 0).astype(np.uint8))
        rows.append([str(i), repr(float(seq.times[i]))] + [f"{name}/{file}" for name in columns]
                    + ([] if bad is None else [str(int(bad[i]))]))
    with open(root / FRAMES_FILE, "w", newline="") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow([*FRAME_COLUMNS, *columns[2:], *([] if bad is None else [BAD_FRAME_COLUMN])])
        writer.writerows(rows)
    calib = {key: int(value) if key in ("width", "height") else float(value)
             for key, value in seq.calib.to_dict().items()}
    (root / CALIB_FILE).write_text(yaml.safe_dump(calib, sort_keys=False))
    if seq.gyro is not None:
        _write_numeric_csv(root / IMU_FILE, IMU_COLUMNS, np.column_stack([seq.gyro.t, seq.gyro.omega]))
    if seq.poses is not None:
        q = rotations_to_quaternions(seq.poses.R)
        _write_numeric_csv(root / POSES_FILE, POSE_COLUMNS, np.column_stack([seq.times, seq.poses.p, q]))


def _mask_extras(seq: Sequence) -> dict[str, np.ndarray | LazyFrames]:
    n, (h, w) = len(seq), seq.size
    return {name: value for name, value in seq.extras.items()
            if isinstance(value, (np.ndarray, LazyFrames)) and np.dtype(value.dtype) == np.bool_
            and tuple(value.shape) == (n, h, w) and _MASK_NAME.match(name)
            and name not in (*FRAME_COLUMNS, "disparity", BAD_FRAME_COLUMN)}


def _bad_frames(seq: Sequence) -> np.ndarray | None:
    """``extras["bad_frames"]`` as [N] bool, or None when absent; anything else is an error."""
    value = seq.extras.get("bad_frames")
    if value is None:
        return None
    flags = np.asarray(value)
    if flags.shape != (len(seq),) or flags.dtype != np.bool_:
        raise ValueError(f"extras['bad_frames'] of {seq.name!r} is {flags.dtype} {flags.shape}, "
                         f"expected bool ({len(seq)},)")
    return flags


def _rgb_to_bgr(image: np.ndarray, size: tuple[int, int], what: str) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.shape != (*size, 3):
        raise ValueError(f"{what} is {image.dtype} {image.shape}, expected uint8 {(*size, 3)}")
    return cv2.cvtColor(image, cv2.COLOR_RGB2BGR)


def _write_png(file: Path, image: np.ndarray) -> None:
    from mipstereo.atomic import write_image

    write_image(file, image)  # cv2.imwrite would only return False on a full disk


def _write_numeric_csv(file: Path, header: tuple[str, ...], data: np.ndarray) -> None:
    # %.17g round-trips every float64 exactly.
    np.savetxt(file, data, fmt="%.17g", delimiter=",", header=",".join(header), comments="")


def read_calibration(file: str | os.PathLike) -> Calibration:
    """The calibration of a ``calib.yaml`` (keys ``CALIBRATION_KEYS``), every value checked as :func:`load` does."""
    return _read_calib(Path(file))
