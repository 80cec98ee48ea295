"""A Rerun recording (``.rrd``) of a run: images, disparity, depth, 3-D points and the gyroscope.

Open the file with the Rerun viewer (``rerun FILE.rrd``; best the version of the SDK that wrote it).
Entities::

    world                         view coordinates RDF (x right, y down, z forward) without poses
    world/camera                  left-camera-to-world pose per frame, when the sequence has poses
    world/camera/image            pinhole camera (fx, fy, cx, cy, width, height), static
    world/camera/image/left       left image (JPEG unless ``jpeg_quality=None``)
    world/camera/image/disparity  colour-mapped disparity (mipstereo.viz.disparity_to_color)
    world/camera/image/depth      depth image in metres, 0 = invalid; the viewer back-projects it
    world/camera/points           3-D points in the camera frame, subsampled, coloured by the left image
    fusion/variance               latent posterior variance per frame, when given
    fusion/trust                  per-pixel trust in the prior [H, W] in (0, 1], when given (a per-pixel
                                  noise model): a float32 DepthImage (meter 1, range 0..1, viridis) only for
                                  its colour map; outside the camera, so the viewer does not back-project it
    gyro/x, gyro/y, gyro/z        angular rates in rad/s (rectified left-camera frame)

Frames are logged on two timelines: ``frame`` (the sequence index) and ``time`` (seconds, as a
duration); the gyroscope only on ``time``. The file is written under a temporary name in the same
folder and renamed by :meth:`RerunRecorder.close`, so a crash never leaves a truncated file at the
final name (an exception inside ``with`` discards the partial recording).
"""

from __future__ import annotations

import os
from pathlib import Path
from types import TracebackType
from typing import Any

import cv2
import numpy as np

from mipstereo import viz
from mipstereo.atomic import temporary_name
from mipstereo.data.sequence import Calibration, Poses

__all__ = ["RerunRecorder", "backproject"]

MISSING_RERUN = "--rerun needs the rerun-sdk package: pip install 'mipstereo[rerun]'"

TRUST_ENTITY = "fusion/trust"
_GYRO_AXES = (("x", (230, 80, 60)), ("y", (80, 180, 80)), ("z", (70, 120, 230)))


def _import_rerun() -> Any:
    try:
        import rerun
        import rerun.blueprint
    except ImportError as error:
        raise ImportError(MISSING_RERUN) from error
    return rerun


def backproject(disparity_px: np.ndarray, calib: Calibration,
                stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points of the valid pixels on a ``stride`` grid.

    Pixel centres are at integer coordinates (OpenCV's and Rerun's depth-cloud convention):
    z = fx·B/d, x = (u - cx)·z/fx, y = (v - cy)·z/fy.

    Args:
        disparity_px: disparity [H, W] px; pixels with d <= 0 or not finite are skipped.
        calib: the rectified pair's calibration.
        stride: keep every ``stride``-th row and column.
    Returns:
        points [P, 3] float32 in metres (x right, y down, z forward) and their pixels [P, 2] int (row, col).
    """
    d = np.asarray(disparity_px, dtype=np.float64)[::stride, ::stride]
    rows, cols = np.nonzero(np.isfinite(d) & (d > 0))
    z = calib.fx * calib.baseline_m / d[rows, cols]
    v, u = rows * stride, cols * stride
    points = np.stack([(u - calib.cx) * z / calib.fx, (v - calib.cy) * z / calib.fy, z], axis=1)
    return points.astype(np.float32), np.stack([v, u], axis=1)


class RerunRecorder:
    """Writes one ``.rrd`` file; use as a context manager or call :meth:`close`.

    Args:
        path: the ``.rrd`` file to write (replaced if it exists; its folder is created).
        calib: calibration of the rectified left camera (intrinsics, baseline, size).
        application_id: the viewer groups recordings by this name.
        poses: left-camera-to-world poses, one per frame index, or None (the camera is the world).
        vmax_px: disparity drawn in the brightest colour; fixed so the colours do not flicker
            (default: each frame's largest disparity).
        point_stride: keep every n-th row and column for the 3-D points (KITTI size, stride 4:
            about 29 000 points a frame).
        jpeg_quality: JPEG quality for the left and colour images (JPEG is ~25x smaller than raw);
            None stores them losslessly.
        trust: the frames come with trust maps (:meth:`log_frame`'s ``trust``): the layout shows them.
    Raises:
        ImportError: rerun-sdk is not installed.
    """

    def __init__(self, path: str | os.PathLike, calib: Calibration, application_id: str = "mipstereo", *,
                 poses: Poses | None = None, vmax_px: float | None = None, point_stride: int = 4,
                 jpeg_quality: int | None = 90, trust: bool = False):
        self.path = Path(path)
        if self.path.suffix != ".rrd":
            raise ValueError(f"Rerun recording {self.path}: the file name must end in .rrd")
        if point_stride < 1:
            raise ValueError(f"point_stride must be >= 1, got {point_stride}")
        rr = _import_rerun()
        self._rr = rr
        self.calib, self.poses, self.vmax_px = calib, poses, vmax_px
        self.point_stride, self.jpeg_quality, self.trust = point_stride, jpeg_quality, trust
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # Not mkstemp, whose 0600 mode would stick to the recording: rerun creates the file (umask's mode).
        self._tmp: Path | None = temporary_name(self.path)
        try:
            self._stream = rr.RecordingStream(application_id)
            self._stream.save(self._tmp, default_blueprint=self._blueprint())
            self._log_static()
        except BaseException:
            self._tmp.unlink(missing_ok=True)
            raise

    def _blueprint(self) -> Any:
        rrb = self._rr.blueprint
        image = "world/camera/image"
        return rrb.Blueprint(rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="3-D"),
            rrb.Vertical(
                rrb.Spatial2DView(origin=image, contents="$origin/left", name="left"),
                rrb.Spatial2DView(origin=image, contents="$origin/disparity", name="disparity"),
                *([rrb.Spatial2DView(origin=TRUST_ENTITY, name="trust in the prior")] if self.trust else []),
                rrb.TimeSeriesView(origin="gyro", name="gyro (rad/s)"),
            ),
            column_shares=[3, 2],
        ))

    def _log_static(self) -> None:
        rr, c = self._rr, self.calib
        if self.poses is None:
            self._stream.log("world", rr.ViewCoordinates.RDF, static=True)
        self._stream.log("world/camera/image", rr.Pinhole(
            focal_length=[c.fx, c.fy], principal_point=[c.cx, c.cy], width=c.width, height=c.height,
            camera_xyz=rr.ViewCoordinates.RDF), static=True)
        for axis, color in _GYRO_AXES:
            series = rr.SeriesLines(names=f"omega_{axis}", colors=[color])
            self._stream.log(f"gyro/{axis}", series, static=True)

    def _image(self, rgb: np.ndarray) -> Any:
        if self.jpeg_quality is None:
            return self._rr.Image(rgb)
        # OpenCV rather than Image.compress: faster, and it raises instead of silently logging raw pixels.
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                [cv2.IMWRITE_JPEG_QUALITY, int(self.jpeg_quality)])
        if not ok:
            raise ValueError(f"JPEG encoding failed for an image of shape {rgb.shape}")
        return self._rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg")

    def log_frame(self, index: int, timestamp_s: float, left: np.ndarray, disparity: np.ndarray,
                  variance: float | None = None, trust: np.ndarray | None = None) -> None:
        """Log frame ``index`` at ``timestamp_s`` (s).

        Args:
            left: left image [H, W, 3] uint8.
            disparity: estimated disparity [H, W] px; <= 0 or not finite = invalid.
            variance: the latent posterior variance of the frame, logged as a time series.
            trust: the frame's trust in the prior [H, W] in [0, 1] (:func:`mipstereo.fusion.trust.image_trust`),
                logged under ``fusion/trust``.
        """
        rr, c = self._rr, self.calib
        left = np.asarray(left)
        disparity = np.asarray(disparity)
        if left.shape != (c.height, c.width, 3) or left.dtype != np.uint8:
            raise ValueError(f"frame {index}: left image must be uint8 [{c.height}, {c.width}, 3], "
                             f"got {left.dtype} {left.shape}")
        if disparity.shape != (c.height, c.width):
            raise ValueError(f"frame {index}: disparity must be [{c.height}, {c.width}], "
                             f"got {disparity.shape}")
        if trust is not None and np.shape(trust) != (c.height, c.width):
            raise ValueError(f"frame {index}: trust must be [{c.height}, {c.width}], got {np.shape(trust)}")
        if self.poses is not None and not 0 <= index < len(self.poses):
            raise ValueError(f"frame {index}: no pose (the sequence has {len(self.poses)})")
        stream = self._open_stream()
        stream.set_time("frame", sequence=int(index))
        stream.set_time("time", duration=float(timestamp_s))
        if self.poses is not None:
            pose = rr.Transform3D(translation=self.poses.p[index], mat3x3=self.poses.R[index])
            stream.log("world/camera", pose)
        stream.log("world/camera/image/left", self._image(left))
        color = viz.disparity_to_color(disparity, vmax=self.vmax_px)
        stream.log("world/camera/image/disparity", self._image(color))
        depth = c.depth_from_disparity(disparity).astype(np.float32)
        stream.log("world/camera/image/depth", rr.DepthImage(depth, meter=1.0))
        points, pixels = backproject(disparity, c, self.point_stride)
        stream.log("world/camera/points", rr.Points3D(points, colors=left[pixels[:, 0], pixels[:, 1]]))
        if variance is not None:
            stream.log("fusion/variance", rr.Scalars(float(variance)))
        if trust is not None:
            stream.log(TRUST_ENTITY, rr.DepthImage(np.asarray(trust, dtype=np.float32), meter=1.0,
                                                   colormap=viz.TRUST_CMAP, depth_range=(0.0, 1.0)))

    def log_gyro(self, t: np.ndarray, omega: np.ndarray) -> None:
        """Log a gyroscope stream: ``t`` [M] s and ``omega`` [M, 3] rad/s, one series per axis."""
        t = np.asarray(t, dtype=np.float64)
        omega = np.asarray(omega, dtype=np.float64)
        if t.ndim != 1 or omega.shape != (t.shape[0], 3):
            raise ValueError(f"gyro stream needs t [M] and omega [M, 3], got {t.shape} and {omega.shape}")
        rr, stream = self._rr, self._open_stream()
        for k, (axis, _) in enumerate(_GYRO_AXES):
            stream.send_columns(f"gyro/{axis}", indexes=[rr.TimeColumn("time", duration=t)],
                                columns=rr.Scalars.columns(scalars=omega[:, k]))

    def _open_stream(self) -> Any:
        if self._tmp is None:
            raise ValueError(f"Rerun recording {self.path} is already closed")
        return self._stream

    def close(self, discard: bool = False) -> Path | None:
        """Finish the file and move it to ``path``; with ``discard`` delete it instead. Idempotent.

        Returns ``path`` when the recording was written.
        """
        if self._tmp is None:
            return None
        tmp, self._tmp = self._tmp, None
        try:
            self._stream.flush()
            self._stream.disconnect()
            if not discard:
                os.replace(tmp, self.path)
                return self.path
        finally:
            if tmp.exists():
                tmp.unlink()
        return None

    def __enter__(self) -> RerunRecorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close(discard=exc_type is not None)
