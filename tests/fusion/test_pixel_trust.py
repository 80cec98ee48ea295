"""Per-pixel trust (noise "pixel") against independent references.

Oracle: for each pixel, the joint Gaussian of the linear state-space model the engine claims to
solve, written out densely in float64 with SciPy (state_space_reference.py) and conditioned on the
frames each mode may see. The jumps J_t(p) and noise σ²_t are the ones the causal filter chose.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from state_space_reference import dense_jump_reference

from mipstereo import gp
from mipstereo.fusion import engine
from mipstereo.fusion.config import FusionConfig
from mipstereo.fusion.engine import fuse_offline

MAGNITUDE, LENGTHSCALE, NOISE = 1.7, 0.8, 0.25
N = 10


def make_prior() -> gp.GPPrior:
    return gp.GPPrior.from_dict({"kernel": "matern32", "magnitude": MAGNITUDE, "lengthscale": LENGTHSCALE,
                                 "noise_var": NOISE}).double()


@pytest.fixture
def inputs() -> torch.Tensor:
    x = np.cumsum(np.random.default_rng(1).uniform(0.05, 0.3, N))
    x[4] = x[3]  # a repeated input (zero gap) must work
    return torch.as_tensor(x)


def crossing_field(seed: int = 0) -> torch.Tensor:
    """[N, 2, 6, 8]: a smooth random field; a block that jumps by +12 from frame 5 on (an object crossing the
    view) and, at frame 8, a whole-frame fault of +30."""
    gen = torch.Generator().manual_seed(seed)
    y = 0.3 * torch.randn(N, 2, 6, 8, generator=gen, dtype=torch.float64)
    y[5:, :, 1:4, 2:5] += 12.0
    y[8] += 30.0
    return y


def causal_choices(y: torch.Tensor, inputs: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """The jumps [N, h, w] and frame noise [N] the causal filter picks (its own steps, one at a time)."""
    prior = make_prior()
    stepper = engine.CausalStepper(prior, "pixel")
    A, Q = gp.statespace.transitions(prior.kernel, inputs)
    jumps, noise = np.zeros((N, *y.shape[-2:])), np.empty(N)
    with torch.no_grad():
        for t in range(N):
            _, _, _, sigma2 = stepper.step(y[t], A[t], Q[t])
            noise[t] = float(sigma2)
            if stepper.jump is not None:
                jumps[t] = stepper.jump.numpy()
    return jumps, noise


@pytest.mark.parametrize("mode", ["smoother", "filter", "fixed-lag"])
def test_per_pixel_trust_in_every_mode_equals_a_dense_heteroscedastic_solve_with_the_jumps(inputs, mode):
    y = crossing_field()
    jumps, noise = causal_choices(y, inputs)
    assert (jumps[5, 1:4, 2:5] > 0).all()  # the crossing block takes a jump when it appears
    assert noise[8] > 10 * NOISE and np.delete(noise, 8).max() < 1.5 * NOISE  # the faulty frame is distrusted
    with torch.no_grad():
        out = fuse_offline({"l": y}, inputs, {"l": make_prior()}, mode, lag=2, noise="pixel")["l"]
    np.testing.assert_allclose(out.noise_var.numpy(), noise, rtol=1e-12)
    fused = out.mean.numpy()
    for i in range(y.shape[-2]):
        for j in range(y.shape[-1]):
            expected = dense_jump_reference(y[:, :, i, j].numpy(), inputs.numpy(), jumps[:, i, j], noise, mode,
                                            MAGNITUDE, LENGTHSCALE, lag=2)
            np.testing.assert_allclose(fused[:, :, i, j], expected, atol=1e-6, rtol=0)
    trust = out.trust.numpy()
    assert trust.shape == (N, 6, 8)
    np.testing.assert_allclose(trust[jumps == 0], 1.0)
    np.testing.assert_array_less(trust[jumps > 0], 1.0)


def test_per_pixel_trust_follows_a_crossing_object_where_per_frame_trust_smears_it(inputs):
    """The block's true value is +12 from frame 5 on: the per-pixel filter follows it at once; the
    per-frame robust filter distrusts the whole frame and stays near the old value. Both keep the
    faulty frame 8 near the truth."""
    y = crossing_field()
    with torch.no_grad():
        pixel = fuse_offline({"l": y}, inputs, {"l": make_prior()}, "filter", noise="pixel")["l"].mean
        robust = fuse_offline({"l": y}, inputs, {"l": make_prior()}, "filter", noise="robust")["l"].mean
    block = (5, slice(None), slice(1, 4), slice(2, 5))
    error_pixel = float((pixel[block] - 12.0).abs().mean())
    error_robust = float((robust[block] - 12.0).abs().mean())
    assert error_pixel < 1.5 < error_robust
    outside = (8, slice(None), slice(4, 6), slice(None))  # pixels of the faulty frame off the block: truth ≈ 0
    assert float(pixel[outside].abs().mean()) < 0.2 * 30.0


def test_filter_with_per_pixel_trust_stays_causal(inputs):
    y = crossing_field()
    changed = y.clone()
    changed[6:] = 10 * torch.randn(changed[6:].shape, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        a = fuse_offline({"l": y}, inputs, {"l": make_prior()}, "filter", noise="pixel")["l"]
        b = fuse_offline({"l": changed}, inputs, {"l": make_prior()}, "filter", noise="pixel")["l"]
    torch.testing.assert_close(a.mean[:6], b.mean[:6], atol=0, rtol=0)
    torch.testing.assert_close(a.trust[:6], b.trust[:6], atol=0, rtol=0)
    assert not torch.allclose(a.mean[6:], b.mean[6:])


def test_the_dense_reference_mode_refuses_per_pixel_trust(inputs):
    with pytest.raises(ValueError, match="per-pixel trust"):
        fuse_offline({"l": crossing_field()}, inputs, {"l": make_prior()}, "dense", noise="pixel")


def test_per_pixel_trust_is_an_adaptive_noise_model():
    assert FusionConfig(noise="pixel").adaptive_noise and FusionConfig(noise="robust").adaptive_noise
    assert not FusionConfig(noise="fixed").adaptive_noise


def test_the_estimator_returns_each_levels_trust_map():
    from test_estimators import make_sequence, tiny_dispnetc

    from mipstereo.fusion import SequenceEstimator

    seq = make_sequence(n=4, size=(64, 128), seed=3)
    pixel = SequenceEstimator(tiny_dispnetc(), "gyro", "smoother", levels="all", noise="pixel").run(seq)
    robust = SequenceEstimator(tiny_dispnetc(), "gyro", "smoother", levels="all", noise="robust").run(seq)
    assert set(pixel.level_trust) == set(pixel.level_variance) and not robust.level_trust
    for trust in pixel.level_trust.values():
        assert trust.shape[0] == 4 and ((trust > 0) & (trust <= 1)).all()
