"""Disparity and depth files for a whole sequence, in the formats the next tool expects.

``OUT/`` after :func:`infer`::

    disparity/000000.png   uint16, disparity_px * 256, 0 = invalid (the KITTI convention)
    depth/000000.png       uint16 depth in mm, 0 = invalid   (or depth/000000.npy float32 metres)
    preview/000000.png     colour-mapped disparity
    video.mp4              left image | disparity, side by side
    run.json               what produced it (model, prior, mode, frames done)

with ``bag_out=FILE.mcap`` (or ``.bag``, or a folder) a ROS bag of the fused disparity, depth and
posterior variance stamped like the input frames (see :mod:`mipstereo.bag_writer`), and, with
``rerun=FILE.rrd``, a Rerun recording (see :mod:`mipstereo.recording`) of every frame, the
gyroscope stream and back-projected 3-D points; on resume it again holds every frame.

Each file is written under a temporary name and renamed, so an interrupted run leaves only whole
files. Causal modes (``filter``, or prior ``none``) stream: frames are written as they are
estimated, in constant memory. ``resume=True`` continues after the last frame written; the
filter's state at that frame is rebuilt by running the network over the frames before it again
(their files are not rewritten), so the continued outputs equal an uninterrupted run's.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm.auto import tqdm

from mipstereo import viz
from mipstereo.atomic import atomic_path
from mipstereo.bag_writer import bag_output
from mipstereo.data.sequence import Sequence
from mipstereo.fusion import SequenceEstimator

__all__ = ["InferConfig", "infer", "write_disparity_png", "read_disparity_png"]


@dataclass
class InferConfig:
    """What ``mipstereo infer`` writes."""

    prior: str = "gyro"  # the gyroscope kernel: the paper's main result, needs only a gyro
    mode: str = "filter"  # causal and streaming: what a live system would run
    lag: int | None = None  # look-ahead frames for mode "fixed-lag"
    depth: str | None = None  # "png" (uint16 mm), "npy" (float32 m) or None
    previews: bool = True  # colour PNGs a person can look at
    video: bool = True  # an MP4 of left | disparity
    fps: float = 10.0  # frame rate of the video
    batch_size: int = 4  # frames per network batch
    resume: bool = False  # continue an interrupted run in OUT
    force: bool = False  # write into a non-empty OUT that is not a run to resume
    rerun: Path | None = None  # a .rrd file for the Rerun viewer; optional: needs the rerun-sdk package
    bag_out: Path | None = None  # a .bag/.mcap/ROS 2 folder of disparity, depth, variance (mipstereo.bag_writer)


def _atomic_write(path: Path, write) -> None:
    with atomic_path(path) as tmp:
        write(str(tmp))


def write_disparity_png(path: Path, disparity_px: np.ndarray) -> None:
    """uint16 PNG of disparity * 256 (KITTI), 0 where invalid (<= 0 or not finite), clipped at 255.996 px."""
    d = np.nan_to_num(np.asarray(disparity_px, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    encoded = np.clip(np.round(d * 256.0), 0, 65535).astype(np.uint16)
    encoded[d <= 0] = 0
    _atomic_write(path, lambda tmp: _imwrite(tmp, encoded))


def read_disparity_png(path: Path) -> np.ndarray:
    """Disparity in px from a KITTI-convention uint16 PNG (0 = invalid)."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise FileNotFoundError(f"cannot read disparity PNG: {path}")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(f"{path}: expected a single-channel uint16 PNG, got {raw.dtype} with shape {raw.shape}")
    return raw.astype(np.float32) / 256.0


def _imwrite(path: str, image: np.ndarray) -> None:
    if not cv2.imwrite(path, image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR),
                       [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise OSError(f"could not write {path}")


class _Writer:
    """Writes one frame's outputs; the video is built at the end from the previews on disk."""

    def __init__(self, out: Path, seq: Sequence, config: InferConfig, vmax: float):
        self.out, self.seq, self.config, self.vmax = out, seq, config, vmax
        for sub in ["disparity"] + (["depth"] if config.depth else []) + (["preview"] if config.previews
                                                                         or config.video else []):
            (out / sub).mkdir(parents=True, exist_ok=True)

    def write(self, i: int, disparity: np.ndarray) -> None:
        name = f"{i:06d}"
        write_disparity_png(self.out / "disparity" / f"{name}.png", disparity)
        if self.config.depth == "png":
            depth_mm = np.clip(np.round(self.seq.calib.depth_from_disparity(disparity) * 1000.0), 0, 65535)
            _atomic_write(self.out / "depth" / f"{name}.png", lambda t: _imwrite(t, depth_mm.astype(np.uint16)))
        elif self.config.depth == "npy":
            depth = self.seq.calib.depth_from_disparity(disparity).astype(np.float32)
            _atomic_write(self.out / "depth" / f"{name}.npy", lambda t: np.save(t, depth))
        if self.config.previews or self.config.video:
            color = viz.disparity_to_color(disparity, vmax=self.vmax)
            _atomic_write(self.out / "preview" / f"{name}.png", lambda t: _imwrite(t, color))

    def video(self) -> Path:
        def frames():
            for i in range(len(self.seq)):
                color = cv2.cvtColor(cv2.imread(str(self.out / "preview" / f"{i:06d}.png")), cv2.COLOR_BGR2RGB)
                yield np.concatenate([np.asarray(self.seq.left[i]), color], axis=1)

        path = self.out / "video.mp4"
        viz.write_video(frames(), path, fps=self.config.fps)
        return path


def _check_out(out: Path, config: InferConfig, run_info: dict) -> int:
    """Frames already done (for resume), after refusing to clobber an unrelated non-empty folder."""
    if not out.exists() or not any(out.iterdir()):
        return 0
    run_file = out / "run.json"
    if config.resume:
        if not run_file.is_file():
            raise FileExistsError(f"{out} holds no run to resume (no run.json); use a new --out or --force")
        previous = json.loads(run_file.read_text())
        same = {k: previous.get(k) for k in run_info} == run_info
        if not same:
            raise ValueError(f"{run_file} was written by another configuration "
                             f"({ {k: previous.get(k) for k in run_info} }); cannot resume with {run_info}")
        return int(previous.get("frames_done", 0))
    if not config.force:
        raise FileExistsError(f"output folder {out} is not empty; pass --force to write into it "
                              "or --resume to continue an interrupted run")
    return 0


def infer(model: torch.nn.Module, seq: Sequence, out: Path, config: InferConfig,
          gp_prior: dict | None = None, model_name: str = "", progress: bool = True) -> dict:
    """Estimate every frame of ``seq`` and write the files described in the module docstring.

    Returns the contents of ``run.json``.
    """
    out = Path(out)
    run_info = {"sequence": seq.name, "n_frames": len(seq), "model": model_name, "prior": config.prior,
                "mode": config.mode, "lag": config.lag}
    done = _check_out(out, config, run_info)
    vmax = _disparity_range(seq, model)
    # Opened first, so a missing rerun-sdk fails before OUT is touched.
    with _open_recording(config, seq, vmax) as rerun_frame, bag_output(config.bag_out, seq) as bag_frame:
        def recording(i: int, disparity: np.ndarray, variance: float) -> None:
            rerun_frame(i, disparity, variance)
            bag_frame(i, disparity, variance)

        out.mkdir(parents=True, exist_ok=True)
        estimator = SequenceEstimator(model, prior=config.prior, mode=config.mode, gp_prior=gp_prior,
                                      lag=config.lag, batch_size=config.batch_size)
        writer = _Writer(out, seq, config, vmax)
        record = {**run_info, "config": asdict(config), "frames_done": done}

        def mark(frames_done: int) -> None:
            record["frames_done"] = frames_done
            text = json.dumps(record, indent=1, default=str)  # default=str: the Path of config.rerun
            _atomic_write(out / "run.json", lambda t: Path(t).write_text(text))

        mark(done)
        bar = tqdm(total=len(seq), initial=done, desc=f"infer {seq.name}", unit="frame", disable=not progress)
        # Frames before ``done`` are recorded too (their files are not rewritten): the .rrd is new each run.
        if estimator.is_causal:
            for frame in estimator.iter_frames(seq):
                recording(frame.index, frame.disparity, frame.variance)
                if frame.index >= done:
                    writer.write(frame.index, frame.disparity)
                    mark(frame.index + 1)
                    bar.update(1)
        else:
            result = estimator.run(seq)
            for i in range(len(seq)):
                recording(i, result.disparity[i], float(result.variance[i]))
                if i >= done:
                    writer.write(i, result.disparity[i])
                    mark(i + 1)
                    bar.update(1)
        bar.close()
    if config.video:
        record["video"] = str(writer.video().name)
        mark(len(seq))
    return record


@contextmanager
def _open_recording(config: InferConfig, seq: Sequence,
                    vmax: float) -> Iterator[Callable[[int, np.ndarray, float], None]]:
    """``record(i, disparity, variance)`` into ``config.rerun`` (with the gyro stream), or a no-op."""
    if config.rerun is None:
        yield lambda i, disparity, variance: None
        return
    from mipstereo.recording import RerunRecorder

    with RerunRecorder(config.rerun, seq.calib, poses=seq.poses, vmax_px=vmax) as recorder:
        if seq.gyro is not None:
            recorder.log_gyro(seq.gyro.t, seq.gyro.omega)
        def record(i: int, disparity: np.ndarray, variance: float) -> None:
            recorder.log_frame(i, float(seq.times[i]), np.asarray(seq.left[i]), disparity, variance)

        yield record


def _disparity_range(seq: Sequence, model: torch.nn.Module) -> float:
    """A fixed colour scale for the whole sequence, so previews do not flicker."""
    if seq.disparity is not None:
        gt = np.asarray(seq.disparity[:1])
        finite = gt[np.isfinite(gt) & (gt > 0)]
        if finite.size:
            return float(np.percentile(finite, 99.5))
    return float(getattr(model, "max_disparity", 0) or 0.4 * seq.calib.width / 2)
