"""The rectification check: the right view's vertical offset, measured on a real pair moved by a known
amount with SciPy's ``ndimage.shift`` (the reference), and the warning that infer and evaluate print."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy import ndimage

from mipstereo.cli import main
from mipstereo.data import middlebury
from mipstereo.rectification import rectification_warning, shifted_down, vertical_offset

ALOE = Path(__file__).parent / "data" / "aloe-eighth"  # Middlebury Aloe at 1/8: 139x160, GT to 28 px


def moved_down(image: np.ndarray, dy: float) -> np.ndarray:
    """``image`` [H, W, 3] uint8 with output(x, y) = image(x, y - dy), bilinear (SciPy)."""
    moved = ndimage.shift(image.astype(np.float64), (dy, 0.0, 0.0), order=1, mode="nearest")
    return np.clip(np.rint(moved), 0, 255).astype(np.uint8)


def test_shifted_down_is_scipys_shift(aloe):
    _, right = aloe
    for dy in (-1.3, 0.25, 2.0):
        np.testing.assert_allclose(shifted_down(right, dy).astype(int), moved_down(right, dy).astype(int), atol=1)


@pytest.fixture(scope="module")
def aloe():
    seq = middlebury.load(ALOE)
    return np.asarray(seq.left)[0], np.asarray(seq.right)[0]


@pytest.mark.parametrize("dy", [-1.0, -0.4, 0.0, 0.7])
def test_vertical_offset_of_a_real_pair_moved_by_a_known_amount(aloe, dy):
    left, right = aloe
    offset = vertical_offset(left, moved_down(right, dy))
    assert offset is not None and offset.tracks >= 50
    assert offset.dy_px == pytest.approx(dy, abs=0.1)  # Middlebury's own pair is rectified to ~0.05 px


def test_warning_names_the_offset_and_its_direction_and_is_silent_on_a_rectified_pair(aloe):
    left, right = aloe
    assert rectification_warning(left[None], right[None]) is None
    warning = rectification_warning(left[None], moved_down(right, -1.2)[None])
    assert warning is not None and "poorly rectified" in warning and "higher than the left" in warning
    assert "1.2" in warning


def test_frames_without_an_estimate_are_skipped_and_bad_input_is_refused(aloe):
    left, right = aloe
    flat = np.full_like(left, 128)  # nothing to track: a dropout
    assert vertical_offset(flat, flat) is None
    lefts, rights = np.stack([flat, left]), np.stack([flat, moved_down(right, 1.0)])
    assert "lower than the left" in rectification_warning(lefts, rights)
    with pytest.raises(ValueError, match=r"differ in size: \(139, 160\) and \(139, 150\)"):
        vertical_offset(left, right[:, :150])


def test_infer_warns_about_a_poorly_rectified_pair_folder(tmp_path, aloe, one_torch_thread, capsys):
    _, right = aloe
    pair = tmp_path / "pair"
    shutil.copytree(ALOE, pair)
    cv2.imwrite(str(pair / "im1.png"), cv2.cvtColor(moved_down(right, 1.0), cv2.COLOR_RGB2BGR))
    assert main(["infer", str(pair), "--prior", "none", "--out", str(tmp_path / "out"), "--no-video",
                 "--no-previews"]) == 0
    err = capsys.readouterr().err
    assert "warning: the pair looks poorly rectified" in err and "lower than the left" in err
