"""StereoNet-style network: its cost volume, 3-D aggregation and soft argmin against independent references.

References: ``nn.Conv3d`` for the 3x3x3 aggregation computed by 2-D convolutions, float64 NumPy loops
of cosines for the group-wise cost volume and the fine one (with its linear interpolation written out),
SciPy's softmax for the soft argmin.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.special
import torch
from models_testing import STEREONET_SIZE, STEREONET_TINY, randomise, stereo_pair, tiny_stereonet

from mipstereo.models import (
    STEREONET_MULTISCALE_WEIGHTS,
    DisparityConv,
    StereoNet,
    build,
    fine_cost_volume,
    group_cosine_cost_volume,
    load_checkpoint,
    save_checkpoint,
    soft_argmin,
)
from mipstereo.training.growth import grown_state, loads_into, shallows


def numpy_cost_volume(left: np.ndarray, right: np.ndarray, levels: int, groups: int) -> np.ndarray:
    """out[b, d, g, y, x] = cos(left group g at x, right group g at x - d), 0 where x - d < 0."""
    b, c, h, w = left.shape
    out = np.zeros((b, levels, groups, h, w))
    size = c // groups
    for d in range(levels):
        for g in range(groups):
            lg = left[:, g * size:(g + 1) * size]
            for x in range(d, w):
                u, v = lg[..., x], right[:, g * size:(g + 1) * size, :, x - d]
                norms = np.maximum(np.linalg.norm(u, axis=1), 1e-12) * np.maximum(np.linalg.norm(v, axis=1), 1e-12)
                out[:, d, g, :, x] = (u * v).sum(1) / norms
    return out


@pytest.mark.parametrize("levels", [1, 5, 9])  # 9 > the width 7: levels beyond it are all zero
def test_cost_volume_is_the_groupwise_cosine(levels, device):
    generator = torch.Generator().manual_seed(levels)
    left, right = (torch.randn(2, 8, 3, 7, generator=generator, dtype=torch.float64) for _ in range(2))
    got = group_cosine_cost_volume(left.to(device), right.to(device), levels, groups=4)
    expected = numpy_cost_volume(left.numpy(), right.numpy(), levels, 4)
    np.testing.assert_allclose(got.cpu().numpy(), expected, atol=1e-12)


def numpy_fine_cost_volume(left: np.ndarray, right: np.ndarray, disparity: np.ndarray, radius: int,
                           groups: int) -> np.ndarray:
    """out[b, g (2r + 1) + r + k, y, x]: the cosine of the groups at x and at p = x - disparity - k,
    interpolated linearly between the columns floor(p) and floor(p) + 1 (a column outside counts 0)."""
    b, c, h, w = left.shape
    size = c // groups
    out = np.zeros((b, groups * (2 * radius + 1), h, w))

    def cosine(u: np.ndarray, v: np.ndarray) -> float:
        return float(u @ v) / (max(np.linalg.norm(u), 1e-12) * max(np.linalg.norm(v), 1e-12))

    for i, y, x in np.ndindex(b, h, w):
        for j, k in enumerate(range(-radius, radius + 1)):
            p = x - disparity[i, 0, y, x] - k
            column = int(np.floor(p))
            t = p - column
            for g in range(groups):
                u = left[i, g * size:(g + 1) * size, y, x]
                out[i, g * (2 * radius + 1) + j, y, x] = sum(
                    weight * cosine(u, right[i, g * size:(g + 1) * size, y, col])
                    for col, weight in ((column, 1 - t), (column + 1, t)) if 0 <= col < w)
    return out


@pytest.mark.parametrize("radius", [0, 2])
def test_fine_cost_volume_is_the_interpolated_groupwise_cosine(radius, device):
    generator = torch.Generator().manual_seed(radius)
    left, right = (torch.randn(2, 8, 3, 9, generator=generator, dtype=torch.float64) for _ in range(2))
    disparity = 6 * torch.rand(2, 1, 3, 9, generator=generator, dtype=torch.float64) - 1  # some samples leave the map
    got = fine_cost_volume(left.to(device), right.to(device), disparity.to(device), radius, groups=2)
    expected = numpy_fine_cost_volume(left.numpy(), right.numpy(), disparity.numpy(), radius, 2)
    np.testing.assert_allclose(got.cpu().numpy(), expected, atol=1e-12)


def test_fine_cost_volume_peaks_at_the_true_shift():
    """Right features = left moved 3 cells left and an estimate of 2 px: the candidate k = +1 is the match."""
    left = torch.randn(1, 8, 4, 16, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    right = torch.zeros_like(left)
    right[..., :-3] = left[..., 3:]
    cost = fine_cost_volume(left, right, torch.full((1, 1, 4, 16), 2.0, dtype=torch.float64), radius=2, groups=2)
    valid = cost.view(1, 2, 5, 4, 16)[..., 5:]  # where x - 2 - k stays inside the map for every k
    torch.testing.assert_close(valid[:, :, 3], torch.ones_like(valid[:, :, 3]))  # k = +1 is index r + 1 = 3
    assert (valid.argmax(dim=2) == 3).all()


def test_a_grown_fine_network_starts_as_the_function_it_grew_from():
    """fine_radius added: the refinement's new input weights start at zero (mipstereo.training.growth), so the
    grown network computes the start network's disparities (up to the rounding of a convolution over more
    channels); the other way round does not load."""
    start = randomise(tiny_stereonet()).eval()
    grown = StereoNet(**STEREONET_TINY, fine_radius=1).eval()
    assert loads_into(start, grown) and not loads_into(grown, start)
    grown.load_state_dict(grown_state(start, grown))
    left, right = stereo_pair(STEREONET_SIZE)
    with torch.no_grad():
        torch.testing.assert_close(grown(left, right), start(left, right), atol=1e-5, rtol=0)
        _, skips = grown.encode(left, right)
    assert skips["left4"].shape == skips["right4"].shape == (2, 16, STEREONET_SIZE[0] // 4, STEREONET_SIZE[1] // 4)


def sliced(network: StereoNet, tower: int, aggregation: int, refine4: int, refine2: int) -> StereoNet:
    """``network`` with layers dropped by slicing its own module lists (the reference for layer dropping):
    the first blocks of each stage and each stage's last layer."""
    features = list(network.features)
    network.features = torch.nn.Sequential(*features[:3 + tower], features[-1])
    network.aggregation = torch.nn.ModuleList([*network.aggregation[:aggregation - 1], network.aggregation[-1]])
    network.refine4.blocks = network.refine4.blocks[:refine4]
    network.refine2.blocks = network.refine2.blocks[:refine2]
    return network


@pytest.mark.parametrize(("depth", "fine_radius"), [
    ({"tower": 2, "aggregation": 2, "refine4": 2, "refine2": 0}, 0),
    ({"tower": 0, "aggregation": 3, "refine4": 4, "refine2": 1}, 0),
    ({"tower": 1}, 1),  # shallower and grown in one go
    ({"tower": 0, "aggregation": 2, "refine4": 0, "refine2": 0}, 2),
])
def test_a_shallower_network_from_a_deeper_ones_weights_is_the_deeper_network_with_those_layers_sliced_off(
        depth, fine_radius):
    start = randomise(tiny_stereonet()).eval()
    shallow = StereoNet(**STEREONET_TINY, fine_radius=fine_radius, depth=depth).eval()
    assert loads_into(start, shallow) and not loads_into(shallow, start)
    assert shallows(start, shallow) == (not fine_radius)
    shallow.load_state_dict(grown_state(start, shallow))
    left, right = stereo_pair(STEREONET_SIZE)
    reference = sliced(start, **shallow.depth)
    with torch.no_grad():
        torch.testing.assert_close(shallow(left, right), reference(left, right), atol=1e-5, rtol=0)


def test_depth_is_written_only_when_not_the_default_and_rebuilds_the_architecture(tmp_path):
    model = build("stereonet", **STEREONET_TINY, depth={"tower": 4, "aggregation": 4})  # the default depth
    assert "depth" not in model.config
    shallow = build("stereonet", **STEREONET_TINY, depth={"aggregation": 3, "refine2": 0})
    assert shallow.config["depth"] == {"tower": 4, "aggregation": 3, "refine4": 4, "refine2": 0}
    assert len(shallow.aggregation) == 3 and len(shallow.refine2.blocks) == 0 and len(shallow.features) == 8
    assert [p.shape for p in StereoNet(**shallow.config).parameters()] == [p.shape for p in shallow.parameters()]
    loaded, _, _ = load_checkpoint(save_checkpoint(tmp_path / "shallow.pt", shallow))  # torch.load(weights_only=True)
    assert loaded.config == shallow.config and loaded.depth == shallow.depth
    assert all(torch.equal(value, shallow.state_dict()[key]) for key, value in loaded.state_dict().items())


@pytest.mark.parametrize(("depth", "message"), [
    ({"towr": 2}, r"unknown depth stage\(s\) \['towr'\]; stages: tower, aggregation, refine4, refine2"),
    ({"aggregation": 1}, r"depth\['aggregation'\] must be an integer >= 2, got 1"),
    ({"refine4": 5}, r"depth\['refine4'\] must be an integer 0 \.\. 4, got 5"),
    ({"tower": True}, r"depth\['tower'\] must be an integer >= 0, got True"),
])
def test_a_bad_depth_names_the_stage_and_its_range(depth, message):
    with pytest.raises(ValueError, match=message):
        StereoNet(depth=depth)


def test_cost_volume_peaks_at_the_true_shift():
    """Right features = left features moved 3 cells left: every cosine at d = 3 is 1, the maximum."""
    left = torch.randn(1, 8, 4, 16, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    right = torch.zeros_like(left)
    right[..., :-3] = left[..., 3:]  # x_right = x_left - 3
    volume = group_cosine_cost_volume(left, right, levels=6, groups=2)
    valid = volume[..., 3:-3]  # where x - d stays inside both maps for every level
    torch.testing.assert_close(valid[:, 3], torch.ones_like(valid[:, 3]))
    assert (valid.argmax(dim=1) == 3).all()


@pytest.mark.parametrize("shape", [(1, 4, 3, 5, 6), (2, 1, 2, 3, 4)])  # [B, D, C, h, w]; D = 1: no neighbour
def test_disparity_conv_equals_conv3d(shape, device):
    torch.manual_seed(0)
    volume = torch.randn(*shape, dtype=torch.float64)
    layer = DisparityConv(shape[2], 5).double()
    torch.nn.init.normal_(layer.weight)
    torch.nn.init.normal_(layer.bias)
    reference = torch.nn.Conv3d(shape[2], 5, 3, padding=1).double()
    with torch.no_grad():
        reference.weight.copy_(layer.weight)
        reference.bias.copy_(layer.bias)
        expected = reference(volume.transpose(1, 2)).transpose(1, 2)  # Conv3d reads [B, C, D, h, w]
        got = layer.to(device)(volume.to(device))
    torch.testing.assert_close(got.cpu(), expected, atol=1e-10, rtol=1e-10)


def test_soft_argmin_is_the_expectation_under_the_softmax():
    scores = np.random.default_rng(0).normal(size=(2, 6, 3, 4)) * 3
    expected = (scipy.special.softmax(scores, axis=1) * np.arange(6).reshape(1, 6, 1, 1)).sum(1, keepdims=True)
    got = soft_argmin(torch.from_numpy(scores))
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12)


def test_encode_decode_shapes_and_multiscale_outputs(device):
    model = tiny_stereonet().to(device).eval()
    left, right = stereo_pair(STEREONET_SIZE, device=device)
    height, width = STEREONET_SIZE
    with torch.no_grad():
        latent, skips = model.encode(left, right)
        disparity = model.decode(latent, skips)
        outputs = model.decode(latent, skips, multiscale=True)
    assert latent.shape == (2, STEREONET_TINY["maxdisp"] // 8, height // 8, width // 8)
    assert skips["guide4"].shape[-2:] == (height // 4, width // 4)
    assert skips["guide2"].shape[-2:] == (height // 2, width // 2)
    assert disparity.shape == (2, height, width)
    assert len(outputs) == len(STEREONET_MULTISCALE_WEIGHTS) == 3
    assert torch.equal(outputs[0], disparity)
    assert [o.shape[-2:] for o in outputs[1:]] == [(height // 4, width // 4), (height // 8, width // 8)]
    # a fresh network's refinement adds nothing: the output lies within the soft argmin's range
    assert ((disparity >= 0) & (disparity <= STEREONET_TINY["maxdisp"] - 8)).all()


@pytest.mark.parametrize("fine_radius", [0, 1])
def test_every_parameter_learns_from_the_multiscale_loss(fine_radius):
    torch.manual_seed(0)
    model = randomise(StereoNet(**STEREONET_TINY, fine_radius=fine_radius)).train()
    left, right = stereo_pair(STEREONET_SIZE)
    outputs = model.decode(*model.encode(left, right), multiscale=True)
    sum(w * o.mean() for w, o in zip(STEREONET_MULTISCALE_WEIGHTS, outputs, strict=True)).backward()
    missing = [name for name, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing


def test_config_rebuilds_the_architecture():
    model = build("stereonet", **STEREONET_TINY)
    rebuilt = StereoNet(**model.config)
    assert model.config == {"maxdisp": 32, "width": 0.5, "groups": 4}  # no fine_radius: written only when used
    assert [p.shape for p in rebuilt.parameters()] == [p.shape for p in model.parameters()]
    fine = build("stereonet", **STEREONET_TINY, fine_radius=2)
    assert fine.config == {**STEREONET_TINY, "fine_radius": 2}
    assert [p.shape for p in StereoNet(**fine.config).parameters()] == [p.shape for p in fine.parameters()]


def test_bad_configurations_and_inputs_raise_value_errors():
    with pytest.raises(ValueError, match="multiple of 8"):
        StereoNet(maxdisp=100)
    with pytest.raises(ValueError, match="divisor of the 32 feature channels"):
        StereoNet(groups=5)
    model = tiny_stereonet()
    left, right = stereo_pair(STEREONET_SIZE, batch=1)
    with pytest.raises(ValueError, match="multiples of 8"):
        model(left[..., :60], right[..., :60])
    latent, skips = model.encode(left, right)
    with pytest.raises(ValueError, match="skip 'guide2'"):
        model.decode(latent, {"guide4": skips["guide4"]})
    with pytest.raises(ValueError, match="latent cost"):
        model.decode(latent[:, :2], skips)
    with pytest.raises(ValueError, match="fine_radius must be a non-negative integer"):
        StereoNet(fine_radius=-1)
    fine = StereoNet(**STEREONET_TINY, fine_radius=1)
    latent, skips = fine.encode(left, right)
    with pytest.raises(ValueError, match="skip 'right4'"):
        fine.decode(latent, {k: v for k, v in skips.items() if k != "right4"})
    with pytest.raises(ValueError, match="a disparity"):
        fine_cost_volume(skips["left4"], skips["right4"], torch.zeros(1, 1, 2, 2), 1, 4)
    with pytest.raises(ValueError, match="fine cost volume: 16 channels do not split into 3 groups"):
        fine_cost_volume(skips["left4"], skips["right4"], torch.zeros(1, 1, 8, 16), 1, 3)
    with pytest.raises(ValueError, match="cost volume expects two feature maps .* of one shape"):
        group_cosine_cost_volume(torch.zeros(1, 8, 4, 8), torch.zeros(1, 8, 4, 6), 2, 4)
