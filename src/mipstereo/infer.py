"""Disparity and depth files for a whole sequence, in the formats the next tool expects.

``OUT/`` after :func:`infer`::

    disparity/000000.png   uint16, disparity_px * 256, 0 = invalid (the KITTI convention)
    depth/000000.png       uint16 depth in mm, 0 = invalid   (or depth/000000.npy float32 metres)
    preview/000000.png     colour-mapped disparity (| trust, with its colour bar, when there is a trust map)
    trust/000000.png       per-pixel noise models only: uint16, trust in the prior * 65535 (read_trust_png)
    video.mp4              left image | disparity (| trust), side by side
    run.json               what produced it (model, prior, mode, frames done, colour range)

A per-pixel noise model (``noise="pixel"``: the estimator's :attr:`~SequenceEstimator.gives_trust`)
gives each frame a trust map in (0, 1] (:func:`mipstereo.fusion.trust.image_trust`: the minimum over
the fused levels at the image's size); it is written to every output (trust/, previews, video,
``/mipstereo/trust`` in the bag, ``fusion/trust`` in the recording). Other noise models write none.

with ``bag_out=FILE.mcap`` (or ``.bag``, or a folder) a ROS bag of the fused disparity, depth and
posterior variance stamped like the input frames (see :mod:`mipstereo.bag_writer`), and, with
``rerun=FILE.rrd``, a Rerun recording (see :mod:`mipstereo.recording`). The layout, the colour
scale, resume and what a failed run leaves are described in docs/infer.md.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm.auto import tqdm

from mipstereo import viz
from mipstereo.atomic import atomic_path, atomic_write_image, remove_stale_temporaries
from mipstereo.bag_writer import bag_output, check_bag_target
from mipstereo.data.disparity_png import read_disparity_png, write_disparity_png
from mipstereo.data.sequence import Sequence
from mipstereo.fusion import DEFAULT_FUSION, FusionConfig, SequenceEstimator
from mipstereo.fusion.trust import image_trust

__all__ = ["InferConfig", "colour_range_px", "infer", "read_trust_png", "TRUST_PNG_SCALE"]

TRUST_PNG_SCALE = 65535  # codes per unit of trust: trust 1 is the largest uint16 code, steps of 1.5e-5


@dataclass
class InferConfig:
    """What ``mipstereo infer`` writes."""

    prior: str = "gyro"  # the gyroscope kernel: the paper's main result, needs only a gyro
    mode: str = "filter"  # causal and streaming: what a live system would run
    lag: int | None = None  # look-ahead frames for mode "fixed-lag"
    levels: str = DEFAULT_FUSION.as_dict()["levels"]  # the fused levels: "latent", "all" or names
    compensate: str = DEFAULT_FUSION.compensate.value  # "rotation": follow the camera's turns between frames
    noise: str = DEFAULT_FUSION.noise.value  # "robust"/"pixel"/"learned": distrust faulty frames or pixels
    depth: str | None = None  # "png" (uint16 mm), "npy" (float32 m) or None
    previews: bool = True  # colour PNGs a person can look at
    video: bool = True  # an MP4 of left | disparity
    fps: float = 10.0  # frame rate of the video
    batch_size: int = 4  # frames per network batch
    workers: int = 1  # network threads on batches at once (mipstereo.fusion.workers); 2 suit a multi-core CPU
    iters: int | None = None  # iterations of an iterative decoder (RAFT-Stereo); None: the model's own
    warm_start: str | None = None  # "off", "disparity", "state" (mipstereo.fusion.WarmStart); None: the default
    resume: bool = False  # continue an interrupted run in OUT
    force: bool = False  # write into a non-empty OUT that is not a run to resume
    rerun: Path | None = None  # a .rrd file for the Rerun viewer; optional: needs the rerun-sdk package
    bag_out: Path | None = None  # a .bag/.mcap/ROS 2 folder of disparity, depth, variance (mipstereo.bag_writer)


def _atomic_write(path: Path, write) -> None:
    with atomic_path(path) as tmp:
        write(str(tmp))


def _write_png(path: Path, image: np.ndarray) -> None:
    """An RGB or single-channel PNG, atomically; a full disk is an OSError naming ``path``."""
    atomic_write_image(path, image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR),
                       (cv2.IMWRITE_PNG_COMPRESSION, 1))


def _write_trust_png(path: Path, trust: np.ndarray) -> None:
    """A trust map [H, W] in [0, 1] as uint16 round(trust * :data:`TRUST_PNG_SCALE`), atomically."""
    code = np.round(np.clip(np.nan_to_num(np.asarray(trust, np.float64), nan=0.0), 0.0, 1.0) * TRUST_PNG_SCALE)
    _write_png(path, code.astype(np.uint16))


def read_trust_png(path: str | os.PathLike) -> np.ndarray:
    """A trust map [H, W] float32 in [0, 1] from ``OUT/trust/NNNNNN.png`` (uint16 trust * 65535)."""
    code = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if code is None:
        raise FileNotFoundError(f"trust map {path} is missing or not an image")
    if code.dtype != np.uint16 or code.ndim != 2:
        raise ValueError(f"{path} is {code.dtype} with shape {code.shape}; expected a single-channel uint16 PNG "
                         f"(trust * {TRUST_PNG_SCALE})")
    return (code.astype(np.float64) / TRUST_PNG_SCALE).astype(np.float32)


# The colour scale is fixed for the whole run (no flicker) and taken from the predictions, not the
# ground truth: the 99.5th percentile of frame 0's valid disparities, with 25 % headroom for nearer
# surfaces later on. Frame 0 is estimated again on resume, so a resumed run keeps the same scale.
_COLOUR_PERCENTILE = 99.5
_COLOUR_HEADROOM = 1.25


def colour_range_px(disparity_px: np.ndarray, width_px: int) -> float:
    """The disparity [px] drawn brightest in previews, from one predicted frame [H, W] (see above).

    Without a valid pixel, 40 % of half the image width (a close surface) stands in.
    """
    d = np.asarray(disparity_px, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        valid = d[np.isfinite(d) & (d > 0)]
    if valid.size == 0:
        return 0.4 * width_px / 2
    return float(np.percentile(valid, _COLOUR_PERCENTILE)) * _COLOUR_HEADROOM


class _Writer:
    """Writes one frame's outputs; the video is built at the end from the disparity (and trust) PNGs on
    disk. ``trust``: every frame comes with a trust map [H, W]."""

    def __init__(self, out: Path, seq: Sequence, config: InferConfig, trust: bool = False):
        self.out, self.seq, self.config, self.trust = out, seq, config, trust
        self.vmax: float | None = None
        for sub in (["disparity"] + (["trust"] if trust else []) + (["depth"] if config.depth else [])
                    + (["preview"] if config.previews else [])):
            (out / sub).mkdir(parents=True, exist_ok=True)

    def complete(self, i: int) -> bool:
        """Whether every file of frame ``i`` is on disk (a resumed run rewrites a frame that lost one)."""
        name = f"{i:06d}"
        files = [self.out / "disparity" / f"{name}.png"]
        if self.trust:
            files.append(self.out / "trust" / f"{name}.png")
        if self.config.depth:
            files.append(self.out / "depth" / f"{name}.{'png' if self.config.depth == 'png' else 'npy'}")
        if self.config.previews:
            files.append(self.out / "preview" / f"{name}.png")
        return all(f.is_file() for f in files)

    def write(self, i: int, disparity: np.ndarray, trust: np.ndarray | None = None) -> None:
        name = f"{i:06d}"
        if self.trust and trust is None:
            raise ValueError(f"frame {i} has no trust map, though the noise model gives one for every frame")
        write_disparity_png(self.out / "disparity" / f"{name}.png", disparity)
        if self.trust:
            _write_trust_png(self.out / "trust" / f"{name}.png", trust)
        if self.config.depth == "png":
            depth_mm = np.clip(np.round(self.seq.calib.depth_from_disparity(disparity) * 1000.0), 0, 65535)
            _write_png(self.out / "depth" / f"{name}.png", depth_mm.astype(np.uint16))
        elif self.config.depth == "npy":
            depth = self.seq.calib.depth_from_disparity(disparity).astype(np.float32)
            _atomic_write(self.out / "depth" / f"{name}.npy", lambda t: np.save(t, depth))
        if self.config.previews:
            _write_png(self.out / "preview" / f"{name}.png", self._panels(disparity, trust))

    def _panels(self, disparity: np.ndarray, trust: np.ndarray | None) -> np.ndarray:
        """Colour-mapped disparity [H, W, 3], with the trust panel and its colour bar beside it when given."""
        color = viz.disparity_to_color(disparity, vmax=self.vmax)
        return color if trust is None else np.concatenate([color, viz.trust_panel(trust)], axis=1)

    def video(self) -> Path:
        def frames():
            for i in range(len(self.seq)):
                disparity = read_disparity_png(self.out / "disparity" / f"{i:06d}.png")
                trust = read_trust_png(self.out / "trust" / f"{i:06d}.png") if self.trust else None
                yield np.concatenate([np.asarray(self.seq.left[i]), self._panels(disparity, trust)], axis=1)

        path = self.out / "video.mp4"
        viz.write_video(frames(), path, fps=self.config.fps)
        return path


def _check_out(out: Path, config: InferConfig, run_info: dict) -> int:
    """Frames already done (for resume), after refusing to clobber an unrelated non-empty folder, an
    existing --bag-out or --rerun without ``force``, or a folder in their place."""
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out} is a file; give a folder (new or empty) for the outputs")
    for flag, target in (("--bag-out", config.bag_out), ("--rerun", config.rerun)):
        if target is not None and Path(os.path.realpath(out)) in (Path(os.path.realpath(target)),
                                                                  *Path(os.path.realpath(out)).parents):
            raise ValueError(f"{flag} {target} is or holds --out {out}; write it somewhere else")
    if config.bag_out is not None:
        check_bag_target(config.bag_out, overwrite=config.force)
    rerun = None if config.rerun is None else Path(config.rerun)
    if rerun is not None and (rerun.exists() or rerun.is_symlink()):
        if rerun.is_dir():
            raise FileExistsError(f"--rerun {config.rerun} is a folder; give a .rrd file name")
        if not config.force:
            raise FileExistsError(f"--rerun {config.rerun} exists; pass --force to replace it")
    if not out.exists() or not any(out.iterdir()):
        return 0
    run_file = out / "run.json"
    if config.resume:
        if not run_file.is_file():
            raise FileExistsError(f"{out} holds no run to resume (no run.json); use a new --out or --force")
        try:
            previous = json.loads(run_file.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise ValueError(f"{run_file}: not a run record ({error}); use a new --out or --force") from None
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

    A run that fails before its first frame is written removes the folders and run.json it made, so
    the same command can simply be run again. Returns the contents of ``run.json``.
    """
    out = Path(out)
    run_info = {"sequence": seq.name, "n_frames": len(seq), "model": model_name, "prior": config.prior,
                "mode": config.mode, "lag": config.lag, "levels": config.levels, "compensate": config.compensate,
                "noise": config.noise, "iters": config.iters, "warm_start": config.warm_start}
    done = _check_out(out, config, run_info)
    # Made first, so a bad prior, mode or lag fails before OUT is touched.
    estimator = SequenceEstimator(model, prior=config.prior, mode=config.mode, gp_prior=gp_prior,
                                  lag=config.lag, batch_size=config.batch_size, workers=config.workers,
                                  fusion=FusionConfig(config.levels, config.compensate, config.noise),
                                  iters=config.iters, warm_start=config.warm_start)
    was_empty = not out.exists() or not any(out.iterdir())
    created = not out.exists()
    record = {**run_info, "config": asdict(config), "frames_done": done}
    try:
        _run(estimator, seq, out, config, record, progress)
    except BaseException:
        if record["frames_done"] == 0 and was_empty:
            _remove_what_we_made(out, created)
        raise
    return record


def _run(estimator: SequenceEstimator, seq: Sequence, out: Path, config: InferConfig, record: dict,
         progress: bool) -> None:
    done = record["frames_done"]
    # Opened first, so a missing rerun-sdk fails before OUT is touched.
    trust = estimator.gives_trust
    if trust:
        record["trust_maps"] = True
    with _open_recording(config, seq, trust) as rerun_frame, bag_output(config.bag_out, seq, overwrite=config.force,
                                                                         trust=trust) as bag_frame:
        def recording(i: int, disparity: np.ndarray, variance: float, vmax: float,
                      trust_map: np.ndarray | None) -> None:
            rerun_frame(i, disparity, variance, vmax, trust_map)
            bag_frame(i, disparity, variance, trust_map)

        out.mkdir(parents=True, exist_ok=True)
        for folder in [out, *(p for p in out.iterdir() if p.is_dir())]:
            remove_stale_temporaries(folder)  # left by a run killed while writing a file
        writer = _Writer(out, seq, config, trust)

        def mark(frames_done: int) -> None:
            record["frames_done"] = frames_done
            text = json.dumps(record, indent=1, default=str)  # default=str: the Path of config.rerun
            _atomic_write(out / "run.json", lambda t: Path(t).write_text(text))

        def emit(i: int, disparity: np.ndarray, variance: float, level_trust: dict[str, np.ndarray]) -> None:
            _check_usable(disparity, i, seq.name, record["model"])
            if writer.vmax is None:
                writer.vmax = record["colour_range_px"] = colour_range_px(disparity, seq.calib.width)
            trust_map = image_trust(level_trust, estimator.available_levels, seq.size) if level_trust else None
            recording(i, disparity, variance, writer.vmax, trust_map)
            if i >= done:
                writer.write(i, disparity, trust_map)
                mark(i + 1)
                bar.update(1)
            elif not writer.complete(i):  # resumed over a folder that lost a file of an earlier frame
                writer.write(i, disparity, trust_map)

        with tqdm(total=len(seq), initial=done, desc=f"infer {seq.name}", unit="frame",
                  disable=not progress) as bar:
            # Frames before ``done`` are estimated (and recorded: the .rrd is new each run), not rewritten.
            if estimator.streams:
                for frame in estimator.iter_frames(seq):
                    emit(frame.index, frame.disparity, frame.variance, frame.trust)
            else:
                result = estimator.run(seq)
                for i in range(len(seq)):
                    emit(i, result.disparity[i], float(result.variance[i]),
                         {name: maps[i] for name, maps in result.level_trust.items()})
    if config.video:
        record["video"] = str(writer.video().name)
        mark(len(seq))


def _check_usable(disparity: np.ndarray, i: int, name: str, model_name: str) -> None:
    """Refuse a frame whose prediction has a NaN/inf pixel (as ``evaluate`` does) or no valid pixel at all:
    such output means a broken model or prior, and writing it would pass all-zero maps off as results."""
    from mipstereo.metrics import check_finite_prediction

    model = f"model {model_name}" if model_name else "the model"
    try:
        check_finite_prediction(disparity, i)
    except ValueError as error:
        raise ValueError(f"{name}: {error} (is {model} or its prior broken?); frame {i} was not written") from None
    if not np.any(np.asarray(disparity) > 0):
        raise ValueError(f"{name}: predicted disparity of frame {i} has no valid pixel (all <= 0) (is {model} "
                         f"or its prior broken?); frame {i} was not written")


def _remove_what_we_made(out: Path, created: bool) -> None:
    """Undo a run that wrote no frame: OUT itself if this run made it, else what it put in the empty OUT."""
    if created:
        shutil.rmtree(out, ignore_errors=True)
    elif out.is_dir():
        for child in out.iterdir():
            shutil.rmtree(child, ignore_errors=True) if child.is_dir() else child.unlink(missing_ok=True)


@contextmanager
def _open_recording(config: InferConfig, seq: Sequence, trust: bool = False
                    ) -> Iterator[Callable[[int, np.ndarray, float, float, np.ndarray | None], None]]:
    """``record(i, disparity, variance, vmax_px, trust)`` into ``config.rerun`` (with the gyro stream), or a
    no-op; ``trust``: the frames come with trust maps (the recording's layout shows them)."""
    if config.rerun is None:
        yield lambda i, disparity, variance, vmax, trust_map: None
        return
    from mipstereo.recording import RerunRecorder

    with RerunRecorder(config.rerun, seq.calib, poses=seq.poses, trust=trust) as recorder:
        if seq.gyro is not None:
            recorder.log_gyro(seq.gyro.t, seq.gyro.omega)

        def record(i: int, disparity: np.ndarray, variance: float, vmax: float, trust_map: np.ndarray | None) -> None:
            recorder.vmax_px = vmax
            recorder.log_frame(i, float(seq.times[i]), np.asarray(seq.left[i]), disparity, variance, trust=trust_map)

        yield record
