"""Fused disparity, depth and posterior variance as a ROS bag that plays back beside the recording.

:class:`BagWriter` writes, per frame, stamped with the input frame's header stamp (as both the
header stamp and the bag's log time):

- ``/mipstereo/disparity``: ``stereo_msgs/DisparityImage`` (32FC1 px; ``f`` = fx px, ``T`` =
  baseline m; invalid pixels -1, below ``min_disparity`` = 0);
- ``/mipstereo/depth``: ``sensor_msgs/Image`` 32FC1 in metres, NaN where invalid (REP 118);
- ``/mipstereo/posterior_variance``: ``std_msgs/Float64``, the frame's mean posterior variance of
  the latent (its time is the bag log time, as Float64 has no header);
- ``/mipstereo/trust`` (only with ``trust=True``: a per-pixel noise model): ``sensor_msgs/Image``
  32FC1, the frame's trust in the prior in (0, 1] at the image's size (1: the prior kept, near 0:
  the frame's own observation taken over), with the disparity's header.

The format follows the file name: ``.bag`` is a ROS 1 bag, ``.mcap`` a single MCAP file (ROS 2
CDR messages, as Foxglove and ``ros2 bag`` read), a name without a suffix a ROS 2 bag folder with
MCAP storage (``NAME/NAME.mcap`` and ``NAME/metadata.yaml``); any other suffix is refused. The bag
is written in a hidden temporary folder beside the target and renamed into place when closed, so
an interrupted run leaves no half-written bag under the final name.

An existing target is refused unless ``overwrite``; even then a folder is replaced only when it is
itself a ROS 2 bag folder (it holds ``metadata.yaml``): any other folder is never deleted.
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

__all__ = ["BagWriter", "bag_output", "check_bag_target", "frame_stamps_ns", "DISPARITY_TOPIC", "DEPTH_TOPIC",
           "VARIANCE_TOPIC", "TRUST_TOPIC"]

DISPARITY_TOPIC = "/mipstereo/disparity"
DEPTH_TOPIC = "/mipstereo/depth"
VARIANCE_TOPIC = "/mipstereo/posterior_variance"
TRUST_TOPIC = "/mipstereo/trust"
_TYPES = {DISPARITY_TOPIC: "stereo_msgs/msg/DisparityImage", DEPTH_TOPIC: "sensor_msgs/msg/Image",
          VARIANCE_TOPIC: "std_msgs/msg/Float64", TRUST_TOPIC: "sensor_msgs/msg/Image"}


_FILE_SUFFIXES = (".bag", ".mcap")


def check_bag_target(path: Path | str, overwrite: bool = False, flag: str = "--bag-out") -> None:
    """Refuse a bag target that cannot or must not be written, before any work (see the module docstring)."""
    path = Path(path)
    is_ros2_folder = path.is_dir() and (path / "metadata.yaml").is_file()
    if path.suffix not in (*_FILE_SUFFIXES, "") and not is_ros2_folder:
        raise ValueError(f"{flag} {path}: unknown bag format {path.suffix!r}; name it FILE.mcap (one MCAP file), "
                         "FILE.bag (ROS 1) or a name without a suffix (a ROS 2 bag folder)")
    if not path.parent.is_dir():
        raise FileNotFoundError(f"{flag} {path}: folder {path.parent} does not exist")
    if not (path.exists() or path.is_symlink()):
        return
    if path.suffix in _FILE_SUFFIXES and path.is_dir():
        raise FileExistsError(f"{flag} {path} is a folder; a {path.suffix} bag is a file (choose another name)")
    if path.suffix == "" and not path.is_dir():
        raise FileExistsError(f"{flag} {path} is a file; a ROS 2 bag is a folder (choose another name, or "
                              "end it in .mcap or .bag for a file)")
    if path.is_dir() and not is_ros2_folder:
        raise FileExistsError(f"{flag} {path} is a folder that is not a ROS 2 bag (no metadata.yaml); it is "
                              "never replaced: choose a new name")
    if not overwrite:
        raise FileExistsError(f"{flag} {path} exists; pass --force to replace it")


class BagWriter:
    """Write one frame at a time: ``with BagWriter(path, calib) as bag: bag.write(stamp_ns, d, v)``;
    with ``trust=True`` every frame also takes its trust map (``bag.write(stamp_ns, d, v, trust)``)."""

    def __init__(self, path: Path | str, calib: Calibration, frame_id: str = "left_camera",
                 overwrite: bool = False, trust: bool = False):
        self.path = Path(path)
        self.calib = calib
        self.frame_id = frame_id
        self.trust = trust
        self.ros1 = self.path.suffix == ".bag"
        check_bag_target(self.path, overwrite)
        # A hidden folder beside the target; the bag is written inside it under the target's own name, so
        # that a ROS 2 folder's storage file is NAME.mcap (rosbags names it after its folder).
        self._stage = self.path.with_name(f".{self.path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.partial")
        self._tmp = self._stage / (self.path.stem if self.path.suffix == ".mcap" else self.path.name)
        self._writer: Any = None
        self._connections: dict[str, Any] = {}
        self.frames = 0

    def __enter__(self) -> BagWriter:
        from rosbags.typesys import Stores, get_typestore

        self.typestore = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        self._stage.mkdir()
        try:
            if self.ros1:
                from rosbags.rosbag1 import Writer as Writer1

                self._writer = Writer1(self._tmp)
            else:
                from rosbags.rosbag2 import StoragePlugin
                from rosbags.rosbag2 import Writer as Writer2

                self._writer = Writer2(self._tmp, version=9, storage_plugin=StoragePlugin.MCAP)
            self._writer.open()
            for topic, msgtype in _TYPES.items():
                if topic == TRUST_TOPIC and not self.trust:
                    continue
                self._connections[topic] = self._writer.add_connection(topic, msgtype, typestore=self.typestore)
        except BaseException:
            self._discard()
            raise
        return self

    def write(self, stamp_ns: int, disparity_px: np.ndarray, variance: float, trust: np.ndarray | None = None) -> None:
        """One frame: disparity [H, W] px (<= 0 or NaN = invalid), the frame's posterior variance and, for a
        writer made with ``trust=True`` (else None), its trust map [H, W] in [0, 1]."""
        d = np.asarray(disparity_px, dtype=np.float32)
        if (trust is not None) != self.trust:
            raise ValueError(f"frame {self.frames}: " + ("a trust map is needed: the bag was opened with trust=True"
                                                         if self.trust else "a trust map was given, but the bag was "
                                                         "opened without trust=True"))
        if trust is not None and np.shape(trust) != d.shape:
            raise ValueError(f"frame {self.frames}: trust is {np.shape(trust)}, expected the disparity's {d.shape}")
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
        if trust is not None:
            self._emit(TRUST_TOPIC, int(stamp_ns), self._image(types, header, np.asarray(trust, dtype=np.float32)))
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
        try:
            if self.path.suffix == ".mcap":
                # rosbags writes a ROS 2 bag folder; its one .mcap file is self-contained.
                os.replace(self._tmp / f"{self._tmp.name}.mcap", self.path)
            elif self.path.is_dir():  # a ROS 2 bag folder (check_bag_target): swapped, then the old one removed
                if not (self.path / "metadata.yaml").is_file():
                    raise FileExistsError(f"{self.path} is a folder that is not a ROS 2 bag (no metadata.yaml); "
                                          "it is never replaced: choose a new name")
                old = self._stage / ".old"
                os.replace(self.path, old)
                try:
                    os.replace(self._tmp, self.path)
                except BaseException:
                    os.replace(old, self.path)
                    raise
            else:
                os.replace(self._tmp, self.path)
        finally:
            self._discard()

    def _discard(self) -> None:
        shutil.rmtree(self._stage, ignore_errors=True)


def frame_stamps_ns(seq: Sequence) -> np.ndarray:
    """Each frame's stamp [N] int64 ns: the recording's own (``extras["timestamps_ns"]``, as the bag and
    EuRoC loaders keep them) or else ``times`` in ns."""
    stamps = seq.extras.get("timestamps_ns")
    if stamps is not None and len(stamps) == len(seq):
        return np.asarray(stamps, dtype=np.int64)
    return np.round(np.asarray(seq.times) * 1e9).astype(np.int64)


@contextmanager
def bag_output(path: Path | None, seq: Sequence, overwrite: bool = False, trust: bool = False
               ) -> Iterator[Callable[[int, np.ndarray, float, np.ndarray | None], None]]:
    """``record(i, disparity_px [H, W], variance, trust [H, W] or None)`` writing frame ``i`` of ``seq`` into
    the bag ``path`` (stamped like the frame; ``trust``: every frame has a trust map), or a no-op when
    ``path`` is None. The bag appears when the block ends."""
    if path is None:
        yield lambda i, disparity, variance, trust_map=None: None
        return
    stamps = frame_stamps_ns(seq)
    with BagWriter(path, seq.calib, frame_id=str(seq.extras.get("frame_id", "left_camera")),
                   overwrite=overwrite, trust=trust) as bag:
        yield lambda i, disparity, variance, trust_map=None: bag.write(int(stamps[i]), disparity, variance, trust_map)
