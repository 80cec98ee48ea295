"""Fake data-set trees in the real on-disk layouts, written into a test's tmp_path.

Each builder writes the files exactly as the data set distributes them (names, headers, number
formats) and returns what it wrote, so tests can compare a loader's output with the values that
went in rather than with the loader's own earlier output.

The calibration numbers are the real ones (KITTI 2011_09_26; EuRoC MH_01 cam0/cam1, found in
public copies of those files), with the intrinsics scaled to the tiny test images.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime, timedelta
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

# ---------------------------------------------------------------------------------------------------
# KITTI raw + depth annotations

KITTI_R_RECT_00 = np.array([9.999239e-01, 9.837760e-03, -7.445048e-03, -9.869795e-03, 9.999421e-01,
                            -4.278459e-03, 7.402527e-03, 4.351614e-03, 9.999631e-01]).reshape(3, 3)
KITTI_R_VELO_TO_CAM = np.array([7.533745e-03, -9.999714e-01, -6.166020e-04, 1.480249e-02, 7.280733e-04,
                                -9.998902e-01, 9.998621e-01, 7.523790e-03, 1.480755e-02]).reshape(3, 3)
KITTI_T_VELO_TO_CAM = np.array([-4.069766e-03, -7.631618e-02, -2.717806e-01])
KITTI_R_IMU_TO_VELO = np.array([9.999976e-01, 7.553071e-04, -2.035826e-03, -7.854027e-04, 9.998898e-01,
                                -1.482298e-02, 2.024406e-03, 1.482454e-02, 9.998881e-01]).reshape(3, 3)
KITTI_T_IMU_TO_VELO = np.array([-8.086759e-01, 3.195559e-01, -7.997231e-01])
# Real 2011_09_26 rectified projections, full resolution 1242x375: fx, cx, cy and P[:, 3].
KITTI_FULL_WIDTH = 1242
KITTI_P02_COL3 = np.array([4.485728e+01, 2.163791e-01, 2.745884e-03])
KITTI_P03_COL3 = np.array([-3.395242e+02, 2.199936e+00, 2.729905e-03])
KITTI_FX, KITTI_CX, KITTI_CY = 7.215377e+02, 6.095593e+02, 1.728540e+02


@dataclass
class FakeKittiDrive:
    """What :func:`make_kitti_drive` wrote. Arrays are per frame of the drive unless said otherwise."""

    raw_root: Path
    date: str
    drive: str  # "0001"
    drive_dir: Path
    depth_dir: Path | None
    P2: np.ndarray  # [3, 4]
    P3: np.ndarray  # [3, 4]
    image_ns: np.ndarray  # [N] int64 ns since the epoch
    oxts_ns: np.ndarray  # [N]
    packets: np.ndarray  # [N, 30] as written
    left: np.ndarray  # [N, H, W, 3] uint8 RGB
    right: np.ndarray
    depth_png: dict[int, np.ndarray] = field(default_factory=dict)  # frame -> uint16 [H, W]
    extract_ns: np.ndarray | None = None  # [M] unsynced log, as written (repeats included)
    extract_packets: np.ndarray | None = None  # [M, 30]


def kitti_timestamp(ns: int) -> str:
    """KITTI's "YYYY-MM-DD HH:MM:SS.fffffffff" for ns since the epoch (UTC)."""
    seconds, frac = divmod(int(ns), 1_000_000_000)
    stamp = datetime(1970, 1, 1) + timedelta(seconds=seconds)
    return f"{stamp:%Y-%m-%d %H:%M:%S}.{frac:09d}"


def _ns(text: str) -> int:
    whole, frac = text.split(".")
    base = datetime.strptime(whole, "%Y-%m-%d %H:%M:%S") - datetime(1970, 1, 1)
    return (base.days * 86400 + base.seconds) * 1_000_000_000 + int(frac)


def _oxts_line(packet: np.ndarray) -> str:
    floats = " ".join(f"{v:.12g}" for v in packet[:25])
    ints = " ".join(str(int(v)) for v in packet[25:])
    return f"{floats} {ints}"


def _random_packets(rng: np.random.Generator, n: int) -> np.ndarray:
    """OXTS packets [n, 30] near Karlsruhe with plausible motion and small random rates."""
    k = np.arange(n)[:, None]
    packets = np.zeros((n, 30))
    packets[:, 0:3] = [49.011, 8.4237, 112.8] + k * [1e-5, 2e-5, 0.01]
    packets[:, 3:6] = [0.02, -0.01, 1.3] + 0.01 * rng.standard_normal((n, 3))
    packets[:, 6:17] = rng.standard_normal((n, 11))
    packets[:, 17:23] = 0.05 * rng.standard_normal((n, 6))
    packets[:, 23:25] = [0.3, 0.05]
    packets[:, 25:30] = [4, 10, 4, 4, 0]
    return packets


def _write_timestamps(path: Path, ns: np.ndarray) -> None:
    path.write_text("".join(kitti_timestamp(t) + "\n" for t in ns))


def write_kitti_calibration(date_dir: Path, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Write the three calibration files of a recording day, scaled to ``width``; returns (P2, P3)."""
    s = width / KITTI_FULL_WIDTH
    K = np.array([[KITTI_FX * s, 0, KITTI_CX * s], [0, KITTI_FX * s, KITTI_CY * s], [0, 0, 1]])
    P2 = np.hstack([K, (KITTI_P02_COL3 * [s, s, 1])[:, None]])
    P3 = np.hstack([K, (KITTI_P03_COL3 * [s, s, 1])[:, None]])
    P0 = np.hstack([K, np.zeros((3, 1))])
    P1 = np.hstack([K, np.array([[-3.875744e+02 * s], [0], [0]])])

    def fmt(a: np.ndarray) -> str:
        return " ".join(f"{v:.6e}" for v in np.ravel(a))

    lines = ["calib_time: 09-Jan-2012 13:57:47", "corner_dist: 9.950000e-02"]
    for cam, P in enumerate((P0, P1, P2, P3)):
        lines += [f"S_0{cam}: 1.392000e+03 5.120000e+02", f"K_0{cam}: {fmt(K)}",
                  f"D_0{cam}: -3.728755e-01 2.037299e-01 2.219027e-03 1.383707e-03 -7.233722e-02",
                  f"R_0{cam}: {fmt(np.eye(3))}", f"T_0{cam}: {fmt(P[:, 3] / P[0, 0])}",
                  f"S_rect_0{cam}: {fmt([width, round(375 * s)])}",
                  f"R_rect_0{cam}: {fmt(KITTI_R_RECT_00 if cam == 0 else np.eye(3))}",
                  f"P_rect_0{cam}: {fmt(P)}"]
    date_dir.mkdir(parents=True, exist_ok=True)
    (date_dir / "calib_cam_to_cam.txt").write_text("\n".join(lines) + "\n")
    (date_dir / "calib_velo_to_cam.txt").write_text(
        f"calib_time: 15-Mar-2012 11:37:16\nR: {fmt(KITTI_R_VELO_TO_CAM)}\nT: {fmt(KITTI_T_VELO_TO_CAM)}\n"
        "delta_f: 0.000000e+00 0.000000e+00\ndelta_c: 0.000000e+00 0.000000e+00\n")
    (date_dir / "calib_imu_to_velo.txt").write_text(
        f"calib_time: 25-May-2012 16:47:16\nR: {fmt(KITTI_R_IMU_TO_VELO)}\nT: {fmt(KITTI_T_IMU_TO_VELO)}\n")
    # What was written, at the precision it was written with.
    return tuple(np.array(fmt(P).split(), dtype=np.float64).reshape(3, 4) for P in (P2, P3))


def make_kitti_drive(root: Path, rng: np.random.Generator, *, n_frames: int = 8,
                     size: tuple[int, int] = (24, 40), date: str = "2011_09_26", drive: str = "0001",
                     start: str = "2011-09-26 23:59:59.612345678", depth_skip: int | None = 2,
                     extract: bool = False, split: str = "val") -> FakeKittiDrive:
    """Write a raw sync drive (images, timestamps, OXTS, calibration) and optionally its depth annotations.

    The default start time makes the drive cross midnight. ``depth_skip`` frames at either end get no
    annotation (the real annotations skip 5); None writes no annotation folder. ``extract`` also writes
    a ~100 Hz unsynced OXTS log in the sibling ``_extract`` drive, with one repeated timestamp.
    """
    h, w = size
    name = f"{date}_drive_{drive}_sync"
    date_dir = Path(root) / date
    drive_dir = date_dir / name
    P2, P3 = write_kitti_calibration(date_dir, w)

    t0 = _ns(start)
    image_ns = t0 + np.cumsum(np.r_[0, rng.integers(103_000_000, 104_000_000, n_frames - 1)]).astype(np.int64)
    oxts_ns = image_ns + rng.integers(-4_000_000, 4_000_000, n_frames)
    packets = _random_packets(rng, n_frames)
    left = rng.integers(0, 256, (n_frames, h, w, 3), dtype=np.uint8)
    right = rng.integers(0, 256, (n_frames, h, w, 3), dtype=np.uint8)
    for sub, images in (("image_02", left), ("image_03", right)):
        (drive_dir / sub / "data").mkdir(parents=True)
        for i, image in enumerate(images):
            bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
            cv2.imwrite(str(drive_dir / sub / "data" / f"{i:010d}.png"), bgr)
        _write_timestamps(drive_dir / sub / "timestamps.txt", image_ns)
    (drive_dir / "oxts" / "data").mkdir(parents=True)
    for i, packet in enumerate(packets):
        (drive_dir / "oxts" / "data" / f"{i:010d}.txt").write_text(_oxts_line(packet) + "\n")
    _write_timestamps(drive_dir / "oxts" / "timestamps.txt", oxts_ns)

    fake = FakeKittiDrive(raw_root=Path(root), date=date, drive=drive, drive_dir=drive_dir, depth_dir=None,
                          P2=P2, P3=P3, image_ns=image_ns, oxts_ns=oxts_ns, packets=packets, left=left,
                          right=right)
    if extract:
        m = 10 * n_frames + 20
        ns = (image_ns[0] - 100_000_000 + np.arange(m) * 10_000_000 + rng.integers(-200_000, 200_000, m))
        ns[m // 2] = ns[m // 2 - 1]  # the real unsynced logs repeat a timestamp now and then
        fake.extract_ns, fake.extract_packets = ns.astype(np.int64), _random_packets(rng, m)
        oxts_dir = date_dir / f"{date}_drive_{drive}_extract" / "oxts"
        (oxts_dir / "data").mkdir(parents=True)
        for i, packet in enumerate(fake.extract_packets):
            (oxts_dir / "data" / f"{i:010d}.txt").write_text(_oxts_line(packet) + "\n")
        _write_timestamps(oxts_dir / "timestamps.txt", fake.extract_ns)
    if depth_skip is not None:
        fake.depth_dir = Path(root) / "data_depth_annotated" / split / name
        gt_dir = fake.depth_dir / "proj_depth" / "groundtruth" / "image_02"
        gt_dir.mkdir(parents=True)
        for i in range(depth_skip, n_frames - depth_skip):
            depth = (rng.uniform(2.0, 80.0, (h, w)) * 256).astype(np.uint16)
            depth[rng.random((h, w)) < 0.7] = 0  # annotations are sparse
            cv2.imwrite(str(gt_dir / f"{i:010d}.png"), depth)
            fake.depth_png[i] = depth
    return fake


# ---------------------------------------------------------------------------------------------------
# EuRoC / ASL mav0

EUROC_T_BS_CAM0 = np.array([
    [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
    [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
    [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
    [0.0, 0.0, 0.0, 1.0]])
EUROC_T_BS_CAM1 = np.array([
    [0.0125552670891, -0.999755099723, 0.0182237714554, -0.0198435579556],
    [0.999598781151, 0.0130119051815, 0.0251588363115, 0.0453689425024],
    [-0.0253898008918, 0.0179005838253, 0.999517347078, 0.00786212447038],
    [0.0, 0.0, 0.0, 1.0]])
EUROC_INTRINSICS = {0: (458.654, 457.296, 367.215, 248.375), 1: (457.587, 456.134, 379.999, 255.238)}
EUROC_DISTORTION = {0: (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05),
                    1: (-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05)}
EUROC_START_NS = 1403636579763555584  # MH_01_easy's first camera timestamp

EUROC_CAMERA_YAML = """%YAML:1.0
# General sensor definitions.
sensor_type: camera
comment: VI-Sensor cam{index} (MT9M034)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [{t_bs}]

# Camera specific definitions.
rate_hz: 20
resolution: [{width}, {height}]
camera_model: pinhole
intrinsics: [{intrinsics}] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [{distortion}]
"""

EUROC_IMU_YAML = """%YAML:1.0
#Default imu sensor yaml file
sensor_type: imu
comment: VI-Sensor IMU (ADIS16448)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [1.0, 0.0, 0.0, 0.0,
         0.0, 1.0, 0.0, 0.0,
         0.0, 0.0, 1.0, 0.0,
         0.0, 0.0, 0.0, 1.0]
rate_hz: 200

# inertial sensor noise model parameters (static)
gyroscope_noise_density: 1.6968e-04     # [ rad / s / sqrt(Hz) ]   ( gyro "white noise" )
gyroscope_random_walk: 1.9393e-05       # [ rad / s^2 / sqrt(Hz) ] ( gyro bias diffusion )
accelerometer_noise_density: 2.0000e-3  # [ m / s^2 / sqrt(Hz) ]   ( accel "white noise" )
accelerometer_random_walk: 3.0000e-3    # [ m / s^3 / sqrt(Hz) ].  ( accel bias diffusion )
"""

EUROC_IMU_HEADER = ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
                    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]")
EUROC_GT_HEADER = ("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], "
                   "q_RS_y [], q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], "
                   "b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], "
                   "b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]")


@dataclass
class EurocCameraSpec:
    """One camera as written to its sensor.yaml: K [3, 3], D [4], T_BS [4, 4], (width, height)."""

    K: np.ndarray
    D: np.ndarray
    T_BS: np.ndarray
    size: tuple[int, int]


@dataclass
class FakeEuroc:
    """What :func:`make_euroc` wrote."""

    mav0: Path
    cams: tuple[EurocCameraSpec, EurocCameraSpec]
    frame_ns: np.ndarray  # [N] ns of the pairs present in both cameras
    images: dict[int, np.ndarray] = field(default_factory=dict)  # camera -> [N, H, W] uint8 as written
    imu_ns: np.ndarray | None = None  # [M]
    imu_omega: np.ndarray | None = None  # [M, 3] rad/s in the IMU frame
    gt_ns: np.ndarray | None = None  # [G]
    gt_p: np.ndarray | None = None  # [G, 3] body position in world, m
    gt_q_wxyz: np.ndarray | None = None  # [G, 4] body-to-world rotation


def euroc_camera(index: int, width: int, height: int) -> EurocCameraSpec:
    """The real MH_01 camera ``index`` with its intrinsics scaled to ``width`` x ``height``."""
    fu, fv, cu, cv = EUROC_INTRINSICS[index]
    sx, sy = width / 752, height / 480
    K = np.array([[fu * sx, 0, cu * sx], [0, fv * sy, cv * sy], [0, 0, 1]])
    T = EUROC_T_BS_CAM0 if index == 0 else EUROC_T_BS_CAM1
    return EurocCameraSpec(K=K, D=np.array(EUROC_DISTORTION[index]), T_BS=T.copy(), size=(width, height))


def write_euroc_camera_yaml(path: Path, index: int, cam: EurocCameraSpec) -> None:
    rows = [", ".join(repr(float(v)) for v in row) for row in cam.T_BS]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(EUROC_CAMERA_YAML.format(
        index=index, t_bs=",\n         ".join(rows), width=cam.size[0], height=cam.size[1],
        intrinsics=", ".join(repr(float(v)) for v in (cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2])),
        distortion=", ".join(repr(float(v)) for v in cam.D)))


def render_points(cam: EurocCameraSpec, points_cam: np.ndarray, sigma_px: float = 1.3) -> np.ndarray:
    """A dark image [H, W] uint8 with a Gaussian spot at each point [P, 3] (camera frame, m) projected
    through the camera's distorted pinhole model."""
    w, h = cam.size
    px, _ = cv2.projectPoints(points_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.D)
    yy, xx = np.mgrid[0:h, 0:w]
    image = np.zeros((h, w))
    for u, v in px.reshape(-1, 2):
        image += np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * sigma_px ** 2))
    return np.clip(np.rint(240 * image), 0, 255).astype(np.uint8)


def make_euroc(root: Path, rng: np.random.Generator, *, n_frames: int = 6, size: tuple[int, int] = (48, 32),
               points_cam0: np.ndarray | None = None, imu: bool = True, groundtruth: bool = True,
               gt_starts_late: bool = True) -> FakeEuroc:
    """Write ``root/mav0`` with cam0, cam1 (20 Hz), imu0 (200 Hz) and state_groundtruth_estimate0.

    ``size`` is (width, height). Images are random, or show spots at ``points_cam0`` [P, 3] (cam0
    frame, m) when given. cam1 has one extra frame that cam0 lacks (it must be dropped). With
    ``gt_starts_late`` the ground truth starts after the first frame, as in MH_01. The ground-truth
    body motion is a constant-rate rotation and a constant velocity, so interpolation is exact.
    """
    width, height = size
    mav0 = Path(root) / "mav0"
    cams = (euroc_camera(0, width, height), euroc_camera(1, width, height))
    frame_ns = EUROC_START_NS + 50_000_000 * np.arange(n_frames, dtype=np.int64)
    extra_ns = int(frame_ns[-1] + 50_000_000)
    fake = FakeEuroc(mav0=mav0, cams=cams, frame_ns=frame_ns)
    T_c1_c0 = np.linalg.inv(cams[1].T_BS) @ cams[0].T_BS
    for index, cam in enumerate(cams):
        cam_dir = mav0 / f"cam{index}"
        write_euroc_camera_yaml(cam_dir / "sensor.yaml", index, cam)
        (cam_dir / "data").mkdir(parents=True)
        if points_cam0 is None:
            images = rng.integers(0, 256, (n_frames, height, width), dtype=np.uint8)
        else:
            pts = points_cam0 if index == 0 else points_cam0 @ T_c1_c0[:3, :3].T + T_c1_c0[:3, 3]
            images = np.stack([render_points(cam, pts)] * n_frames)
        fake.images[index] = images
        stamps = list(frame_ns) + ([extra_ns] if index == 1 else [])
        rows = ["#timestamp [ns],filename"]
        for k, ns in enumerate(stamps):
            image = images[k] if k < n_frames else images[-1]
            cv2.imwrite(str(cam_dir / "data" / f"{ns}.png"), image)
            rows.append(f"{ns},{ns}.png")
        (cam_dir / "data.csv").write_text("\r\n".join(rows) + "\r\n")  # the real files use CRLF
    if imu:
        fake.imu_ns = frame_ns[0] - 20_000_000 + 5_000_000 * np.arange(10 * n_frames + 10, dtype=np.int64)
        fake.imu_omega = 0.5 * rng.standard_normal((len(fake.imu_ns), 3))
        acc = rng.standard_normal((len(fake.imu_ns), 3)) + [9.81, 0, 0]
        (mav0 / "imu0").mkdir(parents=True)
        (mav0 / "imu0" / "sensor.yaml").write_text(EUROC_IMU_YAML)
        rows = [EUROC_IMU_HEADER] + [f"{ns},{','.join(repr(float(v)) for v in np.r_[w, a])}"
                                     for ns, w, a in zip(fake.imu_ns, fake.imu_omega, acc, strict=True)]
        (mav0 / "imu0" / "data.csv").write_text("\n".join(rows) + "\n")
    if groundtruth:
        first = frame_ns[1] - 2_000_000 if gt_starts_late else frame_ns[0] - 10_000_000
        fake.gt_ns = first + 5_000_000 * np.arange(10 * n_frames + 10, dtype=np.int64)
        t = (fake.gt_ns - frame_ns[0]) / 1e9
        fake.gt_p, fake.gt_q_wxyz = euroc_body_motion(t)
        gt_dir = mav0 / "state_groundtruth_estimate0"
        gt_dir.mkdir(parents=True)
        (gt_dir / "sensor.yaml").write_text(
            "%YAML:1.0\nsensor_type: visual-inertial\ncomment: The nonlinear least-squares batch solution\n"
            "T_BS:\n  cols: 4\n  rows: 4\n"
            "  data: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]\n")
        rest = rng.standard_normal((len(t), 9))
        table = np.c_[fake.gt_p, fake.gt_q_wxyz, rest]
        rows = [EUROC_GT_HEADER] + [f"{ns}," + ",".join(f"{v:.9f}" for v in row)
                                    for ns, row in zip(fake.gt_ns, table, strict=True)]
        (gt_dir / "data.csv").write_text("\n".join(rows) + "\n")
    return fake


def euroc_body_motion(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The fake ground truth at times ``t`` [G] s: positions [G, 3] m and quaternions [G, 4] (w, x, y, z).

    Constant velocity and a constant-rate rotation about a fixed world axis, so that linear and
    spherical-linear interpolation between samples reproduce it exactly.
    """
    p = np.array([4.688319, -1.786938, 0.783338]) + np.outer(t, [0.3, -0.2, 0.05])
    axis = np.array([0.2, -0.3, 0.93]) / np.linalg.norm([0.2, -0.3, 0.93])
    R = Rotation.from_rotvec(np.outer(t, 0.8 * axis)) * Rotation.from_quat([-0.153029, -0.827383, -0.082152,
                                                                             0.534108])
    xyzw = R.as_quat()
    return p, np.c_[xyzw[:, 3], xyzw[:, :3]]
