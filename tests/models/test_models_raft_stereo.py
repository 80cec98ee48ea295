"""RAFT-Stereo: the official state_dict layout, official-format files, correlation, upsampling, protocol."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch
from models_testing import randomise, stereo_pair

import mipstereo.models as models
from mipstereo.models import CheckpointError, build, check_fusable, load
from mipstereo.models.raft_corr import CorrelationOnTheFly1D, CorrelationPyramid1D, convex_upsample, correlation_pyramid
from mipstereo.models.raft_stereo import RAFTStereo

REFERENCE_TSV = Path(__file__).resolve().parent.parent / "data" / "raft_stereo_state_dicts.tsv"
VARIANTS = [("standard", "raft-stereo"), ("realtime", "raft-stereo-realtime")]
SIZE = (32, 64)  # the smallest multiple of 32: every level exists (1/16 of it is 2 x 4)
FEW_ITERS = 2


def reference_layout(config: str) -> list[tuple[str, str]]:
    """(key without ``module.``, shape) of the official state_dict, in the file's order."""
    rows = [line.rstrip("\n").split("\t") for line in REFERENCE_TSV.read_text().splitlines()
            if line and not line.startswith("#")][1:]
    return [(key.removeprefix("module."), shape) for name, key, shape in rows if name == config]


def reference_counts() -> dict[str, tuple[int, int]]:
    """Tensors and parameters per official model, from the TSV's comment lines."""
    counts = {}
    for line in REFERENCE_TSV.read_text().splitlines():
        match = re.match(r"# (\S+)(?: \(.*\))?: (\d+) tensors, (\d+) parameters", line)
        if match:
            counts[match.group(1)] = (int(match.group(2)), int(match.group(3)))
    return counts


def layout(model: torch.nn.Module) -> list[tuple[str, str]]:
    return [(key, "x".join(str(s) for s in value.shape) or "scalar") for key, value in model.state_dict().items()]


def stored_parameters(model: torch.nn.Module) -> int:
    """Elements of the state_dict's parameters (a norm registered under two names counts twice, as in the file)."""
    return sum(v.numel() for v in model.state_dict(keep_vars=True).values() if isinstance(v, torch.nn.Parameter))


def tiny(name: str, seed: int = 0, **config) -> RAFTStereo:
    torch.manual_seed(seed)
    return build(name, iters=FEW_ITERS, **config)


def official_file(model: torch.nn.Module, path: Path) -> Path:
    """What the official release holds: torch.save(nn.DataParallel(model).state_dict()), a flat dict."""
    torch.save({f"module.{key}": value for key, value in model.state_dict().items()}, path)
    return path


@pytest.mark.parametrize("config, name", VARIANTS)
def test_state_dict_keys_shapes_and_counts_equal_the_official(config, name):
    model = build(name)
    assert layout(model) == reference_layout(config)
    tensors, parameters = reference_counts()[config]
    assert len(model.state_dict()) == tensors and stored_parameters(model) == parameters


def test_instance_context_norm_has_the_rvc_counts():
    model = build("raft-stereo", context_norm="instance")
    tensors, parameters = reference_counts()["iraftstereo_rvc"]
    assert len(model.state_dict()) == tensors and stored_parameters(model) == parameters
    standard = dict(reference_layout("standard"))
    assert all(standard[key] == shape for key, shape in layout(model))  # a subset of the standard layout


def test_registry_builds_both_variants_with_the_official_options():
    standard, realtime = build("raft-stereo"), build("raft-stereo-realtime")
    assert (standard.name, standard.iters, standard.size_multiple) == ("raft-stereo", 32, 32)
    assert (realtime.name, realtime.iters, realtime.size_multiple) == ("raft-stereo-realtime", 7, 32)
    assert realtime.config == {"hidden_dims": [128, 128, 128], "n_gru_layers": 2, "n_downsample": 3,
                               "corr_levels": 4, "corr_radius": 4, "context_norm": "batch",
                               "shared_backbone": True, "slow_fast_gru": True, "iters": 7}
    assert {"raft-stereo", "raft-stereo-realtime"} <= set(models.available_models()["architectures"])
    with pytest.raises(ValueError, match="context_norm"):
        build("raft-stereo", context_norm="group")


@pytest.mark.parametrize("config, name", VARIANTS)
def test_official_format_file_loads_and_reproduces_outputs(tmp_path, config, name):
    model = randomise(tiny(name)).eval()
    path = official_file(model, tmp_path / f"raftstereo-{config}.pth")
    loaded = load(name, checkpoint=path, iters=FEW_ITERS)
    assert isinstance(loaded, RAFTStereo) and not loaded.training and loaded.name == name
    assert loaded.config["context_norm"] == "batch"
    reloaded = loaded.state_dict()
    assert all(torch.equal(reloaded[key], value) for key, value in model.state_dict().items())
    left, right = stereo_pair(SIZE, batch=1)
    with torch.no_grad():
        assert torch.equal(loaded(left, right), model(left, right))
        # a fresh model differs, so the equality above means the weights were loaded
        assert not torch.equal(tiny(name, seed=5).eval()(left, right), model(left, right))


def test_instance_context_norm_is_detected_from_the_keys(tmp_path):
    path = official_file(randomise(tiny("raft-stereo", context_norm="instance")), tmp_path / "iraftstereo_rvc.pth")
    loaded = load("raft-stereo", checkpoint=path)
    assert loaded.config["context_norm"] == "instance"
    assert isinstance(loaded.cnet.norm1, torch.nn.InstanceNorm2d)
    assert models.weights_of(loaded).config["context_norm"] == "instance"


def test_a_file_with_wrong_keys_is_refused_naming_them(tmp_path):
    state = {f"module.{k}": v for k, v in build("raft-stereo").state_dict().items()}
    state.pop("module.update_block.mask.2.weight")
    state["module.update_block.extra.weight"] = torch.zeros(3)
    torch.save(state, tmp_path / "bad.pth")
    with pytest.raises(CheckpointError, match=r"missing keys: update_block\.mask\.2\.weight.*"
                                              r"unexpected keys: update_block\.extra\.weight"):
        load("raft-stereo", checkpoint=tmp_path / "bad.pth")
    realtime = official_file(build("raft-stereo-realtime"), tmp_path / "raftstereo-realtime.pth")
    with pytest.raises(CheckpointError, match=r"unexpected keys: .*conv2\.1\.weight.*"
                                              r"the layout of 'raft-stereo-realtime': load it with --model"):
        load("raft-stereo", checkpoint=realtime)


# -- correlation pyramid ---------------------------------------------------------------------------


def numpy_correlation_lookup(left: np.ndarray, right: np.ndarray, match_x: np.ndarray, levels: int,
                             radius: int) -> np.ndarray:
    """Loop-by-loop reference: [B, C, H, W] x 2, positions [B, H, W] -> [B, levels (2r+1), H, W]."""
    batch, channels, height, width = left.shape
    volume = np.einsum("bcyx,bcyw->byxw", left, right) / np.sqrt(channels)
    out = np.zeros((batch, levels * (2 * radius + 1), height, width))
    for level in range(levels):
        columns = volume.shape[-1]
        for b, y, x in np.ndindex(batch, height, width):
            row = volume[b, y, x]
            for k, offset in enumerate(range(-radius, radius + 1)):
                position = match_x[b, y, x] / 2**level + offset
                x0 = int(np.floor(position))
                value = 0.0
                for index, weight in ((x0, x0 + 1 - position), (x0 + 1, position - x0)):
                    if 0 <= index < columns:
                        value += weight * row[index]
                out[b, level * (2 * radius + 1) + k, y, x] = value
        pooled = volume[..., : columns // 2 * 2]
        volume = 0.5 * (pooled[..., 0::2] + pooled[..., 1::2])
    return out


@pytest.mark.parametrize("lookup", [CorrelationPyramid1D, CorrelationOnTheFly1D])
def test_correlation_pyramid_matches_a_numpy_reference_including_out_of_range(lookup):
    rng = np.random.default_rng(0)
    left, right = rng.standard_normal((2, 2, 5, 3, 13))  # odd width: pooling drops the last column
    # fractional positions well inside, near the borders and outside on both sides
    match_x = rng.uniform(-6.0, 19.0, size=(2, 3, 13))
    match_x[0, 0, :3] = [-0.5, 12.25, 30.0]
    levels, radius = 4, 2
    pyramid = lookup(torch.from_numpy(left), torch.from_numpy(right), levels, radius)
    looked_up = pyramid(torch.from_numpy(match_x)).numpy()
    assert looked_up.shape == (2, levels * (2 * radius + 1), 3, 13) and pyramid.channels == levels * (2 * radius + 1)
    np.testing.assert_allclose(looked_up, numpy_correlation_lookup(left, right, match_x, levels, radius),
                               rtol=1e-10, atol=1e-12)
    assert np.all(looked_up[0, :, 0, 2] == 0)  # every position of every level far beyond the right edge


@pytest.mark.parametrize("lookup", [CorrelationPyramid1D, CorrelationOnTheFly1D])
def test_correlation_pyramid_rejects_bad_shapes(lookup):
    with pytest.raises(ValueError, match="one shape"):
        lookup(torch.zeros(1, 4, 2, 8), torch.zeros(1, 4, 2, 9))
    pyramid = lookup(torch.zeros(1, 4, 2, 8), torch.zeros(1, 4, 2, 8))
    with pytest.raises(ValueError, match="positions"):
        pyramid(torch.zeros(1, 2, 7))


def test_auto_takes_the_volume_until_its_budget_then_the_memory_light_lookup(monkeypatch):
    features = torch.zeros(1, 4, 2, 8)
    assert isinstance(correlation_pyramid(features, features), CorrelationPyramid1D)
    monkeypatch.setattr("mipstereo.models.raft_corr.VOLUME_BUDGET_BYTES", 4 * 2 * 8 * 8 - 1)  # one byte short
    assert isinstance(correlation_pyramid(features, features), CorrelationOnTheFly1D)
    assert isinstance(correlation_pyramid(features, features, implementation="volume"), CorrelationPyramid1D)
    with pytest.raises(ValueError, match="on-the-fly"):
        correlation_pyramid(features, features, implementation="alt")
    with pytest.raises(ValueError, match="unknown correlation implementation 'alt'"):
        RAFTStereo(iters=1).corr_implementation = "alt"  # refused when set, not at the first decode


@pytest.mark.parametrize("name", [name for _, name in VARIANTS])
def test_the_memory_light_lookup_gives_the_volumes_disparity(name):
    # float64: in float32 the two summation orders differ by ~1e-6, which random weights amplify
    torch.manual_seed(0)
    model = randomise(build(name)).eval().double()
    left, right = stereo_pair(SIZE, dtype=torch.float64)
    with torch.no_grad():
        model.corr_implementation = "volume"
        volume = model.decode(*model.encode(left, right), iters=FEW_ITERS)
        model.corr_implementation = "on-the-fly"
        on_the_fly = model.decode(*model.encode(left, right), iters=FEW_ITERS)
    torch.testing.assert_close(on_the_fly, volume, rtol=1e-8, atol=1e-8)


# -- convex upsampling -----------------------------------------------------------------------------


def numpy_convex_upsample(flow: np.ndarray, mask: np.ndarray, factor: int) -> np.ndarray:
    """Per fine pixel: softmax over the 9 weights of its coarse 3x3 neighbourhood, times factor * flow."""
    batch, channels, height, width = flow.shape
    padded = np.pad(factor * flow, ((0, 0), (0, 0), (1, 1), (1, 1)))
    out = np.zeros((batch, channels, factor * height, factor * width))
    for b, y, x, i, j in np.ndindex(batch, height, width, factor, factor):
        logits = np.array([mask[b, k * factor * factor + i * factor + j, y, x] for k in range(9)])
        weights = np.exp(logits - logits.max())
        weights /= weights.sum()
        for k, (dy, dx) in enumerate((dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)):
            out[b, :, y * factor + i, x * factor + j] += weights[k] * padded[b, :, y + 1 + dy, x + 1 + dx]
    return out


@pytest.mark.parametrize("factor", [4, 8])
def test_convex_upsampling_matches_a_numpy_reference(factor):
    rng = np.random.default_rng(factor)
    flow = rng.standard_normal((2, 2, 3, 5))
    mask = 3 * rng.standard_normal((2, 9 * factor * factor, 3, 5))
    upsampled = convex_upsample(torch.from_numpy(flow), torch.from_numpy(mask), factor).numpy()
    np.testing.assert_allclose(upsampled, numpy_convex_upsample(flow, mask, factor), rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="mask"):
        convex_upsample(torch.from_numpy(flow), torch.from_numpy(mask[:, 1:]), factor)


# -- the fusable-network protocol ------------------------------------------------------------------


@pytest.mark.parametrize("name", ["raft-stereo", "raft-stereo-realtime"])
def test_both_variants_pass_the_protocol_check(name, device):
    model = randomise(tiny(name)).to(device)
    model.iters = 1  # the check runs the network five times; what iterations add is tested below
    check_fusable(model, image_size=SIZE)
    assert model.training  # the check restores the mode it found
    assert list(model.fusion_levels)[0] == "context0"
    latent, skips = model.eval().encode(*stereo_pair(SIZE, batch=1, device=device))
    for key, stride in model.fusion_levels.items():
        level = latent if key == "context0" else skips[key]
        assert level.shape[-2:] == (SIZE[0] // stride, SIZE[1] // stride)


@pytest.mark.parametrize("name", ["raft-stereo", "raft-stereo-realtime"])
def test_forward_is_decode_of_encode_and_iters_sets_the_outputs(name):
    model = randomise(tiny(name)).eval()
    left, right = stereo_pair(SIZE, batch=1)
    with torch.no_grad():
        latent, skips = model.encode(left, right)
        assert torch.equal(model(left, right), model.decode(latent, skips))
        outputs = model.decode(latent, skips, multiscale=True)
        assert len(outputs) == FEW_ITERS == len(model.multiscale_weights)
        assert torch.equal(outputs[0], model.decode(latent, skips))
        three = model.decode(latent, skips, multiscale=True, iters=3)
        model.iters = 3
        assert len(three) == 3 and torch.equal(three[0], model(left, right))
        # the final estimate comes first: after one iteration the same as a one-iteration run
        assert torch.equal(three[-1], model.decode(latent, skips, iters=1))
    assert model.multiscale_weights == pytest.approx((1.0, 0.9, 0.81))


def test_init_disparity_warm_starts_the_iterations():
    model = randomise(tiny("raft-stereo-realtime")).eval()
    latent, skips = model.encode(*stereo_pair(SIZE, batch=1))
    low = (1, SIZE[0] // 8, SIZE[1] // 8)
    with torch.no_grad():
        cold = model.decode(latent, skips)
        # the official start is a zero flow
        assert torch.equal(model.decode(latent, skips, init_disparity=torch.zeros(low)), cold)
        warm = model.decode(latent, skips, init_disparity=torch.full(low, 16.0))
        assert not torch.allclose(warm, cold)
        assert torch.equal(model.decode(latent, {**skips, "init_disparity": torch.full(low, 16.0)}), warm)
    with pytest.raises(ValueError, match="init_disparity must be"):
        model.decode(latent, skips, init_disparity=torch.zeros(1, *SIZE))
    with pytest.raises(ValueError, match="both"):
        model.decode(latent, {**skips, "init_disparity": torch.zeros(low)}, init_disparity=torch.zeros(low))


def test_a_still_update_keeps_the_warm_start_in_input_pixels():
    """With a zero flow head and uniform upsampling weights, the output is the warm start itself: positive
    disparity in input px, upsampled as the mean of each 3x3 neighbourhood (zero-padded at the border)."""
    model = randomise(tiny("raft-stereo-realtime")).eval()
    with torch.no_grad():
        for layer in (model.update_block.flow_head.conv2, model.update_block.mask[2]):
            layer.weight.zero_()
            layer.bias.zero_()
        latent, skips = model.encode(*stereo_pair(SIZE, batch=1))
        coarse = torch.arange(4 * 8, dtype=torch.float32).reshape(1, 4, 8)  # input px, at 1/8
        disparity = model.decode(latent, skips, init_disparity=coarse)
    padded = np.pad(coarse[0].numpy(), 1)
    means = np.array([[padded[y:y + 3, x:x + 3].mean() for x in range(8)] for y in range(4)])
    np.testing.assert_allclose(disparity[0].numpy(), np.kron(means, np.ones((8, 8))), rtol=1e-6, atol=1e-5)


@pytest.mark.parametrize("name, config, calls", [
    ("raft-stereo", {}, {"gru08": 1, "gru16": 1, "gru32": 1}),
    ("raft-stereo", {"slow_fast_gru": True}, {"gru08": 1, "gru16": 2, "gru32": 3}),
    ("raft-stereo-realtime", {}, {"gru08": 1, "gru16": 2, "gru32": 0}),
])
def test_gru_levels_step_as_the_official_schedule(name, config, calls):
    """Per iteration the finest GRU steps once; slow-fast steps the coarser ones more often."""
    model = tiny(name, **config).eval()
    counted = dict.fromkeys(calls, 0)
    for level in calls:
        getattr(model.update_block, level).register_forward_hook(
            lambda *_, level=level: counted.__setitem__(level, counted[level] + 1))
    with torch.no_grad():
        model.decode(*model.encode(*stereo_pair(SIZE, batch=1)), iters=2)
    assert counted == {level: 2 * n for level, n in calls.items()}


def test_decode_names_a_missing_or_misshapen_skip():
    model = tiny("raft-stereo").eval()
    latent, skips = model.encode(*stereo_pair(SIZE, batch=1))
    with pytest.raises(ValueError, match="skip 'hidden2'"):
        model.decode(latent, {k: v for k, v in skips.items() if k != "hidden2"})
    with pytest.raises(ValueError, match="skip 'fmap_right'"):
        model.decode(latent, {**skips, "fmap_right": skips["fmap_right"][..., :-1]})
    with pytest.raises(ValueError, match="latent"):
        model.decode(latent[:, :5], skips)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("name", ["raft-stereo", "raft-stereo-realtime"])
def test_cuda_forward_matches_the_cpu(name):
    model = randomise(tiny(name)).eval()
    left, right = stereo_pair((64, 128), batch=2)
    with torch.no_grad():
        expected = model(left, right)
        on_gpu = model.to("cuda")(left.to("cuda"), right.to("cuda")).cpu()
    assert (on_gpu - expected).abs().max().item() <= 1e-3 * max(1.0, expected.abs().max().item())


# -- the command line ------------------------------------------------------------------------------


def test_infer_runs_an_official_format_file_and_names_a_mismatched_one(tmp_path, capsys):
    from mipstereo.cli import main
    from mipstereo.data import folder, synthetic
    from mipstereo.data.disparity_png import read_disparity_png

    weights = official_file(randomise(tiny("raft-stereo-realtime")), tmp_path / "raftstereo-realtime.pth")
    seq = folder.save(synthetic.render("handheld", 2, size=(64, 128), seed=3), tmp_path / "seq")
    argv = ["infer", str(seq), "--model", "raft-stereo-realtime", "--checkpoint", str(weights), "--prior", "none",
            "--out", str(tmp_path / "out")]
    assert main(argv) == 0
    written = [read_disparity_png(tmp_path / "out" / "disparity" / f"{i:06d}.png") for i in range(2)]
    assert [disparity.shape for disparity in written] == [(64, 128)] * 2
    capsys.readouterr()
    argv = ["infer", str(seq), "--model", "raft-stereo", "--checkpoint", str(weights), "--out", str(tmp_path / "o2")]
    assert main(argv) == 2
    error = capsys.readouterr().err
    assert "raftstereo-realtime.pth" in error and "--model raft-stereo-realtime" in error
    assert "Traceback" not in error
