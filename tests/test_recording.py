"""Rerun recordings: ``mipstereo infer --rerun`` writes a .rrd that Rerun itself reads back.

References: 3-D points against OpenCV's ``reprojectImageTo3D`` with the stereo Q matrix; depth
against fx·B/d; images, timestamps, gyro rates and poses against the sequence on disk; the run's
disparity against an independent ``SequenceEstimator`` run.
"""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from mipstereo import models
from mipstereo.cli import main
from mipstereo.data import folder, synthetic
from mipstereo.data.sequence import Calibration
from mipstereo.fusion import DEFAULT_FUSION, SequenceEstimator
from mipstereo.fusion.trust import image_trust
from mipstereo.infer import InferConfig, infer
from mipstereo.recording import MISSING_RERUN, RerunRecorder, backproject

N_FRAMES = 4
FRAME_ENTITIES = ["/world/camera/image/left", "/world/camera/image/disparity", "/world/camera/image/depth",
                  "/world/camera/points", "/world/camera", "/fusion/variance"]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("recording")
    torch.manual_seed(0)
    ckpt = root / "tiny.pt"
    model = models.build("dispnetc", width=0.0625, max_displacement=8)
    models.save_checkpoint(ckpt, model, priors={}, metadata={})
    seq_dir = folder.save(synthetic.render("handheld", N_FRAMES, size=(64, 128), seed=3), root / "seq")
    return ckpt, seq_dir


def reference_points(disparity: np.ndarray, calib: Calibration, stride: int) -> np.ndarray:
    """OpenCV's back-projection with Q for a rectified pair (Tx = -B); its single focal length is fx,
    so y is rescaled by fx/fy."""
    q = np.array([[1, 0, 0, -calib.cx], [0, 1, 0, -calib.cy], [0, 0, 0, calib.fx],
                  [0, 0, 1 / calib.baseline_m, 0]], dtype=np.float64)
    xyz = cv2.reprojectImageTo3D(disparity.astype(np.float32), q)[::stride, ::stride]
    xyz[..., 1] *= calib.fx / calib.fy
    d = disparity[::stride, ::stride]
    return xyz[np.isfinite(d) & (d > 0)]


def test_backproject_matches_opencv(rng):
    calib = Calibration(fx=80.0, fy=72.0, cx=30.5, cy=11.0, baseline_m=0.12, width=64, height=24)
    d = rng.uniform(0.5, 20.0, (24, 64))
    d[rng.random(d.shape) < 0.2] = 0.0
    d[3, 5], d[7, 8], d[0, 0] = -1.0, np.nan, np.inf
    points, pixels = backproject(d, calib, stride=3)
    np.testing.assert_allclose(points, reference_points(d, calib, 3), rtol=1e-5, atol=1e-6)
    assert np.all(pixels % 3 == 0) and np.all(d[pixels[:, 0], pixels[:, 1]] > 0)


def _chunks(rrd):
    """{entity path: [record batch, ...]} of the temporal chunks, plus the static ones under "static:"."""
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    for chunk in RrdReader(rrd).store().stream():
        key = ("static:" if chunk.is_static else "") + chunk.entity_path
        out.setdefault(key, []).append(chunk.to_record_batch())
    return out


def _column(batches, name: str) -> list:
    """One column of every batch, as Python values; durations (the "time" timeline) as int ns."""
    import pyarrow as pa

    values = []
    for batch in batches:
        column = batch.column(batch.schema.names.index(name))
        values += (column.cast(pa.int64()) if pa.types.is_duration(column.type) else column).to_pylist()
    return values


def _view_origins(rrd) -> list[str]:
    """The space origin of every view of the recording's one default layout (blueprint)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(rrd)
    (blueprint,) = reader.blueprints()
    batches: dict[str, list] = {}
    for chunk in reader.store(store=blueprint).stream():
        batches.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return [origin for batch in batches.values() if "ViewBlueprint:space_origin" in batch[0].schema.names
            for origin in np.ravel(_column(batch, "ViewBlueprint:space_origin"))]


@pytest.mark.parametrize("mode", ["filter", "smoother"])
def test_infer_rerun_recording_reads_back(setup, tmp_path, mode):
    pytest.importorskip("rerun")
    from rerun.chunk import RrdReader

    ckpt, seq_dir = setup
    rrd = tmp_path / "rec" / "out.rrd"
    assert main(["infer", str(seq_dir), "--model", str(ckpt), "--prior", "gyro", "--mode", mode, "--no-video",
                 "--out", str(tmp_path / "out"), "--rerun", str(rrd)]) == 0
    assert rrd.stat().st_size > 0
    assert sorted(p.name for p in rrd.parent.iterdir()) == ["out.rrd"]  # no temporary file left
    seq = folder.load(seq_dir)
    calib = seq.calib
    config = json.loads((tmp_path / "out" / "run.json").read_text())["config"]  # the workers and batch infer ran
    expected = SequenceEstimator(models.load(ckpt), prior="gyro", mode=mode, fusion=DEFAULT_FUSION,
                                 workers=config["workers"], batch_size=config["batch_size"]).run(seq)
    chunks = _chunks(rrd)
    assert len(RrdReader(rrd).blueprints()) == 1  # the default layout: 3-D, left, disparity, gyro
    assert sorted(_view_origins(rrd)) == ["gyro", "world", "world/camera/image", "world/camera/image"]

    for entity in FRAME_ENTITIES:
        frames = _column(chunks[entity], "frame")
        assert sorted(frames) == list(range(N_FRAMES)), entity
        ns = _column(chunks[entity], "time")
        np.testing.assert_allclose(np.sort(ns) / 1e9, seq.times, atol=1e-9)

    order = np.argsort(_column(chunks["/world/camera/points"], "frame"))
    positions = _column(chunks["/world/camera/points"], "Points3D:positions")
    colors = _column(chunks["/world/camera/points"], "Points3D:colors")
    for i, k in enumerate(order):
        ref = reference_points(expected.disparity[i], calib, stride=4)
        assert len(ref) > 0
        np.testing.assert_allclose(np.array(positions[k]), ref, rtol=1e-4, atol=1e-5)
        d = expected.disparity[i][::4, ::4]
        rgb = np.asarray(seq.left[i])[::4, ::4][np.isfinite(d) & (d > 0)]
        packed = np.array(colors[k], dtype=np.uint64)  # RGBA as one uint32, red in the top byte
        np.testing.assert_array_equal(np.stack([(packed >> s) & 255 for s in (24, 16, 8)], 1), rgb)

    order = np.argsort(_column(chunks["/world/camera/image/left"], "frame"))
    blobs = _column(chunks["/world/camera/image/left"], "EncodedImage:blob")
    for i, k in enumerate(order):
        bgr = cv2.imdecode(np.frombuffer(bytes(blobs[k][0]), np.uint8), cv2.IMREAD_COLOR)
        assert cv2.PSNR(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), np.asarray(seq.left[i])) > 30  # JPEG quality 90

    order = np.argsort(_column(chunks["/world/camera/image/depth"], "frame"))
    buffers = _column(chunks["/world/camera/image/depth"], "DepthImage:buffer")
    for i, k in enumerate(order):
        depth = np.frombuffer(bytes(buffers[k][0]), dtype=np.float32).reshape(calib.height, calib.width)
        d = expected.disparity[i]
        valid = d > 0
        np.testing.assert_allclose(depth[valid], calib.fx * calib.baseline_m / d[valid], rtol=1e-5)
        assert np.all(depth[~valid] == 0)

    order = np.argsort(_column(chunks["/fusion/variance"], "frame"))
    variance = np.ravel(_column(chunks["/fusion/variance"], "Scalars:scalars"))[order]  # one scalar a row
    np.testing.assert_allclose(variance, expected.variance, rtol=1e-5, atol=1e-9)

    order = np.argsort(_column(chunks["/world/camera"], "frame"))
    translations = np.reshape(_column(chunks["/world/camera"], "Transform3D:translation"), (-1, 3))[order]
    np.testing.assert_allclose(translations, seq.poses.p, atol=1e-6)
    rotations = np.reshape(_column(chunks["/world/camera"], "Transform3D:mat3x3"), (-1, 3, 3))[order]
    np.testing.assert_allclose(rotations.transpose(0, 2, 1), seq.poses.R, atol=1e-6)  # column-major
    assert "static:/world" not in chunks  # view coordinates only when the camera is the world
    assert "/fusion/trust" not in chunks  # noise robust: no trust maps

    (projection,) = _column(chunks["static:/world/camera/image"], "Pinhole:image_from_camera")
    np.testing.assert_allclose(np.reshape(projection, (3, 3)).T, calib.K, rtol=1e-6)  # Rerun: column-major

    assert seq.gyro is not None and len(seq.gyro) > 1
    for k, axis in enumerate("xyz"):
        batches = chunks[f"/gyro/{axis}"]
        np.testing.assert_allclose(np.array(_column(batches, "time")) / 1e9, seq.gyro.t, atol=1e-9)
        np.testing.assert_allclose(np.ravel(_column(batches, "Scalars:scalars")), seq.gyro.omega[:, k])


@pytest.mark.parametrize("mode", ["filter", "smoother"])
def test_infer_records_the_trust_map_of_a_per_pixel_noise_model(setup, tmp_path, mode):
    pytest.importorskip("rerun")
    ckpt, seq_dir = setup
    rrd = tmp_path / "trust.rrd"
    assert main(["infer", str(seq_dir), "--model", str(ckpt), "--prior", "gyro", "--mode", mode, "--noise", "pixel",
                 "--no-video", "--no-previews", "--out", str(tmp_path / "out"), "--rerun", str(rrd)]) == 0
    seq = folder.load(seq_dir)
    config = json.loads((tmp_path / "out" / "run.json").read_text())["config"]
    estimator = SequenceEstimator(models.load(ckpt), prior="gyro", mode=mode, noise="pixel",
                                  workers=config["workers"], batch_size=config["batch_size"])
    expected = image_trust(estimator.run(seq).level_trust, estimator.available_levels, seq.size)
    assert expected.min() < 0.9  # some pixel took a jump
    chunks = _chunks(rrd)
    frames = _column(chunks["/fusion/trust"], "frame")
    assert sorted(frames) == list(range(N_FRAMES))
    np.testing.assert_allclose(np.sort(_column(chunks["/fusion/trust"], "time")) / 1e9, seq.times, atol=1e-9)
    buffers = _column(chunks["/fusion/trust"], "DepthImage:buffer")
    for i, k in enumerate(np.argsort(frames)):
        trust = np.frombuffer(bytes(buffers[k][0]), dtype=np.float32).reshape(seq.size)
        np.testing.assert_allclose(trust, expected[i], rtol=0, atol=1e-6)
    assert "fusion/trust" in _view_origins(rrd)  # the layout gains a trust view


def test_resumed_run_records_every_frame(setup, tmp_path):
    pytest.importorskip("rerun")
    ckpt, seq_dir = setup
    out = tmp_path / "out"
    args = ["infer", str(seq_dir), "--model", str(ckpt), "--prior", "time", "--no-video", "--no-previews",
            "--out", str(out)]
    assert main(args) == 0
    run = json.loads((out / "run.json").read_text())
    run["frames_done"] = 2  # as if interrupted after frame 1
    (out / "run.json").write_text(json.dumps(run))
    assert main([*args, "--resume", "--rerun", str(out / "rec.rrd")]) == 0
    assert json.loads((out / "run.json").read_text())["config"]["rerun"] == str(out / "rec.rrd")
    chunks = _chunks(out / "rec.rrd")
    assert sorted(_column(chunks["/world/camera/image/left"], "frame")) == list(range(N_FRAMES))
    # Rerun's own checker (its exit code is 0 even for a garbage file, hence the message).
    verify = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(out / "rec.rrd")],
                            capture_output=True, text=True, timeout=120)
    assert "1 file verified without error" in verify.stdout + verify.stderr


def test_recorder_discards_partial_file_and_replaces_old_one(tmp_path):
    pytest.importorskip("rerun")
    calib = Calibration(fx=40.0, fy=40.0, cx=15.5, cy=7.5, baseline_m=0.1, width=32, height=16)
    path = tmp_path / "a.rrd"
    path.write_bytes(b"old")
    with pytest.raises(RuntimeError), RerunRecorder(path, calib) as recorder:
        recorder.log_frame(0, 0.0, np.zeros((16, 32, 3), np.uint8), np.ones((16, 32)))
        raise RuntimeError("crash mid-run")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.rrd"] and path.read_bytes() == b"old"

    left = np.random.default_rng(0).integers(0, 256, (16, 32, 3), dtype=np.uint8)
    with RerunRecorder(path, calib, jpeg_quality=None) as recorder:
        with pytest.raises(ValueError, match="frame 3: disparity must be"):
            recorder.log_frame(3, 0.0, left, np.ones((16, 31)))
        recorder.log_frame(0, 0.0, left, np.ones((16, 32)))
    (raw,) = _column(_chunks(path)["/world/camera/image/left"], "Image:buffer")
    np.testing.assert_array_equal(np.array(raw[0], np.uint8).reshape(left.shape), left)  # lossless
    with pytest.raises(ValueError, match="must end in .rrd"):
        RerunRecorder(tmp_path / "a.rerun", calib)


def test_missing_rerun_names_the_extra(setup, tmp_path, monkeypatch):
    for name in ("rerun", "rerun.blueprint"):
        monkeypatch.setitem(sys.modules, name, None)  # makes `import rerun` raise ImportError
    calib = Calibration(fx=40.0, fy=40.0, cx=15.5, cy=7.5, baseline_m=0.1, width=32, height=16)
    with pytest.raises(ImportError) as error:
        RerunRecorder(tmp_path / "a.rrd", calib)
    assert str(error.value) == MISSING_RERUN
    assert MISSING_RERUN == "--rerun needs the rerun-sdk package: pip install 'mipstereo[rerun]'"
    ckpt, seq_dir = setup
    out = tmp_path / "out"
    with pytest.raises(ImportError, match="pip install 'mipstereo\\[rerun\\]'"):
        infer(models.load(ckpt), folder.load(seq_dir), out, InferConfig(rerun=tmp_path / "b.rrd"),
              progress=False)
    assert not out.exists()  # failed before writing anything
    assert sorted(p.name for p in tmp_path.iterdir()) == []
