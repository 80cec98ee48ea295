"""The learned per-pixel trust head (noise "learned-pixel") against independent references.

Oracle: the model it claims — heteroscedastic observation noise σ²_t(p) and process-noise jumps J_t(p)
on the value — as the dense float64 joint Gaussian of each pixel (state_space_reference.py, SciPy),
given the noise maps and jumps the causal filter recorded from the head. Gradients against finite
differences (torch.autograd.gradcheck); the start against noise "pixel" (the hand rule it corrects);
the saved head against its JSON text and a checkpoint read back.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from state_space_reference import dense_jump_reference

from mipstereo import gp
from mipstereo.fusion import FusionParameters, engine
from mipstereo.fusion.config import Noise
from mipstereo.fusion.engine import NoiseHead, fuse_offline
from mipstereo.fusion.pixel_head import PixelTrustHead

MAGNITUDE, LENGTHSCALE, NOISE = 1.7, 0.8, 0.25
N, C = 10, 2


def make_prior() -> gp.GPPrior:
    return gp.GPPrior.from_dict({"kernel": "matern32", "magnitude": MAGNITUDE, "lengthscale": LENGTHSCALE,
                                 "noise_var": NOISE}).double()


def trained_head(seed: int = 0, channels: int = C) -> PixelTrustHead:
    """A head whose output layer is no longer zero (as after training): jumps and weights vary per pixel."""
    torch.manual_seed(seed)
    head = PixelTrustHead(channels).double()
    with torch.no_grad():
        head.conv2.weight.normal_(0.0, 0.1)
        head.conv2.bias.copy_(torch.tensor([0.2, 0.5]))
    return head


@pytest.fixture
def inputs() -> torch.Tensor:
    x = np.cumsum(np.random.default_rng(1).uniform(0.05, 0.3, N))
    x[4] = x[3]  # a repeated input (zero gap) must work
    return torch.as_tensor(x)


def crossing_field(seed: int = 0, n: int = N, size: tuple[int, int] = (6, 8)) -> torch.Tensor:
    """[n, C, h, w]: a smooth random field; a block that jumps by +12 from frame 5 on (an object crossing the
    view) and, at frame 8, a whole-frame fault of +30 (where the sequence is that long)."""
    gen = torch.Generator().manual_seed(seed)
    y = 0.3 * torch.randn(n, C, *size, generator=gen, dtype=torch.float64)
    y[5:, :, 1:4, 2:5] += 12.0
    if n > 8:
        y[8] += 30.0
    return y


def recorded_choices(y: torch.Tensor, inputs: torch.Tensor, head: PixelTrustHead) -> tuple[np.ndarray, np.ndarray]:
    """The jumps [N, h, w] and per-pixel noise variances [N, h, w] the causal filter took from the head."""
    prior = make_prior()
    stepper = engine.CausalStepper(prior, "learned-pixel", head)
    A, Q = gp.statespace.transitions(prior.kernel, inputs)
    n, shape = y.shape[0], y.shape[-2:]
    jumps, noise = np.zeros((n, *shape)), np.full((n, *shape), NOISE)
    with torch.no_grad():
        for t in range(n):
            stepper.step(y[t], A[t], Q[t])
            if stepper.jump is not None:
                jumps[t] = stepper.jump.numpy()
                noise[t] = stepper.noise_map.numpy()
    return jumps, noise


@pytest.mark.parametrize("mode", ["smoother", "filter", "fixed-lag"])
def test_every_mode_equals_a_dense_solve_with_the_heads_noise_maps_and_jumps(inputs, mode):
    y, head = crossing_field(), trained_head()
    jumps, noise = recorded_choices(y, inputs, head)
    # the head really jumps, and not alike; somewhere its correction holds λ at 1 (the clamp)
    assert (jumps[1:] > 0).mean() > 0.9 and (jumps[1:] == 0).any() and np.ptp(jumps[1:]) > 0.1
    assert np.ptp(noise[1:]) > 0.1 * NOISE  # and its noise differs between pixels
    with torch.no_grad():
        out = fuse_offline({"l": y}, inputs, {"l": make_prior()}, mode, lag=2, noise="learned-pixel",
                           heads={"l": head})["l"]
    np.testing.assert_allclose(out.noise_var.numpy(), noise.mean(axis=(1, 2)), rtol=1e-12)
    fused = out.mean.numpy()
    for i in range(y.shape[-2]):
        for j in range(y.shape[-1]):
            expected = dense_jump_reference(y[:, :, i, j].numpy(), inputs.numpy(), jumps[:, i, j], noise[:, i, j],
                                            mode, MAGNITUDE, LENGTHSCALE, lag=2)
            np.testing.assert_allclose(fused[:, :, i, j], expected, atol=1e-6, rtol=0)
    np.testing.assert_allclose(out.trust.numpy(), recorded_trust(jumps, y, inputs, head), rtol=1e-12)


def recorded_trust(jumps: np.ndarray, y: torch.Tensor, inputs: torch.Tensor, head: PixelTrustHead) -> np.ndarray:
    """The trust maps 1 / λ_t [N, h, w] the causal filter recorded (1 on frame 0)."""
    prior = make_prior()
    stepper = engine.CausalStepper(prior, "learned-pixel", head)
    A, Q = gp.statespace.transitions(prior.kernel, inputs)
    trust = np.ones(jumps.shape)
    with torch.no_grad():
        for t in range(y.shape[0]):
            stepper.step(y[t], A[t], Q[t])
            if stepper.trust is not None:
                trust[t] = stepper.trust.numpy()
    assert (trust[1:] < 1).mean() > 0.9 and (trust > 0).all() and (trust <= 1).all()
    return trust


def test_the_filter_stays_causal(inputs):
    y, head = crossing_field(), trained_head()
    changed = y.clone()
    changed[6:] = 10 * torch.randn(changed[6:].shape, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        a = fuse_offline({"l": y}, inputs, {"l": make_prior()}, "filter", noise="learned-pixel", heads={"l": head})["l"]
        b = fuse_offline({"l": changed}, inputs, {"l": make_prior()}, "filter", noise="learned-pixel",
                         heads={"l": head})["l"]
    torch.testing.assert_close(a.mean[:6], b.mean[:6], atol=0, rtol=0)
    torch.testing.assert_close(a.trust[:6], b.trust[:6], atol=0, rtol=0)
    torch.testing.assert_close(a.noise_var[:6], b.noise_var[:6], atol=0, rtol=0)
    assert not torch.allclose(a.mean[6:], b.mean[6:])


@pytest.mark.parametrize("mode", ["filter", "smoother"])
def test_gradients_through_the_head_and_the_observations_match_finite_differences(mode):
    n, size = 6, (3, 4)
    x = torch.as_tensor(np.cumsum(np.random.default_rng(2).uniform(0.1, 0.3, n)))
    y = crossing_field(seed=3, n=n, size=size).requires_grad_(True)
    head = trained_head(seed=4)
    parameters = list(head.parameters())

    def fused(y: torch.Tensor, *_parameters: torch.Tensor) -> torch.Tensor:
        # gradcheck perturbs the head's parameters in place: the head sees them through its modules
        return fuse_offline({"l": y}, x, {"l": make_prior()}, mode, noise="learned-pixel", heads={"l": head})["l"].mean

    assert torch.autograd.gradcheck(fused, (y, *parameters), eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("mode", ["filter", "smoother", "fixed-lag"])
def test_a_new_head_is_noise_pixel_exactly(inputs, mode):
    """A new head's correction is exactly 0: its posterior, noise and trust are noise "pixel"'s (the hand rule,
    engine.CausalStepper._pixel_trust) to float64 rounding, on a sequence where the rule both jumps (the
    crossing block) and inflates a frame's noise (the fault at frame 8)."""
    y = crossing_field()
    with torch.no_grad():
        learned = fuse_offline({"l": y}, inputs, {"l": make_prior()}, mode, lag=2, noise="learned-pixel",
                               heads={"l": PixelTrustHead(C).double()})["l"]
        rule = fuse_offline({"l": y}, inputs, {"l": make_prior()}, mode, lag=2, noise="pixel")["l"]
    assert float(rule.trust[5].min()) < 0.1 and float(rule.noise_var[8]) > 10 * NOISE  # the rule acts here
    for field in ("mean", "variance", "noise_var", "trust"):
        torch.testing.assert_close(getattr(learned, field), getattr(rule, field), atol=1e-12, rtol=1e-12,
                                   msg=lambda m, field=field: f"{field}: {m}")


def test_the_head_round_trips_through_json_and_a_checkpoint_and_old_linear_heads_still_load(tmp_path, checkpoint):
    """The prior dict (``noise_heads`` as plain float lists) through JSON text and through a checkpoint
    written and read back (torch.load(weights_only=True)): the same parameters, bit for bit."""
    from mipstereo import models

    params = FusionParameters({"latent": make_prior().float(), "skip": make_prior().float()},
                              {"latent": trained_head(seed=7, channels=3).float(),
                               "skip": trained_head(seed=8, channels=5).float()})
    network = models.load(checkpoint)
    path = models.save_checkpoint(tmp_path / "with-head.pt", network, priors={"gyro": params.to_dict()})
    from_checkpoint = models.trained_priors(models.load(path))["gyro"]
    for saved in (json.loads(json.dumps(params.to_dict())), from_checkpoint):
        loaded = FusionParameters.from_dict(saved, ["latent", "skip"])
        for name in ("latent", "skip"):
            assert isinstance(loaded.heads[name], PixelTrustHead)
            expected, read = params.heads[name].state_dict(), loaded.heads[name].state_dict()
            assert expected.keys() == read.keys()
            for key in expected:
                torch.testing.assert_close(read[key], expected[key], atol=0, rtol=0)
    old = {**make_prior().to_dict(), "noise_heads": {"latent": {"weight": [0.5, -0.25, 1.0], "bias": 0.125}}}
    linear = FusionParameters.from_dict(old, ["latent"]).heads["latent"]
    assert isinstance(linear, NoiseHead) and linear.noise is Noise.LEARNED
    np.testing.assert_array_equal(linear.linear.weight.detach().numpy(), [[0.5, -0.25, 1.0]])
    assert float(linear.linear.bias.detach()) == 0.125


def _saved_head() -> dict:
    return PixelTrustHead(3).to_dict()


@pytest.mark.parametrize(("edit", "message"), [
    (lambda e: e.pop("channels"), r"level 'latent' needs 'channels', 'reduced' and 'hidden' as integers .*None"),
    (lambda e: e.update(channels=None), r"integers >= 1, got \{'channels': None"),
    (lambda e: e.update(kind="conv"), r"level 'latent' is not a saved learned-pixel head"),
    (lambda e: e["parameters"].update({"conv1.weight": [1.0, 2.0]}),
     r"parameter 'conv1.weight' must be 252 finite numbers \(shape \(4, 7, 3, 3\)\), got 'a list of 2'"),
    (lambda e: e.pop("version"), r"level 'latent' has version None, expected 2: heads saved before .*train the head"),
    (lambda e: e["parameters"].update({"conv2.bias": [0.0, float("nan")]}), r"'conv2.bias' must be 2 finite"),
    (lambda e: e["parameters"].pop("reduce.bias"), r"'reduce.bias' must be 2 finite numbers .*got None"),
    (lambda e: e["parameters"].update({"extra": [1.0]}), r"unknown parameter\(s\) extra"),
    (lambda e: e.update(hidden=0), r"integers >= 1, got .*'hidden': 0"),
])
def test_a_malformed_saved_head_is_a_clear_error(edit, message):
    entry = _saved_head()
    edit(entry)
    with pytest.raises(ValueError, match=message):
        FusionParameters.from_dict({**make_prior().to_dict(), "noise_heads": {"latent": entry}}, ["latent"])


def test_a_head_of_the_other_kind_is_refused_and_training_replaces_it():
    with pytest.raises(ValueError, match="noise 'learned-pixel' needs a trained noise head of its kind.*'learned'"):
        engine.CausalStepper(make_prior(), "learned-pixel", NoiseHead(C))
    with pytest.raises(ValueError, match="noise 'learned' needs a trained noise head of its kind"):
        engine.CausalStepper(make_prior(), "learned", PixelTrustHead(C))
    old = {**make_prior().to_dict(), "noise_heads": {"latent": {"weight": [0.5, -0.25], "bias": 0.1}}}
    fresh = FusionParameters.from_dict(old, ["latent"], {"latent": C}, with_heads=True, head_kind="learned-pixel")
    assert isinstance(fresh.heads["latent"], PixelTrustHead)


def test_learned_pixel_is_adaptive_needs_heads_and_has_no_dense_mode(inputs):
    noise = Noise("learned-pixel")
    assert noise.adaptive and noise.needs_heads and noise.per_pixel and not noise.dense
    with pytest.raises(ValueError, match="per-pixel trust \\(noise 'learned-pixel'\\)"):
        fuse_offline({"l": crossing_field()}, inputs, {"l": make_prior()}, "dense", noise="learned-pixel",
                     heads={"l": PixelTrustHead(C).double()})


@pytest.mark.parametrize("train_priors", [True, False])
def test_a_stage2_step_with_learned_pixel_trust_trains_the_heads_on_scenes_with_crossing_objects(checkpoint, tmp_path,
                                                                                                train_priors):
    from mipstereo.data import synthetic
    from mipstereo.training import TrainingModule
    from mipstereo.training.config import TrainConfig, config_from_dict
    from mipstereo.training.data import OCCLUDER_EVENTS, SampleStream, scene_seed
    from mipstereo.training.loop import _build_network, _freeze_priors, _initial_priors

    config = config_from_dict({
        "out": str(tmp_path / "run"), "model": {"name": "dispnetc", "width": 0.0625, "max_displacement": 8,
                                                "init": str(checkpoint)},
        "data": {"source": "synthetic", "presets": {"handheld": 1.0}, "render_size": [64, 128],
                 "crop_size": [64, 128], "scene_frames": 6, "prefetch": False},
        "stage1": {"steps": 0},
        "stage2": {"steps": 1, "batch_size": 1, "priors": ["gyro"], "frames": 3, "max_gap": 2, "levels": ["all"],
                   "noise": "learned-pixel", "occluder_prob": 1.0, "fault_prob": 0.3, "train_network": False,
                   "train_priors": train_priors}})
    assert isinstance(config, TrainConfig)
    network, trained = _build_network(config)
    module = TrainingModule(network, _initial_priors(config, network, trained), "l1", config.stage2.fusion())
    _freeze_priors(module, config)
    heads, gp_priors = module.priors["gyro"].heads, module.priors["gyro"].priors
    gp_before = {k: v.detach().clone() for k, v in gp_priors.state_dict().items()}
    assert heads and all(isinstance(head, PixelTrustHead) for head in heads.values())
    stream = SampleStream(config)
    try:
        batch = stream.batch(2, 0, prefetch=False)
        scene = stream._scene(2, 0)
    finally:
        stream.close()
    # the scene is the renderer's with its near-object crossings (their frames have exact GT)
    reference = synthetic.render("handheld", 6, size=(64, 128), seed=scene_seed(config.seed, 2, 0),
                                 corruptions={"occluders": OCCLUDER_EVENTS})
    assert "occluder" in set(reference.extras["bad_kind"])
    np.testing.assert_array_equal(scene.left, np.asarray(reference.left))
    np.testing.assert_array_equal(scene.disparity, np.asarray(reference.disparity))
    before = {k: v.detach().clone() for k, v in heads.state_dict().items()}
    network.requires_grad_(False)
    optimizer = torch.optim.Adam(module.priors.parameters(), lr=0.01)
    loss = module(batch.left, batch.right, batch.disparity, batch.inputs["gyro"], "gyro")
    assert math.isfinite(float(loss.detach()))
    loss.backward()
    optimizer.step()
    changed = [k for k, v in heads.state_dict().items() if not torch.equal(v, before[k])]
    assert any(k.endswith("conv2.weight") for k in changed) and any(k.endswith("conv2.bias") for k in changed)
    gp_changed = [k for k, v in gp_priors.state_dict().items() if not torch.equal(v, gp_before[k])]
    assert bool(gp_changed) == train_priors, gp_changed


def test_the_estimators_stream_and_fuse_offline_alike_and_return_the_trust_maps():
    """The live path (StreamingEstimator, one frame at a time) and the offline filter agree, and the
    smoother returns each level's trust map in (0, 1]."""
    from test_estimators import gyro_since_last, make_sequence, tiny_dispnetc

    from mipstereo.fusion import SequenceEstimator, StreamingEstimator
    from mipstereo.fusion.sequence import network_levels

    net = tiny_dispnetc()
    seq = make_sequence(n=5, size=(64, 128), seed=3)
    levels = list(network_levels(net))
    with torch.no_grad():
        encode = net.encode(torch.zeros(1, 3, 64, 128, dtype=torch.float64), torch.zeros(1, 3, 64, 128,
                                                                                      dtype=torch.float64))
    channels = {name: (encode[0] if k == 0 else encode[1][name]).shape[1] for k, name in enumerate(levels)}
    prior = gp.GPPrior.from_dict({"kernel": "matern32", "magnitude": 1.0, "lengthscale": 0.3, "noise_var": 0.2})
    heads = {name: trained_head(seed=k, channels=channels[name]) for k, name in enumerate(levels)}
    params = FusionParameters({name: prior for name in levels}, heads).double()
    offline = SequenceEstimator(net, "gyro", "filter", gp_prior=params, noise="learned-pixel").run(seq)
    with StreamingEstimator(net, "gyro", gp_prior=params, K=seq.calib.K, noise="learned-pixel") as stream:
        pushed = [stream.push(seq.left[i], seq.right[i], seq.times[i], gyro)
                  for i, gyro in enumerate(gyro_since_last(seq))]
    np.testing.assert_allclose(np.stack(pushed), offline.disparity, atol=1e-6, rtol=0)
    smoothed = SequenceEstimator(net, "gyro", "smoother", gp_prior=params, noise="learned-pixel").run(seq)
    assert set(smoothed.level_trust) == set(levels)
    for trust in smoothed.level_trust.values():
        assert trust.shape[0] == 5 and ((trust > 0) & (trust <= 1)).all() and (trust[1:] < 1).any()


@pytest.mark.parametrize(("stage2", "message"), [
    ({"occluder_prob": 1.5}, r"stage2\.occluder_prob.*must be a probability in \[0, 1\], got 1\.5"),
    ({"train_network": False, "train_priors": False, "noise": "robust"}, r"stage2\.train_priors.*nothing to learn"),
])
def test_stage2_options_of_the_trust_head_are_checked(stage2, message):
    from mipstereo.training.config import config_from_dict

    with pytest.raises(ValueError, match=message):
        config_from_dict({"stage2": {"priors": ["gyro"], **stage2}})


@pytest.mark.parametrize("noise", ["learned", "learned-pixel"])
def test_a_cost_volume_level_is_read_by_its_head_as_c_times_d_channels(inputs, noise):
    """A level [N, C, D, h, w] (PSMNet's) is fused as C·D channels; its head must read the same, and the
    result equals fusing the same values given as [N, C·D, h, w]."""
    volume = crossing_field().reshape(N, 1, C, 6, 8)  # C = 1, D = 2
    head = trained_head(channels=C) if noise == "learned-pixel" else NoiseHead(C).double()
    if noise == "learned":
        with torch.no_grad():
            head.linear.weight.normal_(0.0, 0.3)
    prior = make_prior()
    as_volume = fuse_offline({"l": volume}, inputs, {"l": prior}, "smoother", noise=noise, heads={"l": head})["l"]
    as_field = fuse_offline({"l": volume.reshape(N, C, 6, 8)}, inputs, {"l": prior}, "smoother", noise=noise,
                            heads={"l": head})["l"]
    torch.testing.assert_close(as_volume.mean.reshape(N, C, 6, 8), as_field.mean, rtol=0, atol=1e-12)
    torch.testing.assert_close(as_volume.noise_var, as_field.noise_var, rtol=0, atol=1e-12)
