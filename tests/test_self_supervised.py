"""Self-supervised losses against independent references: SSIM against scikit-image on the same window
definition, the warp on images shifted by a known disparity, the left-right check and the flipped-pair
trick with a brute-force block matcher, and the smoothness term against a loop written from its formula."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from skimage.metrics import structural_similarity

from mipstereo.training.self_supervised import (
    flipped_right_disparity,
    left_right_consistent,
    photometric_error,
    smoothness_loss,
    ssim_map,
)

H, W, SHIFT = 12, 40, 3


def textured_pair(rng: np.random.Generator, shift: int = SHIFT) -> tuple[torch.Tensor, torch.Tensor]:
    """Random RGB images [1, 3, H, W] with left(x) = right(x - shift): true left-view disparity = shift."""
    scene = rng.uniform(0, 1, (3, H, W + shift))
    right = scene[:, :, :W]
    left = np.empty_like(right)
    left[:, :, shift:] = right[:, :, :W - shift]
    left[:, :, :shift] = scene[:, :, W:]  # the band the right camera does not see: any content
    return torch.from_numpy(left)[None], torch.from_numpy(right)[None]


def test_ssim_matches_scikit_image(rng):
    x = rng.uniform(0, 1, (9, 11))
    y = np.clip(x + rng.normal(0, 0.1, x.shape), 0, 1)
    _, reference = structural_similarity(x, y, win_size=3, gaussian_weights=False, use_sample_covariance=False,
                                         data_range=1.0, full=True)
    ours = ssim_map(torch.from_numpy(x), torch.from_numpy(y)).numpy()
    np.testing.assert_allclose(ours, reference[1:-1, 1:-1], rtol=1e-10, atol=1e-12)


def test_ssim_is_differentiable(rng):
    x = torch.from_numpy(rng.uniform(0, 1, (1, 5, 6))).requires_grad_()
    y = torch.from_numpy(rng.uniform(0, 1, (1, 5, 6))).requires_grad_()
    assert torch.autograd.gradcheck(ssim_map, (x, y))


def test_photometric_error_is_zero_at_the_true_disparity_only(rng):
    left, right = textured_pair(rng)
    errors = {}
    for d in (SHIFT - 1.0, SHIFT - 0.5, float(SHIFT), SHIFT + 1.0):
        error, inside = photometric_error(left, right, torch.full((1, H, W), d, dtype=torch.float64))
        errors[d] = float(error[inside].mean())
        # pixels whose 3x3 window samples x - d < 0 are not inside
        assert not inside[0, :, : int(np.ceil(d))].any() and inside[0, :, int(np.ceil(d)) + 1:].all()
    assert errors[float(SHIFT)] < 1e-12
    assert min(v for d, v in errors.items() if d != SHIFT) > 0.05


def test_photometric_gradient_points_to_the_true_disparity(rng):
    left, right = textured_pair(rng)
    for start, sign in ((SHIFT - 0.3, -1), (SHIFT + 0.3, 1)):
        d = torch.full((1, H, W), start, dtype=torch.float64, requires_grad=True)
        error, inside = photometric_error(left, right, d)
        error[inside].mean().backward()
        assert sign * float(d.grad.sum()) > 0  # descending the gradient moves d towards SHIFT


def block_matcher(left: torch.Tensor, right: torch.Tensor, max_d: int = 6) -> torch.Tensor:
    """Brute force: per pixel the integer d minimising |left(x) - right(x - d)| summed over RGB."""
    costs = []
    for d in range(max_d + 1):
        shifted = torch.full_like(right, 10.0)
        shifted[..., d:] = right[..., : right.shape[-1] - d]
        costs.append((left - shifted).abs().sum(dim=1))
    return torch.stack(costs).argmin(dim=0).to(left.dtype)


def test_flipped_pair_gives_the_right_view_disparity(rng):
    left, right = textured_pair(rng)
    d_left = block_matcher(left, right)
    d_right = flipped_right_disparity(block_matcher, left, right)
    # right(x) = left(x + d): the right view's disparity is SHIFT where x + SHIFT stays in the image
    assert (d_left[0, :, SHIFT:] == SHIFT).all()
    assert (d_right[0, :, : W - SHIFT] == SHIFT).all()


def test_left_right_check_masks_disagreeing_pixels():
    d_left = torch.full((1, H, W), float(SHIFT))
    d_right = d_left.clone()
    d_right[0, 4:8, 10:20] = SHIFT + 2.0  # an "occluder" seen only by the right view
    consistent = left_right_consistent(d_left, d_right)
    # left pixel x reads the right view at x - SHIFT
    expected = torch.ones(H, W, dtype=torch.bool)
    expected[:, :SHIFT] = False
    expected[4:8, 10 + SHIFT:20 + SHIFT] = False
    assert torch.equal(consistent[0], expected)
    # within max(1 px, 5 %) is consistent
    assert left_right_consistent(d_left, d_left + 0.9)[0, :, SHIFT + 1:].all()


def test_smoothness_matches_its_formula(rng):
    d = rng.uniform(1, 5, (2, 4, 5))
    image = rng.uniform(0, 1, (2, 3, 4, 5))
    expected = np.zeros(2)
    for b in range(2):
        n = d[b] / d[b].mean()
        gx = [abs(n[y, x + 1] - n[y, x]) * np.exp(-np.abs(image[b, :, y, x + 1] - image[b, :, y, x]).mean())
              for y in range(4) for x in range(4)]
        gy = [abs(n[y + 1, x] - n[y, x]) * np.exp(-np.abs(image[b, :, y + 1, x] - image[b, :, y, x]).mean())
              for y in range(3) for x in range(5)]
        expected[b] = np.mean(gx) + np.mean(gy)
    ours = smoothness_loss(torch.from_numpy(d), torch.from_numpy(image)).numpy()
    np.testing.assert_allclose(ours, expected, rtol=1e-12)
    # mean-normalised: scaling the disparity does not change it
    np.testing.assert_allclose(smoothness_loss(torch.from_numpy(3 * d), torch.from_numpy(image)).numpy(), ours)


@pytest.mark.parametrize("value", [0.0, 7.5])
def test_smoothness_of_a_constant_map_is_zero(value):
    assert float(smoothness_loss(torch.full((1, 4, 4), value), torch.rand(1, 3, 4, 4)).sum()) == 0.0
