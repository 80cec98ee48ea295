"""KITTI raw sync drives and the KITTI depth annotations, read into a :class:`Sequence`.

Layout (as distributed by the KITTI raw-data and depth-completion pages)::

    RAW/DATE/calib_cam_to_cam.txt, calib_imu_to_velo.txt, calib_velo_to_cam.txt
    RAW/DATE/DATE_drive_NNNN_sync/image_02/data/0000000000.png ...   rectified left (cam2)
    RAW/DATE/DATE_drive_NNNN_sync/image_03/data/0000000000.png ...   rectified right (cam3)
    RAW/DATE/DATE_drive_NNNN_sync/image_02/timestamps.txt            "2011-09-26 13:02:25.964389445"
    RAW/DATE/DATE_drive_NNNN_sync/oxts/data/0000000000.txt ...       one 30-field packet per frame
    RAW/DATE/DATE_drive_NNNN_sync/oxts/timestamps.txt
    RAW/DATE/DATE_drive_NNNN_extract/oxts/{data,timestamps.txt}      optional, unsynced ~100 Hz
    DEPTH/{train,val}/DATE_drive_NNNN_sync/proj_depth/groundtruth/image_02/0000000005.png ...

The images are returned as they are on disk (1242x375 and similar): the loader does not pad them;
the estimator pads to the network's multiple and crops back. Gyro rates (OXTS wx, wy, wz, in the
IMU frame: x forward, y left, z up) are rotated into the rectified left-camera (cam2) frame. Times
are seconds since the drive's first image (frame 0000000000), on the shared system clock of the
image and OXTS timestamps. Calibration follows pykitti: intrinsics from ``P_rect_02``, baseline
``P_rect_02[0,3]/fx - P_rect_03[0,3]/fx``, and IMU-to-cam2 ``T2 R_rect_00 T_velo_cam T_imu_velo``.
"""

from __future__ import annotations

import calendar
import re
import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace
from datetime import datetime
from pathlib import Path

import cv2
import numpy as np
from PIL import Image
from scipy.spatial.transform import Rotation

from mipstereo.data.sequence import Calibration, GyroStream, LazyFrames, Poses, Sequence, check_stream_covers

__all__ = [
    "OXTS_FIELDS",
    "PAPER_VAL_DRIVES",
    "PAPER_VAL_SPLITS",
    "KittiCalibration",
    "DriveSegment",
    "read_calib_file",
    "read_timestamps_ns",
    "read_oxts_packet",
    "load_calibration",
    "load",
    "paper_val_split",
]

# Per the raw-data devkit's dataformat.txt; the last five are integer flags and counts.
OXTS_FIELDS = (
    "lat", "lon", "alt", "roll", "pitch", "yaw",
    "vn", "ve", "vf", "vl", "vu",
    "ax", "ay", "az", "af", "al", "au",
    "wx", "wy", "wz", "wf", "wl", "wu",
    "pos_accuracy", "vel_accuracy", "navstat", "numsats", "posmode", "velmode", "orimode",
)
_WX = OXTS_FIELDS.index("wx")

# The 13 drives of the KITTI depth ``val`` set (3426 frames with ground truth in the paper).
PAPER_VAL_DRIVES = (
    "2011_09_26_drive_0002_sync", "2011_09_26_drive_0005_sync", "2011_09_26_drive_0013_sync",
    "2011_09_26_drive_0020_sync", "2011_09_26_drive_0023_sync", "2011_09_26_drive_0036_sync",
    "2011_09_26_drive_0079_sync", "2011_09_26_drive_0095_sync", "2011_09_26_drive_0113_sync",
    "2011_09_28_drive_0037_sync", "2011_09_29_drive_0026_sync", "2011_09_30_drive_0016_sync",
    "2011_10_03_drive_0047_sync",
)
# The public evaluation code (AaltoVision/movement-induced-prior, psmnet/eval_kitti.py) cuts these two
# drives into two sequences, at a position in the sorted list of ground-truth files (gts[:k], gts[k:]).
PAPER_VAL_SPLITS = {"2011_09_26_drive_0036_sync": 396, "2011_10_03_drive_0047_sync": 413}

_DRIVE_NAME = re.compile(r"^(\d{4}_\d{2}_\d{2})_drive_(\d{4})_sync$")
_TIMESTAMP_EXAMPLE = "2011-09-26 13:02:25.964389445"
# Required keys of each calibration file and how many numbers each holds.
_CAM_TO_CAM_KEYS = {"P_rect_02": 12, "P_rect_03": 12, "R_rect_00": 9}
_RIGID_KEYS = {"R": 9, "T": 3}


@dataclass(frozen=True)
class KittiCalibration:
    """The rectified cam2/cam3 pair and the IMU-to-camera transform of one recording day.

    Attributes:
        calib: intrinsics of rectified cam2 and the cam2-cam3 baseline.
        T_cam2_imu: [4, 4] maps IMU coordinates (m) to rectified cam2 coordinates (pykitti's name).
    """

    calib: Calibration
    T_cam2_imu: np.ndarray

    @property
    def R_cam2_imu(self) -> np.ndarray:
        """[3, 3] rotation taking IMU-frame vectors (rates in rad/s) to the rectified cam2 frame."""
        return self.T_cam2_imu[:3, :3]


@dataclass(frozen=True)
class DriveSegment:
    """One sequence of the paper's validation split, loaded on demand with :meth:`load`.

    ``gt_slice`` selects positions in the drive's sorted list of ground-truth frames, as the public
    evaluation code does; a drive that is not split has ``slice(None)``.
    """

    name: str
    drive_dir: Path
    depth_dir: Path
    gt_slice: slice

    def load(self) -> Sequence:
        seq = load(self.drive_dir, self.depth_dir)[self.gt_slice]
        if len(seq) == 0:
            raise ValueError(f"segment {self.name}: no ground-truth frames at positions "
                             f"{self.gt_slice.start}:{self.gt_slice.stop} of {self.depth_dir}")
        return replace(seq, name=self.name)


# ---------------------------------------------------------------------------------------------------
# File parsers


def read_calib_file(path: Path, required: dict[str, int]) -> dict[str, np.ndarray]:
    """Parse a KITTI ``KEY: v1 v2 ...`` calibration file; non-numeric entries (calib_time) are skipped.

    Args:
        path: the calibration file.
        required: key -> number of values it must hold; a missing key or a wrong count is an error.
    Returns:
        key -> float64 values [count].
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"calibration file missing: {path}")
    values: dict[str, np.ndarray] = {}
    lines: dict[str, int] = {}
    for line_no, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise ValueError(f"{path} line {line_no}: expected 'KEY: values', got {line.strip()!r}")
        try:
            values[key.strip()] = np.array([float(x) for x in rest.split()], dtype=np.float64)
            lines[key.strip()] = line_no
        except ValueError:
            continue  # dates such as "calib_time: 09-Jan-2012 13:57:47"
    for key, count in required.items():
        if key not in values:
            raise ValueError(f"{path}: missing calibration key {key!r} (expected {count} numbers)")
        if values[key].size != count:
            raise ValueError(f"{path} line {lines[key]}: calibration key {key!r} has {values[key].size} "
                             f"numbers, expected {count}")
    return values


def _parse_timestamp_ns(text: str, path: Path, line_no: int) -> int:
    """Nanoseconds since the Unix epoch of one KITTI timestamp, read as UTC so days and midnight count."""
    try:
        date_part, time_part = text.split()
        hms, _, frac = time_part.partition(".")
        whole = datetime.strptime(f"{date_part} {hms}", "%Y-%m-%d %H:%M:%S")
        if frac and (not frac.isdigit() or len(frac) > 9):
            raise ValueError(frac)
    except ValueError:
        raise ValueError(f"{path} line {line_no}: expected a timestamp like {_TIMESTAMP_EXAMPLE!r}, "
                         f"got {text!r}") from None
    return calendar.timegm(whole.timetuple()) * 1_000_000_000 + int(frac.ljust(9, "0") or 0)


def read_timestamps_ns(path: Path, *, allow_repeats: bool = False) -> np.ndarray:
    """Read a KITTI ``timestamps.txt`` as int64 nanoseconds since the epoch [M].

    Timestamps must increase line by line; with ``allow_repeats`` equal neighbours are accepted
    (the unsynced OXTS logs repeat some), a decrease is always an error.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"timestamps file missing: {path}")
    lines = path.read_text().splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise ValueError(f"{path}: no timestamps")
    ns = np.array([_parse_timestamp_ns(line.strip(), path, k) for k, line in enumerate(lines, start=1)],
                  dtype=np.int64)
    step = np.diff(ns)
    bad = np.flatnonzero(step < 0 if allow_repeats else step <= 0)
    if bad.size:
        k = int(bad[0])
        raise ValueError(f"{path} line {k + 2}: timestamp {lines[k + 1].strip()!r} does not come after "
                         f"line {k + 1} ({lines[k].strip()!r}); timestamps must increase")
    return ns


def read_oxts_packet(path: Path) -> np.ndarray:
    """Read one OXTS packet file: a single line of the 30 fields of :data:`OXTS_FIELDS` -> float64 [30]."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"OXTS packet missing: {path}")
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    if len(lines) != 1:
        raise ValueError(f"{path}: expected one line with an OXTS packet, found {len(lines)}")
    fields = lines[0].split()
    if len(fields) != len(OXTS_FIELDS):
        raise ValueError(f"{path} line 1: expected {len(OXTS_FIELDS)} space-separated OXTS fields "
                         f"(lat lon alt ... velmode orimode), got {len(fields)}")
    out = np.empty(len(OXTS_FIELDS))
    for k, (name, text) in enumerate(zip(OXTS_FIELDS, fields, strict=True)):
        try:
            out[k] = float(text)
        except ValueError:
            raise ValueError(f"{path} line 1: OXTS field {k + 1} ({name}) is not a number: "
                             f"{text!r}") from None
    return out


# ---------------------------------------------------------------------------------------------------
# Calibration


def _rotation(values: np.ndarray, path: Path, key: str) -> np.ndarray:
    R = values.reshape(3, 3)
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
        raise ValueError(f"{path}: {key} is not a rotation matrix: {R.tolist()}")
    return R


def _rigid(path: Path) -> np.ndarray:
    data = read_calib_file(path, _RIGID_KEYS)
    T = np.eye(4)
    T[:3, :3] = _rotation(data["R"], path, "R")
    T[:3, 3] = data["T"]
    return T


def load_calibration(calib_dir: Path, width: int, height: int) -> KittiCalibration:
    """Read a recording day's three calibration files.

    Args:
        calib_dir: the DATE folder holding ``calib_cam_to_cam.txt``, ``calib_imu_to_velo.txt`` and
            ``calib_velo_to_cam.txt``.
        width, height: size of the rectified images in pixels (taken from the images themselves).
    """
    calib_dir = Path(calib_dir)
    cam_path = calib_dir / "calib_cam_to_cam.txt"
    cam = read_calib_file(cam_path, _CAM_TO_CAM_KEYS)
    P2 = cam["P_rect_02"].reshape(3, 4)
    P3 = cam["P_rect_03"].reshape(3, 4)
    # The rectified cameras differ by a pure x translation: camera i sits at -P_i[0,3] / fx.
    x2 = P2[0, 3] / P2[0, 0]
    baseline = x2 - P3[0, 3] / P3[0, 0]
    if not baseline > 0:
        raise ValueError(f"{cam_path}: P_rect_03 does not place cam3 to the right of cam2 "
                         f"(baseline {baseline} m from P_rect_02[0,3] and P_rect_03[0,3])")
    calib = Calibration(fx=float(P2[0, 0]), fy=float(P2[1, 1]), cx=float(P2[0, 2]), cy=float(P2[1, 2]),
                        baseline_m=float(baseline), width=int(width), height=int(height))
    T_rect = np.eye(4)
    T_rect[:3, :3] = _rotation(cam["R_rect_00"], cam_path, "R_rect_00")
    T2 = np.eye(4)
    T2[0, 3] = x2
    T_cam2_imu = T2 @ T_rect @ _rigid(calib_dir / "calib_velo_to_cam.txt") @ _rigid(
        calib_dir / "calib_imu_to_velo.txt")
    return KittiCalibration(calib=calib, T_cam2_imu=T_cam2_imu)


# ---------------------------------------------------------------------------------------------------
# Drive contents


def _frame_index(path: Path) -> int:
    if not path.stem.isdigit():
        raise ValueError(f"{path}: expected a frame-numbered file name such as 0000000042{path.suffix}")
    return int(path.stem)


def _list_frames(folder: Path, suffix: str, what: str) -> dict[int, Path]:
    """Frame index -> file for the numbered files of ``folder`` (sorted by index)."""
    if not folder.is_dir():
        raise FileNotFoundError(f"{what} folder missing: {folder}")
    files = {_frame_index(p): p for p in folder.glob(f"*{suffix}")}
    if not files:
        raise FileNotFoundError(f"no {what} files (*{suffix}) in {folder}")
    return dict(sorted(files.items()))


def _image_size(path: Path) -> tuple[int, int]:
    """(width, height) in pixels from the file header, without decoding the pixels."""
    try:
        with Image.open(path) as im:
            return im.size
    except (OSError, ValueError) as exc:
        raise ValueError(f"cannot read image {path}: {exc}") from None


def _read_rgb(path: Path, width: int, height: int) -> np.ndarray:
    """An 8-bit colour image [H, W, 3] uint8 RGB, checked against the expected size."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise (FileNotFoundError if not path.exists() else ValueError)(f"cannot read image {path}")
    if bgr.shape[:2] != (height, width):
        raise ValueError(f"image {path} is {bgr.shape[1]}x{bgr.shape[0]}, expected {width}x{height} "
                         f"like the first left image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _stereo_files(drive_dir: Path, report: Callable[[str], None] | None = None,
                  ) -> tuple[list[int], list[Path], list[Path]]:
    """The frames with both images; a frame with only one of them is skipped, with one warning."""
    left_dir, right_dir = drive_dir / "image_02" / "data", drive_dir / "image_03" / "data"
    left = _list_frames(left_dir, ".png", "left image (image_02)")
    right = _list_frames(right_dir, ".png", "right image (image_03)")
    frames = [i for i in left if i in right]
    only = {folder: sorted(set(a) - set(b)) for folder, a, b in ((right_dir, left, right), (left_dir, right, left))}
    lost = [f"{len(indices)} missing from {folder} (first frame {indices[0]:010d})"
            for folder, indices in only.items() if indices]
    if lost:
        _warn(report, f"{drive_dir}: {sum(map(len, only.values()))} frames have only one of their two "
                      f"images and are skipped ({'; '.join(lost)})")
    if not frames:
        raise FileNotFoundError(f"{left_dir} and {right_dir} share no frame number; no stereo pair to load")
    return frames, [left[i] for i in frames], [right[i] for i in frames]


def _warn(report: Callable[[str], None] | None, line: str) -> None:
    if report is None:
        warnings.warn(line, stacklevel=3)
    else:
        report(f"warning: {line}")


def _hold_ends(t: np.ndarray, values: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hold the first and last sample out to the first and last frame: the synced OXTS packet of a frame
    is a few ms off its image (check_stream_covers has allowed up to one frame interval)."""
    if t[0] > times[0]:
        t, values = np.r_[times[0], t], np.vstack([values[:1], values])
    if t[-1] < times[-1]:
        t, values = np.r_[t, times[-1]], np.vstack([values, values[-1:]])
    return t, values


def _sync_oxts(drive_dir: Path, frames: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """The synced OXTS packets of ``frames``: timestamps ns [N] and packets [N, 30]."""
    oxts_dir = drive_dir / "oxts"
    packets = _list_frames(oxts_dir / "data", ".txt", "OXTS packet (oxts/data)")
    missing = [i for i in frames if i not in packets]
    if missing:
        raise ValueError(f"{oxts_dir / 'data'}: fewer OXTS packets ({len(packets)}) than images "
                         f"({len(frames)}); no {missing[0]:010d}.txt for frame {missing[0]}")
    stamps_path = oxts_dir / "timestamps.txt"
    ns = read_timestamps_ns(stamps_path)
    if len(ns) <= frames[-1]:
        raise ValueError(f"{stamps_path}: {len(ns)} timestamps, fewer than the {frames[-1] + 1} images "
                         f"(frames 0..{frames[-1]})")
    return ns[frames], np.stack([read_oxts_packet(packets[i]) for i in frames])


def _extract_oxts(oxts_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """The unsynced (~100 Hz) OXTS log: timestamps ns [M] and packets [M, 30].

    The logs repeat a timestamp now and then; the repeated packet is dropped (the first is kept).
    """
    packets = _list_frames(oxts_dir / "data", ".txt", "unsynced OXTS packet")
    stamps_path = oxts_dir / "timestamps.txt"
    ns = read_timestamps_ns(stamps_path, allow_repeats=True)
    if len(ns) != len(packets) or list(packets) != list(range(len(packets))):
        raise ValueError(f"{stamps_path}: {len(ns)} timestamps for {len(packets)} packets numbered "
                         f"{next(iter(packets))}..{next(reversed(packets))} in {oxts_dir / 'data'}; "
                         f"pass oxts='sync' to use the 10 Hz synced stream instead")
    keep = np.concatenate([[True], np.diff(ns) > 0])
    values = np.stack([read_oxts_packet(p) for p, k in zip(packets.values(), keep, strict=True) if k])
    return ns[keep], values


def _poses_from_oxts(packets: np.ndarray, T_cam2_imu: np.ndarray) -> Poses:
    """Rectified-cam2-to-world poses from OXTS packets [N, 30], as pykitti builds ``T_w_imu``.

    The world frame is East-North-Up with its origin at the first packet; positions come from a
    Mercator projection scaled by the first latitude, rotations from yaw-pitch-roll (Rz Ry Rx).
    """
    earth_radius_m = 6378137.0
    lat, lon, alt = packets[:, 0], packets[:, 1], packets[:, 2]
    scale = np.cos(np.deg2rad(lat[0]))
    t = np.stack([scale * np.deg2rad(lon) * earth_radius_m,
                  scale * earth_radius_m * np.log(np.tan(np.deg2rad(90.0 + lat) / 2.0)),
                  alt], axis=1)
    R_w_imu = Rotation.from_euler("ZYX", packets[:, [5, 4, 3]]).as_matrix()
    T_imu_cam2 = np.linalg.inv(T_cam2_imu)
    R = R_w_imu @ T_imu_cam2[:3, :3]
    p = (t - t[0]) + R_w_imu @ T_imu_cam2[:3, 3]
    return Poses(p=p, R=R)


def _depth_files(depth_dir: Path, frames: list[int], width: int, height: int) -> dict[int, Path]:
    """Frame index -> annotated depth PNG, each checked (from its header) for size and bit depth."""
    folder = Path(depth_dir) / "proj_depth" / "groundtruth" / "image_02"
    files = _list_frames(folder, ".png", "depth annotation")
    known = set(frames)
    for index, path in files.items():
        if index not in known:
            raise ValueError(f"depth annotation {path} has no matching left image {index:010d}.png")
        with Image.open(path) as im:
            size, mode = im.size, im.mode
        if size != (width, height):
            raise ValueError(f"depth annotation {path} is {size[0]}x{size[1]}, expected {width}x{height} "
                             f"like the images")
        if not mode.startswith("I"):
            raise ValueError(f"depth annotation {path} has PIL mode {mode!r}, expected a 16-bit "
                             f"single-channel PNG (depth in m x 256)")
    return files


def _read_disparity(path: Path | None, calib: Calibration) -> np.ndarray:
    """GT disparity [H, W] float32 px = fx B / depth from a uint16 depth*256 PNG; 0 = invalid or absent."""
    shape = (calib.height, calib.width)
    if path is None:
        return np.zeros(shape, dtype=np.float32)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"cannot read depth annotation {path}")
    if raw.dtype != np.uint16 or raw.shape != shape:
        raise ValueError(f"depth annotation {path} is {raw.dtype} {raw.shape}, expected uint16 {shape}")
    depth_m = raw.astype(np.float64) / 256.0
    with np.errstate(divide="ignore"):
        disparity = np.where(raw > 0, calib.fx * calib.baseline_m / depth_m, 0.0)
    return disparity.astype(np.float32)


# ---------------------------------------------------------------------------------------------------
# Public loaders


def load(drive_dir: Path | str, depth_dir: Path | str | None = None, *, oxts: str = "auto",
         restrict_to_gt: bool = True, report: Callable[[str], None] | None = None) -> Sequence:
    """Load a KITTI raw sync drive, with ground-truth disparity when ``depth_dir`` is given.

    Args:
        drive_dir: the ``DATE_drive_NNNN_sync`` folder; the calibration files are in its parent.
        depth_dir: that drive's folder in the depth annotations
            (``data_depth_annotated/{train,val}/DATE_drive_NNNN_sync``), or None.
        oxts: gyro source: ``"auto"`` uses the unsynced ~100 Hz log of the sibling
            ``DATE_drive_NNNN_extract/oxts`` when it exists and the 10 Hz synced packets otherwise;
            ``"extract"`` requires the 100 Hz log, ``"sync"`` always uses the synced packets.
        restrict_to_gt: with ``depth_dir``, keep only the frames that have an annotation (the
            annotations skip the first and last 5 frames of each drive), as the paper evaluates;
            False keeps every frame and gives frames without annotation an all-invalid (0) disparity.
        report: called with each warning line (default: :func:`warnings.warn`): a frame with only one
            of its two images is skipped, with one warning that counts them.
    Returns:
        A :class:`Sequence` with lazily read images [N, H, W, 3] uint8 (not padded), times [N] s
        since frame 0000000000, the cam2/cam3 calibration, disparity [N, H, W] float32 px (0 =
        invalid) or None, the gyro in the rectified cam2 frame, cam2-to-world poses from the synced
        OXTS packets, and ``extras["frame_index"]`` [N] (KITTI frame numbers) and
        ``extras["kitti_calibration"]`` (:class:`KittiCalibration`).
    """
    drive_dir = Path(drive_dir)
    if oxts not in ("auto", "extract", "sync"):
        raise ValueError(f"oxts must be 'auto', 'extract' or 'sync', got {oxts!r}")
    if not drive_dir.is_dir():
        raise FileNotFoundError(f"KITTI drive folder missing: {drive_dir}")
    frames, left_files, right_files = _stereo_files(drive_dir, report)
    width, height = _image_size(left_files[0])
    kcal = load_calibration(drive_dir.parent, width, height)

    stamps_path = drive_dir / "image_02" / "timestamps.txt"
    image_ns = read_timestamps_ns(stamps_path)
    if len(image_ns) <= frames[-1]:
        raise ValueError(f"{stamps_path}: {len(image_ns)} timestamps, fewer than the {frames[-1] + 1} images "
                         f"(frames 0..{frames[-1]})")
    t0_ns = int(image_ns[0])
    times = (image_ns[frames] - t0_ns) / 1e9

    sync_ns, sync_packets = _sync_oxts(drive_dir, frames)
    extract_dir = drive_dir.parent / drive_dir.name.replace("_sync", "_extract") / "oxts"
    if oxts == "extract" or (oxts == "auto" and (extract_dir / "data").is_dir()):
        gyro_ns, gyro_packets, source = (*_extract_oxts(extract_dir), extract_dir)
    else:
        gyro_ns, gyro_packets, source = sync_ns, sync_packets, drive_dir / "oxts"
    t_gyro = (gyro_ns - t0_ns) / 1e9
    check_stream_covers(t_gyro, times, source, what="OXTS stream")
    omega_cam = gyro_packets[:, _WX:_WX + 3] @ kcal.R_cam2_imu.T
    t_gyro, omega_cam = _hold_ends(t_gyro, omega_cam, times)
    poses = _poses_from_oxts(sync_packets, kcal.T_cam2_imu)

    keep = np.arange(len(frames))
    depth_paths: list[Path | None] | None = None
    if depth_dir is not None:
        depth = _depth_files(Path(depth_dir), frames, width, height)
        if restrict_to_gt:
            keep = np.array([k for k, i in enumerate(frames) if i in depth])
        depth_paths = [depth.get(frames[k]) for k in keep]

    shape = (height, width, 3)
    left = LazyFrames(lambda k: _read_rgb(left_files[keep[k]], width, height), len(keep), shape, np.uint8)
    right = LazyFrames(lambda k: _read_rgb(right_files[keep[k]], width, height), len(keep), shape, np.uint8)
    disparity = None
    if depth_paths is not None:
        disparity = LazyFrames(lambda k: _read_disparity(depth_paths[k], kcal.calib), len(keep),
                               (height, width), np.float32)
    times = times[keep]
    gyro = GyroStream(t_gyro, omega_cam).crop(float(times[0]), float(times[-1]))
    return Sequence(left=left, right=right, times=times, calib=kcal.calib, disparity=disparity, gyro=gyro,
                    poses=poses[keep], name=drive_dir.name,
                    extras={"frame_index": np.asarray(frames)[keep], "kitti_calibration": kcal,
                            "gyro_source": str(source)})


def paper_val_split(raw_root: Path | str, depth_root: Path | str) -> list[DriveSegment]:
    """The paper's KITTI validation sequences: every drive of ``depth_root/val``, lazily loadable.

    Drives 2011_09_26_drive_0036 and 2011_10_03_drive_0047 are cut into two segments at positions
    396 and 413 of their sorted ground-truth frames (:data:`PAPER_VAL_SPLITS`), as the public
    evaluation code does; segment names get ``_part1`` / ``_part2``. A full download holds the 13
    drives of :data:`PAPER_VAL_DRIVES`. Nothing is read until :meth:`DriveSegment.load`, so a caller
    can skip a broken drive and report it.

    Args:
        raw_root: the KITTI raw root holding ``DATE/DATE_drive_NNNN_sync``.
        depth_root: the ``data_depth_annotated`` folder holding ``val/DATE_drive_NNNN_sync``.
    """
    val_dir = Path(depth_root) / "val"
    if not val_dir.is_dir():
        raise FileNotFoundError(f"KITTI depth validation folder missing: {val_dir}")
    segments: list[DriveSegment] = []
    for depth_dir in sorted(p for p in val_dir.iterdir() if p.is_dir()):
        match = _DRIVE_NAME.match(depth_dir.name)
        if match is None:
            raise ValueError(f"{depth_dir}: expected a drive folder named like 2011_09_26_drive_0002_sync")
        drive_dir = Path(raw_root) / match.group(1) / depth_dir.name
        cut = PAPER_VAL_SPLITS.get(depth_dir.name)
        if cut is None:
            segments.append(DriveSegment(depth_dir.name, drive_dir, depth_dir, slice(None)))
        else:
            segments.append(DriveSegment(f"{depth_dir.name}_part1", drive_dir, depth_dir, slice(0, cut)))
            segments.append(DriveSegment(f"{depth_dir.name}_part2", drive_dir, depth_dir, slice(cut, None)))
    if not segments:
        raise FileNotFoundError(f"no drive folders in {val_dir}")
    return segments
