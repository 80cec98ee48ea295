"""Turn what a user names on the command line into stereo sequences, lazily and one at a time.

A *source* is one of:

- ``synthetic:PRESET[:SEED[:FRAMES[:HxW]]]`` — a sequence rendered by :mod:`mipstereo.data.synthetic`;
- a folder in the mipstereo folder format (it holds ``frames.csv``), or a folder of such folders;
- a KITTI raw ``..._sync`` drive (it holds ``image_02``); ground truth is taken from
  ``kitti_depth_root/{val,train}/DRIVE`` when that exists;
- a EuRoC ``mav0`` folder, or a folder that holds one;
- a ROS bag: a ROS 1 ``.bag`` file, a ``.mcap`` file or a ROS 2 bag folder (``metadata.yaml``), with
  optional topic and calibration choices as a query: ``run.bag?left=/cam0/image_raw&right=/cam1/image_raw
  &imu=/imu0&calib=mav0`` (keys: see :data:`BAG_OPTIONS`; topics left out are discovered);
- ``kitti-val:RAW_ROOT`` — the paper's KITTI validation split (13 drives, 15 segments), ground
  truth from ``kitti_depth_root``;
- a single stereo pair in a Middlebury layout (``im0.png``/``im1.png``[/``disp0.pfm``/``calib.txt``],
  OpenCV's ``NAMEL.jpg``/``NAMER.jpg``[/``NAMEGT.png``] or ``left.png``/``right.png``) as a one-frame
  sequence, at full size, or
  ``middlebury:PAIR_DIR:SCALE`` resized by SCALE (e.g. ``middlebury:aloe:0.25``).

Each source yields ``(name, load)`` pairs where ``load()`` builds the :class:`Sequence`, so that a
sequence that fails to load can be reported and skipped while the rest still run.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

from mipstereo.data.sequence import Sequence

__all__ = ["SequenceSource", "resolve_sources", "source_paths", "missing_motion", "parse_size", "split_bag_spec",
           "BAG_OPTIONS"]

SequenceSource = tuple[str, Callable[[], Sequence]]

NO_IMU = "none"  # the ?imu= value that loads a bag without its IMU (a topic name otherwise)

# query keys of a bag source -> what they set
BAG_OPTIONS = {
    "left": "left image topic (sensor_msgs/Image or CompressedImage)",
    "right": "right image topic",
    "imu": f"sensor_msgs/Imu topic, or {NO_IMU!r} to load without the IMU",
    "left_info": "left sensor_msgs/CameraInfo topic",
    "right_info": "right sensor_msgs/CameraInfo topic",
    "disparity": "stereo_msgs/DisparityImage ground-truth topic",
    "calib": "a EuRoC mav0 folder or a calib.yaml, for bags without CameraInfo",
    "tolerance": "largest left/right header-stamp difference of a pair, in seconds",
}


def missing_motion(seq: Sequence, prior: str) -> str | None:
    """Why ``seq`` cannot drive ``prior`` (the prior's own sentence), or None; where the loader knows
    which file lacked the poses (``extras["poses_missing"]``, e.g. an empty EuRoC ground truth), the
    sentence names that file (the gyro's source, ``extras["gyro_source"]``, the prior kind names itself)."""
    from mipstereo.fusion import get_prior

    reason = get_prior(prior).missing(seq)
    if reason is None:
        return None
    if get_prior(prior).needs_poses and seq.poses is None and seq.extras.get("poses_missing"):
        reason = f"{reason}: {seq.extras['poses_missing']}"
    return reason


def parse_size(text: str) -> tuple[int, int]:
    """'256x512' -> (256, 512) as (H, W); anything else is a clear error."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"size must look like HxW in pixels, e.g. 256x512; got {text!r}") from None
    if not (8 <= h <= 8192 and 8 <= w <= 8192):
        raise ValueError(f"size must be between 8 and 8192 pixels per side; got {text!r}")
    return h, w


def _synthetic(spec: str, lazy: bool = False) -> SequenceSource:
    parts = spec.split(":")[1:]
    if not parts or len(parts) > 4:
        raise ValueError(f"synthetic source must look like synthetic:PRESET[:SEED[:FRAMES[:HxW]]], got {spec!r}")
    preset = parts[0]
    seed = _spec_int(spec, "SEED", parts[1], 0) if len(parts) > 1 else 0
    frames = _spec_int(spec, "FRAMES", parts[2], 1) if len(parts) > 2 else 40
    size = parse_size(parts[3]) if len(parts) > 3 else (128, 256)

    def load() -> Sequence:
        from mipstereo.data import synthetic

        return synthetic.render(preset, frames, size=size, seed=seed, lazy=lazy)

    return f"{preset}-s{seed}", load


def _spec_int(spec: str, field: str, text: str, minimum: int) -> int:
    """One integer field of a synthetic:PRESET[:SEED[:FRAMES[:HxW]]] spec, >= ``minimum``."""
    try:
        value = int(text)
    except ValueError:
        value = None
    if value is None or value < minimum:
        raise ValueError(f"{spec}: {field} must be an integer >= {minimum}, got {text!r} "
                         "(synthetic:PRESET[:SEED[:FRAMES[:HxW]]])")
    return value


def resolve_sources(specs: list[str], kitti_depth_root: str | None = None, streamed: bool = False
                    ) -> list[SequenceSource]:
    """Expand each spec into named lazy loaders; a path that is none of the known kinds is an error.

    ``streamed``: the caller reads each frame in order (``infer``), so a synthetic sequence renders each
    frame when it is read (constant memory; :func:`mipstereo.data.synthetic.render`'s ``lazy``)."""
    sources: list[SequenceSource] = []
    for spec in specs:
        if spec.startswith("synthetic:"):
            sources.append(_synthetic(spec, lazy=streamed))
            continue
        if spec.startswith("middlebury:"):
            sources.append(_middlebury_spec(spec))
            continue
        if spec.startswith("kitti-val:"):
            sources.extend(_kitti_val(spec[len("kitti-val:"):], kitti_depth_root))
            continue
        path = Path(spec)
        if not path.exists() and "?" in spec:
            bag, options = split_bag_spec(spec)
            sources.append(_bag(bag, options))
            continue
        if not path.exists():
            raise FileNotFoundError(f"no such sequence or data set: {spec}")
        sources.extend(_resolve_path(path, kitti_depth_root))
    return sources


def source_paths(spec: str, kitti_depth_root: str | None = None) -> list[Path]:
    """The files and folders a source spec reads (the sequence folder, the bag file or folder, a bag's
    ``calib=`` folder, the KITTI depth root), for refusing an output that would overwrite one of them."""
    paths: list[Path] = [Path(kitti_depth_root)] if kitti_depth_root else []
    if spec.startswith("synthetic:"):
        return paths
    if spec.startswith("kitti-val:"):
        return [*paths, Path(spec[len("kitti-val:"):])]
    if spec.startswith("middlebury:"):
        head, sep, tail = spec[len("middlebury:"):].rpartition(":")
        try:
            float(tail)
            folder = head if sep else tail
        except ValueError:
            folder = spec[len("middlebury:"):]
        return [*paths, Path(folder)]
    if not Path(spec).exists() and "?" in spec:
        from urllib.parse import parse_qsl

        text, _, query = spec.partition("?")
        calib = dict(parse_qsl(query, keep_blank_values=True)).get("calib")
        return [*paths, Path(text), *([Path(calib)] if calib else [])]
    return [*paths, Path(spec)]


def split_bag_spec(spec: str) -> tuple[Path, dict[str, str]]:
    """'run.bag?left=/a&imu=none' -> (Path('run.bag'), {'left': '/a', 'imu': 'none'}), keys checked."""
    from urllib.parse import parse_qsl

    text, _, query = spec.partition("?")
    path = Path(text)
    try:
        pairs = parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query))
    except ValueError:
        raise ValueError(f"{spec}: the options after '?' must look like key=value&key=value") from None
    options = dict(pairs)
    repeated = sorted({key for key, _ in pairs if [k for k, _ in pairs].count(key) > 1})
    if repeated:
        raise ValueError(f"{spec}: bag option {', '.join(repeated)} is given more than once; give each key once")
    unknown = sorted(set(options) - set(BAG_OPTIONS))
    if unknown:
        raise ValueError(f"{spec}: unknown bag option {', '.join(unknown)} (expected {', '.join(BAG_OPTIONS)})")
    if not path.exists():
        raise FileNotFoundError(f"no such bag: {path}")
    from mipstereo.data.rosbag import is_bag

    if not is_bag(path):
        raise ValueError(f"{path} is not a bag (expected a .bag or .mcap file, or a ROS 2 bag folder with "
                         "metadata.yaml); only bags take ?options")
    return path, options


def _bag(path: Path, options: dict[str, str]) -> SequenceSource:
    tolerance, tolerance_s = options.get("tolerance"), None
    if tolerance is not None:
        try:
            tolerance_s = float(tolerance)
        except ValueError:
            tolerance_s = -1.0
        if not tolerance_s > 0:
            raise ValueError(f"{path}: tolerance={tolerance!r} must be a positive number of seconds")

    def load() -> Sequence:
        from mipstereo.data import rosbag

        topics = {k: options[k] for k in ("left", "right", "left_info", "right_info", "disparity") if k in options}
        imu = options.get("imu")
        return rosbag.load(path, **topics, imu="" if imu == NO_IMU else imu, calib=options.get("calib"),
                           pair_tolerance_s=tolerance_s,
                           report=lambda line: print(line, file=sys.stderr))

    return (path.stem if path.is_file() else path.name), load


def _resolve_path(path: Path, kitti_depth_root: str | None) -> list[SequenceSource]:
    from mipstereo.data.rosbag import is_bag

    if is_bag(path):
        return [_bag(path, {})]
    if path.is_file():
        raise ValueError(f"{path} is a file but not a bag (.bag, .mcap); a sequence is a folder (with frames.csv), "
                         "a KITTI drive, a EuRoC mav0, a stereo pair, a bag, a folder of those, or "
                         "synthetic:PRESET[:SEED[:FRAMES[:HxW]]]")
    if (path / "frames.csv").is_file():
        return [(path.name, lambda p=path: _load_folder(p))]
    if (path / "image_02").is_dir():
        return [(path.name, lambda p=path: _load_kitti(p, kitti_depth_root))]
    for mav0 in (path, path / "mav0"):
        if (mav0 / "cam0").is_dir() and (mav0 / "cam1").is_dir():
            name = path.name if path.name != "mav0" else path.parent.name
            return [(name, lambda p=mav0: _load_euroc(p))]
    if _is_pair_folder(path):
        return [(path.name, lambda p=path: _load_middlebury(p, 1.0))]
    children = sorted(p for p in path.iterdir() if p.is_dir())
    found = [src for child in children for src in _resolve_child(child, kitti_depth_root)]
    if not found:
        raise ValueError(f"{path} is not a sequence folder (no frames.csv), a KITTI drive (no image_02), "
                         "a EuRoC mav0, a stereo pair (im0.png + im1.png or left.png + right.png), a ROS 2 bag "
                         "(no metadata.yaml), "
                         "or a folder of those")
    return found


def _resolve_child(child: Path, kitti_depth_root: str | None) -> list[SequenceSource]:
    try:
        return _resolve_path(child, kitti_depth_root)
    except ValueError:
        return []


def _kitti_val(raw_root: str, depth_root: str | None) -> list[SequenceSource]:
    from mipstereo.data import kitti

    if depth_root is None:
        raise ValueError("kitti-val:RAW_ROOT needs the depth annotations root too (--kitti-depth DIR)")
    return [(segment.name, segment.load) for segment in kitti.paper_val_split(raw_root, depth_root)]


def _middlebury_spec(spec: str) -> SequenceSource:
    body = spec[len("middlebury:"):]
    head, sep, tail = body.rpartition(":")
    try:
        folder, scale = (head, float(tail)) if sep else (body, 1.0)
    except ValueError:
        folder, scale = body, 1.0
    path = Path(folder)
    if not _is_pair_folder(path):
        from mipstereo.data.middlebury import PAIR_NAMES

        raise FileNotFoundError(f"{spec}: {path} holds no stereo pair (expected {PAIR_NAMES}); the form is "
                                "middlebury:PAIR_DIR[:SCALE]")
    if not 0 < scale <= 8:
        raise ValueError(f"{spec}: SCALE must be in (0, 8], e.g. 0.25; got {tail!r}")
    return f"{path.name}@{scale:g}", lambda: _load_middlebury(path, scale)


def _is_pair_folder(path: Path) -> bool:
    from mipstereo.data import middlebury

    return middlebury.find_pair(path) is not None


def _load_middlebury(path: Path, scale: float) -> Sequence:
    from mipstereo.data import middlebury

    return middlebury.load(path, scale=scale)


def _load_folder(path: Path) -> Sequence:
    from mipstereo.data import folder

    return folder.load(path, report=lambda line: print(line, file=sys.stderr))


def _load_kitti(drive: Path, depth_root: str | None) -> Sequence:
    from mipstereo.data import kitti

    depth_dir = None
    if depth_root is not None:
        for split in ("val", "train"):
            candidate = Path(depth_root) / split / drive.name
            if candidate.is_dir():
                depth_dir = candidate
                break
    return kitti.load(drive, depth_dir=depth_dir, report=lambda line: print(line, file=sys.stderr))


def _load_euroc(mav0: Path) -> Sequence:
    from mipstereo.data import euroc

    return euroc.load(mav0, report=lambda line: print(line, file=sys.stderr))
