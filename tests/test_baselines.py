"""The baseline rows against independent references: a hand-written EMA, scikit-learn's GP, OpenCV's SGBM."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import ConstantKernel, Matern

from mipstereo import baselines, gp


def test_output_ema_is_the_recursion(rng):
    d = rng.uniform(1, 40, (6, 3, 4)).astype(np.float32)
    alpha = 0.3
    expected = [d[0].astype(np.float64)]
    for frame in d[1:]:
        expected.append(alpha * frame + (1 - alpha) * expected[-1])
    np.testing.assert_allclose(baselines.output_ema(d, alpha), np.stack(expected), rtol=1e-6)
    with pytest.raises(ValueError, match="alpha"):
        baselines.output_ema(d, 0.0)


def _fixed_gp() -> baselines.OutputGP:
    prior = gp.GPPrior.from_dict({"kernel": "matern32", "magnitude": 0.8, "lengthscale": 0.35, "noise_var": 0.2})
    return baselines.OutputGP(mean_px=20.0, std_px=4.0, prior=prior)


def _sklearn(x_train: np.ndarray, z_train: np.ndarray, x_test: np.ndarray) -> np.ndarray:
    """Posterior mean of a GP with a fixed γ² Matern(ℓ, ν=1.5) kernel and noise σ² (no refitting)."""
    kernel = ConstantKernel(0.8, "fixed") * Matern(length_scale=0.35, length_scale_bounds="fixed", nu=1.5)
    reg = GaussianProcessRegressor(kernel, alpha=0.2, optimizer=None, normalize_y=False)
    return reg.fit(x_train[:, None], z_train).predict(x_test[:, None])


def test_output_gp_smoother_and_filter_match_sklearn(rng):
    n, h, w = 7, 2, 3
    x = np.cumsum(rng.uniform(0.05, 0.3, n))  # e.g. a gyro distance: uneven steps
    d = (20 + 4 * rng.normal(size=(n, h, w))).astype(np.float32)
    fitted = _fixed_gp()
    z = (d.reshape(n, -1).astype(np.float64) - 20.0) / 4.0
    smooth = baselines.apply_output_gp(d, x, fitted, causal=False)
    np.testing.assert_allclose(smooth.reshape(n, -1), _sklearn(x, z, x) * 4.0 + 20.0, rtol=1e-5)
    causal = baselines.apply_output_gp(d, x, fitted, causal=True)
    for t in range(n):  # the filter at frame t = the GP posterior given frames 0..t only
        expected = _sklearn(x[: t + 1], z[: t + 1], x[t : t + 1])[0] * 4.0 + 20.0
        np.testing.assert_allclose(causal[t].reshape(-1), expected, rtol=1e-5)


@pytest.mark.slow  # five marginal-likelihood fits: ~3 s on a quiet core, ~9 s on a loaded one
def test_causal_output_gp_sees_only_the_past(rng):
    n = 10
    x = np.arange(n) * 0.1
    d = (20 + rng.normal(size=(n, 4, 5))).astype(np.float32)
    out = baselines.output_gp(d, x, causal=True)
    changed = d.copy()
    changed[9:] += 30.0  # the future changes ...
    out_changed = baselines.output_gp(changed, x, causal=True)
    np.testing.assert_array_equal(out[:9], out_changed[:9])  # ... the past outputs do not
    np.testing.assert_array_equal(out[:4], d[:4])  # nothing to fit on yet: the network's maps
    # From frame 8 on the hyperparameters are those fitted on frames 0..7, applied by the filter.
    fitted = baselines.fit_output_gp(d[:8], x[:8])
    np.testing.assert_allclose(out[8:], baselines.apply_output_gp(d, x, fitted, causal=True)[8:])
    assert baselines.causal_fit_frames(20) == [4, 8, 16]
    np.testing.assert_array_equal(baselines.output_gp(d[:4], x[:4], causal=True), d[:4])  # too short to fit


def test_sgbm_is_opencv_stereo_sgbm():
    rng = np.random.default_rng(3)
    right = rng.integers(0, 255, (2, 48, 96, 3), dtype=np.uint8)
    left = np.roll(right, 6, axis=2)  # a fronto-parallel plane at 6 px disparity
    area = baselines.SGBM_BLOCK_SIZE**2
    matcher = cv2.StereoSGBM_create(minDisparity=0, numDisparities=48, blockSize=baselines.SGBM_BLOCK_SIZE,
                                    P1=8 * 3 * area, P2=32 * 3 * area, uniquenessRatio=10, speckleWindowSize=100,
                                    speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    got = baselines.sgbm(left, right)
    for i in range(2):
        raw = matcher.compute(left[i], right[i]).astype(np.float32) / 16.0
        np.testing.assert_array_equal(got[i], np.where(raw > 0, raw, 0.0))
    assert np.median(got[0][:, 60:]) == pytest.approx(6.0, abs=0.25)


def test_sgbm_refuses_images_narrower_than_its_range():
    tiny = np.zeros((1, 16, 16, 3), np.uint8)
    with pytest.raises(ValueError, match="wider than 16 px"):
        baselines.sgbm(tiny, tiny)
