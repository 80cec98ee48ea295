"""Peak memory of ``mipstereo infer`` on a long ROS bag (issue 13: a 2,000-frame 256x512 bag < 1 GB).

Writes a bag of N stereo pairs (raw rgb8 ``sensor_msgs/Image``, CameraInfo, a 200 Hz Imu) with
rosbags' own writer under a scratch folder (default: a temporary folder that is removed at the end;
the bag is ~1.6 GB for 2,000 frames), then runs ``mipstereo infer BAG --prior gyro --mode filter``
in a child process and reports the child's peak resident memory (``ru_maxrss``) next to the bag's
size, so the reader can see the bag was not read into RAM.

    python benchmarks/bag_memory.py                       # 2,000 frames, 256x512, MCAP
    python benchmarks/bag_memory.py --frames 200 --format bag --bag-out
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mipstereo.data import synthetic


def write_bag(path: Path, frames: int, size: tuple[int, int], fmt: str) -> None:
    """``frames`` pairs cycling through 16 rendered ones at 20 Hz, with CameraInfo and a 200 Hz gyro."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    seq = synthetic.render("handheld", 16, size=size, seed=0, clean=True)
    ros1 = fmt == "bag"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    T = ts.types
    h, w = size
    folder = path.with_suffix("")
    writer = Writer1(path) if ros1 else Writer2(folder, version=9, storage_plugin=StoragePlugin.MCAP)

    def header(ns: int, frame: str):
        stamp = T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
        return T["std_msgs/msg/Header"](**({"seq": 0} if ros1 else {}), stamp=stamp, frame_id=frame)

    def serialize(message, msgtype: str) -> bytes:
        return ts.serialize_ros1(message, msgtype) if ros1 else ts.serialize_cdr(message, msgtype)

    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    K = seq.calib.K
    vector, quat = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
    rng = np.random.default_rng(0)
    t0 = 1_700_000_000 * 10**9
    with writer:
        c = {topic: writer.add_connection(topic, msgtype, typestore=ts) for topic, msgtype in (
            ("/left/image_raw", "sensor_msgs/msg/Image"), ("/right/image_raw", "sensor_msgs/msg/Image"),
            ("/left/camera_info", "sensor_msgs/msg/CameraInfo"), ("/right/camera_info", "sensor_msgs/msg/CameraInfo"),
            ("/imu", "sensor_msgs/msg/Imu"))}
        for i in range(frames):
            ns = t0 + i * 50_000_000
            tx_right = -seq.calib.fx * seq.calib.baseline_m
            for side, images, tx in (("left", seq.left, 0.0), ("right", seq.right, tx_right)):
                image = np.ascontiguousarray(images[i % 16])
                msg = T["sensor_msgs/msg/Image"](header=header(ns, f"{side}_camera"), height=h, width=w,
                                                 encoding="rgb8", is_bigendian=0, step=3 * w, data=image.ravel())
                writer.write(c[f"/{side}/image_raw"], ns, serialize(msg, "sensor_msgs/msg/Image"))
                P = np.c_[K, [tx, 0, 0]].ravel()
                fields = dict(zip(("K", "D", "R", "P") if ros1 else ("k", "d", "r", "p"),
                                  (K.ravel(), np.zeros(5), np.eye(3).ravel(), P), strict=True))
                info = T["sensor_msgs/msg/CameraInfo"](header=header(ns, f"{side}_camera"), height=h, width=w,
                                                       distortion_model="plumb_bob", binning_x=0, binning_y=0,
                                                       roi=roi, **fields)
                writer.write(c[f"/{side}/camera_info"], ns, serialize(info, "sensor_msgs/msg/CameraInfo"))
            for k in range(10):
                imu_ns = ns + k * 5_000_000
                omega = 0.3 * rng.standard_normal(3)
                msg = T["sensor_msgs/msg/Imu"](
                    header=header(imu_ns, "left_camera"), orientation=quat, orientation_covariance=np.zeros(9),
                    angular_velocity=vector(x=omega[0], y=omega[1], z=omega[2]),
                    angular_velocity_covariance=np.zeros(9),
                    linear_acceleration=vector(x=0.0, y=9.81, z=0.0), linear_acceleration_covariance=np.zeros(9))
                writer.write(c["/imu"], imu_ns, serialize(msg, "sensor_msgs/msg/Imu"))
    if not ros1:
        (folder / f"{folder.name}.mcap").rename(path)
        shutil.rmtree(folder)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=2000)
    parser.add_argument("--size", default="256x512", help="HxW")
    parser.add_argument("--format", choices=("mcap", "bag"), default="mcap")
    parser.add_argument("--bag-out", action="store_true", help="also write infer --bag-out (a second big file)")
    parser.add_argument("--model", default="stereonet-flying-noise")
    parser.add_argument("--scratch", type=Path, default=None, help="keep the bag and outputs here")
    args = parser.parse_args()
    h, w = (int(v) for v in args.size.split("x"))
    scratch = args.scratch or Path(tempfile.mkdtemp(prefix="mipstereo-bag-memory-"))
    scratch.mkdir(parents=True, exist_ok=True)
    try:
        bag = scratch / f"long.{args.format}"
        start = time.perf_counter()
        if not bag.exists():
            write_bag(bag, args.frames, (h, w), args.format)
        write_s = time.perf_counter() - start
        out = scratch / "out"
        shutil.rmtree(out, ignore_errors=True)
        command = [sys.executable, "-m", "mipstereo", "infer", str(bag), "--model", args.model, "--prior", "gyro",
                   "--mode", "filter", "--out", str(out), "--no-previews", "--no-video", "--device", "cpu"]
        if args.bag_out:
            command += ["--bag-out", str(scratch / "fused.mcap")]
        start = time.perf_counter()
        subprocess.run(command, check=True, stderr=subprocess.DEVNULL)
        infer_s = time.perf_counter() - start
        peak_mib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # KiB on Linux
        frames_done = len(list((out / "disparity").iterdir()))
        print(f"{datetime.date.today()}, {platform.machine()}, {os.cpu_count()} CPUs, "
              f"load average {os.getloadavg()[0]:.1f}")
        print("| bag | frames | size | bag on disk | write s | infer s | frames written | peak RSS of infer |")
        print("|---|---:|---|---:|---:|---:|---:|---:|")
        print(f"| {args.format}{' + --bag-out' if args.bag_out else ''} | {args.frames} | {h}x{w} | "
              f"{bag.stat().st_size / 2**30:.2f} GiB | {write_s:.0f} | {infer_s:.0f} | {frames_done} | "
              f"{peak_mib:.0f} MiB |")
    finally:
        if args.scratch is None:
            shutil.rmtree(scratch, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
