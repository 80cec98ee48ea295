"""The fusion engine against independent references.

Oracle: the GP posterior of eq. ``gp-regression`` solved densely in float64 with NumPy/SciPy from
the closed-form Matérn-3/2 covariance (written out here, not the package's), with diagonal
heteroscedastic noise Σ = diag(σ²_t) where the noise model sets one per frame. Compensation is
checked against fusing a field that was aligned beforehand, and gradients against central finite
differences.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch
from scipy.spatial.transform import Rotation

from mipstereo import gp
from mipstereo.fusion import engine
from mipstereo.fusion.compensation import LevelWarps, level_intrinsics, rotation_grid, warp
from mipstereo.fusion.engine import NoiseHead, fuse_offline

MAGNITUDE, LENGTHSCALE, NOISE = 1.7, 0.8, 0.25


def matern32(d: np.ndarray, magnitude: float, lengthscale: float) -> np.ndarray:
    r = np.sqrt(3.0) * d / lengthscale
    return magnitude * (1.0 + r) * np.exp(-r)


def dense_reference(y: np.ndarray, x: np.ndarray, noise_var: np.ndarray, mode: str, lag: int = 0
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Posterior mean [N, D] and variance [N] by Cholesky; frame i sees frames 0..visible(i)."""
    n = y.shape[0]
    C = matern32(np.abs(x[:, None] - x[None, :]), MAGNITUDE, LENGTHSCALE)
    mean, var = np.empty_like(y), np.empty(n)
    for i in range(n):
        last = {"filter": i, "fixed-lag": min(i + lag, n - 1)}.get(mode, n - 1)
        seen = slice(0, last + 1)
        factor = scipy.linalg.cho_factor(C[seen, seen] + np.diag(noise_var[seen]))
        mean[i] = C[i, seen] @ scipy.linalg.cho_solve(factor, y[seen])
        var[i] = C[i, i] - C[i, seen] @ scipy.linalg.cho_solve(factor, C[seen, i])
    return mean, var


def make_prior() -> gp.GPPrior:
    return gp.GPPrior.from_dict({"kernel": "matern32", "magnitude": MAGNITUDE, "lengthscale": LENGTHSCALE,
                                 "noise_var": NOISE}).double()


@pytest.fixture
def levels() -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    return {"coarse": torch.randn(9, 3, 2, 3, generator=gen, dtype=torch.float64),
            "fine": torch.randn(9, 2, 4, 6, generator=gen, dtype=torch.float64)}


@pytest.fixture
def inputs() -> torch.Tensor:
    x = np.cumsum(np.random.default_rng(1).uniform(0.05, 0.6, 9))
    x[4] = x[3]  # a repeated input (zero gap) must work
    return torch.as_tensor(x)


def assert_gradients_match_central_differences(loss, parameters: list[torch.Tensor], step: float = 1e-6) -> None:
    """Autograd's gradient of ``loss()`` w.r.t. every element of ``parameters`` (float64) == central differences."""
    grads = torch.autograd.grad(loss(), parameters)
    for parameter, grad in zip(parameters, grads, strict=True):
        assert grad.abs().sum() > 0
        flat = parameter.data.view(-1)
        for k in range(flat.numel()):
            keep = float(flat[k])
            with torch.no_grad():
                flat[k] = keep + step
                up = float(loss())
                flat[k] = keep - step
                down = float(loss())
                flat[k] = keep
            np.testing.assert_allclose(float(grad.view(-1)[k]), (up - down) / (2 * step), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("mode", ["smoother", "filter", "fixed-lag", "dense"])
@pytest.mark.parametrize("noise", ["fixed", "robust", "learned"])
@pytest.mark.parametrize("autograd", [False, True], ids=["inference", "autograd"])
def test_every_level_mode_and_noise_model_equals_dense_float64_solve(levels, inputs, mode, noise, autograd):
    """Without autograd the causal step reuses and overwrites its temporaries; with it, it must not."""
    levels = {k: v.clone() for k, v in levels.items()}
    levels["fine"][5] += 40.0  # a faulty frame, so that the robust model inflates its noise
    priors = {name: make_prior() for name in levels}
    heads = None
    if noise == "learned":
        heads = {}
        for name, y in levels.items():
            heads[name] = NoiseHead(y.shape[1]).double()
            with torch.no_grad():
                heads[name].linear.weight.normal_(0, 0.5, generator=torch.Generator().manual_seed(2))
    with torch.set_grad_enabled(autograd):
        out = fuse_offline(levels, inputs, priors, mode, lag=2, noise=noise, heads=heads)
    for name, y in levels.items():
        noise_var = out[name].noise_var.detach().numpy()
        if noise == "fixed":
            np.testing.assert_allclose(noise_var, NOISE, rtol=1e-12)
        if noise == "robust" and name == "fine":
            assert noise_var[5] > 10 * NOISE and np.delete(noise_var, 5).max() < 2 * NOISE
        reference_mode = "smoother" if mode == "dense" else mode
        mean, var = dense_reference(y.reshape(9, -1).numpy(), inputs.numpy(), np.broadcast_to(noise_var, 9),
                                    reference_mode, lag=2)
        np.testing.assert_allclose(out[name].mean.detach().reshape(9, -1).numpy(), mean, atol=1e-6, rtol=0)
        np.testing.assert_allclose(out[name].variance.detach().numpy(), var, atol=1e-6, rtol=0)


def test_learned_noise_is_the_heads_prediction(levels, inputs):
    head = NoiseHead(3).double()
    with torch.no_grad():
        head.linear.bias.fill_(0.7)
        out = fuse_offline({"coarse": levels["coarse"]}, inputs, {"coarse": make_prior()}, "smoother",
                           noise="learned", heads={"coarse": head})
    np.testing.assert_allclose(out["coarse"].noise_var.numpy(), NOISE * np.exp(0.7), rtol=1e-12)


def _rotation_about_optical_axis(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _warps(rotations: list[np.ndarray], K_s: np.ndarray, h: int, w: int) -> LevelWarps:
    grid = [rotation_grid(R, K_s, h, w, torch.device("cpu"), torch.float64) for R in rotations]
    back = [rotation_grid(R.T, K_s, h, w, torch.device("cpu"), torch.float64) for R in rotations]
    return LevelWarps([None, *grid], [*back, None])


@pytest.mark.parametrize("mode", ["smoother", "filter", "fixed-lag"])
def test_zero_motion_with_compensation_equals_no_compensation(levels, inputs, mode):
    K = np.array([[20.0, 0, 11.5], [0, 20.0, 7.5], [0, 0, 1]])
    y = levels["fine"]
    warps = {"fine": _warps([np.eye(3)] * 8, level_intrinsics(K, 4), *y.shape[-2:])}
    priors = {"fine": make_prior()}
    with torch.no_grad():
        plain = fuse_offline({"fine": y}, inputs, priors, mode, lag=3)["fine"]
        compensated = fuse_offline({"fine": y}, inputs, priors, mode, lag=3, warps=warps)["fine"]
    torch.testing.assert_close(compensated.mean, plain.mean, atol=1e-12, rtol=0)
    torch.testing.assert_close(compensated.variance, plain.variance, atol=1e-12, rtol=0)


@pytest.mark.parametrize("mode", ["smoother", "filter"])
@pytest.mark.parametrize("compensate", [False, True])
@pytest.mark.parametrize("autograd", [False, True], ids=["inference", "autograd"])
def test_channels_last_levels_fuse_like_contiguous_ones(levels, inputs, mode, compensate, autograd):
    """CPU convolutions hand over channels-last maps; the causal step keeps its state in their layout.
    The layout must not change a number (the contiguous result is the one checked against SciPy above)."""
    K = np.array([[20.0, 0, 11.5], [0, 20.0, 7.5], [0, 0, 1]])
    y = levels["fine"].clone()
    y[5] += 40.0  # a faulty frame for the robust rule
    channels_last = y.contiguous(memory_format=torch.channels_last)
    assert not channels_last[0].is_contiguous()
    turns = [Rotation.from_rotvec([0.01 * t, -0.02, 0.005 * t]).as_matrix() for t in range(8)]
    warps = {"fine": _warps(turns, level_intrinsics(K, 4), *y.shape[-2:])} if compensate else None
    priors = {"fine": make_prior()}
    with torch.set_grad_enabled(autograd):
        plain = fuse_offline({"fine": y}, inputs, priors, mode, noise="robust", warps=warps)["fine"]
        strided = fuse_offline({"fine": channels_last}, inputs, priors, mode, noise="robust", warps=warps)["fine"]
    torch.testing.assert_close(strided.mean, plain.mean, atol=1e-12, rtol=0)
    torch.testing.assert_close(strided.variance, plain.variance, atol=1e-12, rtol=0)
    torch.testing.assert_close(strided.noise_var, plain.noise_var, atol=1e-12, rtol=0)


@pytest.mark.parametrize("mode", ["smoother", "filter", "fixed-lag"])
@pytest.mark.parametrize("noise", ["fixed", "robust"])
def test_field_moved_by_a_known_rotation_fuses_like_the_prealigned_field(inputs, mode, noise):
    """Each frame the camera turns 90° about its optical axis; on a square level centred on the
    principal point this moves every pixel onto another pixel, so compensation must give exactly the
    result of fusing the field rotated back into frame 0's grid, rotated forward again."""
    n, size, stride = 9, 6, 4
    image = size * stride
    K = np.array([[30.0, 0, (image - 1) / 2], [0, 30.0, (image - 1) / 2], [0, 0, 1]])
    quarter = _rotation_about_optical_axis(np.pi / 2)
    gen = torch.Generator().manual_seed(3)
    scene = torch.randn(2, size, size, generator=gen, dtype=torch.float64)
    # what the camera sees at frame t: the scene turned by t quarter turns, plus noise
    R_t = [np.linalg.matrix_power(quarter, t) for t in range(n)]
    K_s = level_intrinsics(K, stride)
    # frame t samples frame 0 along R_t (camera t -> camera 0); frame 0 samples frame t along R_tᵀ
    to_frame = [rotation_grid(R, K_s, size, size, torch.device("cpu"), torch.float64)[0] for R in R_t]
    to_first = [rotation_grid(R.T, K_s, size, size, torch.device("cpu"), torch.float64)[0] for R in R_t]
    observed = torch.stack([warp(scene, to_frame[t]) for t in range(n)])
    observed = observed + 0.3 * torch.randn(observed.shape, generator=gen, dtype=torch.float64)
    if noise == "robust":
        observed[6] += 25.0
    aligned = torch.stack([warp(observed[t], to_first[t]) for t in range(n)])
    np.testing.assert_allclose(warp(aligned[2], to_frame[2]).numpy(), observed[2].numpy(), atol=1e-12)
    relative = [R_t[t - 1].T @ R_t[t] for t in range(1, n)]
    priors = {"level": make_prior()}
    with torch.no_grad():
        compensated = fuse_offline({"level": observed}, inputs, priors, mode, lag=2, noise=noise,
                                   warps={"level": _warps(relative, K_s, size, size)})["level"]
        reference = fuse_offline({"level": aligned}, inputs, priors, mode, lag=2, noise=noise)["level"]
    expected = torch.stack([warp(reference.mean[t], to_frame[t]) for t in range(n)])
    torch.testing.assert_close(compensated.mean, expected, atol=1e-9, rtol=0)
    torch.testing.assert_close(compensated.noise_var, reference.noise_var, atol=1e-9, rtol=0)


def test_pixels_from_outside_the_view_restart_from_the_prior(inputs):
    """A turn that brings new pixels into view: there the filtered variance is that of a first frame."""
    size, stride = 8, 2
    K = np.array([[8.0, 0, 7.5], [0, 8.0, 7.5], [0, 0, 1]])
    K_s = level_intrinsics(K, stride)
    y = torch.zeros(2, 1, size, size, dtype=torch.float64)
    R = _rotation_about_optical_axis(0.0)
    R = R @ np.array([[np.cos(0.4), 0, np.sin(0.4)], [0, 1, 0], [-np.sin(0.4), 0, np.cos(0.4)]])
    warps = {"l": _warps([R], K_s, size, size)}
    _, inside = warps["l"].forward[1]
    assert 0 < int(inside.sum()) < size * size
    with torch.no_grad():
        out = fuse_offline({"l": y}, inputs[:2], {"l": make_prior()}, "filter", warps=warps)["l"]
    first_frame_variance = MAGNITUDE * NOISE / (MAGNITUDE + NOISE)
    stepper = engine.CausalStepper(make_prior())
    with torch.no_grad():
        A, Q = gp.statespace.transitions(make_prior().kernel, inputs[:2])
        stepper.step(y[0], A[0], Q[0])
        _, P, _, _ = stepper.step(y[1], A[1], Q[1], warps["l"].forward[1])
    outside = ~inside
    np.testing.assert_allclose(P[0, 0][outside].numpy(), first_frame_variance, rtol=1e-12)
    assert float(P[0, 0][inside].max()) < first_frame_variance
    assert out.variance.shape == (2,)


def test_filter_with_compensation_and_robust_noise_stays_causal(levels, inputs):
    K = np.array([[20.0, 0, 11.5], [0, 20.0, 7.5], [0, 0, 1]])
    y = levels["fine"]
    turns = [_rotation_about_optical_axis(0.05 * (t + 1)) for t in range(8)]
    warps = {"fine": _warps(turns, level_intrinsics(K, 4), *y.shape[-2:])}
    changed = y.clone()
    changed[6:] = torch.randn(changed[6:].shape, dtype=torch.float64) * 10
    with torch.no_grad():
        a = fuse_offline({"fine": y}, inputs, {"fine": make_prior()}, "filter", noise="robust", warps=warps)
        b = fuse_offline({"fine": changed}, inputs, {"fine": make_prior()}, "filter", noise="robust", warps=warps)
    torch.testing.assert_close(a["fine"].mean[:6], b["fine"].mean[:6], atol=0, rtol=0)
    assert not torch.allclose(a["fine"].mean[6:], b["fine"].mean[6:])


def test_gradients_reach_every_hyperparameter_and_the_noise_head(inputs):
    """Autograd against central finite differences on a tiny compensated, learned-noise smoother."""
    gen = torch.Generator().manual_seed(4)
    y = torch.randn(5, 2, 3, 3, generator=gen, dtype=torch.float64)
    K = np.array([[6.0, 0, 2.5], [0, 6.0, 2.5], [0, 0, 1]])
    turns = [_rotation_about_optical_axis(0.2 * (t + 1)) for t in range(4)]
    warps = {"l": _warps(turns, level_intrinsics(K, 2), 3, 3)}
    prior, head = make_prior(), NoiseHead(2).double()
    with torch.no_grad():
        head.linear.weight.fill_(0.3)
    target = torch.randn(5, 2, 3, 3, generator=gen, dtype=torch.float64)

    def loss() -> torch.Tensor:
        out = fuse_offline({"l": y}, inputs[:5], {"l": prior}, "smoother", noise="learned",
                           heads={"l": head}, warps=warps)["l"]
        return ((out.mean - target) ** 2).sum() + out.variance.sum()

    assert_gradients_match_central_differences(loss, [*prior.parameters(), *head.parameters()])


def test_product_kernel_general_path_equals_shared_path():
    gen = torch.Generator().manual_seed(5)
    y = torch.randn(6, 2, 2, 2, generator=gen, dtype=torch.float64)
    x = torch.as_tensor(np.cumsum(np.random.default_rng(2).uniform(0.1, 0.5, (6, 2)), axis=0))
    prior = gp.GPPrior.from_dict({"kernel": "product", "noise_var": 0.3,
                                  "factors": [{"magnitude": 1.2, "lengthscale": 0.6},
                                              {"magnitude": 0.9, "lengthscale": 1.4}]}).double()
    with torch.no_grad():
        shared = fuse_offline({"l": y}, x, {"l": prior}, "smoother")["l"]
        A, Q = gp.statespace.transitions(prior.kernel, x)
        general = engine._general_path(y, A, Q, prior, "smoother", None, "fixed", None, None)
    torch.testing.assert_close(general.mean, shared.mean, atol=1e-10, rtol=0)
    torch.testing.assert_close(general.variance, shared.variance, atol=1e-10, rtol=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_general_path_equals_cpu(levels, inputs):
    K = np.array([[20.0, 0, 11.5], [0, 20.0, 7.5], [0, 0, 1]])
    y = levels["fine"]
    turns = [_rotation_about_optical_axis(0.05 * (t + 1)) for t in range(8)]
    cpu_warps = {"fine": _warps(turns, level_intrinsics(K, 4), *y.shape[-2:])}
    gpu = torch.device("cuda")

    def moved(warps: list) -> list:
        return [None if w is None else (w[0].to(gpu), w[1].to(gpu)) for w in warps]

    gpu_warps = {"fine": LevelWarps(moved(cpu_warps["fine"].forward), moved(cpu_warps["fine"].backward))}
    with torch.no_grad():
        cpu = fuse_offline({"fine": y}, inputs, {"fine": make_prior()}, "smoother", noise="robust", warps=cpu_warps)
        cuda = fuse_offline({"fine": y.to(gpu)}, inputs.to(gpu), {"fine": make_prior().to(gpu)}, "smoother",
                            noise="robust", warps=gpu_warps)
    torch.testing.assert_close(cuda["fine"].mean.cpu(), cpu["fine"].mean, atol=1e-9, rtol=0)


@pytest.mark.parametrize("mode, noise, warped, markovian, path", [
    ("filter", "fixed", False, True, engine.Path.SHARED),  # gp.StreamingFilter live, gp.posterior offline
    ("filter", "robust", False, True, engine.Path.GENERAL),  # the weight comes from the frame's innovation
    ("smoother", "robust", False, True, engine.Path.SHARED),  # weights first, then the shared-gain smoother
    ("fixed-lag", "learned", False, True, engine.Path.SHARED),
    ("smoother", "pixel", False, True, engine.Path.GENERAL),  # per-pixel jumps: per-pixel covariances
    ("smoother", "fixed", True, True, engine.Path.GENERAL),  # warps: per-pixel covariances
    ("filter", "fixed", False, False, engine.Path.DENSE),  # pose-full
    ("dense", "robust", False, True, engine.Path.DENSE),
])
def test_level_path_is_the_one_rule(mode, noise, warped, markovian, path):
    assert engine.level_path(mode, noise, warped, markovian) is path


def _numpy_robust_noise(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """σ²_t [N] of noise "robust" by a level-wide Kalman filter written here (docs/fusion.md, Noise models):
    r_t = mean (y_t − m⁻_t)² / (P⁻_t[0, 0] + σ²), w_t = max(1, r_t / (3 median(r_1..r_{t−1})))."""
    lam = np.sqrt(3.0) / LENGTHSCALE
    F = np.array([[0.0, 1.0], [-lam ** 2, -2.0 * lam]])
    pinf = np.diag([MAGNITUDE, lam ** 2 * MAGNITUDE])
    m, P, history, out = np.zeros((2, y.shape[1])), pinf, [], []
    for t in range(len(x)):
        if t > 0:
            A = scipy.linalg.expm(F * (x[t] - x[t - 1]))
            m, P = A @ m, A @ P @ A.T + pinf - A @ pinf @ A.T
        innovation = y[t] - m[0]
        ratio = float(np.mean(innovation ** 2) / (P[0, 0] + NOISE))
        weight = max(1.0, ratio / (3.0 * np.median(history))) if history else 1.0
        if t > 0:
            history.append(ratio)
        sigma2 = NOISE * weight
        gain = P[:, 0] / (P[0, 0] + sigma2)
        m, P = m + np.outer(gain, innovation), P - np.outer(gain, P[0])
        out.append(sigma2)
    return np.array(out)


def test_frame_noise_vars_equal_a_numpy_robust_filter(levels, inputs):
    y = levels["fine"].clone()
    y[6] += 30.0
    noise_var = engine.frame_noise_vars(y, inputs, make_prior(), "robust")
    expected = _numpy_robust_noise(y.reshape(9, -1).numpy(), inputs.numpy())
    assert expected[6] > 10 * NOISE  # the reference does see the fault
    np.testing.assert_allclose(noise_var.detach().numpy(), expected, rtol=1e-9)
    with pytest.raises(ValueError, match="'pixel' has no single variance per frame"):
        engine.frame_noise_vars(y, inputs, make_prior(), "pixel")


def test_learned_noise_gradients_on_the_shared_path_match_finite_differences(inputs):
    """Uncompensated learned noise runs the shared-gain smoother with per-frame noise (training's path)."""
    gen = torch.Generator().manual_seed(6)
    y = torch.randn(6, 2, 2, 3, generator=gen, dtype=torch.float64)
    prior, head = make_prior(), NoiseHead(2).double()
    with torch.no_grad():
        head.linear.weight.fill_(0.4)
    target = torch.randn(6, 2, 2, 3, generator=gen, dtype=torch.float64)

    def loss() -> torch.Tensor:
        out = fuse_offline({"l": y}, inputs[:6], {"l": prior}, "fixed-lag", lag=1, noise="learned",
                           heads={"l": head})["l"]
        return ((out.mean - target) ** 2).sum() + out.variance.sum()

    assert_gradients_match_central_differences(loss, [*prior.parameters(), *head.parameters()])
