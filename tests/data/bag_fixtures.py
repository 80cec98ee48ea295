"""Bags written with rosbags' own writers and typestores from a Sequence, for the bag loader tests.

Nothing here uses mipstereo's bag code: messages are built from the typestore's classes and
written by ``rosbags.rosbag1.Writer`` / ``rosbags.rosbag2.Writer``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

T0_NS = 1_403_636_579_763_555_584  # EuRoC-like epoch stamps: ns precision matters


@dataclass
class BagSpec:
    """What to write. ``kind``: ros1 (.bag), sqlite3 / mcap (ROS 2 folders) or mcap-file (bare .mcap)."""

    kind: str = "mcap"
    encoding: str = "rgb8"  # rgb8, bgr8, mono8, mono16, bayer_rggb8, or "png"/"jpeg" for CompressedImage
    camera_info: bool = True
    imu: bool = True
    disparity: bool = True
    left: str = "/stereo/left/image_raw"
    right: str = "/stereo/right/image_raw"
    imu_topic: str = "/imu0"
    right_offset_ns: int = 0  # added to every right stamp
    receive_delay_ns: int = 3_000_000  # bag log time - header stamp
    raw: tuple | None = None  # ((K, D, R, P) left, (K, D, R, P) right) for CameraInfo of raw images
    imu_from_camera: np.ndarray | None = None  # R [3, 3]: write the IMU in a rotated frame, with /tf_static
    step_padding: int = 0  # extra bytes per image row
    imu_frame: str = "imu_link"  # header.frame_id of the Imu messages
    imu_recorded: dict[int, tuple[float, float, float]] | None = None  # sample index -> angular velocity as written


def _ts(kind: str):
    return get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)


def _header(ts, kind: str, stamp_ns: int, frame_id: str):
    stamp = ts.types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    if kind == "ros1":
        return ts.types["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame_id)
    return ts.types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)


def encode_frame(rgb: np.ndarray, encoding: str, padding: int = 0) -> tuple[np.ndarray, int]:
    """The raw pixel bytes of an RGB uint8 image in a ROS encoding, and the row step (bytes)."""
    if encoding == "rgb8":
        pixels = rgb
    elif encoding == "bgr8":
        pixels = rgb[..., ::-1]
    elif encoding == "mono8":
        pixels = rgb[..., 0]
    elif encoding == "mono16":
        pixels = (rgb[..., 0].astype(np.uint16) * 257)
    elif encoding == "bayer_rggb8":
        pixels = np.zeros(rgb.shape[:2], np.uint8)
        pixels[0::2, 0::2] = rgb[0::2, 0::2, 0]
        pixels[0::2, 1::2] = rgb[0::2, 1::2, 1]
        pixels[1::2, 0::2] = rgb[1::2, 0::2, 1]
        pixels[1::2, 1::2] = rgb[1::2, 1::2, 2]
    else:
        raise ValueError(encoding)
    rows = np.ascontiguousarray(pixels).reshape(rgb.shape[0], -1).view(np.uint8)
    rows = np.concatenate([rows, np.full((rows.shape[0], padding), 7, np.uint8)], axis=1)
    return rows.ravel(), rows.shape[1]


def _image_message(ts, kind: str, header, rgb: np.ndarray, encoding: str, padding: int):
    if encoding in ("png", "jpeg"):
        ok, data = cv2.imencode(".png" if encoding == "png" else ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        assert ok
        return COMPRESSED, ts.types[COMPRESSED](header=header, format=encoding, data=data.ravel())
    data, step = encode_frame(rgb, encoding, padding)
    return IMAGE, ts.types[IMAGE](header=header, height=rgb.shape[0], width=rgb.shape[1], encoding=encoding,
                                  is_bigendian=0, step=step, data=data)


IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"


def _camera_info(ts, kind: str, header, width: int, height: int, K, D, R, P):
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    names = ("K", "D", "R", "P") if kind == "ros1" else ("k", "d", "r", "p")
    values = [np.asarray(K, float).ravel(), np.asarray(D, float).ravel(), np.asarray(R, float).ravel(),
              np.asarray(P, float).ravel()]
    return ts.types["sensor_msgs/msg/CameraInfo"](header=header, height=height, width=width,
                                                  distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi,
                                                  **dict(zip(names, values, strict=True)))


def _rectified_info(calib, right: bool):
    K = calib.K
    P = np.c_[K, [-calib.fx * calib.baseline_m if right else 0.0, 0.0, 0.0]]
    return K, np.zeros(5), np.eye(3), P


def write_bag(path: Path, seq, spec: BagSpec, images: tuple[np.ndarray, np.ndarray] | None = None) -> Path:
    """Write ``seq`` (or raw ``images`` = (left [N, H, W, 3], right) with ``spec.raw``) to ``path``."""
    ts = _ts(spec.kind)
    kind = spec.kind
    if kind == "ros1":
        writer = Writer1(path)
    else:
        plugin = StoragePlugin.SQLITE3 if kind == "sqlite3" else StoragePlugin.MCAP
        writer = Writer2(path if kind != "mcap-file" else path.with_suffix(""), version=9, storage_plugin=plugin)
    left_images, right_images = images if images is not None else (seq.left, seq.right)
    h, w = np.asarray(left_images[0]).shape[:2]
    stamps = [T0_NS + int(round(t * 1e9)) for t in seq.times]
    messages = []  # (log time, topic, msgtype, message)
    for i, stamp in enumerate(stamps):
        for topic, frames, offset, frame in ((spec.left, left_images, 0, "cam_left"),
                                             (spec.right, right_images, spec.right_offset_ns, "cam_right")):
            header = _header(ts, kind, stamp + offset, frame)
            msgtype, message = _image_message(ts, kind, header, np.asarray(frames[i]), spec.encoding,
                                              spec.step_padding)
            messages.append((stamp + offset + spec.receive_delay_ns, topic, msgtype, message))
            if spec.camera_info:
                right = topic == spec.right
                info = spec.raw[int(right)] if spec.raw is not None else _rectified_info(seq.calib, right)
                messages.append((stamp + offset + spec.receive_delay_ns, topic.rsplit("/", 1)[0] + "/camera_info",
                                 "sensor_msgs/msg/CameraInfo", _camera_info(ts, kind, header, w, h, *info)))
        if spec.disparity and seq.disparity is not None:
            d = np.asarray(seq.disparity[i], dtype=np.float32)
            header = _header(ts, kind, stamp, "cam_left")
            image = ts.types[IMAGE](header=header, height=h, width=w, encoding="32FC1", is_bigendian=0, step=4 * w,
                                    data=np.frombuffer(d.tobytes(), np.uint8))
            roi = ts.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=h, width=w,
                                                               do_rectify=False)
            msg = ts.types["stereo_msgs/msg/DisparityImage"](
                header=header, image=image, f=seq.calib.fx, **{"T" if kind == "ros1" else "t": seq.calib.baseline_m},
                valid_window=roi, min_disparity=0.0, max_disparity=64.0, delta_d=0.01)
            messages.append((stamp + spec.receive_delay_ns, "/stereo/disparity", "stereo_msgs/msg/DisparityImage", msg))
    if spec.imu and seq.gyro is not None:
        R = np.eye(3) if spec.imu_from_camera is None else spec.imu_from_camera
        vector = ts.types["geometry_msgs/msg/Vector3"]
        quat = ts.types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
        for k, (t, omega) in enumerate(zip(seq.gyro.t, seq.gyro.omega @ R.T, strict=True)):
            omega = (spec.imu_recorded or {}).get(k, omega)
            stamp = T0_NS + int(round(t * 1e9))
            msg = ts.types["sensor_msgs/msg/Imu"](
                header=_header(ts, kind, stamp, spec.imu_frame), orientation=quat, orientation_covariance=np.zeros(9),
                angular_velocity=vector(x=float(omega[0]), y=float(omega[1]), z=float(omega[2])),
                angular_velocity_covariance=np.zeros(9), linear_acceleration=vector(x=0.0, y=0.0, z=9.81),
                linear_acceleration_covariance=np.zeros(9))
            messages.append((stamp + 1000, spec.imu_topic, "sensor_msgs/msg/Imu", msg))
    if spec.imu_from_camera is not None:
        messages.append((T0_NS - 10**6, "/tf_static", "tf2_msgs/msg/TFMessage", _tf(ts, kind, spec.imu_from_camera)))
    messages.sort(key=lambda m: m[0])
    with writer:
        connections = {}
        for _, topic, msgtype, _ in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=ts)
        for time_ns, topic, msgtype, message in messages:
            raw = ts.serialize_ros1(message, msgtype) if kind == "ros1" else ts.serialize_cdr(message, msgtype)
            writer.write(connections[topic], time_ns, raw)
    if kind == "mcap-file":
        folder = path.with_suffix("")
        (folder / f"{folder.name}.mcap").rename(path)
        for leftover in folder.iterdir():
            leftover.unlink()
        folder.rmdir()
    return path


def _tf(ts, kind: str, R_imu_cam: np.ndarray):
    """/tf_static: camera frame as parent of the IMU frame; the child's rotation in the parent is R_cam_imu."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R_imu_cam.T).as_quat()
    transform = ts.types["geometry_msgs/msg/Transform"](
        translation=ts.types["geometry_msgs/msg/Vector3"](x=0.01, y=0.0, z=0.0),
        rotation=ts.types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))
    stamped = ts.types["geometry_msgs/msg/TransformStamped"](header=_header(ts, kind, T0_NS, "cam_left"),
                                                             child_frame_id="imu_link", transform=transform)
    return ts.types["tf2_msgs/msg/TFMessage"](transforms=[stamped])


def write_euroc_bag(path: Path, fake) -> Path:
    """A ROS 1 bag laid out as EuRoC publishes theirs (/cam0/image_raw, /cam1/image_raw mono8 raw images,
    /imu0; no CameraInfo) from a fake mav0 tree (tests/data/fake_trees.make_euroc)."""
    ts = _ts("ros1")
    messages = []
    for index in (0, 1):
        cam_dir = fake.mav0 / f"cam{index}"
        for line in (cam_dir / "data.csv").read_text().splitlines()[1:]:
            ns, name = (int(line.split(",")[0]), line.split(",")[1])
            gray = cv2.imread(str(cam_dir / "data" / name), cv2.IMREAD_GRAYSCALE)
            header = _header(ts, "ros1", ns, f"cam{index}")
            message = ts.types[IMAGE](header=header, height=gray.shape[0], width=gray.shape[1], encoding="mono8",
                                      is_bigendian=0, step=gray.shape[1], data=gray.ravel())
            messages.append((ns + 2_000_000, f"/cam{index}/image_raw", IMAGE, message))
    vector = ts.types["geometry_msgs/msg/Vector3"]
    quat = ts.types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
    for ns, omega in zip(fake.imu_ns, fake.imu_omega, strict=True):
        message = ts.types["sensor_msgs/msg/Imu"](
            header=_header(ts, "ros1", int(ns), "imu4"), orientation=quat, orientation_covariance=np.zeros(9),
            angular_velocity=vector(x=float(omega[0]), y=float(omega[1]), z=float(omega[2])),
            angular_velocity_covariance=np.zeros(9), linear_acceleration=vector(x=9.81, y=0.0, z=0.0),
            linear_acceleration_covariance=np.zeros(9))
        messages.append((int(ns) + 500_000, "/imu0", "sensor_msgs/msg/Imu", message))
    messages.sort(key=lambda m: m[0])
    with Writer1(path) as writer:
        connections = {}
        for time_ns, topic, msgtype, message in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            writer.write(connections[topic], time_ns, ts.serialize_ros1(message, msgtype))
    return path


def relabel_encoding(src: Path, dst: Path, encoding: str) -> Path:
    """Copy the ROS 2 bag ``src`` to ``dst`` (MCAP) with every Image's encoding label replaced."""
    from rosbags.highlevel import AnyReader

    with AnyReader([src]) as reader, Writer2(dst, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        out = {}
        for connection, time_ns, raw in reader.messages():
            if connection.topic not in out:
                out[connection.topic] = writer.add_connection(connection.topic, connection.msgtype,
                                                              typestore=reader.typestore)
            message = reader.deserialize(raw, connection.msgtype)
            if connection.msgtype == IMAGE:
                message.encoding = encoding
            writer.write(out[connection.topic], time_ns, reader.typestore.serialize_cdr(message, connection.msgtype))
    return dst
