"""The fusable-network protocol: padding helpers, check_fusable, and a toy network wrapped in it."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from models_testing import (
    DISPNETC_SIZE,
    PSMNET_SIZE,
    STEREONET_SIZE,
    tiny_dispnetc,
    tiny_psmnet,
    tiny_stereonet,
)
from torch import nn

from mipstereo.models import (
    FusableStereoNetwork,
    check_fusable,
    check_stereo_pair,
    crop_padding,
    pad_to_multiple,
)


class ToyNet(nn.Module):
    """The example of the protocol docstring: encoder = one strided conv, decoder = one conv."""

    name, size_multiple = "toy", 8

    def __init__(self, channels: int = 4):
        super().__init__()
        self.config = {"channels": channels}
        self.features = nn.Conv2d(6, channels, 3, stride=8, padding=1)
        self.head = nn.Conv2d(channels, 1, 3, padding=1)

    def encode(self, left, right):
        check_stereo_pair(left, right, self.size_multiple, self.name)
        return self.features(torch.cat([left, right], 1)), {}

    def decode(self, latent, skips, multiscale=False):
        full = 8 * F.interpolate(self.head(latent), scale_factor=8, mode="bilinear")[:, 0]
        return [full] if multiscale else full

    def forward(self, left, right):
        return self.decode(*self.encode(left, right))


def test_pad_to_multiple_replicates_right_and_bottom_like_numpy_edge_padding(rng):
    x = rng.random((2, 3, 13, 21))
    padded, pad = pad_to_multiple(torch.from_numpy(x), 8)
    assert pad == (3, 3)
    expected = np.pad(x, ((0, 0), (0, 0), (0, 3), (0, 3)), mode="edge")
    np.testing.assert_array_equal(padded.numpy(), expected)
    np.testing.assert_array_equal(crop_padding(padded[:, 0], pad).numpy(), x[:, 0])


def test_pad_to_multiple_leaves_multiples_alone_and_rejects_bad_input():
    x = torch.rand(1, 3, 16, 32)
    padded, pad = pad_to_multiple(x, 16)
    assert pad == (0, 0) and padded is x
    with pytest.raises(ValueError, match=r"\[B, C, H, W\]"):
        pad_to_multiple(torch.rand(3, 16, 32), 16)
    with pytest.raises(ValueError, match="does not fit"):
        crop_padding(torch.rand(1, 4, 4), (4, 0))


def test_toy_network_wrapped_in_a_few_lines_passes_the_protocol_check():
    model = ToyNet()
    assert isinstance(model, FusableStereoNetwork)
    check_fusable(model, image_size=(16, 32))
    # build-style use: rebuild from the config, pad an odd-sized pair, crop the output
    rebuilt = type(model)(**model.config)
    left, pad = pad_to_multiple(torch.rand(1, 3, 13, 30), rebuilt.size_multiple)
    right, _ = pad_to_multiple(torch.rand(1, 3, 13, 30), rebuilt.size_multiple)
    assert crop_padding(rebuilt(left, right), pad).shape == (1, 13, 30)


def test_check_fusable_rejects_a_forward_that_is_not_decode_of_encode():
    class Broken(ToyNet):
        def forward(self, left, right):
            return super().forward(left, right) + 1.0

    with pytest.raises(ValueError, match="differs from decode"):
        check_fusable(Broken(), image_size=(16, 32))


def test_check_fusable_rejects_wrong_output_shape_and_batch_interaction():
    class WrongShape(ToyNet):
        def decode(self, latent, skips, multiscale=False):
            out = super().decode(latent, skips, multiscale)
            return [o[:, :-1] for o in out] if multiscale else out[:, :-1]

    class Interacting(ToyNet):
        def encode(self, left, right):
            latent, skips = super().encode(left, right)
            return latent - latent.mean(0, keepdim=True), skips

    with pytest.raises(ValueError, match="must return disparity"):
        check_fusable(WrongShape(), image_size=(16, 32))
    with pytest.raises(ValueError, match="must not interact"):
        check_fusable(Interacting(), image_size=(16, 32))


def test_check_fusable_rejects_missing_attributes():
    model = ToyNet()
    model.config = {"bad": object()}
    with pytest.raises(TypeError, match="JSON"):
        check_fusable(model)
    del model.config
    with pytest.raises(TypeError, match="config"):
        check_fusable(model)


@pytest.mark.parametrize("factory, size", [(tiny_dispnetc, DISPNETC_SIZE), (tiny_psmnet, PSMNET_SIZE),
                                           (tiny_stereonet, STEREONET_SIZE)])
def test_bundled_architectures_pass_the_protocol_check(factory, size, device):
    model = factory().to(device)
    check_fusable(model, image_size=size)
    assert model.training  # the check restores the mode it found
