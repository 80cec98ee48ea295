"""ROS 1 bags, ROS 2 bags (sqlite3 or MCAP) and bare ``.mcap`` files as a :class:`Sequence`.

Read with the pure-Python ``rosbags`` package; no ROS install is needed.

- **Images**: ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8, mono16, bayer_*8/16) and
  ``sensor_msgs/CompressedImage`` (jpeg, png), returned as RGB uint8 [H, W, 3]. Frames are read
  lazily: opening a bag indexes each image message's header stamp and bag position, and a frame is
  decoded when it is read, so a long recording costs a few bytes per frame until then.
- **Pairing**: left and right images are paired by header stamp (not receive time) within
  ``pair_tolerance_s`` (default: a quarter of the median left frame interval); unpaired frames
  are dropped and counted. Frame times are the left header stamps, in seconds since the first pair.
- **Calibration**: from the ``sensor_msgs/CameraInfo`` of both cameras (K, D, R, P). Raw images
  (a topic without a ``rect`` part in its name, as ``image_rect`` has, whose CameraInfo has
  non-zero D, or R other than the identity) are rectified with OpenCV from K, D, R, P, as
  ``image_proc`` does; the baseline is
  ``-P_right[0, 3] / P_right[0, 0]``. Bags without CameraInfo (EuRoC's) take ``calib=``: a EuRoC
  ``mav0`` folder (``cam0/sensor.yaml``, ``cam1/sensor.yaml``, ``imu0/sensor.yaml``; rectified as
  :mod:`mipstereo.data.euroc` does) or a folder-format ``calib.yaml`` (images already rectified).
- **Gyro**: ``sensor_msgs/Imu`` angular velocity by header stamp, rotated into the rectified left
  camera frame by, in this order: ``imu_to_camera`` (a rotation [3, 3] the caller gives, IMU to
  unrectified left camera), the ``calib=`` mav0 folder's T_BS matrices, ``/tf_static`` (the
  transform from the Imu's ``frame_id`` to the left image's ``frame_id``), else the identity.
  ``extras["gyro_extrinsic"]`` says which was used.
- **Ground truth**: a ``stereo_msgs/DisparityImage`` topic (paired with the left stamps; frames
  without one get an all-invalid map; values below ``min_disparity`` are invalid).

Errors name the bag, the topic and the frame: a missing topic lists the bag's topics of the
right type, an unsupported encoding names the encodings that are, and a truncated bag is read up
to where it breaks (the report says at which message and time it stopped).
"""

from __future__ import annotations

import re
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mipstereo.data import euroc
from mipstereo.data.sequence import Calibration, GyroStream, LazyFrames, Sequence, check_stream_covers

__all__ = ["BagTopics", "TopicInfo", "is_bag", "list_topics", "discover", "load", "decode_image",
           "IMAGE_TYPE", "COMPRESSED_TYPE", "CAMERA_INFO_TYPE", "IMU_TYPE", "DISPARITY_TYPE"]

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
IMU_TYPE = "sensor_msgs/msg/Imu"
DISPARITY_TYPE = "stereo_msgs/msg/DisparityImage"
TF_TYPE = "tf2_msgs/msg/TFMessage"
IMAGE_TYPES = (IMAGE_TYPE, COMPRESSED_TYPE)
# encoding -> (numpy dtype, channels, cv2 conversion to RGB or None for grey/RGB as stored)
_ENCODINGS: dict[str, tuple[str, int, int | None]] = {
    "mono8": ("uint8", 1, cv2.COLOR_GRAY2RGB), "8UC1": ("uint8", 1, cv2.COLOR_GRAY2RGB),
    "mono16": ("uint16", 1, cv2.COLOR_GRAY2RGB), "16UC1": ("uint16", 1, cv2.COLOR_GRAY2RGB),
    "rgb8": ("uint8", 3, None), "bgr8": ("uint8", 3, cv2.COLOR_BGR2RGB), "8UC3": ("uint8", 3, cv2.COLOR_BGR2RGB),
    "rgba8": ("uint8", 4, cv2.COLOR_RGBA2RGB), "bgra8": ("uint8", 4, cv2.COLOR_BGRA2RGB),
    "rgb16": ("uint16", 3, None), "bgr16": ("uint16", 3, cv2.COLOR_BGR2RGB),
    # OpenCV names Bayer patterns by the second row: ROS rggb is OpenCV's BG.
    "bayer_rggb8": ("uint8", 1, cv2.COLOR_BayerBG2RGB), "bayer_bggr8": ("uint8", 1, cv2.COLOR_BayerRG2RGB),
    "bayer_gbrg8": ("uint8", 1, cv2.COLOR_BayerGR2RGB), "bayer_grbg8": ("uint8", 1, cv2.COLOR_BayerGB2RGB),
    "bayer_rggb16": ("uint16", 1, cv2.COLOR_BayerBG2RGB), "bayer_bggr16": ("uint16", 1, cv2.COLOR_BayerRG2RGB),
    "bayer_gbrg16": ("uint16", 1, cv2.COLOR_BayerGR2RGB), "bayer_grbg16": ("uint16", 1, cv2.COLOR_BayerGB2RGB),
}
_REPAIR = {".bag": "`rosbag reindex` rebuilds a ROS 1 bag's index", ".mcap": "`mcap recover` rewrites an MCAP file",
           "": "`ros2 bag reindex` rebuilds a ROS 2 bag's metadata.yaml"}
_RECTIFIED_TOPIC = re.compile(r"(^|[/_])rect(ified)?($|[/_])")  # image_rect, image_rect_color, /rect/...
_PAIR_NAMES = (("left", "right"), ("cam0", "cam1"), ("infra1", "infra2"), ("image_0", "image_1"),
               ("camera_0", "camera_1"))


def is_bag(path: Path) -> bool:
    """A ROS 1 ``.bag`` file, a ``.mcap`` file, or a ROS 2 bag folder (``metadata.yaml`` inside)."""
    path = Path(path)
    if path.is_file():
        return path.suffix in (".bag", ".mcap")
    return path.is_dir() and (path / "metadata.yaml").is_file()


# --------------------------------------------------------------------------------------- reading


def _reader_errors() -> tuple[type[BaseException], ...]:
    """What reading a damaged bag can raise: rosbags' errors, and whatever its parsers meet in broken
    bytes (struct, int overflow, zstd/lz4, sqlite). Only calls into rosbags are guarded with these."""
    return (Exception,)


def _open_reader(path: Path) -> Any:
    """An open ``rosbags.highlevel.AnyReader``; rosbags' own errors become one-line ValueErrors."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    if not path.exists():
        raise FileNotFoundError(f"no such bag: {path}")
    if not is_bag(path):
        raise ValueError(f"{path} is not a bag (expected a .bag or .mcap file, or a ROS 2 bag folder with "
                         "metadata.yaml)")
    store = Stores.ROS1_NOETIC if path.suffix == ".bag" else Stores.ROS2_HUMBLE
    try:
        reader = AnyReader([path], default_typestore=get_typestore(store))
        reader.open()
    except _reader_errors() as error:
        raise ValueError(f"{path}: cannot open the bag, it is truncated or damaged ({_one_line(error)}); "
                         f"repair it first ({_REPAIR.get(path.suffix, _REPAIR[''])})") from None
    return reader


def _one_line(error: BaseException) -> str:
    cause, seen = error.__cause__ or error.__context__, 0
    while cause is not None and getattr(cause, "problem_mark", None) is None and seen < 8:
        cause, seen = cause.__cause__ or cause.__context__, seen + 1
    if cause is not None and getattr(cause, "problem_mark", None) is not None:
        # rosbags quotes the YAML parser's message of metadata.yaml, caret drawing and all
        from mipstereo.data.yaml_errors import yaml_error_line

        return yaml_error_line("metadata.yaml", cause)
    text = " ".join(str(error).split()) or type(error).__name__
    return text if len(text) < 300 else text[:297] + "..."


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag: its name, normalised message type and message count."""

    topic: str
    msgtype: str
    count: int


def list_topics(path: Path | str) -> list[TopicInfo]:
    """The bag's topics, sorted by name."""
    reader = _open_reader(Path(path))
    try:
        return _topics(reader)
    finally:
        reader.close()


def _topics(reader: Any) -> list[TopicInfo]:
    counts: dict[tuple[str, str], int] = {}
    for c in reader.connections:
        counts[(c.topic, c.msgtype)] = counts.get((c.topic, c.msgtype), 0) + int(c.msgcount)
    return [TopicInfo(t, m, n) for (t, m), n in sorted(counts.items())]


@dataclass(frozen=True)
class BagTopics:
    """The topics a sequence is read from; ``None`` = absent (or, as an argument, discover it)."""

    left: str | None = None
    right: str | None = None
    imu: str | None = None
    left_info: str | None = None
    right_info: str | None = None
    disparity: str | None = None


def discover(topics: list[TopicInfo], given: BagTopics = BagTopics()) -> BagTopics:
    """Fill the topics left out of ``given`` by type and name.

    The stereo pair is the first two image topics (Image preferred over CompressedImage) whose
    names differ only by left/right, cam0/cam1, infra1/infra2, image_0/image_1 or
    camera_0/camera_1; CameraInfo is ``<namespace of the image>/camera_info``; the IMU is the only
    Imu topic, or the first whose name holds "imu"; the disparity the first DisparityImage topic.
    """
    by_type: dict[str, list[str]] = {}
    for info in topics:
        by_type.setdefault(info.msgtype, []).append(info.topic)
    images = by_type.get(IMAGE_TYPE, []) + by_type.get(COMPRESSED_TYPE, [])
    left, right = given.left, given.right
    if left is None or right is None:
        pair = _find_pair(images, left, right)
        if pair is not None:
            left, right = pair
    infos = by_type.get(CAMERA_INFO_TYPE, [])
    imus = by_type.get(IMU_TYPE, [])
    imu = given.imu
    if imu is None and imus:
        imu = imus[0] if len(imus) == 1 else next((t for t in imus if "imu" in t.lower()), imus[0])
    disparity = given.disparity
    if disparity is None and by_type.get(DISPARITY_TYPE):
        disparity = by_type[DISPARITY_TYPE][0]
    return BagTopics(left=left, right=right, imu=imu,
                     left_info=given.left_info or _info_topic(left, infos),
                     right_info=given.right_info or _info_topic(right, infos), disparity=disparity)


def _find_pair(images: list[str], left: str | None, right: str | None) -> tuple[str, str] | None:
    for a, b in _PAIR_NAMES:
        for topic in images:
            if left is not None and topic != left or right is not None and _swap(topic, a, b) != right:
                continue
            if a in topic.lower() and (other := _swap(topic, a, b)) in images:
                return topic, other
    return None


def _swap(topic: str, a: str, b: str) -> str:
    index = topic.lower().rfind(a)
    return topic[:index] + (b.upper() if topic[index:index + len(a)].isupper() else b) + topic[index + len(a):]


def _info_topic(image_topic: str | None, infos: list[str]) -> str | None:
    if image_topic is None:
        return None
    namespace = image_topic.rsplit("/", 1)[0]
    candidates = [f"{namespace}/camera_info", f"{namespace.rsplit('/', 1)[0]}/camera_info"]
    return next((c for c in candidates if c in infos), None)


# ----------------------------------------------------------------------------------- the index


def _stamp_ns(message: Any) -> int:
    stamp = message.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


@dataclass
class _TopicIndex:
    """Per message of one topic: header stamp ns, bag time ns, and its ordinal among messages that
    share that bag time (so a message can be found again by a [t, t+1) time window)."""

    stamps: list[int] = field(default_factory=list)
    bag_times: list[int] = field(default_factory=list)
    ordinals: list[int] = field(default_factory=list)

    def add(self, stamp: int, bag_time: int) -> None:
        same = 0
        k = len(self.bag_times) - 1
        while k >= 0 and self.bag_times[k] == bag_time:
            same, k = same + 1, k - 1
        self.stamps.append(stamp)
        self.bag_times.append(bag_time)
        self.ordinals.append(same)


class _BagFile:
    """An open bag shared by the lazy frames of one sequence; reads one message by (topic, bag time,
    ordinal). A lock serialises reads, as rosbags readers hold one file position."""

    def __init__(self, path: Path, reader: Any):
        self.path = path
        self._reader = reader
        self._lock = threading.Lock()
        self._connections = {}
        for c in reader.connections:
            self._connections.setdefault(c.topic, []).append(c)

    def connections(self, topic: str) -> list[Any]:
        return self._connections.get(topic, [])

    def message(self, topic: str, bag_time: int, ordinal: int) -> Any:
        with self._lock:
            try:
                found = self._reader.messages(connections=self.connections(topic), start=bag_time, stop=bag_time + 1)
                for k, (connection, _, raw) in enumerate(found):
                    if k == ordinal:
                        return self._reader.deserialize(raw, connection.msgtype)
            except _reader_errors() as error:
                raise ValueError(f"{self.path}: {topic} message at {bag_time} ns: cannot read it "
                                 f"({_one_line(error)})") from None
        raise ValueError(f"{self.path}: {topic} message at {bag_time} ns vanished from the bag since it was indexed")

    def close(self) -> None:
        self._reader.close()


def _index(bag: _BagFile, reader: Any, topics: BagTopics,
           report: Callable[[str], None]) -> tuple[dict[str, _TopicIndex], dict[str, list[Any]], list[tuple]]:
    """One pass over the chosen topics: stamps of the image topics, the first CameraInfo of each
    camera, the first Imu message, the /tf_static messages, and the Imu rows (stamp ns, wx, wy, wz
    rad/s). A bag that breaks part-way is read up to the break."""
    image_topics = {t for t in (topics.left, topics.right, topics.disparity) if t}
    kept_topics = {t for t in (topics.imu, topics.left_info, topics.right_info) if t} | {"/tf_static"}
    connections = [c for t in image_topics | kept_topics for c in bag.connections(t)]
    index = {t: _TopicIndex() for t in image_topics}
    kept: dict[str, list[Any]] = {t: [] for t in kept_topics}
    count, last_time = 0, None
    imu_rows: list[tuple[int, float, float, float]] = []
    try:
        for connection, bag_time, raw in reader.messages(connections=connections):
            topic = connection.topic
            if topic in index:
                message = reader.deserialize(raw, connection.msgtype)
                index[topic].add(_stamp_ns(message), bag_time)
            elif topic == topics.imu:  # only the numbers: a 20-minute bag holds ~240,000 Imu messages
                message = reader.deserialize(raw, connection.msgtype)
                w = message.angular_velocity
                imu_rows.append((_stamp_ns(message), w.x, w.y, w.z))
                if not kept[topic]:
                    kept[topic].append(message)
            elif topic not in (topics.left_info, topics.right_info) or not kept[topic]:
                kept[topic].append(reader.deserialize(raw, connection.msgtype))
            count, last_time = count + 1, bag_time
    except _reader_errors() as error:
        where = f"after {count} messages (bag time {last_time} ns)" if last_time is not None else "at the first message"
        report(f"warning: {bag.path}: the bag stops being readable {where}: {_one_line(error)}; "
               "using what was read before")
        if count == 0:
            raise ValueError(f"{bag.path}: no message could be read ({_one_line(error)})") from None
    return index, kept, imu_rows


# ------------------------------------------------------------------------------------- decoding


def decode_image(message: Any, where: str) -> np.ndarray:
    """An Image or CompressedImage message as RGB uint8 [H, W, 3] (16-bit scaled by 255/65535).

    ``where`` names the message in errors (bag, topic, frame).
    """
    if hasattr(message, "format"):  # CompressedImage
        image = cv2.imdecode(np.frombuffer(bytes(message.data), np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise ValueError(f"{where}: cannot decode the compressed image (format {message.format!r}; "
                             "expected jpeg or png)")
        if image.ndim == 2:
            return _to_uint8(cv2.cvtColor(image, cv2.COLOR_GRAY2RGB))
        return _to_uint8(cv2.cvtColor(image, cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB))
    return _to_uint8(_raw_image(message, where))


def _raw_image(message: Any, where: str) -> np.ndarray:
    encoding = str(message.encoding)
    if encoding not in _ENCODINGS:
        raise ValueError(f"{where}: image encoding {encoding!r} is not supported (expected one of "
                         f"{', '.join(_ENCODINGS)})")
    dtype_name, channels, conversion = _ENCODINGS[encoding]
    dtype = np.dtype(dtype_name).newbyteorder(">" if message.is_bigendian else "<")
    h, w, step = int(message.height), int(message.width), int(message.step)
    row = w * channels * dtype.itemsize
    data = np.asarray(message.data, dtype=np.uint8)
    if step < row or data.size < step * h:
        raise ValueError(f"{where}: {encoding} image of {w}x{h} needs {row} bytes per row and {step * h} in all, "
                         f"got step {step} and {data.size} bytes")
    rows = data[:step * h].reshape(h, step)[:, :row]
    image = np.ascontiguousarray(rows).view(dtype).reshape(h, w, channels).astype(dtype.newbyteorder("="))
    image = image[:, :, 0] if channels == 1 else image
    return image if conversion is None else cv2.cvtColor(image, conversion)


def _to_uint8(image: np.ndarray) -> np.ndarray:
    if image.dtype == np.uint16:
        return np.round(image.astype(np.float32) * (255.0 / 65535.0)).astype(np.uint8)
    return image


def _disparity_map(message: Any, where: str) -> np.ndarray:
    """A DisparityImage as float32 [H, W] px, 0 where invalid (below min_disparity or not finite)."""
    image = message.image
    if image.encoding != "32FC1":
        raise ValueError(f"{where}: disparity image encoding {image.encoding!r} is not supported (expected 32FC1)")
    dtype = np.dtype("float32").newbyteorder(">" if image.is_bigendian else "<")
    h, w, step = int(image.height), int(image.width), int(image.step)
    data = np.asarray(image.data, dtype=np.uint8)
    if step < 4 * w or data.size < step * h:
        raise ValueError(f"{where}: disparity image {w}x{h} has step {step} and {data.size} bytes")
    d = np.ascontiguousarray(data[:step * h].reshape(h, step)[:, :4 * w]).view(dtype).reshape(h, w).astype(np.float32)
    return np.where(np.isfinite(d) & (d >= float(message.min_disparity)) & (d > 0), d, 0.0).astype(np.float32)


# --------------------------------------------------------------------------------- calibration


def _field(message: Any, name: str) -> Any:
    """CameraInfo fields are upper case in ROS 1 (K, D, R, P) and lower case in ROS 2."""
    return getattr(message, name) if hasattr(message, name) else getattr(message, name.lower())


@dataclass(frozen=True)
class _Geometry:
    """How raw images become rectified ones, and the IMU rotation that goes with it."""

    calib: Calibration
    rectification: euroc.StereoRectification | None  # None: the images are rectified already
    R_rect_cam: np.ndarray  # [3, 3] unrectified left camera -> rectified left camera
    imu_to_camera: np.ndarray | None = None  # [3, 3] from the calib folder, when it has one
    source: str = ""


def _geometry_from_info(left: Any, right: Any, topics: BagTopics, rectified: bool | None) -> _Geometry:
    matrices = []
    for message, topic in ((left, topics.left_info), (right, topics.right_info)):
        K = np.asarray(_field(message, "K"), dtype=np.float64).reshape(3, 3)
        D = np.asarray(_field(message, "D"), dtype=np.float64).ravel()
        R = np.asarray(_field(message, "R"), dtype=np.float64).reshape(3, 3)
        P = np.asarray(_field(message, "P"), dtype=np.float64).reshape(3, 4)
        if not (np.all(np.isfinite(P)) and P[0, 0] > 0):
            raise ValueError(f"{topic}: CameraInfo P must hold a positive focal length, got {P.ravel().tolist()}")
        matrices.append((K, D, R, P))
    (K1, D1, R1, P1), (K2, D2, R2, P2) = matrices
    if not P2[0, 3] < 0:
        raise ValueError(f"{topics.right_info}: P[0, 3] = {P2[0, 3]} must be -fx * baseline < 0 for the right "
                         "camera (is the pair swapped?)")
    size = (int(left.width), int(left.height))
    if rectified is None:
        raw = (np.any(D1 != 0) or np.any(D2 != 0) or not np.allclose(R1, np.eye(3))
               or not np.allclose(R2, np.eye(3)))
        rectified = bool(_RECTIFIED_TOPIC.search(topics.left or "")) or not raw
    if rectified:
        calib = Calibration(fx=float(P1[0, 0]), fy=float(P1[1, 1]), cx=float(P1[0, 2]), cy=float(P1[1, 2]),
                            baseline_m=float(-P2[0, 3] / P2[0, 0]), width=size[0], height=size[1])
        return _Geometry(calib, None, np.eye(3), source=f"CameraInfo {topics.left_info}, images already rectified")
    rect = euroc.rectification_from_projections((K1, D1, R1, P1), (K2, D2, R2, P2), size)
    return _Geometry(rect.calib, rect, R1, source=f"CameraInfo {topics.left_info}, rectified with OpenCV")


def _geometry_from_folder(calib_path: Path) -> _Geometry:
    """A EuRoC mav0 folder (raw images; rectified as the EuRoC loader does) or a calib.yaml."""
    calib_path = Path(calib_path)
    if calib_path.is_dir() and (calib_path / "mav0").is_dir():
        calib_path = calib_path / "mav0"
    if calib_path.is_dir() and (calib_path / "cam0" / "sensor.yaml").is_file():
        cam0, cam1 = (euroc.read_camera(calib_path / f"cam{k}" / "sensor.yaml") for k in (0, 1))
        rect = euroc.stereo_rectification(cam0, cam1)
        # gyro_to_rectified = R1 R_BS0^T R_BS_imu; split off R1 so that _gyro applies one rotation.
        R_cam_imu = rect.R1.T @ euroc.gyro_to_rectified(rect, cam0, euroc.read_imu_extrinsic(calib_path))
        return _Geometry(rect.calib, rect, rect.R1, imu_to_camera=R_cam_imu,
                         source=f"{calib_path} (EuRoC sensor.yaml), rectified with OpenCV")
    file = calib_path / "calib.yaml" if calib_path.is_dir() else calib_path
    if file.suffix in (".yaml", ".yml") and file.is_file():
        from mipstereo.data.folder import read_calibration

        return _Geometry(read_calibration(file), None, np.eye(3), source=f"{file}, images already rectified")
    raise ValueError(f"calib {calib_path}: expected a EuRoC mav0 folder (cam0/sensor.yaml, cam1/sensor.yaml) or a "
                     "calib.yaml (fx, fy, cx, cy, baseline_m, width, height)")


# ----------------------------------------------------------------------------------------- gyro


def _tf_rotation(tf_messages: list[Any], source: str, target: str) -> np.ndarray | None:
    """The rotation [3, 3] taking ``source``-frame vectors into ``target`` coordinates, or None when
    /tf_static does not connect the two frames."""
    from scipy.spatial.transform import Rotation

    parent: dict[str, tuple[str, np.ndarray]] = {}
    for message in tf_messages:
        for transform in message.transforms:
            q = transform.transform.rotation
            parent[transform.child_frame_id.lstrip("/")] = (
                transform.header.frame_id.lstrip("/"), Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix())

    def to_root(frame: str) -> tuple[str, np.ndarray]:
        R, seen = np.eye(3), set()
        while frame in parent and frame not in seen:
            seen.add(frame)
            frame, R_parent_child = parent[frame]
            R = R_parent_child @ R
        return frame, R

    (root_s, R_root_s), (root_t, R_root_t) = to_root(source.lstrip("/")), to_root(target.lstrip("/"))
    return R_root_t.T @ R_root_s if root_s == root_t else None


def _gyro(imu_rows: list[tuple[int, float, float, float]], imu_frame: str, topic: str, geometry: _Geometry,
          camera_frame: str, tf_messages: list[Any],
          imu_to_camera: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, str]:
    """IMU stamps [M] ns (strictly increasing; repeats dropped), rates [M, 3] rad/s in the rectified
    left-camera frame, and which extrinsic was used; from rows (stamp ns, wx, wy, wz)."""
    stamps = np.array([row[0] for row in imu_rows], dtype=np.int64)
    omega = np.array([row[1:] for row in imu_rows], dtype=np.float64).reshape(-1, 3)
    order = np.argsort(stamps, kind="stable")
    stamps, omega = stamps[order], omega[order]
    keep = np.r_[True, np.diff(stamps) > 0]
    stamps, omega = stamps[keep], omega[keep]
    bad = np.flatnonzero(~np.all(np.isfinite(omega), axis=1))
    if bad.size:  # named here, with the values as recorded: after the rotation below a NaN spreads to all axes
        k = int(bad[0])
        stamp = int(stamps[k])
        more = f" ({bad.size - 1} more such samples)" if bad.size > 1 else ""
        raise ValueError(f"{topic}: the IMU sample stamped {stamp // 10**9}.{stamp % 10**9:09d} s has angular "
                         f"velocity {omega[k].tolist()}{more}; expected finite rad/s (or read the bag without its IMU: "
                         "'BAG?imu=none' and --prior time)")
    if imu_to_camera is not None:
        R, used = np.asarray(imu_to_camera, dtype=np.float64), "the extrinsic given (imu_to_camera)"
    elif geometry.imu_to_camera is not None:
        R, used = geometry.imu_to_camera, f"T_BS of {geometry.source.split(' ')[0]}"
    elif imu_frame.lstrip("/") == camera_frame.lstrip("/"):  # not a /tf_static transform: none is needed
        R, used = np.eye(3), f"identity: the IMU messages are in the camera's frame {camera_frame!r}"
    elif (R_tf := _tf_rotation(tf_messages, imu_frame, camera_frame)) is not None:
        R, used = R_tf, f"/tf_static {imu_frame!r} -> {camera_frame!r}"
    else:
        R, used = np.eye(3), (f"identity: no /tf_static transform from {imu_frame!r} to {camera_frame!r} and no "
                              "extrinsic given, so the IMU axes are taken to be the camera's")
    if R.shape != (3, 3) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"{topic}: the IMU-to-camera extrinsic is not a rotation: {R.tolist()}")
    return stamps, omega @ (geometry.R_rect_cam @ R).T, used


# -------------------------------------------------------------------------------------- pairing


def _pair(left: np.ndarray, right: np.ndarray, tolerance_ns: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices (into ``left``, ``right``; both sorted) of the pairs whose stamps differ by at most
    ``tolerance_ns``; each right stamp is used once (the nearest left one wins)."""
    if len(right) == 0 or len(left) == 0:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    k = np.clip(np.searchsorted(right, left), 1, len(right) - 1) if len(right) > 1 else np.zeros(len(left), int)
    if len(right) > 1:
        k = np.where(np.abs(right[k - 1] - left) <= np.abs(right[k] - left), k - 1, k)
    gap = np.abs(right[k] - left)
    li = np.flatnonzero(gap <= tolerance_ns)
    ri = k[li]
    # a right frame claimed twice keeps its nearest left frame
    order = np.lexsort((gap[li], ri))
    first = np.diff(ri[order], prepend=-1) != 0
    keep = np.sort(order[first])
    return li[keep], ri[keep]


# ------------------------------------------------------------------------------------------ load


def _require_topic(topic: str | None, role: str, wanted: Iterable[str], topics: list[TopicInfo], path: Path,
                   hint: str) -> str:
    have = {t.topic: t.msgtype for t in topics}
    wanted = tuple(wanted)
    candidates = [f"{t.topic} ({t.msgtype.split('/')[-1]}, {t.count})" for t in topics if t.msgtype in wanted]
    listing = ", ".join(candidates) or f"none of type {' or '.join(wanted)}"
    if topic is None:
        raise ValueError(f"{path}: no {role} topic found automatically; give it with {hint} "
                         f"(candidates: {listing})")
    if topic not in have:
        raise ValueError(f"{path}: {role} topic {topic} is not in the bag (candidates: {listing})")
    if have[topic] not in wanted:
        raise ValueError(f"{path}: {role} topic {topic} holds {have[topic]}, expected {' or '.join(wanted)}")
    return topic


def load(path: Path | str, *, left: str | None = None, right: str | None = None, imu: str | None = None,
         left_info: str | None = None, right_info: str | None = None, disparity: str | None = None,
         calib: Path | str | None = None, imu_to_camera: np.ndarray | None = None,
         pair_tolerance_s: float | None = None, rectified: bool | None = None,
         report: Callable[[str], None] | None = None) -> Sequence:
    """Load a stereo sequence from a ROS 1/ROS 2 bag or an MCAP file (see the module docstring).

    Args:
        path: a ``.bag`` file, a ``.mcap`` file or a ROS 2 bag folder.
        left, right, imu, left_info, right_info, disparity: topic names; those left out are
            discovered (:func:`discover`). Give ``imu=""`` to load without the IMU.
        calib: a EuRoC mav0 folder or a calib.yaml, for bags without CameraInfo (overrides it).
        imu_to_camera: rotation [3, 3] of IMU-frame vectors into the (unrectified) left camera frame.
        pair_tolerance_s: the largest left/right stamp difference of a pair, s.
        rectified: whether the images are rectified already (default: decided from the topic name
            and CameraInfo; see the module docstring).
        report: called with one line per decision (topics chosen, frames dropped, extrinsic used).
    Returns:
        A :class:`Sequence` with lazy RGB uint8 images [N, H, W, 3], times [N] s since the first
        pair, the rectified calibration, gyro (rad/s, rectified left-camera frame) or None, GT
        disparity or None; ``extras``: ``timestamps_ns`` [N] int64 (left header stamps),
        ``frame_id`` (the left image's), ``topics`` (:class:`BagTopics`), ``unpaired``
        ({"left": n, "right": n}), ``gyro_extrinsic`` (str) and ``rectification`` (or None).
    """
    path = Path(path)
    say = report or (lambda line: None)
    reader = _open_reader(path)
    try:
        seq = _load(path, reader, BagTopics(left, right, imu or None, left_info, right_info, disparity),
                    imu == "", calib, imu_to_camera, pair_tolerance_s, rectified, say)
    except BaseException:
        reader.close()
        raise
    return seq


def _load(path: Path, reader: Any, given: BagTopics, no_imu: bool, calib: Path | str | None,
          imu_to_camera: np.ndarray | None, tolerance_s: float | None, rectified: bool | None,
          say: Callable[[str], None]) -> Sequence:
    topics_in_bag = _topics(reader)
    topics = discover(topics_in_bag, given)
    if no_imu:
        topics = BagTopics(topics.left, topics.right, None, topics.left_info, topics.right_info, topics.disparity)
    _require_topic(topics.left, "left image", IMAGE_TYPES, topics_in_bag, path, "left=TOPIC")
    _require_topic(topics.right, "right image", IMAGE_TYPES, topics_in_bag, path, "right=TOPIC")
    for role, topic, types in (("IMU", topics.imu, (IMU_TYPE,)), ("disparity", topics.disparity, (DISPARITY_TYPE,)),
                               ("left camera info", topics.left_info, (CAMERA_INFO_TYPE,)),
                               ("right camera info", topics.right_info, (CAMERA_INFO_TYPE,))):
        if topic is not None:
            _require_topic(topic, role, types, topics_in_bag, path, "")
    say(f"{path.name}: left {topics.left}, right {topics.right}, imu {topics.imu or '(none)'}, "
        f"camera info {topics.left_info or '(none)'} / {topics.right_info or '(none)'}"
        + (f", disparity {topics.disparity}" if topics.disparity else ""))
    if topics.imu is None:
        say(f"{path.name}: no IMU topic: the gyro priors are unavailable (use --prior time)")
    bag = _BagFile(path, reader)
    index, kept, imu_rows = _index(bag, reader, topics, say)

    left_idx, right_idx = index[topics.left], index[topics.right]
    left_rows, right_rows, unpaired, tolerance_s = _pair_frames(path, topics, left_idx, right_idx, tolerance_s, say)
    frame_ns = np.array(left_idx.stamps, np.int64)[left_rows]

    first_left = bag.message(topics.left, left_idx.bag_times[left_rows[0]], left_idx.ordinals[left_rows[0]])
    geometry = _geometry(path, topics, kept, calib, rectified)
    size = (geometry.calib.height, geometry.calib.width)
    image = decode_image(first_left, f"{path}: {topics.left} frame 0")
    raw_size = size  # rectification keeps the image size (as euroc.stereo_rectification and image_proc do)
    if image.shape[:2] != tuple(raw_size):
        raise ValueError(f"{path}: {topics.left} frame 0 is {image.shape[1]}x{image.shape[0]}, but the calibration "
                         f"({geometry.source}) is for {raw_size[1]}x{raw_size[0]}")
    say(f"{path.name}: calibration from {geometry.source}")

    t0 = int(frame_ns[0])
    times = (frame_ns - t0) / 1e9
    gyro, used = None, "no IMU"
    if topics.imu is not None:
        if not kept[topics.imu]:
            raise ValueError(f"{path}: IMU topic {topics.imu} has no readable message")
        imu_ns, omega, used = _gyro(imu_rows, str(kept[topics.imu][0].header.frame_id), f"{path}: {topics.imu}",
                                    geometry,
                                    str(first_left.header.frame_id), kept["/tf_static"], imu_to_camera)
        t_imu = (imu_ns - t0) / 1e9
        check_stream_covers(t_imu, times, f"{path}: {topics.imu}", what="IMU stamps")
        gyro = GyroStream(t_imu, omega).crop(float(times[0]), float(times[-1]))
        say(f"{path.name}: gyro rotated into the camera frame by {used}")

    def frames(topic: str, idx: _TopicIndex, rows: np.ndarray, camera: int) -> LazyFrames:
        def read(k: int) -> np.ndarray:
            message = bag.message(topic, idx.bag_times[rows[k]], idx.ordinals[rows[k]])
            rgb = decode_image(message, f"{path}: {topic} frame {k}")
            if rgb.shape[:2] != tuple(raw_size):
                raise ValueError(f"{path}: {topic} frame {k} is {rgb.shape[1]}x{rgb.shape[0]}, expected "
                                 f"{raw_size[1]}x{raw_size[0]}")
            return rgb if geometry.rectification is None else geometry.rectification.rectify(camera, rgb)

        return LazyFrames(read, len(rows), (*size, 3), np.uint8)

    disparity = None
    if topics.disparity is not None:
        disparity = _disparity_frames(bag, path, topics.disparity, index[topics.disparity], frame_ns,
                                      tolerance_s, size)
    return Sequence(left=frames(topics.left, left_idx, left_rows, 0),
                    right=frames(topics.right, right_idx, right_rows, 1),
                    times=times, calib=geometry.calib, disparity=disparity, gyro=gyro,
                    name=path.stem if path.is_file() else path.name,
                    extras={"timestamps_ns": frame_ns, "frame_id": str(first_left.header.frame_id),
                            "topics": topics, "unpaired": unpaired, "gyro_extrinsic": used,
                            "rectification": geometry.rectification})


def _pair_frames(path: Path, topics: BagTopics, left_idx: _TopicIndex, right_idx: _TopicIndex,
                 tolerance_s: float | None, say: Callable[[str], None],
                 ) -> tuple[np.ndarray, np.ndarray, dict[str, int], float]:
    """Rows of the paired left and right messages [N] in stamp order, the unpaired counts and the
    tolerance used (s)."""
    left_stamps, right_stamps = np.array(left_idx.stamps, np.int64), np.array(right_idx.stamps, np.int64)
    for role, stamps, topic in (("left", left_stamps, topics.left), ("right", right_stamps, topics.right)):
        if stamps.size == 0:
            raise ValueError(f"{path}: {role} topic {topic} has no messages")
    lo, ro = np.argsort(left_stamps, kind="stable"), np.argsort(right_stamps, kind="stable")
    if tolerance_s is None:
        tolerance_s = 0.25 * float(np.median(np.diff(left_stamps[lo]))) / 1e9 if len(lo) > 1 else 1e-3
    li, ri = _pair(left_stamps[lo], right_stamps[ro], tolerance_s * 1e9)
    if li.size == 0:
        raise ValueError(f"{path}: no left/right pair within {tolerance_s * 1e3:.3g} ms: {topics.left} stamps span "
                         f"{left_stamps.min() / 1e9:.6f}..{left_stamps.max() / 1e9:.6f} s and {topics.right} "
                         f"{right_stamps.min() / 1e9:.6f}..{right_stamps.max() / 1e9:.6f} s (header stamps); "
                         "give a larger pair tolerance (tolerance=SECONDS)")
    left_rows, right_rows = lo[li], ro[ri]
    unpaired = {"left": int(len(left_stamps) - li.size), "right": int(len(right_stamps) - ri.size)}
    if unpaired["left"] or unpaired["right"]:
        say(f"{path.name}: {li.size} stereo pairs; dropped {unpaired['left']} unpaired left and "
            f"{unpaired['right']} unpaired right frames (tolerance {tolerance_s * 1e3:.3g} ms)")
    frame_ns = left_stamps[left_rows]
    if np.any(np.diff(frame_ns) == 0):
        repeated = int(frame_ns[np.argmax(np.diff(frame_ns) == 0)])
        raise ValueError(f"{path}: {topics.left} repeats the header stamp {repeated} ns; each frame needs its own")
    return left_rows, right_rows, unpaired, tolerance_s


def _geometry(path: Path, topics: BagTopics, kept: dict[str, list[Any]], calib: Path | str | None,
              rectified: bool | None) -> _Geometry:
    if calib is not None:
        return _geometry_from_folder(Path(calib))
    missing = [role for role, t in (("left", topics.left_info), ("right", topics.right_info))
               if t is None or not kept[t]]
    if missing:
        raise ValueError(f"{path}: no sensor_msgs/CameraInfo for the {' and '.join(missing)} camera (looked for "
                         f"<image namespace>/camera_info); give the calibration with calib=DIR (a EuRoC mav0 "
                         "folder with cam0/sensor.yaml and cam1/sensor.yaml, or a calib.yaml of rectified images)")
    return _geometry_from_info(kept[topics.left_info][0], kept[topics.right_info][0], topics, rectified)


def _disparity_frames(bag: _BagFile, path: Path, topic: str, idx: _TopicIndex, frame_ns: np.ndarray,
                      tolerance_s: float, size: tuple[int, int]) -> LazyFrames:
    stamps = np.array(idx.stamps, np.int64)
    order = np.argsort(stamps, kind="stable")
    fi, di = _pair(frame_ns, stamps[order], tolerance_s * 1e9)
    row_of_frame = dict(zip(fi.tolist(), order[di].tolist(), strict=True))

    def read(k: int) -> np.ndarray:
        if k not in row_of_frame:
            return np.zeros(size, np.float32)
        row = row_of_frame[k]
        d = _disparity_map(bag.message(topic, idx.bag_times[row], idx.ordinals[row]), f"{path}: {topic} frame {k}")
        if d.shape != size:
            raise ValueError(f"{path}: {topic} frame {k} is {d.shape[1]}x{d.shape[0]}, expected {size[1]}x{size[0]} "
                             "(the rectified image size)")
        return d

    return LazyFrames(read, len(frame_ns), size, np.float32)

