"""mipstereo.metrics against independent references.

References: hand-built cases whose answers are worked out in the comments; the KITTI devkit formula
(``E > 3 & E ./ |D_gt| > 0.05``, devkit/matlab/disp_error.m) transcribed in numpy; skimage's
structural_similarity and peak_signal_noise_ratio; OpenCV's RGB2GRAY; numpy's np.interp for the
warp; the DynamicStereo TEPE formula written out per pixel.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from mipstereo import metrics
from mipstereo.data.sequence import LazyFrames

SKIMAGE_SSIM = {"win_size": 3, "gaussian_weights": False, "use_sample_covariance": False,
                "data_range": 255, "K1": 0.01, "K2": 0.03}
NP_DTYPES = {torch.float32: np.float32, torch.float64: np.float64}


def _smooth_image(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Random image on 0--255 with spatial structure (so SSIM is far from both 0 and 1)."""
    noise = rng.uniform(0, 255, shape).astype(np.float32)
    return np.clip(cv2.GaussianBlur(noise, (5, 5), 1.0) * 1.5 - 60, 0, 255).astype(np.float64)


def _devkit_counts(pred: np.ndarray, gt: np.ndarray) -> tuple[int, int, float]:
    """(valid pixels, outliers, sum of |error|) by the KITTI devkit's formula."""
    valid = gt > 0
    e = np.abs(gt[valid] - pred[valid])
    outliers = (e > 3) & (e / np.abs(gt[valid]) > 0.05)
    return int(valid.sum()), int(outliers.sum()), float(e.sum())


@pytest.fixture
def small_chunks(monkeypatch):
    """Force several chunks per sequence so the chunk seams (and the carried frame) are exercised."""
    monkeypatch.setattr(metrics, "_CHUNK_PIXELS", 1)


# ----------------------------------------------------------------------------------------------------
# valid_mask, d1_all, epe


def test_valid_mask_marks_zero_nan_negative_and_inf_invalid():
    gt = np.array([[0.0, np.nan, -1.0, np.inf, 0.5, 80.0]])
    expected = np.array([[False, False, False, False, True, True]])
    np.testing.assert_array_equal(metrics.valid_mask(gt), expected)
    np.testing.assert_array_equal(metrics.valid_mask(torch.from_numpy(gt)).numpy(), expected)


# One row, each pixel a boundary case of the KITTI rule (outlier iff err > 3 px AND err > 5 % of gt):
#   gt 20,  pred 23     err 3    = 3 px exactly            -> not an outlier
#   gt 20,  pred 23.25  err 3.25 > 3 and > 1 (5 %)         -> outlier
#   gt 100, pred 105    err 5    > 3 but = 5 (5 %) exactly -> not an outlier
#   gt 100, pred 105.5  err 5.5  > 3 and > 5               -> outlier
#   gt 80,  pred 83.5   err 3.5  > 3 but < 4 (5 %)         -> not an outlier
#   gt 80,  pred 84.5   err 4.5  > 3 and > 4               -> outlier
#   gt 0 and NaN: no ground truth, ignored whatever the prediction
BOUNDARY_GT = [20.0, 20.0, 100.0, 100.0, 80.0, 80.0, 0.0, np.nan]
BOUNDARY_PRED = [23.0, 23.25, 105.0, 105.5, 83.5, 84.5, 1000.0, 1000.0]
BOUNDARY_D1 = 100.0 * 3 / 6
BOUNDARY_EPE = (3.0 + 3.25 + 5.0 + 5.5 + 3.5 + 4.5) / 6


def test_d1_and_epe_on_the_boundary_cases(device, dtype):
    gt = torch.tensor([BOUNDARY_GT], dtype=dtype, device=device)
    pred = torch.tensor([BOUNDARY_PRED], dtype=dtype, device=device)
    assert metrics.d1_all(pred, gt) == pytest.approx(BOUNDARY_D1, abs=1e-12)
    assert metrics.epe(pred, gt) == pytest.approx(BOUNDARY_EPE, rel=1e-6)


def test_d1_and_epe_accept_numpy_and_an_extra_valid_mask():
    gt, pred = np.array([BOUNDARY_GT]), np.array([BOUNDARY_PRED])
    # dropping the two outliers of gt 100 / gt 80 leaves 1 outlier (23.25) among 4 pixels
    valid = np.array([[True, True, True, False, True, False, True, True]])
    assert metrics.d1_all(pred, gt, valid) == pytest.approx(25.0)
    assert metrics.epe(pred, gt, valid) == pytest.approx((3.0 + 3.25 + 5.0 + 3.5) / 4)


def test_pooled_and_per_frame_reductions_differ_as_defined():
    # frame 0: 1 valid pixel, an outlier (err 10); frame 1: 3 valid pixels, no outlier (err 1);
    # frame 2: no ground truth at all
    gt = np.array([[[50.0, 0.0, 0.0]], [[50.0, 50.0, 50.0]], [[0.0, 0.0, 0.0]]])
    pred = np.array([[[60.0, 9.0, 9.0]], [[51.0, 51.0, 49.0]], [[1.0, 1.0, 1.0]]])
    assert metrics.d1_all(pred, gt) == pytest.approx(25.0)  # 1 outlier of 4 pooled pixels
    np.testing.assert_allclose(metrics.d1_all(pred, gt, reduction="per_frame"), [100.0, 0.0, np.nan])
    assert metrics.epe(pred, gt) == pytest.approx((10.0 + 3.0) / 4)
    np.testing.assert_allclose(metrics.epe(pred, gt, reduction="per_frame"), [10.0, 1.0, np.nan])


def test_d1_and_epe_match_the_kitti_devkit_formula(rng, small_chunks):
    gt = rng.uniform(1, 100, (5, 7, 9))
    gt[rng.random(gt.shape) < 0.3] = 0.0  # sparse, as KITTI's LiDAR ground truth
    pred = gt + rng.normal(0, 4, gt.shape)
    counts = [_devkit_counts(pred[i], gt[i]) for i in range(len(gt))]
    n_valid, n_out, abs_sum = (sum(c[k] for c in counts) for k in range(3))
    assert metrics.d1_all(pred, gt) == pytest.approx(100.0 * n_out / n_valid, rel=1e-12)
    assert metrics.epe(pred, gt) == pytest.approx(abs_sum / n_valid, rel=1e-12)
    np.testing.assert_allclose(metrics.d1_all(pred, gt, reduction="per_frame"),
                               [100.0 * c[1] / c[0] for c in counts], rtol=1e-12)


def test_metrics_read_lazy_frames(rng):
    gt = rng.uniform(1, 50, (4, 5, 6))
    pred = gt + rng.normal(0, 5, gt.shape)
    lazy = LazyFrames(lambda i: pred[i], len(pred), pred.shape[1:], pred.dtype)
    n_valid, n_out, _ = _devkit_counts(pred, gt)
    assert metrics.d1_all(lazy, gt) == pytest.approx(100.0 * n_out / n_valid)


def test_bad_inputs_raise_clear_errors():
    gt = np.ones((2, 4, 5))
    with pytest.raises(ValueError, match="gt has shape"):
        metrics.d1_all(np.ones((2, 4, 6)), gt)
    with pytest.raises(ValueError, match=r"\[H, W\] or a sequence \[N, H, W\]"):
        metrics.epe(np.ones(5), np.ones(5))
    pred = np.ones((2, 4, 5))
    pred[1, 2, 3] = np.nan
    with pytest.raises(ValueError, match="frame 1 has 1 NaN/inf"):
        metrics.epe(pred, gt)
    with pytest.raises(ValueError, match="reduction"):
        metrics.d1_all(gt, gt, reduction="mean")
    with pytest.raises(ValueError, match="0-255 scale"):
        metrics.photometric_psnr(np.full((4, 5), 300.0), np.ones((4, 5)), np.zeros((4, 5)))
    with pytest.raises(ValueError, match="N >= 2 frames"):
        metrics.tepe(np.ones((1, 4, 5)), np.ones((1, 4, 5)))


# ----------------------------------------------------------------------------------------------------
# warp


def _shifted_pair(rng: np.random.Generator, h: int, w: int, shift: int) -> tuple[np.ndarray, np.ndarray]:
    """A scene at constant disparity ``shift``: left(x) = right(x - shift)."""
    base = rng.uniform(0, 255, (h, w + shift))
    return base[:, :w], base[:, shift:shift + w]


def test_warp_with_a_known_integer_shift(rng, dtype):
    k = 3
    left, right = _shifted_pair(rng, 6, 20, k)
    as_dtype = NP_DTYPES[dtype]
    warped, valid = metrics.warp_right_to_left(right.astype(as_dtype), np.full((6, 20), k, as_dtype))
    assert warped.dtype == as_dtype
    assert not valid[:, :k].any() and valid[:, k:].all()  # the first k columns have no source
    np.testing.assert_allclose(warped[:, k:], left[:, k:], atol=1e-9 if dtype == torch.float64 else 2e-3)
    assert (warped[:, :k] == 0).all()


def test_warp_with_a_known_fractional_shift(rng):
    k, frac = 2, 0.25
    left, right = _shifted_pair(rng, 5, 16, k)
    warped, valid = metrics.warp_right_to_left(right, np.full((5, 16), k + frac))
    # source x - 2.25 = (x - 3) + 0.75: 0.25 of right[x - 3] plus 0.75 of right[x - 2]; valid from x = 3
    expected = 0.25 * right[:, : 16 - k - 1] + 0.75 * right[:, 1 : 16 - k]
    assert not valid[:, : k + 1].any() and valid[:, k + 1 :].all()
    np.testing.assert_allclose(warped[:, k + 1 :], expected, atol=1e-9)


def test_warp_rgb_sequence_matches_np_interp_per_row(rng, device):
    n, h, w = 2, 4, 12
    right = rng.uniform(0, 255, (n, h, w, 3))
    disparity = rng.uniform(-2, 6, (n, h, w))
    warped, valid = metrics.warp_right_to_left(torch.from_numpy(right).to(device),
                                               torch.from_numpy(disparity).to(device))
    assert warped.device.type == device.type and warped.shape == (n, h, w, 3)
    xs = np.arange(w)
    for i in range(n):
        for y in range(h):
            src = xs - disparity[i, y]
            inside = (src >= 0) & (src <= w - 1)
            np.testing.assert_array_equal(valid[i, y].cpu().numpy(), inside)
            for c in range(3):
                ref = np.interp(src, xs, right[i, y, :, c])
                np.testing.assert_allclose(warped[i, y, inside, c].cpu().numpy(), ref[inside], atol=1e-9)


# ----------------------------------------------------------------------------------------------------
# SSIM and PSNR


def test_luma_matches_opencv_rgb2gray(rng):
    rgb = rng.uniform(0, 255, (5, 7, 3)).astype(np.float32)
    np.testing.assert_allclose(metrics.luma(rgb), cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), atol=1e-3)


def test_luma_tensor_on_channels_first_matches_opencv(rng):
    """Training's colour jitter takes luma of [F, 3, h, w] in [0, 1]: the same BT.601 weights as OpenCV."""
    rgb = rng.uniform(0, 1, (2, 5, 7, 3)).astype(np.float32)
    grey = metrics.luma_tensor(torch.from_numpy(rgb).permute(0, 3, 1, 2), channel_dim=-3).numpy()
    expected = np.stack([cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY) for frame in rgb])
    np.testing.assert_allclose(grey, expected, atol=1e-5)
    with pytest.raises(ValueError, match="3 \\(RGB\\) or 1"):
        metrics.luma_tensor(torch.zeros(2, 4, 5))


def test_ssim_matches_skimage_on_fully_valid_images(rng, dtype):
    as_dtype = NP_DTYPES[dtype]  # the disparity's dtype sets the arithmetic (float32 or float64)
    left = _smooth_image(rng, (12, 17)).astype(as_dtype)
    right = np.clip(left + rng.normal(0, 15, left.shape), 0, 255).astype(as_dtype)
    reference = structural_similarity(left.astype(np.float64), right.astype(np.float64), **SKIMAGE_SSIM)
    assert 0.2 < reference < 0.95  # a meaningful comparison, neither trivially 0 nor 1
    ours = metrics.photometric_ssim(left, right, np.zeros(left.shape, as_dtype))
    assert ours == pytest.approx(reference, abs=1e-10 if dtype == torch.float64 else 1e-5)


def test_ssim_and_psnr_on_rgb_use_bt601_luma(rng):
    left = np.stack([_smooth_image(rng, (10, 14)) for _ in range(3)], axis=-1).astype(np.uint8)
    right = np.clip(left + rng.normal(0, 10, left.shape), 0, 255).astype(np.uint8)
    grey_l = cv2.cvtColor(left.astype(np.float32), cv2.COLOR_RGB2GRAY).astype(np.float64)
    grey_r = cv2.cvtColor(right.astype(np.float32), cv2.COLOR_RGB2GRAY).astype(np.float64)
    zero = np.zeros(left.shape[:2])
    assert metrics.photometric_ssim(left, right, zero) == pytest.approx(
        structural_similarity(grey_l, grey_r, **SKIMAGE_SSIM), abs=1e-5)
    assert metrics.photometric_psnr(left, right, zero) == pytest.approx(
        peak_signal_noise_ratio(grey_l, grey_r, data_range=255), abs=1e-4)


def test_ssim_and_psnr_after_a_shift_match_skimage_on_the_valid_pixels(rng):
    h, w, k = 11, 19, 4
    left, right = _shifted_pair(rng, h, w, k)
    left = np.clip(left + rng.normal(0, 8, left.shape), 0, 255)  # not a perfect match
    warped_ref = np.zeros_like(right)
    warped_ref[:, k:] = right[:, : w - k]
    _, ssim_map = structural_similarity(left, warped_ref, full=True, **SKIMAGE_SSIM)
    # a window counts if all its pixels are valid (columns >= k) and it lies inside the image
    window_ok = np.zeros((h, w), bool)
    window_ok[1 : h - 1, k + 1 : w - 1] = True
    ours = metrics.photometric_ssim(left, right, np.full((h, w), float(k)))
    assert ours == pytest.approx(ssim_map[window_ok].mean(), abs=1e-10)
    psnr_ref = peak_signal_noise_ratio(left[:, k:], right[:, : w - k], data_range=255)
    ours = metrics.photometric_psnr(left, right, np.full((h, w), float(k)))
    assert ours == pytest.approx(psnr_ref, abs=1e-9)


def test_ssim_and_psnr_per_frame_and_mean(rng, small_chunks):
    left = np.stack([_smooth_image(rng, (9, 13)) for _ in range(3)])
    right = np.clip(left + rng.normal(0, 1, (3, 1, 1)) * rng.normal(0, 12, left.shape), 0, 255)
    zero = np.zeros(left.shape)
    ssim_ref = [structural_similarity(left[i], right[i], **SKIMAGE_SSIM) for i in range(3)]
    psnr_ref = [peak_signal_noise_ratio(left[i], right[i], data_range=255) for i in range(3)]
    np.testing.assert_allclose(metrics.photometric_ssim(left, right, zero, reduction="per_frame"), ssim_ref,
                               atol=1e-10)
    np.testing.assert_allclose(metrics.photometric_psnr(left, right, zero, reduction="per_frame"), psnr_ref,
                               atol=1e-9)
    assert metrics.photometric_ssim(left, right, zero) == pytest.approx(np.mean(ssim_ref), abs=1e-10)
    assert metrics.photometric_psnr(left, right, zero) == pytest.approx(np.mean(psnr_ref), abs=1e-9)


def test_true_disparity_gives_perfect_scores(rng, device):
    left, right = _shifted_pair(rng, 8, 16, 2)
    disparity = torch.full((8, 16), 2.0, dtype=torch.float64, device=device)
    assert metrics.photometric_ssim(left, right, disparity) == pytest.approx(1.0, abs=1e-12)
    assert metrics.photometric_psnr(left, right, disparity) > 250.0  # MSE ~ float64 round-off


# ----------------------------------------------------------------------------------------------------
# temporal consistency


def test_tepe_is_zero_for_gt_plus_a_constant(rng, small_chunks):
    gt = rng.uniform(1, 60, (5, 6, 7))
    gt[rng.random(gt.shape) < 0.3] = np.nan
    pred = np.nan_to_num(gt, nan=17.0) + 2.5
    assert metrics.tepe(pred, gt) == pytest.approx(0.0, abs=1e-12)


def test_tepe_hand_computed():
    # 3 frames of 1 x 3 px. Pair (0, 1): only pixel 0 valid in both:
    #   |(11 - 14) - (10 - 12)| = |-3 + 2| = 1
    # pair (1, 2): pixels 0 and 2 valid in both:
    #   pixel 0 |(14 - 14) - (12 - 13)| = 1;   pixel 2 |(9 - 4) - (10 - 9)| = 4
    gt = np.array([[[10.0, 10.0, 0.0]], [[12.0, 0.0, 10.0]], [[13.0, 5.0, 9.0]]])
    pred = np.array([[[11.0, 5.0, 7.0]], [[14.0, 9.0, 9.0]], [[14.0, 1.0, 4.0]]])
    assert metrics.tepe(pred, gt) == pytest.approx((1.0 + 1.0 + 4.0) / 3)  # pooled over 3 pixels
    np.testing.assert_allclose(metrics.tepe(pred, gt, reduction="per_frame"), [1.0, 2.5])


def test_tepe_matches_the_per_pixel_formula(rng, small_chunks):
    gt = rng.uniform(1, 60, (6, 4, 5))
    gt[rng.random(gt.shape) < 0.25] = 0.0
    pred = gt + rng.normal(0, 2, gt.shape)
    total, count = 0.0, 0
    for t in range(5):
        for idx in np.ndindex(4, 5):
            if gt[t][idx] > 0 and gt[t + 1][idx] > 0:
                total += abs((pred[t][idx] - pred[t + 1][idx]) - (gt[t][idx] - gt[t + 1][idx]))
                count += 1
    assert metrics.tepe(pred, gt) == pytest.approx(total / count, rel=1e-12)


def test_flicker_is_zero_for_a_constant_prediction(rng):
    pred = np.full((4, 5, 6), 12.5)
    left = rng.integers(0, 256, (4, 5, 6, 3)).astype(np.uint8)
    assert metrics.flicker(pred) == 0.0
    assert metrics.flicker(pred, left) == 0.0


def test_flicker_hand_computed(small_chunks):
    # 3 frames of 1 x 2 px. Prediction changes: pair 0 -> |1|, |4|; pair 1 -> |2|, |2|.
    pred = np.array([[[10.0, 20.0]], [[11.0, 16.0]], [[13.0, 18.0]]])
    assert metrics.flicker(pred) == pytest.approx((1 + 4 + 2 + 2) / 4)
    # grey images: pixel 1 brightens by 50 between frames 0 and 1 (not static), pixel 0 by 4 (static, <= 4)
    left = np.array([[[100.0, 100.0]], [[104.0, 150.0]], [[104.0, 150.0]]])
    assert metrics.flicker(pred, left) == pytest.approx((1 + 2 + 2) / 3)
    np.testing.assert_allclose(metrics.flicker(pred, left, reduction="per_frame"), [1.0, 2.0])


# ----------------------------------------------------------------------------------------------------
# evaluate_sequence


def test_evaluate_sequence_on_a_perfect_prediction(rng):
    n, h, w, k = 3, 8, 16, 2
    pairs = [_shifted_pair(rng, h, w, k) for _ in range(n)]
    left, right = np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])
    gt = np.full((n, h, w), float(k))
    gt[:, :, :3] = 0.0  # no ground truth at the left border
    result = metrics.evaluate_sequence(gt.clip(min=k), left, right, gt)
    assert set(result) == {"d1_all", "epe", "ssim", "psnr", "tepe", "flicker"}
    assert result["d1_all"] == 0.0 and result["epe"] == 0.0 and result["tepe"] == 0.0
    assert result["flicker"] == 0.0
    assert result["ssim"] == pytest.approx(1.0, abs=1e-12) and result["psnr"] > 250.0


def test_evaluate_sequence_reports_none_for_missing_data(rng):
    gt = rng.uniform(1, 30, (3, 5, 6))
    pred = gt + 4.0  # err 4 > 3 px, and > 5 % of every gt below 80: all outliers
    no_images = metrics.evaluate_sequence(pred, gt=gt)
    assert no_images["ssim"] is None and no_images["psnr"] is None
    assert no_images["d1_all"] == pytest.approx(100.0) and no_images["epe"] == pytest.approx(4.0)
    assert no_images["tepe"] == pytest.approx(0.0, abs=1e-12)
    no_gt = metrics.evaluate_sequence(pred)
    assert no_gt["d1_all"] is None and no_gt["epe"] is None and no_gt["tepe"] is None
    assert no_gt["flicker"] == pytest.approx(np.abs(np.diff(pred, axis=0)).mean())
    one_frame = metrics.evaluate_sequence(pred[0], gt=gt[0])
    assert one_frame["tepe"] is None and one_frame["flicker"] is None


def test_evaluate_sequence_leaves_its_inputs_untouched(rng, small_chunks):
    # the metrics work in place on their own temporaries; float32 numpy inputs are shared, not copied
    gt = rng.uniform(1, 30, (3, 6, 7)).astype(np.float32)
    gt[0, 0, 0] = np.nan
    pred = (np.nan_to_num(gt, nan=5.0) + 1).astype(np.float32)
    left = rng.uniform(0, 255, (3, 6, 7)).astype(np.float32)
    right = rng.uniform(0, 255, (3, 6, 7)).astype(np.float32)
    copies = [x.copy() for x in (pred, left, right, gt)]
    metrics.evaluate_sequence(pred, left, right, gt)
    for original, copy in zip((pred, left, right, gt), copies, strict=True):
        np.testing.assert_array_equal(original, copy)
