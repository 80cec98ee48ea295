"""PSMNet: official state_dict layout, cost volume and hourglass split against straightforward references.

The references here are transcriptions of the official code (JiaRenChang/PSMNet,
models/stackhourglass.py and submodule.py): the loop-over-disparities cost volume, the unsplit
hourglass forward and the whole model forward, run on the same layers as our model.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from models_testing import PSMNET_SIZE, PSMNET_TINY, randomise, stereo_pair, tiny_psmnet

from mipstereo.models import PSMNET_MULTISCALE_WEIGHTS, PSMNet, concat_cost_volume, disparity_regression

REFERENCE_TSV = Path(__file__).resolve().parent.parent / "data" / "psmnet_stackhourglass_state_dict.tsv"


def official_cost_volume(ref: torch.Tensor, tgt: torch.Tensor, levels: int) -> torch.Tensor:
    b, c, h, w = ref.shape
    cost = torch.zeros(b, 2 * c, levels, h, w, dtype=ref.dtype)
    for i in range(levels):
        if i > 0:
            cost[:, :c, i, :, i:] = ref[:, :, :, i:]
            cost[:, c:, i, :, i:] = tgt[:, :, :, :-i]
        else:
            cost[:, :c, i] = ref
            cost[:, c:, i] = tgt
    return cost


def official_hourglass(hg, x, presqu, postsqu):
    out = hg.conv1(x)
    pre = hg.conv2(out)
    pre = F.relu(pre + postsqu) if postsqu is not None else F.relu(pre)
    out = hg.conv3(pre)
    out = hg.conv4(out)
    post = F.relu(hg.conv5(out) + presqu) if presqu is not None else F.relu(hg.conv5(out) + pre)
    return hg.conv6(post), pre, post


def official_features(fe, x):
    output = fe.layer1(fe.firstconv(x))
    output_raw = fe.layer2(output)
    output_skip = fe.layer4(fe.layer3(output_raw))
    size = (output_skip.size()[2], output_skip.size()[3])
    branches = [
        F.interpolate(getattr(fe, f"branch{i}")(output_skip), size, mode="bilinear", align_corners=True)
        for i in (1, 2, 3, 4)
    ]
    return fe.lastconv(
        torch.cat((output_raw, output_skip, branches[3], branches[2], branches[1], branches[0]), 1)
    )


def official_forward(model: PSMNet, left: torch.Tensor, right: torch.Tensor, training: bool):
    """The official PSMNet.forward on ImageNet-normalised images; (pred1, pred2, pred3) if training."""
    maxdisp = model.maxdisp
    ref, tgt = (
        official_features(model.feature_extraction, left),
        official_features(model.feature_extraction, right),
    )
    cost = official_cost_volume(ref, tgt, maxdisp // 4)
    cost0 = model.dres0(cost)
    cost0 = model.dres1(cost0) + cost0
    out1, pre1, post1 = official_hourglass(model.dres2, cost0, None, None)
    out1 = out1 + cost0
    out2, pre2, post2 = official_hourglass(model.dres3, out1, pre1, post1)
    out2 = out2 + cost0
    out3, pre3, post3 = official_hourglass(model.dres4, out2, pre1, post2)
    out3 = out3 + cost0
    cost1 = model.classif1(out1)
    cost2 = model.classif2(out2) + cost1
    cost3 = model.classif3(out3) + cost2
    size = [maxdisp, left.size()[2], left.size()[3]]
    disp = torch.arange(maxdisp, dtype=left.dtype).reshape(1, maxdisp, 1, 1)
    preds = []
    for c in (cost1, cost2, cost3) if training else (cost3,):
        c = torch.squeeze(F.interpolate(c, size, mode="trilinear", align_corners=True), 1)
        preds.append(torch.sum(F.softmax(c, dim=1) * disp, 1))
    return tuple(preds) if training else preds[0]


def imagenet(x: torch.Tensor) -> torch.Tensor:
    # torchvision.transforms.Normalize constants used by the official data loaders (preprocess.py)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    return (x - mean) / std


def test_state_dict_matches_the_official_key_list_and_shapes():
    rows = [
        line.rstrip("\n").split("\t")
        for line in REFERENCE_TSV.read_text().splitlines()
        if line and not line.startswith("#")
    ]
    assert rows[0] == ["key", "shape"]
    official = [(key, shape) for key, shape in rows[1:]]
    ours = [
        (key, "x".join(str(s) for s in value.shape) or "scalar")
        for key, value in PSMNet().state_dict().items()
    ]
    assert ours == official
    assert len(official) == 514
    assert sum(p.numel() for p in PSMNet().parameters()) == 5_224_768  # the TSV header's count


@pytest.mark.parametrize("levels", [1, 4, 9])  # 9 > W: levels beyond the image are all zero
def test_cost_volume_equals_the_official_loop(levels, device):
    generator = torch.Generator().manual_seed(levels)
    ref, tgt = (torch.randn(2, 3, 4, 7, generator=generator) for _ in range(2))
    expected = official_cost_volume(ref, tgt, levels)
    got = concat_cost_volume(ref.to(device), tgt.to(device), levels)
    assert torch.equal(got.cpu(), expected)


def test_disparity_regression_is_the_expectation_over_disparities():
    probability = torch.softmax(torch.randn(1, 5, 2, 3, generator=torch.Generator().manual_seed(0)), dim=1)
    expected = sum(d * probability[:, d] for d in range(5))
    torch.testing.assert_close(disparity_regression(probability), expected)


@pytest.mark.parametrize("with_squ", [False, True])
def test_split_hourglass_reproduces_the_unsplit_forward(with_squ):
    model = randomise(tiny_psmnet()).eval()
    generator = torch.Generator().manual_seed(0)
    x = torch.randn(1, 8, 8, 8, 16, generator=generator)
    presqu = torch.randn(1, 16, 4, 4, 8, generator=generator) if with_squ else None
    postsqu = torch.randn(1, 16, 4, 4, 8, generator=generator) if with_squ else None
    with torch.no_grad():
        expected = official_hourglass(model.dres3, x, presqu, postsqu)
        got = model.dres3(x, presqu, postsqu)
        bottleneck, pre = model.dres3.encode(x, postsqu)
        out, post = model.dres3.decode(bottleneck, pre, presqu)
    for a, b in zip(got, expected, strict=True):
        assert torch.equal(a, b)
    assert torch.equal(out, expected[0]) and torch.equal(post, expected[2])
    assert bottleneck.shape == (1, 16, 2, 2, 4)


def test_forward_equals_the_official_forward_in_eval_mode():
    model = randomise(tiny_psmnet()).eval()
    left, right = stereo_pair(PSMNET_SIZE)
    with torch.no_grad():
        expected = official_forward(model, imagenet(left), imagenet(right), training=False)
        latent, skips = model.encode(left, right)
        got = model.decode(latent, skips)
        assert torch.equal(model(left, right), got)
    assert torch.equal(got, expected)


def test_multiscale_outputs_equal_the_official_training_outputs():
    model = randomise(tiny_psmnet()).train()
    left, right = stereo_pair(PSMNET_SIZE)
    pred1, pred2, pred3 = official_forward(model, imagenet(left), imagenet(right), training=True)
    outputs = model.decode(*model.encode(left, right), multiscale=True)
    assert len(outputs) == len(PSMNET_MULTISCALE_WEIGHTS) == 3
    for got, expected in zip(outputs, (pred3, pred2, pred1), strict=True):
        assert torch.equal(got, expected)
    sum(w * o.mean() for w, o in zip(PSMNET_MULTISCALE_WEIGHTS, outputs, strict=True)).backward()
    assert model.dres2.conv1[0][0].weight.grad is not None


def test_encode_decode_shapes(device):
    model = tiny_psmnet().to(device).eval()
    left, right = stereo_pair(PSMNET_SIZE, device=device)
    height, width = PSMNET_SIZE
    d = PSMNET_TINY["maxdisp"]
    with torch.no_grad():
        latent, skips = model.encode(left, right)
        disparity = model.decode(latent, skips)
    assert latent.shape == (2, 16, d // 16, height // 16, width // 16)  # 64 x width channels
    assert skips["cost0"].shape == (2, 8, d // 4, height // 4, width // 4)
    assert skips["pre1"].shape == (2, 16, d // 8, height // 8, width // 8)
    assert disparity.shape == (2, height, width)
    assert ((disparity >= 0) & (disparity <= d - 1)).all()


def test_bad_configurations_and_inputs_raise_value_errors():
    with pytest.raises(ValueError, match="multiple of 16"):
        PSMNet(maxdisp=100)
    with pytest.raises(ValueError, match="spp_pool_sizes"):
        PSMNet(spp_pool_sizes=(8, 4))
    model = tiny_psmnet()
    left, right = stereo_pair(PSMNET_SIZE, batch=1)
    with pytest.raises(ValueError, match="multiples of 16"):
        model(left[..., :40], right[..., :40])
    with pytest.raises(ValueError, match="at least 256"):
        PSMNet(maxdisp=16, width=0.25)(left, right)  # official SPP pools on a 32x64 image
    latent, skips = model.encode(left, right)
    with pytest.raises(ValueError, match="skip 'pre1'"):
        model.decode(latent, {"cost0": skips["cost0"]})
    with pytest.raises(ValueError, match="disparity levels"):
        PSMNet(**{**PSMNET_TINY, "maxdisp": 64}).decode(latent, skips)
