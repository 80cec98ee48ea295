"""Fused disparity, depth and posterior variance as a ROS bag that plays back beside the recording.

:class:`BagWriter` writes, per frame, stamped with the input frame's header stamp (as both the
header stamp and the bag's log time):

- ``/mipstereo/disparity``: ``stereo_msgs/DisparityImage`` (32FC1 px; ``f`` = fx px, ``T`` =
  baseline m; invalid pixels -1, below ``min_disparity`` = 0);
- ``/mipstereo/depth``: ``sensor_msgs/Image`` 32FC1 in metres, NaN where invalid (REP 118);
- ``/mipstereo/posterior_variance``: ``std_msgs/Float64``, the frame's mean posterior variance of
  the latent (its time is the bag log time, as Float64 has no header).

The format follows the file name: ``.bag`` is a ROS 1 bag, ``.mcap`` a single MCAP file (ROS 2
CDR messages, as Foxglove and ``ros2 bag`` read), anything else a ROS 2 bag folder with MCAP
storage. The bag is written under a temporary name beside the target and renamed into place when
closed, so an interrupted run leaves no half-written bag under the final name.
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from mipstereo.data.sequence import Calibration, Sequence

__all__ = ["BagWriter", "bag_output", "frame_stamps_ns", "DISPARITY_TOPIC", "DEPTH_TOPIC", "VARIANCE_TOPIC"]

DISPARITY_TOPIC = "/mipstereo/disparity"
DEPTH_TOPIC = "/mipstereo/depth"
VARIANCE_TOPIC = "/mipstereo/posterior_variance"
_TYPES = {DISPARITY_TOPIC: "stereo_msgs/msg/DisparityImage", DEPTH_TOPIC: "sensor_msgs/msg/Image",
          VARIANCE_TOPIC: "std_msgs/msg/Float64"}


class BagWriter:
    """Write one frame at a time: ``with BagWriter(path, calib) as bag: bag.write(stamp_ns, d, v)``."""

    def __init__(self, path: Path | str, calib: Calibration, frame_id: str = "left_camera"):
        self.path = Path(path)
        self.calib = calib
        self.frame_id = frame_id
        self.ros1 = self.path.suffix == ".bag"
        if not self.path.parent.is_dir():
            raise FileNotFoundError(f"cannot write {self.path}: folder {self.path.parent} does not exist")
        if self.path.exists() and self.path.is_dir() != (self.path.suffix not in (".bag", ".mcap")):
            raise FileExistsError(f"{self.path} exists and is not a {'folder' if self.path.is_dir() else 'file'}")
        self._tmp = self.path.with_name(f".{self.path.stem}.{os.getpid()}.{uuid.uuid4().hex[:8]}.partial")
        self._writer: Any = None
        self._connections: dict[str, Any] = {}
        self.frames = 0

    def __enter__(self) -> BagWriter:
        from rosbags.typesys import Stores, get_typestore

        self.typestore = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if self.ros1:
            from rosbags.rosbag1 import Writer as Writer1

            self._writer = Writer1(self._tmp)
        else:
            from rosbags.rosbag2 import StoragePlugin
            from rosbags.rosbag2 import Writer as Writer2

            self._writer = Writer2(self._tmp, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        for topic, msgtype in _TYPES.items():
            self._connections[topic] = self._writer.add_connection(topic, msgtype, typestore=self.typestore)
        return self

    def write(self, stamp_ns: int, disparity_px: np.ndarray, variance: float) -> None:
        """One frame: disparity [H, W] px (<= 0 or NaN = invalid), the frame's posterior variance."""
        d = np.asarray(disparity_px, dtype=np.float32)
        valid = np.isfinite(d) & (d > 0)
        depth = self.calib.depth_from_disparity(d).astype(np.float32)
        depth[~valid] = np.nan
        types = self.typestore.types
        header = self._header(types, int(stamp_ns))
        roi = types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=d.shape[0], width=d.shape[1],
                                                         do_rectify=False)
        disparity_msg = types["stereo_msgs/msg/DisparityImage"](
            header=header, image=self._image(types, header, np.where(valid, d, -1.0).astype(np.float32)),
            f=float(self.calib.fx), **{"T" if self.ros1 else "t": float(self.calib.baseline_m)}, valid_window=roi,
            min_disparity=0.0, max_disparity=float(np.max(d[valid])) if valid.any() else 0.0, delta_d=1.0 / 256.0)
        self._emit(DISPARITY_TOPIC, int(stamp_ns), disparity_msg)
        self._emit(DEPTH_TOPIC, int(stamp_ns), self._image(types, header, depth))
        self._emit(VARIANCE_TOPIC, int(stamp_ns), types["std_msgs/msg/Float64"](data=float(variance)))
        self.frames += 1

    def _header(self, types: dict[str, Any], stamp_ns: int) -> Any:
        stamp = types["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
        if self.ros1:
            return types["std_msgs/msg/Header"](seq=self.frames, stamp=stamp, frame_id=self.frame_id)
        return types["std_msgs/msg/Header"](stamp=stamp, frame_id=self.frame_id)

    @staticmethod
    def _image(types: dict[str, Any], header: Any, image: np.ndarray) -> Any:
        h, w = image.shape
        data = np.frombuffer(np.ascontiguousarray(image, dtype="<f4").tobytes(), dtype=np.uint8)
        return types["sensor_msgs/msg/Image"](header=header, height=h, width=w, encoding="32FC1", is_bigendian=0,
                                              step=4 * w, data=data)

    def _emit(self, topic: str, stamp_ns: int, message: Any) -> None:
        msgtype = _TYPES[topic]
        raw = (self.typestore.serialize_ros1(message, msgtype) if self.ros1
               else self.typestore.serialize_cdr(message, msgtype))
        self._writer.write(self._connections[topic], stamp_ns, raw)

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 trace: TracebackType | None) -> None:
        try:
            self._writer.close()
        except BaseException:
            self._discard()
            raise
        if kind is not None:
            self._discard()
            return
        self._move_into_place()

    def _move_into_place(self) -> None:
        if self.path.suffix == ".mcap":
            # rosbags writes a ROS 2 bag folder; its one .mcap file is self-contained.
            inner = self._tmp / f"{self._tmp.name}.mcap"
            staged = self._tmp.with_name(self._tmp.name + ".mcap")
            os.replace(inner, staged)
            shutil.rmtree(self._tmp, ignore_errors=True)
            os.replace(staged, self.path)
        elif self.path.is_dir():
            old = self.path.with_name(f".{self.path.name}.old-{uuid.uuid4().hex[:8]}")
            os.replace(self.path, old)
            os.replace(self._tmp, self.path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(self._tmp, self.path)

    def _discard(self) -> None:
        if self._tmp.is_dir():
            shutil.rmtree(self._tmp, ignore_errors=True)
        elif self._tmp.exists():
            self._tmp.unlink()


def frame_stamps_ns(seq: Sequence) -> np.ndarray:
    """Each frame's stamp [N] int64 ns: the recording's own (``extras["timestamps_ns"]``, as the bag and
    EuRoC loaders keep them) or else ``times`` in ns."""
    stamps = seq.extras.get("timestamps_ns")
    if stamps is not None and len(stamps) == len(seq):
        return np.asarray(stamps, dtype=np.int64)
    return np.round(np.asarray(seq.times) * 1e9).astype(np.int64)


@contextmanager
def bag_output(path: Path | None, seq: Sequence) -> Iterator[Callable[[int, np.ndarray, float], None]]:
    """``record(i, disparity_px [H, W], variance)`` writing frame ``i`` of ``seq`` into the bag ``path``
    (stamped like the frame), or a no-op when ``path`` is None. The bag appears when the block ends."""
    if path is None:
        yield lambda i, disparity, variance: None
        return
    stamps = frame_stamps_ns(seq)
    with BagWriter(path, seq.calib, frame_id=str(seq.extras.get("frame_id", "left_camera"))) as bag:
        yield lambda i, disparity, variance: bag.write(int(stamps[i]), disparity, variance)
