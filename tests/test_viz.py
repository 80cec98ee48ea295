"""mipstereo.viz: colour maps, figures written as PNGs that open, videos that read back.

References: PIL opens every PNG; imageio reads every video back; np.corrcoef for the latent
correlation; matplotlib's own colormap for the disparity colours; metrics.d1_all's outlier rule for
the error map's warm/cool split.
"""

from __future__ import annotations

import imageio.v2 as imageio
import numpy as np
import pytest
import torch
from matplotlib import colormaps
from PIL import Image

from mipstereo import viz

WARM = {c for b, c in viz.KITTI_ERROR_BINS if b > 1.0}  # E > 1: D1 outliers
COOL = {c for b, c in viz.KITTI_ERROR_BINS if b <= 1.0}


def _png_size(path) -> tuple[int, int]:
    with Image.open(path) as image:
        image.verify()
    with Image.open(path) as image:
        assert image.format == "PNG"
        return image.size


def test_disparity_to_color_shape_dtype_and_black_invalid(rng):
    d = rng.uniform(1, 50, (6, 8))
    d[0, 0], d[1, 1], d[2, 2] = 0.0, np.nan, -3.0
    rgb = viz.disparity_to_color(d, vmax=50.0)
    assert rgb.shape == (6, 8, 3) and rgb.dtype == np.uint8
    for yx in ((0, 0), (1, 1), (2, 2)):
        assert (rgb[yx] == 0).all()
    expected = colormaps[viz.DISPARITY_CMAP](d[3, 4] / 50.0, bytes=True)[:3]
    np.testing.assert_array_equal(rgb[3, 4], expected)
    assert (rgb[3:].reshape(-1, 3).sum(1) > 0).all()  # no valid pixel is black


def test_disparity_to_color_accepts_tensors_and_all_invalid_maps():
    assert viz.disparity_to_color(torch.zeros(3, 4)).sum() == 0
    rgb = viz.disparity_to_color(torch.arange(1.0, 13.0).view(3, 4))
    expected = colormaps[viz.DISPARITY_CMAP](1.0, bytes=True)[:3]  # default vmax: the largest disparity
    np.testing.assert_array_equal(rgb[2, 3], expected)


def test_error_to_color_splits_d1_outliers_and_blackens_missing_gt():
    # the boundary cases of tests/test_metrics.py: pixels 1, 3, 5 are D1 outliers, 0, 2, 4 not
    gt = np.array([[20.0, 20.0, 100.0, 100.0, 80.0, 80.0, 0.0, np.nan]])
    pred = np.array([[23.0, 23.25, 105.0, 105.5, 83.5, 84.5, 1000.0, 1000.0]])
    rgb = viz.error_to_color(pred, gt)
    assert rgb.shape == (1, 8, 3) and rgb.dtype == np.uint8
    colours = [tuple(int(v) for v in rgb[0, x]) for x in range(8)]
    assert [c in WARM for c in colours[:6]] == [False, True, False, True, False, True]
    assert all(c in COOL for c in colours[0:6:2])
    assert colours[6] == colours[7] == (0, 0, 0)


def test_error_to_color_of_a_perfect_prediction_is_the_darkest_blue(rng):
    gt = rng.uniform(1, 60, (4, 5))
    rgb = viz.error_to_color(gt, gt, valid=np.ones((4, 5), bool))
    assert (rgb.reshape(-1, 3) == viz.KITTI_ERROR_BINS[0][1]).all()


def test_frame_correlation_matches_np_corrcoef(rng):
    shared = rng.normal(size=(3, 4, 5))  # a component shared in varying amounts: correlations far from 0
    latents = rng.normal(size=(7, 3, 4, 5)) + np.linspace(0, 3, 7)[:, None, None, None] * shared
    corr = viz.frame_correlation(latents)
    assert corr.dtype == np.float32 and corr.shape == (7, 7)
    np.testing.assert_allclose(corr, np.corrcoef(latents.reshape(7, -1)), atol=1e-5)


def test_plot_matrices_writes_a_png(tmp_path, rng):
    d = np.abs(np.subtract.outer(np.arange(12.0), np.arange(12.0)))
    path = viz.plot_matrices({"D_t": d, "K_t": np.exp(-d / 3), "K_gyro": torch.from_numpy(np.exp(-d))},
                             tmp_path / "figs" / "matrices.png", "kernels")
    assert path.exists() and not list(path.parent.glob(".*"))  # no temporary file left behind
    width, height = _png_size(path)
    assert width > 2.5 * height > 500  # three panels side by side
    with pytest.raises(ValueError, match="square"):
        viz.plot_matrices({"bad": np.zeros((3, 4))}, tmp_path / "bad.png")


def test_plot_latent_correlation_writes_a_png(tmp_path, rng):
    without = rng.normal(size=(9, 200))
    with_prior = np.cumsum(rng.normal(size=(9, 200)), axis=0)
    width, height = _png_size(viz.plot_latent_correlation(without, with_prior, tmp_path / "corr.png"))
    assert width > 1.5 * height > 300


def test_plot_per_frame_writes_a_png(tmp_path, rng):
    curves = {"none": rng.uniform(0, 20, 15), "gyro": np.r_[rng.uniform(0, 10, 14), np.nan]}
    width, height = _png_size(viz.plot_per_frame(curves, tmp_path / "d1.png", "D1-all (%)"))
    assert width > height > 200


def test_frame_strip_writes_a_grid(tmp_path, rng):
    images = [rng.integers(0, 256, (20, 40, 3)).astype(np.uint8) for _ in range(3)]
    rows = {"reference": images, "no prior": [rng.uniform(0, 1, (20, 40)) for _ in range(3)],
            "error": [viz.error_to_color(np.ones((20, 40)), np.ones((20, 40))) for _ in range(3)]}
    path = viz.frame_strip(rows, tmp_path / "strip.png", column_titles=["frame 3", "frame 10", "frame 17"])
    width, height = _png_size(path)
    assert width > height > 100
    with pytest.raises(ValueError, match="same, non-zero number"):
        viz.frame_strip({"a": images, "b": images[:2]}, tmp_path / "bad.png")


def test_write_video_reads_back_with_the_right_frame_count(tmp_path, rng):
    frames = [rng.integers(0, 256, (15, 21, 3)).astype(np.uint8) for _ in range(5)]  # odd sizes
    path = viz.write_video(iter(frames), tmp_path / "clip.mp4", fps=5)
    reader = imageio.get_reader(path, format="FFMPEG")
    try:
        decoded = [frame for frame in reader]  # list(reader) asks len(), inf for ffmpeg streams
        assert reader.get_meta_data()["fps"] == pytest.approx(5)
    finally:
        reader.close()
    assert len(decoded) == 5
    assert decoded[0].shape == (16, 22, 3)  # padded to even sizes for yuv420p
    assert not list(tmp_path.glob(".*"))


def test_write_video_rejects_bad_frames_and_leaves_no_file(tmp_path):
    good = np.zeros((8, 8, 3), np.uint8)
    with pytest.raises(ValueError, match="video frame 1 must be"):
        viz.write_video([good, np.zeros((8, 10, 3), np.uint8)], tmp_path / "bad.mp4")
    with pytest.raises(ValueError, match="no frames"):
        viz.write_video([], tmp_path / "empty.mp4")
    assert list(tmp_path.iterdir()) == []


def test_labelled_row_keeps_each_panel_under_its_caption():
    rng = np.random.default_rng(0)
    panels = [rng.integers(0, 256, (40, w, 3), dtype=np.uint8) for w in (30, 50)]
    row = viz.labelled_row(panels, ["left", "default fusion"])
    strip = row.shape[0] - 40
    assert row.dtype == np.uint8 and row.shape[1] == 80 and strip > 0
    np.testing.assert_array_equal(row[strip:, :30], panels[0])
    np.testing.assert_array_equal(row[strip:, 30:], panels[1])
    assert row[:strip, :30].any() and row[:strip, 30:].any()  # some caption text in each strip
    with pytest.raises(ValueError, match="2 panels but 1 labels"):
        viz.labelled_row(panels, ["left"])


# viridis's end colours: matplotlib's _viridis_data[0] and [-1] (0.267004, 0.004874, 0.329415) and (0.993248,
# 0.906157, 0.143936), times 255, truncated as colormaps(..., bytes=True) does
VIRIDIS_0, VIRIDIS_1 = (68, 1, 84), (253, 231, 36)


def test_trust_to_color_runs_from_dark_at_zero_to_yellow_at_one(rng):
    t = rng.uniform(0, 1, (5, 7))
    t[0, 0], t[0, 1], t[0, 2], t[0, 3] = 0.0, 1.0, np.nan, 1.7  # above 1: clipped
    rgb = viz.trust_to_color(t)
    assert rgb.shape == (5, 7, 3) and rgb.dtype == np.uint8
    assert tuple(rgb[0, 0]) == VIRIDIS_0 and tuple(rgb[0, 1]) == VIRIDIS_1 == tuple(rgb[0, 3])
    assert (rgb[0, 2] == 0).all()  # not finite: black
    np.testing.assert_array_equal(rgb[2, 3], colormaps["viridis"](t[2, 3], bytes=True)[:3])


@pytest.mark.parametrize("height", [32, 376])
def test_trust_panel_is_the_map_and_a_labelled_colour_bar(height):
    t = np.tile(np.linspace(0.0, 1.0, 50), (height, 1))
    panel = viz.trust_panel(t)
    assert panel.dtype == np.uint8 and panel.shape[0] == height and panel.shape[1] > 50 + 8
    np.testing.assert_array_equal(panel[:, :50], viz.trust_to_color(t))
    bar = panel[:, 50:]
    gradient = bar[:, 4]  # a column inside the gradient strip
    assert tuple(gradient[0]) == VIRIDIS_1 and tuple(gradient[-1]) == VIRIDIS_0  # 1 on top, 0 at the bottom
    assert len({tuple(c) for c in gradient}) > min(height, 256) // 2  # a gradient, not a block
    text = bar[:, bar.shape[1] // 2:]
    assert (text == 255).all(axis=-1).any() and not (text[:, :, :] == 255).all()  # white tick labels on black
