"""`mipstereo infer`: files in the field's formats that read back to the estimator's arrays."""

from __future__ import annotations

import json

import cv2
import imageio.v3 as iio
import numpy as np
import pytest
import torch

from mipstereo import models, viz
from mipstereo.cli import main
from mipstereo.data import folder, synthetic
from mipstereo.data.disparity_png import read_disparity_png
from mipstereo.fusion import DEFAULT_FUSION, SequenceEstimator
from mipstereo.fusion.trust import image_trust
from mipstereo.fusion.workers import default_workers
from mipstereo.infer import read_trust_png


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("infer")
    torch.manual_seed(0)
    model = models.build("dispnetc", width=0.0625, max_displacement=8)
    ckpt = root / "tiny.pt"
    models.save_checkpoint(ckpt, model, priors={}, metadata={})
    seq_dir = folder.save(synthetic.render("handheld", 5, size=(64, 128), seed=11), root / "seq")
    return ckpt, seq_dir


@pytest.mark.parametrize("workers", [None, 1, 2])
@pytest.mark.parametrize("mode", ["filter", "smoother"])
def test_infer_writes_outputs_that_read_back(setup, tmp_path, mode, workers):
    ckpt, seq_dir = setup
    out = tmp_path / "out"
    code = main(["infer", str(seq_dir), "--model", str(ckpt), "--prior", "gyro", "--mode", mode,
                 "--depth", "png", "--out", str(out), *([] if workers is None else ["--workers", str(workers)])])
    assert code == 0
    seq = folder.load(seq_dir)
    expected = SequenceEstimator(models.load(ckpt), prior="gyro", mode=mode, fusion=DEFAULT_FUSION).run(seq).disparity
    for i in range(len(seq)):
        d = read_disparity_png(out / "disparity" / f"{i:06d}.png")
        # Rounding to the 1/256 px grid; non-positive estimates are written as 0 = invalid, tiny positive
        # ones as 1/256 px.
        target = np.where(expected[i] > 0, np.maximum(expected[i], 1 / 256), 0)
        assert np.abs(d - target).max() <= 1 / 512 + 1e-6
        depth_mm = cv2.imread(str(out / "depth" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert depth_mm.dtype == np.uint16
        valid = d > 0.5
        np.testing.assert_allclose(depth_mm[valid] / 1000.0, seq.calib.fx * seq.calib.baseline_m / d[valid],
                                   rtol=0.01, atol=0.002)
        assert iio.imread(out / "preview" / f"{i:06d}.png").shape == (*seq.size, 3)
    video = iio.imread(out / "video.mp4", index=None)
    assert video.shape[0] == len(seq) and video.shape[2] >= 2 * seq.size[1]
    record = json.loads((out / "run.json").read_text())
    assert record["frames_done"] == len(seq)
    assert not (out / "trust").exists() and "trust_maps" not in record  # noise robust: no trust maps
    workers = default_workers("cpu") if workers is None else workers  # left out: 2 with 2+ torch threads
    assert (record["config"]["workers"], record["config"]["batch_size"]) == (workers, 4 // workers)


@pytest.mark.parametrize("mode", ["filter", "smoother"])
def test_infer_writes_the_trust_maps_of_a_per_pixel_noise_model(setup, checkpoint, tmp_path, mode):
    """trust/ PNGs read back to the estimator's maps at the image's size (image_trust, itself checked
    against OpenCV in tests/fusion/test_trust.py); the preview and the video carry the trust panel."""
    _, seq_dir = setup
    out = tmp_path / "out"
    assert main(["infer", str(seq_dir), "--model", str(checkpoint), "--prior", "gyro", "--mode", mode,
                 "--noise", "pixel", "--out", str(out)]) == 0
    seq = folder.load(seq_dir)
    height, width = seq.size
    record = json.loads((out / "run.json").read_text())
    assert record["trust_maps"] is True
    config = record["config"]
    estimator = SequenceEstimator(models.load(checkpoint), prior="gyro", mode=mode, noise="pixel",
                                  workers=config["workers"], batch_size=config["batch_size"])
    expected = image_trust(estimator.run(seq).level_trust, estimator.available_levels, seq.size)
    assert expected.shape == (len(seq), height, width) and expected.min() < 0.9  # some pixel took a jump
    previews = []
    for i in range(len(seq)):
        trust = read_trust_png(out / "trust" / f"{i:06d}.png")
        np.testing.assert_allclose(trust, expected[i], rtol=0, atol=0.5 / 65535 + 1e-6)
        preview = iio.imread(out / "preview" / f"{i:06d}.png")
        bar = preview.shape[1] - 2 * width
        assert preview.shape[0] == height and bar > 8
        np.testing.assert_array_equal(preview[:, width:], viz.trust_panel(expected[i]))
        previews.append(preview)
    video = iio.imread(out / "video.mp4", index=None)  # left | disparity | trust | colour bar
    assert video.shape[0] == len(seq) and video.shape[2] in (width + previews[0].shape[1],
                                                             width + previews[0].shape[1] + 1)
    for frame, preview in zip(video, previews, strict=True):  # H.264: close, not equal
        assert cv2.PSNR(frame[:height, 2 * width:3 * width], preview[:, width:2 * width]) > 25
    if mode == "filter":  # a resumed run rewrites a frame whose trust map was lost
        (out / "trust" / "000002.png").unlink()
        assert main(["infer", str(seq_dir), "--model", str(checkpoint), "--prior", "gyro", "--mode", mode,
                     "--noise", "pixel", "--out", str(out), "--resume", "--no-video"]) == 0
        np.testing.assert_allclose(read_trust_png(out / "trust" / "000002.png"), expected[2], atol=0.5 / 65535 + 1e-6)


def test_infer_refuses_non_empty_out_and_resumes(setup, tmp_path, capsys):
    ckpt, seq_dir = setup
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["infer", str(seq_dir), "--model", str(ckpt), "--out", str(out)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert (out / "keep.txt").read_text() == "mine"

    fresh = tmp_path / "fresh"
    args = ["infer", str(seq_dir), "--model", str(ckpt), "--prior", "time", "--no-video", "--out", str(fresh)]
    assert main(args) == 0
    full = [read_disparity_png(fresh / "disparity" / f"{i:06d}.png") for i in range(5)]
    # Simulate an interruption after frame 2: later files gone, run.json says 3 frames done.
    run = json.loads((fresh / "run.json").read_text())
    run["frames_done"] = 3
    (fresh / "run.json").write_text(json.dumps(run))
    for i in (3, 4):
        (fresh / "disparity" / f"{i:06d}.png").unlink()
    assert main([*args, "--resume"]) == 0
    for i in range(5):
        np.testing.assert_array_equal(read_disparity_png(fresh / "disparity" / f"{i:06d}.png"), full[i])
    # a run made with other decoder iterations or warm start is not resumed with these
    for key, other in (("iters", 3), ("warm_start", "state")):
        changed = {**json.loads((fresh / "run.json").read_text()), key: other, "frames_done": 3}
        (fresh / "run.json").write_text(json.dumps(changed))
        capsys.readouterr()
        assert main([*args, "--resume"]) == 2
        assert f"'{key}': {other!r}" in capsys.readouterr().err
