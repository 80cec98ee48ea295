"""Single stereo pairs in the Middlebury layouts: fake trees written in the real formats (PFM by
OpenCV's writer and by hand, calib.txt as Middlebury writes it), the bundled 1/8-size Aloe, the
``middlebury:DIR:SCALE`` source, and one-line errors that name the file."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from mipstereo.data import middlebury
from mipstereo.sources import resolve_sources

ALOE = Path(__file__).parent / "aloe-eighth"
# calib.txt of Middlebury 2014 "Adirondack" (full size), as the data set distributes it
ADIRONDACK_CALIB = """cam0=[4161.221 0 1445.577; 0 4161.221 984.686; 0 0 1]
cam1=[4161.221 0 1654.636; 0 4161.221 984.686; 0 0 1]
doffs=209.059
baseline=176.252
width=12
height=10
ndisp=280
isint=0
vmin=27
vmax=257
dyavg=0
dymax=0
"""
H, W = 10, 12


def write_2014_pair(root: Path, rng: np.random.Generator) -> dict:
    """im0/im1 PNG (BGR on disk, as OpenCV writes), disp0.pfm by cv2.imwrite with inf holes, calib.txt."""
    root.mkdir()
    left = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    right = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    disparity = rng.uniform(1, 40, (H, W)).astype(np.float32)
    disparity[0, :3] = np.inf
    cv2.imwrite(str(root / "im0.png"), cv2.cvtColor(left, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(root / "im1.png"), cv2.cvtColor(right, cv2.COLOR_RGB2BGR))
    assert cv2.imwrite(str(root / "disp0.pfm"), disparity)
    (root / "calib.txt").write_text(ADIRONDACK_CALIB)
    return {"left": left, "right": right, "disparity": disparity}


def test_pfm_written_by_opencv_reads_back(tmp_path, rng):
    values = rng.normal(size=(7, 5)).astype(np.float32)
    values[2, 3] = np.inf
    assert cv2.imwrite(str(tmp_path / "a.pfm"), values)
    np.testing.assert_array_equal(middlebury.read_pfm(tmp_path / "a.pfm"), values)


def test_pfm_big_endian_and_colour_by_hand(tmp_path, rng):
    values = rng.normal(size=(3, 4, 3)).astype(np.float32)
    # PFM stores rows bottom-up; a positive scale means big endian
    (tmp_path / "b.pfm").write_bytes(b"PF\n4 3\n1.0\n" + values[::-1].astype(">f4").tobytes())
    np.testing.assert_array_equal(middlebury.read_pfm(tmp_path / "b.pfm"), values)


def test_2014_pair_loads_with_calibration_and_ground_truth(tmp_path, rng):
    truth = write_2014_pair(tmp_path / "pair", rng)
    seq = middlebury.load(tmp_path / "pair")
    assert len(seq) == 1 and seq.gyro is None and seq.poses is None
    np.testing.assert_array_equal(seq.left[0], truth["left"])
    np.testing.assert_array_equal(seq.right[0], truth["right"])
    expected = np.where(np.isfinite(truth["disparity"]), truth["disparity"], 0)
    np.testing.assert_array_equal(seq.disparity[0], expected)
    c = seq.calib
    assert (c.fx, c.fy, c.cx, c.cy, c.width, c.height) == (4161.221, 4161.221, 1445.577, 984.686, W, H)
    assert c.baseline_m == pytest.approx(0.176252)
    assert seq.extras["doffs_px"] == pytest.approx(209.059)


def test_scale_resizes_like_opencv_and_scales_disparity(tmp_path, rng):
    truth = write_2014_pair(tmp_path / "pair", rng)
    seq = middlebury.load(tmp_path / "pair", scale=0.5)
    assert seq.size == (5, 6)
    np.testing.assert_array_equal(seq.left[0], cv2.resize(truth["left"], (6, 5), interpolation=cv2.INTER_AREA))
    known = np.where(np.isfinite(truth["disparity"]), truth["disparity"], 0)
    # nearest neighbour of a 2x shrink with OpenCV picks pixel (2i, 2j); values halve, unknown stays 0
    np.testing.assert_allclose(seq.disparity[0], known[::2, ::2] * 0.5)
    assert seq.calib.fx == pytest.approx(4161.221 / 2)
    assert seq.extras["doffs_px"] == pytest.approx(209.059 / 2)


def test_opencv_sample_names_with_8_bit_ground_truth(tmp_path, rng):
    root = tmp_path / "aloe"
    root.mkdir()
    left = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    gt = rng.integers(0, 60, (H, W), dtype=np.uint8)
    cv2.imwrite(str(root / "aloeL.png"), left)
    cv2.imwrite(str(root / "aloeR.png"), left)
    cv2.imwrite(str(root / "aloeGT.png"), gt)
    seq = middlebury.load(root)
    np.testing.assert_array_equal(seq.left[0], cv2.cvtColor(left, cv2.COLOR_BGR2RGB))
    np.testing.assert_array_equal(seq.disparity[0], gt.astype(np.float32))
    assert seq.calib.fx == middlebury.MIDDLEBURY_2006_FOCAL_PX


def test_bundled_aloe_matches_its_files():
    seq = middlebury.load(ALOE)
    left = cv2.cvtColor(cv2.imread(str(ALOE / "im0.png")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(seq.left[0], left)
    assert seq.size == (139, 160)
    gt = cv2.imread(str(ALOE / "disp0.pfm"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(seq.disparity[0], np.where(np.isfinite(gt), gt, 0))
    valid = seq.disparity[0] > 0
    # Aloe's GT spans 1..211 px at full size; at 1/8 every known value is a multiple of 1/8 up to 26.4
    assert 0.9 < valid.mean() < 1.0 and seq.disparity[0].max() <= 211 / 8
    np.testing.assert_array_equal(seq.disparity[0][valid] * 8, np.round(seq.disparity[0][valid] * 8))


def test_sources_resolve_pair_folder_and_scaled_spec(tmp_path, rng):
    write_2014_pair(tmp_path / "pair", rng)
    (name, load), = resolve_sources([str(tmp_path / "pair")])
    assert name == "pair" and load().size == (H, W)
    (name, load), = resolve_sources([f"middlebury:{tmp_path / 'pair'}:0.5"])
    assert name == "pair@0.5" and load().size == (5, 6)
    with pytest.raises(FileNotFoundError, match="holds no stereo pair"):
        resolve_sources([f"middlebury:{tmp_path}:0.5"])


@pytest.mark.parametrize(("file", "text", "message"), [
    ("calib.txt", ADIRONDACK_CALIB.replace("baseline=176.252", "baseline=abc"), r"calib.txt line 4: baseline"),
    ("calib.txt", ADIRONDACK_CALIB.replace("0 0 1]\ncam1", "0 1]\ncam1"), r"calib.txt line 1: cam0"),
    ("calib.txt", ADIRONDACK_CALIB.replace("doffs=209.059", "doffs 209"), r"calib.txt line 3: 'doffs 209' is not"),
    ("calib.txt", ADIRONDACK_CALIB.replace("width=12", "width=13"), r"calib.txt: width=13 but the images"),
    ("disp0.pfm", "P5\n12 10\n255\n", r"disp0.pfm: not a PFM file"),
    ("disp0.pfm", "Pf\n12 10\n-1.0\n" + "x" * 20, r"disp0.pfm: truncated PFM"),
    ("disp0.pfm", "Pf\n12 ten\n-1.0\n", r"disp0.pfm: bad PFM header"),
    ("im1.png", "not a png", r"im1.png: cannot be decoded"),
])
def test_bad_files_name_the_file(tmp_path, rng, file, text, message):
    write_2014_pair(tmp_path / "pair", rng)
    (tmp_path / "pair" / file).write_text(text)
    with pytest.raises(ValueError, match=message) as info:
        middlebury.load(tmp_path / "pair")
    assert "\n" not in str(info.value)


def test_ground_truth_of_another_size_is_refused(tmp_path, rng):
    write_2014_pair(tmp_path / "pair", rng)
    cv2.imwrite(str(tmp_path / "pair" / "disp0.pfm"), np.ones((4, 4), np.float32))
    with pytest.raises(ValueError, match=r"disp0.pfm is 4x4 \(HxW\) but the images are 10x12"):
        middlebury.load(tmp_path / "pair")


def test_folder_without_a_pair(tmp_path):
    with pytest.raises(FileNotFoundError, match="no stereo pair"):
        middlebury.load(tmp_path)


def test_evaluate_and_infer_take_the_pair_folder(tmp_path, one_torch_thread, capsys):
    """The CLI scores the bundled Aloe against its GT and writes its disparity; the reference is the
    network run directly on the padded pair and D1/EPE computed by hand from the PFM."""
    import json

    import torch

    from mipstereo import models
    from mipstereo.cli import main
    from mipstereo.infer import read_disparity_png

    model = models.load(models.DEFAULT_MODEL)  # what the CLI runs without --model
    left, right = (torch.from_numpy(cv2.cvtColor(cv2.imread(str(ALOE / f)), cv2.COLOR_BGR2RGB)).permute(2, 0, 1)[None]
                   .float() / 255 for f in ("im0.png", "im1.png"))
    m = model.size_multiple  # the estimator pads right and bottom to it, replicating the edge
    pad = (0, -160 % m, 0, -139 % m)
    with torch.no_grad():
        direct = model(torch.nn.functional.pad(left, pad, mode="replicate"),
                       torch.nn.functional.pad(right, pad, mode="replicate"))[0, :139, :160].numpy()
    gt = cv2.imread(str(ALOE / "disp0.pfm"), cv2.IMREAD_UNCHANGED)
    known = np.isfinite(gt)
    error = np.abs(direct - gt)[known]
    d1 = 100 * np.mean((error > 3) & (error > 0.05 * gt[known]))

    assert main(["evaluate", str(ALOE), "--priors", "none", "--out", str(tmp_path / "ev"), "--no-figures"]) == 0
    row = next(r for r in json.loads((tmp_path / "ev" / "results.json").read_text()) if r["sequence"] == "aloe-eighth")
    assert row["sequence"] == "aloe-eighth" and row["n_frames"] == 1
    assert row["d1_all"] == pytest.approx(d1, abs=0.05) and row["epe"] == pytest.approx(error.mean(), rel=1e-3)

    assert main(["infer", str(ALOE), "--prior", "none", "--out", str(tmp_path / "inf"), "--no-video"]) == 0
    written = read_disparity_png(tmp_path / "inf" / "disparity" / "000000.png")
    np.testing.assert_allclose(written, np.clip(direct, 0, None), atol=1 / 256 + 1e-4)
