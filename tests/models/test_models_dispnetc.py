"""DispNetC: the correlation layer against a loop, the table's channel arithmetic, shapes and errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from models_testing import DISPNETC_SIZE, DISPNETC_TINY, stereo_pair, tiny_dispnetc
from sklearn.metrics.pairwise import cosine_similarity

from mipstereo.models import DISPNETC_MULTISCALE_WEIGHTS, DispNetC, correlation1d
from mipstereo.models.blocks import imagenet_normalize
from mipstereo.models.dispnetc import _cosine_correlation


def naive_correlation(left: torch.Tensor, right: torch.Tensor, d: int) -> torch.Tensor:
    """Caffe Correlation1D, written out: channel k compares left x with right x + k - d, 0 outside."""
    batch, channels, height, width = left.shape
    out = torch.zeros(batch, 2 * d + 1, height, width, dtype=left.dtype)
    for k in range(2 * d + 1):
        for x in range(width):
            xr = x + k - d
            if 0 <= xr < width:
                out[:, k, :, x] = (left[:, :, :, x] * right[:, :, :, xr]).sum(1) / channels
    return out


@pytest.mark.parametrize("d", [0, 3, 9])  # 9 > W: displacements beyond the image give zeros
def test_correlation1d_equals_naive_loop(d, device, dtype):
    generator = torch.Generator().manual_seed(d)
    left, right = (torch.randn(2, 5, 3, 7, generator=generator, dtype=torch.float64) for _ in range(2))
    expected = naive_correlation(left, right, d)
    got = correlation1d(left.to(device, dtype), right.to(device, dtype), d)
    assert got.shape == (2, 2 * d + 1, 3, 7)
    tolerance = 1e-12 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(got.cpu().double(), expected, atol=tolerance, rtol=tolerance)


@pytest.mark.parametrize("d", [2, 6])  # 6 > W: bands that leave the image carry no gradient
def test_correlation1d_gradcheck(d):
    generator = torch.Generator().manual_seed(0)
    left, right = (
        torch.randn(2, 2, 2, 5, generator=generator, dtype=torch.float64, requires_grad=True)
        for _ in range(2)
    )
    assert torch.autograd.gradcheck(lambda a, b: correlation1d(a, b, d), (left, right))


def test_correlation_peaks_at_channel_d_minus_disparity():
    # right(x) = left(x + s): a left point at x appears at x - s in the right image, disparity s > 0
    generator = torch.Generator().manual_seed(0)
    left = torch.randn(1, 16, 4, 32, generator=generator)
    s, d = 3, 5
    right = torch.roll(left, -s, dims=-1)
    corr = correlation1d(left, right, d)
    assert (corr[0, :, :, s:-s].argmax(0) == d - s).all()


def test_channel_arithmetic_matches_the_table_with_its_typos_fixed():
    model = DispNetC()  # paper size
    # (layer, input channels, output channels) from the supplementary table, typos fixed:
    # conv6b 1024/1024 (table: 512/1024), iconv5 1025/512 (table: 1024/512)
    # fmt: off
    table = [("conv1", 3, 64), ("conv2", 64, 128), ("redir", 128, 64), ("conv3a", 64 + 81, 256),
             ("conv3b", 256, 256), ("conv4a", 256, 512), ("conv4b", 512, 512), ("conv5a", 512, 512),
             ("conv5b", 512, 512), ("conv6a", 512, 1024), ("conv6b", 1024, 1024), ("pr6", 1024, 1),
             ("upconv5", 1024, 512), ("iconv5", 1025, 512), ("pr5", 512, 1), ("upconv4", 512, 256),
             ("iconv4", 769, 256), ("pr4", 256, 1), ("upconv3", 256, 128), ("iconv3", 385, 128),
             ("pr3", 128, 1), ("upconv2", 128, 64), ("iconv2", 193, 64), ("pr2", 64, 1),
             ("upconv1", 64, 32), ("iconv1", 97, 32), ("pr1", 32, 1)]
    # fmt: on
    kernels = {"conv1": 7, "conv2": 5, "redir": 1, "conv3a": 5}
    for name, c_in, c_out in table:
        layer = getattr(model, name)
        conv = layer[0] if isinstance(layer, torch.nn.Sequential) else layer
        assert (conv.in_channels, conv.out_channels) == (c_in, c_out), name
        expected_kernel = 4 if name.startswith("upconv") else kernels.get(name, 3)
        assert conv.kernel_size == (expected_kernel, expected_kernel), name


def test_shapes_and_forward_is_decode_of_encode(device):
    model = tiny_dispnetc().to(device).eval()
    left, right = stereo_pair(DISPNETC_SIZE, device=device)
    height, width = DISPNETC_SIZE
    with torch.no_grad():
        latent, skips = model.encode(left, right)
        c = model.channels
        assert latent.shape == (2, c["conv6b"], height // 64, width // 64)
        expected = {"conv1": 2, "conv2": 4, "conv3b": 8, "conv4b": 16, "conv5b": 32}
        assert {k: tuple(v.shape) for k, v in skips.items()} == {
            k: (2, c[k], height // f, width // f) for k, f in expected.items()
        }
        disparity = model.decode(latent, skips)
        assert disparity.shape == (2, height, width) and disparity.device.type == device.type
        assert torch.equal(model(left, right), disparity)


def test_multiscale_outputs_for_training():
    model = tiny_dispnetc()
    left, right = stereo_pair(DISPNETC_SIZE)
    outputs = model.decode(*model.encode(left, right), multiscale=True)
    height, width = DISPNETC_SIZE
    assert [tuple(o.shape) for o in outputs] == [(2, height // f, width // f) for f in (1, 4, 8, 16, 32, 64)]
    assert len(DISPNETC_MULTISCALE_WEIGHTS) == len(outputs)
    sum(w * o.abs().mean() for w, o in zip(DISPNETC_MULTISCALE_WEIGHTS, outputs, strict=True)).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
    # the coarse maps are pr2..pr6 in full-resolution px: pr6 rescaled by 64 equals outputs[-1]
    with torch.no_grad():
        latent, _ = model.encode(left, right)
        torch.testing.assert_close(outputs[-1].detach(), 64 * model.pr6(latent)[:, 0])


def test_width_multiplier_scales_channels_and_config_rebuilds():
    small = DispNetC(width=0.25, max_displacement=10)
    assert small.channels["conv6b"] == 256 and small.conv3a[0].in_channels == 16 + 21
    assert DispNetC(width=0.01).channels["conv1"] == 8  # rounded up to the minimum of 8
    rebuilt = DispNetC(**small.config)
    assert {k: v.shape for k, v in rebuilt.state_dict().items()} == {
        k: v.shape for k, v in small.state_dict().items()
    }


def test_the_correlation_skip_is_the_cosine_correlation_of_the_conv2_features_read_at_iconv2():
    """With ``correlation_skip`` the decoder's 1/4-resolution input holds the cosine of the conv2 features of
    left x and right x + k - d (scikit-learn's cosine_similarity per row, 0 outside the image); iconv2 reads
    2d + 1 more channels, nothing else changes."""
    torch.manual_seed(0)
    plain, grown = DispNetC(**DISPNETC_TINY), DispNetC(**DISPNETC_TINY, correlation_skip=True)
    d = DISPNETC_TINY["max_displacement"]
    assert grown.config == {**plain.config, "correlation_skip": True} and "correlation_skip" not in plain.config
    assert grown.iconv2[0].in_channels == plain.iconv2[0].in_channels + 2 * d + 1
    assert {k for k, v in grown.state_dict().items() if v.shape != plain.state_dict()[k].shape} == {"iconv2.0.weight"}
    left, right = stereo_pair(DISPNETC_SIZE, batch=1)
    with torch.no_grad():
        _, skips = grown.encode(left, right)
        features = grown.conv2(grown.conv1(imagenet_normalize(torch.cat([left, right])))).double().numpy()
    expected = np.zeros(skips["corr"].shape)
    for y in range(features.shape[2]):
        cosine = cosine_similarity(features[0, :, y].T, features[1, :, y].T)  # [x_left, x_right]
        for k in range(2 * d + 1):
            for x in range(features.shape[3]):
                if 0 <= x + k - d < features.shape[3]:
                    expected[0, k, y, x] = cosine[x, x + k - d]
    np.testing.assert_allclose(skips["corr"].numpy(), expected, atol=1e-5)
    with torch.no_grad():
        assert "corr" not in grown.fusion_levels  # decoded per frame, not fused
        latent, _ = grown.encode(left, right)
        changed = grown.decode(latent, {**skips, "corr": torch.zeros_like(skips["corr"])})
        assert not torch.equal(changed, grown.decode(latent, skips))  # the decoder reads it
    with pytest.raises(ValueError, match="skip 'corr'"):
        grown.decode(latent, {k: v for k, v in skips.items() if k != "corr"})
    with pytest.raises(ValueError, match="correlation_skip must be true or false"):
        DispNetC(correlation_skip=1)


def test_the_cosine_volume_and_its_gradient_match_normalised_features_also_for_a_zero_feature_vector():
    """The skip's volume (from the raw correlation and the two norms) against correlating F.normalize'd
    features in float64, values and gradients, with one all-zero feature vector on each side."""
    generator = torch.Generator().manual_seed(3)
    left, right = (torch.randn(1, 4, 2, 6, generator=generator, dtype=torch.float64) for _ in range(2))
    left[0, :, 0, 1] = 0.0
    right[0, :, 1, 4] = 0.0
    weights = torch.randn(1, 7, 2, 6, generator=generator, dtype=torch.float64)
    results = []
    for form in ("norms", "normalize"):
        a, b = left.clone().requires_grad_(), right.clone().requires_grad_()
        if form == "norms":
            volume = _cosine_correlation(correlation1d(a, b, 3), a, b, 3)
        else:
            volume = correlation1d(F.normalize(a, dim=1), F.normalize(b, dim=1), 3) * a.shape[1]
        (volume * weights).sum().backward()
        results.append((volume.detach(), a.grad, b.grad))
    for got, expected in zip(*results, strict=True):
        assert torch.isfinite(got).all()
        torch.testing.assert_close(got, expected, atol=1e-12, rtol=1e-12)


def test_bad_inputs_raise_value_errors_saying_what_was_expected():
    model = DispNetC(**DISPNETC_TINY)
    left, right = stereo_pair(DISPNETC_SIZE, batch=1)
    with pytest.raises(ValueError, match="multiples of 64"):
        model(left[..., :60], right[..., :60])
    with pytest.raises(ValueError, match="same shape"):
        model(left, right[..., :64])
    with pytest.raises(ValueError, match=r"RGB \[B, 3, H, W\]"):
        model(left[:, :1], right[:, :1])
    with pytest.raises(ValueError, match="float"):
        model((left * 255).to(torch.uint8), (right * 255).to(torch.uint8))
    latent, skips = model.encode(left, right)
    with pytest.raises(ValueError, match="skip 'conv3b'"):
        model.decode(latent, {**skips, "conv3b": skips["conv3b"][..., :-1]})
    with pytest.raises(ValueError, match="expected latent"):
        model.decode(latent[:, :-1], skips)
    with pytest.raises(ValueError, match="max_displacement"):
        DispNetC(max_displacement=-1)
