"""EuRoC MAV / ASL-format recordings (``mav0/``), rectified with OpenCV into a :class:`Sequence`.

Layout (the ASL data-set format)::

    mav0/cam0/data.csv        "#timestamp [ns],filename", one row per image
    mav0/cam0/data/*.png      8-bit grayscale, distorted (EuRoC: 752x480, radial-tangential)
    mav0/cam0/sensor.yaml     T_BS, resolution, camera_model, intrinsics, distortion_*
    mav0/cam1/...             the right camera, likewise
    mav0/imu0/data.csv        "#timestamp [ns],w_RS_S_x [rad s^-1],...,a_RS_S_z [m s^-2]" (200 Hz)
    mav0/imu0/sensor.yaml     T_BS of the IMU (identity in EuRoC)
    mav0/state_groundtruth_estimate0/data.csv   "#timestamp, p_RS_R_x [m], ..., q_RS_w [], q_RS_x [], ..."

``T_BS`` maps sensor coordinates to body coordinates. The pair is rectified with
``cv2.stereoRectify`` (alpha=0: only valid pixels, same image size) from cam0 to cam1; the
returned images are the rectified views as RGB uint8 (gray replicated), read lazily and not padded.
The gyro ``w_RS_S`` is rotated into the rectified left-camera frame, ``R1 R_BS0^T R_BS_imu w``.
Times are seconds since the first returned frame, from the integer nanosecond clock shared by all
sensors.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from scipy.spatial.transform import Rotation, Slerp

from mipstereo.data.sequence import Calibration, GyroStream, LazyFrames, Poses, Sequence, check_stream_covers

__all__ = ["EurocCamera", "StereoRectification", "read_sensor_yaml", "read_camera", "stereo_rectification",
           "rectification_from_projections", "read_imu_extrinsic", "gyro_to_rectified", "load"]

_DISTORTION_MODELS = ("radial-tangential", "radtan")


@dataclass(frozen=True)
class EurocCamera:
    """One camera's sensor.yaml: K [3, 3] px, D [4] or [5] (k1, k2, p1, p2[, k3]), T_BS [4, 4]."""

    K: np.ndarray
    D: np.ndarray
    T_BS: np.ndarray
    width: int
    height: int
    path: Path


@dataclass(frozen=True)
class StereoRectification:
    """The output of ``cv2.stereoRectify`` for a cam0/cam1 pair and the cam0/cam1 remap tables.

    R1, R2: [3, 3] rotate unrectified cam0 / cam1 coordinates into the rectified frames.
    P1, P2: [3, 4] rectified projections; ``P2[0, 3] = -fx * baseline``.
    maps: ((map_x, map_y) of cam0, (map_x, map_y) of cam1), each [H, W] float32.
    """

    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    maps: tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
    calib: Calibration

    def rectify(self, camera: int, image: np.ndarray) -> np.ndarray:
        """Rectify a raw image [H, W] (or [H, W, C]) of camera 0 or 1 (bilinear, black outside)."""
        map_x, map_y = self.maps[camera]
        return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


# ---------------------------------------------------------------------------------------------------
# File parsers


class _SensorYamlLoader(yaml.SafeLoader):
    """Safe loader that also reads OpenCV's ``!!opencv-matrix`` mappings (some ASL exports use them)."""


_SensorYamlLoader.add_constructor("tag:yaml.org,2002:opencv-matrix",
                                  lambda loader, node: loader.construct_mapping(node, deep=True))


def read_sensor_yaml(path: Path) -> dict[str, Any]:
    """Read an ASL ``sensor.yaml``; a leading OpenCV ``%YAML:1.0`` directive (not YAML 1.1) is dropped."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"sensor.yaml missing: {path}")
    lines = path.read_text().splitlines()
    if lines and lines[0].lstrip().startswith("%YAML"):
        lines[0] = ""  # keep the line numbers of YAML errors right
    try:
        data = yaml.load("\n".join(lines), Loader=_SensorYamlLoader)  # a SafeLoader subclass
    except yaml.YAMLError as exc:
        from mipstereo.data.yaml_errors import yaml_error_line

        raise ValueError(yaml_error_line(path, exc)) from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping of sensor fields, got {type(data).__name__}")
    return data


def _numbers(data: dict[str, Any], key: str, counts: tuple[int, ...], path: Path,
             expected: str) -> np.ndarray:
    if key not in data:
        raise ValueError(f"{path}: missing key {key!r} (expected {expected})")
    try:
        values = np.asarray(data[key], dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise ValueError(f"{path}: {key} must be a list of numbers ({expected}), got {data[key]!r}") from None
    if values.size not in counts or not np.all(np.isfinite(values)):
        raise ValueError(f"{path}: {key} must hold {' or '.join(map(str, counts))} finite numbers "
                         f"({expected}), got {data[key]!r}")
    return values


def _t_bs(data: dict[str, Any], path: Path) -> np.ndarray:
    """The sensor-to-body transform [4, 4] of a sensor.yaml, checked to be rigid."""
    block = data.get("T_BS")
    if not isinstance(block, dict):
        raise ValueError(f"{path}: missing key 'T_BS' (expected rows: 4, cols: 4, data: [16 numbers])")
    T = _numbers(block, "data", (16,), path, "T_BS data: 16 numbers, row-major 4x4").reshape(4, 4)
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0 or \
            not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{path}: T_BS is not a rigid transform: {T.tolist()}")
    return T


def read_camera(path: Path) -> EurocCamera:
    """Read a camera's sensor.yaml (pinhole, radial-tangential)."""
    path = Path(path)
    data = read_sensor_yaml(path)
    for key, allowed in (("camera_model", ("pinhole",)), ("distortion_model", _DISTORTION_MODELS)):
        if key not in data:
            raise ValueError(f"{path}: missing key {key!r} (expected one of {allowed})")
        if data[key] not in allowed:
            raise ValueError(f"{path}: {key} {data[key]!r} is not supported (expected one of {allowed})")
    fu, fv, cu, cv = _numbers(data, "intrinsics", (4,), path, "[fu, fv, cu, cv]")
    D = _numbers(data, "distortion_coefficients", (4, 5), path, "[k1, k2, p1, p2]")
    width, height = _numbers(data, "resolution", (2,), path, "[width, height]")
    if fu <= 0 or fv <= 0 or width < 1 or height < 1:
        raise ValueError(f"{path}: focal lengths and resolution must be positive, got intrinsics "
                         f"{data['intrinsics']} and resolution {data['resolution']}")
    K = np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])
    return EurocCamera(K=K, D=D, T_BS=_t_bs(data, path), width=int(width), height=int(height), path=path)


def _read_csv(path: Path, n_columns: int, header: str) -> tuple[np.ndarray, list[list[str]], list[int]]:
    """Rows of an ASL ``data.csv``: ns timestamps [M] int64 (strictly increasing), the other fields of
    each row as strings, and each row's line number. ``#`` lines are headers."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"data.csv missing: {path}")
    stamps: list[int] = []
    rows: list[list[str]] = []
    line_nos: list[int] = []
    for line_no, line in enumerate(path.read_text().splitlines(), start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        fields = [f.strip() for f in text.split(",")]
        if len(fields) != n_columns:
            raise ValueError(f"{path} line {line_no}: expected {n_columns} comma-separated values "
                             f"({header}), got {len(fields)}: {text!r}")
        try:
            ns = int(fields[0])
        except ValueError:
            raise ValueError(f"{path} line {line_no}: timestamp {fields[0]!r} is not an integer "
                             f"number of nanoseconds") from None
        if stamps and ns <= stamps[-1]:
            raise ValueError(f"{path} line {line_no}: timestamp {ns} ns does not come after "
                             f"{stamps[-1]} ns (line {line_nos[-1]}); timestamps must increase")
        stamps.append(ns)
        rows.append(fields[1:])
        line_nos.append(line_no)
    if not stamps:
        raise ValueError(f"{path}: no data rows")
    return np.array(stamps, dtype=np.int64), rows, line_nos


def _read_float_csv(path: Path, n_columns: int, header: str) -> tuple[np.ndarray, np.ndarray]:
    """ns [M] and the remaining columns as float64 [M, n_columns - 1]."""
    ns, rows, line_nos = _read_csv(path, n_columns, header)
    values = np.empty((len(rows), n_columns - 1))
    for k, (row, line_no) in enumerate(zip(rows, line_nos, strict=True)):
        try:
            values[k] = [float(v) for v in row]
        except ValueError:
            raise ValueError(f"{path} line {line_no}: expected numbers ({header}), got {row!r}") from None
    if not np.all(np.isfinite(values)):
        k = int(np.argmax(~np.all(np.isfinite(values), axis=1)))
        raise ValueError(f"{path} line {line_nos[k]}: non-finite value in {rows[k]!r}")
    return ns, values


def _camera_frames(cam_dir: Path) -> tuple[dict[int, Path], list[tuple[int, Path]]]:
    """ns -> image file of one camera, from its data.csv, and the (line, file) of each listed image that
    is not there (published excerpts list frames they do not ship: those frames are skipped)."""
    csv = cam_dir / "data.csv"
    ns, rows, line_nos = _read_csv(csv, 2, "#timestamp [ns],filename")
    frames: dict[int, Path] = {}
    missing: list[tuple[int, Path]] = []
    for t, (name,), line_no in zip(ns, rows, line_nos, strict=True):
        image = cam_dir / "data" / name
        if image.is_file():
            frames[int(t)] = image
        else:
            missing.append((line_no, image))
    return frames, missing


def _warn(report: Callable[[str], None] | None, line: str) -> None:
    if report is None:
        warnings.warn(line, stacklevel=3)
    else:
        report(f"warning: {line}")


# ---------------------------------------------------------------------------------------------------
# Geometry


def stereo_rectification(cam0: EurocCamera, cam1: EurocCamera) -> StereoRectification:
    """Rectify cam0 (left) and cam1 (right) with ``cv2.stereoRectify`` (alpha=0, zero disparity at
    infinity) and build both cameras' remap tables."""
    if (cam0.width, cam0.height) != (cam1.width, cam1.height):
        raise ValueError(f"{cam0.path} and {cam1.path}: resolutions differ "
                         f"({cam0.width}x{cam0.height} vs {cam1.width}x{cam1.height})")
    size = (cam0.width, cam0.height)
    T_c1_c0 = np.linalg.inv(cam1.T_BS) @ cam0.T_BS  # cam0 coordinates -> cam1 coordinates
    # OpenCV 5 insists on T as a [3, 1] column.
    R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(cam0.K, cam0.D, cam1.K, cam1.D, size,
                                                np.ascontiguousarray(T_c1_c0[:3, :3]),
                                                T_c1_c0[:3, 3].reshape(3, 1).copy(),
                                                flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    if abs(P2[1, 3]) > 1e-9 * abs(P2[0, 0]):
        raise ValueError(f"{cam0.path}, {cam1.path}: the cameras are stacked vertically "
                         f"(T_BS baselines); only left/right stereo is supported")
    if not P2[0, 3] < 0:
        raise ValueError(f"{cam1.path}: cam1 is not to the right of cam0 (T_BS of both cameras); "
                         f"the left camera must be cam0")
    return rectification_from_projections((cam0.K, cam0.D, R1, P1), (cam1.K, cam1.D, R2, P2), size)


def rectification_from_projections(left: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
                                   right: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
                                   size: tuple[int, int]) -> StereoRectification:
    """Remap tables and the rectified calibration from each camera's (K [3, 3], D [k], R [3, 3],
    P [3, 4]) -- the output of ``cv2.stereoRectify``, or the K, D, R, P of a ROS CameraInfo pair.

    ``size`` is (width, height) px. The baseline is ``-P2[0, 3] / P2[0, 0]`` (m).
    """
    (K1, D1, R1, P1), (K2, D2, R2, P2) = left, right
    maps = tuple(cv2.initUndistortRectifyMap(K, D, R, P, size, cv2.CV_32FC1)
                 for K, D, R, P in ((K1, D1, R1, P1), (K2, D2, R2, P2)))
    calib = Calibration(fx=float(P1[0, 0]), fy=float(P1[1, 1]), cx=float(P1[0, 2]), cy=float(P1[1, 2]),
                        baseline_m=float(-P2[0, 3] / P2[0, 0]), width=int(size[0]), height=int(size[1]))
    return StereoRectification(R1=R1, R2=R2, P1=P1, P2=P2, maps=maps, calib=calib)  # type: ignore[arg-type]


def read_imu_extrinsic(mav0: Path) -> np.ndarray:
    """T_BS [4, 4] of ``mav0/imu0/sensor.yaml`` (the identity when the file is absent, as in EuRoC)."""
    imu_yaml = Path(mav0) / "imu0" / "sensor.yaml"
    return _t_bs(read_sensor_yaml(imu_yaml), imu_yaml) if imu_yaml.is_file() else np.eye(4)


def gyro_to_rectified(rect: StereoRectification, cam0: EurocCamera, T_BS_imu: np.ndarray) -> np.ndarray:
    """The rotation [3, 3] taking IMU-frame rates into the rectified left-camera frame,
    ``R1 R_BS0^T R_BS_imu``."""
    return rect.R1 @ cam0.T_BS[:3, :3].T @ T_BS_imu[:3, :3]


def _read_gray(path: Path, width: int, height: int) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise (FileNotFoundError if not path.exists() else ValueError)(f"cannot read image {path}")
    if image.shape != (height, width):
        raise ValueError(f"image {path} is {image.shape[1]}x{image.shape[0]}, expected {width}x{height} "
                         f"(resolution in sensor.yaml)")
    return image


def _rectified_rgb(rect: StereoRectification, camera: int, path: Path) -> np.ndarray:
    """A rectified view [H, W, 3] uint8, the gray image replicated into the three channels."""
    gray = _read_gray(path, rect.calib.width, rect.calib.height)
    return cv2.cvtColor(rect.rectify(camera, gray), cv2.COLOR_GRAY2RGB)


_GT_HEADER = "#timestamp, p_RS_R_x [m], ..., q_RS_w [], q_RS_x [], ..., b_a_RS_S_z [m s^-2]"


def _groundtruth_poses(gt_dir: Path, ns: np.ndarray, values: np.ndarray, frame_ns: np.ndarray,
                       cam0: EurocCamera, rect: StereoRectification) -> Poses:
    """Rectified-left-camera-to-world poses at the frame times [N] from the ground-truth rows
    (``ns`` [G], ``values`` [G, 16]): linear in position, Slerp in rotation, and
    T_W_cam = T_W_S inv(T_BS_gt) T_BS0 R1^T, with S the ground-truth sensor (the body in EuRoC)."""
    csv = gt_dir / "data.csv"
    t0_ns = int(frame_ns[0])
    t = (ns - t0_ns) / 1e9
    t_frames = (frame_ns - t0_ns) / 1e9
    q_wxyz = values[:, 3:7]
    norms = np.linalg.norm(q_wxyz, axis=1)
    if np.any(np.abs(norms - 1) > 1e-2):
        k = int(np.argmax(np.abs(norms - 1)))
        raise ValueError(f"{csv}: quaternion at {ns[k]} ns has norm {norms[k]:.4f}, expected 1")
    R_W_S = Slerp(t, Rotation.from_quat(q_wxyz[:, [1, 2, 3, 0]]))(t_frames).as_matrix()
    p_W_S = np.stack([np.interp(t_frames, t, values[:, k]) for k in range(3)], axis=1)
    T_BS_gt = _t_bs(read_sensor_yaml(gt_dir / "sensor.yaml"), gt_dir / "sensor.yaml") \
        if (gt_dir / "sensor.yaml").is_file() else np.eye(4)
    T_S_cam0 = np.linalg.inv(T_BS_gt) @ cam0.T_BS  # cam0 coordinates -> ground-truth sensor coordinates
    R = R_W_S @ T_S_cam0[:3, :3] @ rect.R1.T
    p = p_W_S + R_W_S @ T_S_cam0[:3, 3]
    return Poses(p=p, R=R)


# ---------------------------------------------------------------------------------------------------
# Loader


def load(mav0_dir: Path | str, *, crop_to_groundtruth: bool = True,
         report: Callable[[str], None] | None = None) -> Sequence:
    """Load a EuRoC/ASL ``mav0`` folder as a rectified stereo sequence.

    Frames are the timestamps present in both cam0 and cam1 (a frame missing from either camera is
    dropped). With ground truth (``state_groundtruth_estimate0``) and ``crop_to_groundtruth`` the
    sequence is cut to the frames inside the ground-truth time span (in MH_01 it starts ~1 s after
    the cameras) and gets one pose per frame; with ``crop_to_groundtruth=False`` every frame is kept
    and poses are attached only when the ground truth spans all of them.

    Images listed in a ``data.csv`` but not on disk (published excerpts ship such lists) drop their
    frames, with one warning that counts them. An empty ground-truth csv is like an absent one: no
    poses, with a warning; ``extras["poses_missing"]`` then says why, for the priors that need poses.

    Args:
        mav0_dir: the ``mav0`` folder.
        report: called with each warning line (default: :func:`warnings.warn`).
    Returns:
        A :class:`Sequence`: rectified images [N, H, W, 3] uint8 (lazy), times [N] s since the
        first frame, the rectified calibration (P1, baseline from P2), the gyro (imu0, when
        present) in the rectified left-camera frame, poses (rectified left camera to world) or None,
        and ``extras["timestamps_ns"]`` [N] int64, ``extras["rectification"]``
        (:class:`StereoRectification`).
    """
    mav0 = Path(mav0_dir)
    if not mav0.is_dir():
        raise FileNotFoundError(f"mav0 folder missing: {mav0}")
    cam0, cam1 = (read_camera(mav0 / f"cam{k}" / "sensor.yaml") for k in (0, 1))
    rect = stereo_rectification(cam0, cam1)
    (left_files, left_missing), (right_files, right_missing) = (_camera_frames(mav0 / f"cam{k}") for k in (0, 1))
    if left_missing or right_missing:
        lost = [(f"cam{k}/data.csv", n, first) for k, (n, first) in
                enumerate(((len(left_missing), left_missing[:1]), (len(right_missing), right_missing[:1]))) if n]
        _warn(report, f"{mav0}: {len(left_missing) + len(right_missing)} listed images are missing, their "
                      "frames skipped (" + "; ".join(f"{csv}: {n}, first {first[0][1].name} on line {first[0][0]}"
                                                     for csv, n, first in lost) + ")")
    frame_ns = np.array(sorted(set(left_files) & set(right_files)), dtype=np.int64)
    if frame_ns.size == 0:
        raise ValueError(f"{mav0 / 'cam0' / 'data.csv'} and {mav0 / 'cam1' / 'data.csv'} share no timestamp "
                         f"with an image on disk; cannot pair the stereo images")

    gt_dir = mav0 / "state_groundtruth_estimate0"
    gt_csv = gt_dir / "data.csv"
    poses = None
    poses_missing = f"{gt_csv} is absent" if not gt_csv.is_file() else None
    if gt_csv.is_file() and not _has_data_rows(gt_csv):
        poses_missing = f"{gt_csv} has no data rows"
    if poses_missing is not None:
        _warn(report, f"{poses_missing}: loading without ground-truth poses")
    if poses_missing is None:
        gt_ns, gt_values = _read_float_csv(gt_dir / "data.csv", 17, _GT_HEADER)
        inside = (frame_ns >= gt_ns[0]) & (frame_ns <= gt_ns[-1])
        if crop_to_groundtruth:
            if not inside.any():
                raise ValueError(f"{gt_dir / 'data.csv'}: the ground truth ({gt_ns[0]}..{gt_ns[-1]} ns) "
                                 f"overlaps no stereo frame; pass crop_to_groundtruth=False to load the "
                                 f"frames without poses")
            frame_ns = frame_ns[inside]
        if inside.all() or crop_to_groundtruth:
            poses = _groundtruth_poses(gt_dir, gt_ns, gt_values, frame_ns, cam0, rect)
    t0_ns = int(frame_ns[0])
    times = (frame_ns - t0_ns) / 1e9

    gyro = None
    imu_csv = mav0 / "imu0" / "data.csv"
    if imu_csv.is_file():
        imu_ns, imu = _read_float_csv(imu_csv, 7, "#timestamp [ns],w_RS_S_x [rad s^-1],...,a_RS_S_z [m s^-2]")
        R_rect_imu = gyro_to_rectified(rect, cam0, read_imu_extrinsic(mav0))
        t_imu = (imu_ns - t0_ns) / 1e9
        check_stream_covers(t_imu, times, imu_csv, slack_single_frame_s=0.05)
        gyro = GyroStream(t_imu, imu[:, :3] @ R_rect_imu.T).crop(float(times[0]), float(times[-1]))

    lefts = [left_files[int(t)] for t in frame_ns]
    rights = [right_files[int(t)] for t in frame_ns]
    shape = (rect.calib.height, rect.calib.width, 3)
    left = LazyFrames(lambda k: _rectified_rgb(rect, 0, lefts[k]), len(lefts), shape, np.uint8)
    right = LazyFrames(lambda k: _rectified_rgb(rect, 1, rights[k]), len(rights), shape, np.uint8)
    return Sequence(left=left, right=right, times=times, calib=rect.calib, gyro=gyro, poses=poses,
                    name=mav0.parent.name or mav0.name,
                    extras={"timestamps_ns": frame_ns, "rectification": rect,
                            **({"poses_missing": poses_missing} if poses is None and poses_missing else {})})


def _has_data_rows(csv: Path) -> bool:
    """Whether an ASL csv holds a line that is neither blank nor a ``#`` header."""
    with open(csv, encoding="utf-8", errors="replace") as stream:
        return any(line.strip() and not line.lstrip().startswith("#") for line in stream)
