"""SequenceEstimator and StreamingEstimator: encode once, fuse latents, decode.

Oracles: the dense GP posterior (eq. gp-regression) evaluated in float64 directly from the latents
the network produced, the network run frame by frame (prior ``none``), and the same estimator on a
truncated sequence (causality of ``filter``).
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from torch import nn
from torch.nn import functional as F

from mipstereo import gp
from mipstereo.data import Calibration, GyroStream, Poses, Sequence
from mipstereo.fusion import PRIORS, FusionConfig, SequenceEstimator, StreamingEstimator, prior_inputs


class ToyStereo(nn.Module):
    """A fusable encoder-decoder in a few lines (the protocol of mipstereo.models.protocol)."""

    size_multiple = 8
    name = "toy"

    def __init__(self, channels: int = 6):
        super().__init__()
        self.config = {"channels": channels}
        self.enc = nn.Conv2d(6, channels, 3, stride=8, padding=1)
        self.skip = nn.Conv2d(3, 4, 3, stride=2, padding=1)
        self.dec = nn.Conv2d(channels + 4, 1, 3, padding=1)
        self.encode_calls = 0  # frames encoded, counted

    def encode(self, left, right):
        self.encode_calls += left.shape[0]
        return torch.tanh(self.enc(torch.cat([left, right], 1))), (self.skip(left),)

    def decode(self, latent, skips, multiscale=False):
        (skip,) = skips
        up = F.interpolate(latent, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        half = F.softplus(self.dec(torch.cat([up, skip], 1)))[:, 0]
        return 2 * F.interpolate(half[:, None], scale_factor=2, mode="bilinear", align_corners=False)[:, 0]

    def forward(self, left, right):
        return self.decode(*self.encode(left, right))


def make_sequence(n: int = 7, size=(20, 28), seed: int = 0) -> Sequence:
    """Random images with irregular times, a 200 Hz gyro with rates varying per sample, poses."""
    rng = np.random.default_rng(seed)
    h, w = size
    times = np.cumsum(rng.uniform(0.05, 0.15, n))
    times[3] = times[2]  # a duplicate frame time must work
    t_gyro = np.arange(times[0] - 0.02, times[-1] + 0.02, 0.005)
    omega = rng.normal(0, 0.8, (t_gyro.size, 3))
    from mipstereo.motion import integrate_gyro

    R = integrate_gyro(t_gyro, omega, times)
    p = np.cumsum(rng.normal(0, 0.1, (n, 3)), axis=0)
    calib = Calibration(fx=20.0, fy=20.0, cx=w / 2, cy=h / 2, baseline_m=0.1, width=w, height=h)
    left = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
    right = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
    return Sequence(left, right, times, calib, gyro=GyroStream(t_gyro, omega), poses=Poses(p, R), name="toy")


@pytest.fixture
def model64() -> ToyStereo:
    torch.manual_seed(0)
    return ToyStereo().double()


def dense_reference(y: np.ndarray, distance: np.ndarray, prior: gp.GPPrior) -> np.ndarray:
    """E[Z | Y] = C (C + σ² I)⁻¹ Y in float64 with numpy (eq. gp-regression)."""
    d = torch.as_tensor(distance, dtype=torch.float64)
    C = prior.kernel.double().covariance(d).detach().numpy()  # a product takes [N, N, 2]
    noise = float(prior.noise_var.detach())
    return C @ np.linalg.solve(C + noise * np.eye(len(C)), y)


def distance_matrix(seq: Sequence, prior: str) -> np.ndarray:
    x = prior_inputs(seq, prior)
    if prior == "pose-full":
        return x
    if x.ndim == 1:
        return np.abs(x[:, None] - x[None, :])
    return np.abs(x[:, None, :] - x[None, :, :])


@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.parametrize("prior", [p for p in PRIORS if p != "none"])
def test_smoother_latents_equal_dense_gp_regression(model64, prior, workers):
    seq = make_sequence()
    est = SequenceEstimator(model64, prior=prior, mode="smoother", batch_size=3, keep_latents=True, workers=workers)
    result = est.run(seq)
    expected = dense_reference(result.latents, distance_matrix(seq, prior), est.gp_prior)
    np.testing.assert_allclose(result.fused_latents, expected, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("prior", [p for p in PRIORS if p != "none"])
def test_smoother_output_equals_dense_output(model64, prior):
    seq = make_sequence()
    smooth = SequenceEstimator(model64, prior=prior, mode="smoother").run(seq)
    dense = SequenceEstimator(model64, prior=prior, mode="dense").run(seq)
    np.testing.assert_allclose(smooth.disparity, dense.disparity, rtol=0, atol=1e-6)
    np.testing.assert_allclose(smooth.variance, dense.variance, rtol=1e-8)


@pytest.mark.parametrize("mode", ["smoother", "filter", "fixed-lag", "dense"])
@pytest.mark.parametrize("prior", PRIORS)
def test_encoder_runs_once_per_frame(model64, prior, mode):
    seq = make_sequence()
    model64.encode_calls = 0
    result = SequenceEstimator(model64, prior=prior, mode=mode, lag=2, batch_size=3).run(seq)
    assert model64.encode_calls == len(seq)
    assert result.disparity.shape == (len(seq), *seq.size)
    assert np.all(np.isfinite(result.disparity))
    assert set(result.seconds) == {"encoder", "fusion", "decoder"}


@pytest.mark.parametrize("prior", ["time", "gyro", "time*gyro", "pose", "pose-full"])
def test_filter_is_causal(model64, prior):
    seq = make_sequence(n=7)
    full = SequenceEstimator(model64, prior=prior, mode="filter", batch_size=2).run(seq)
    head = SequenceEstimator(model64, prior=prior, mode="filter", batch_size=2).run(seq[:4])
    np.testing.assert_allclose(full.disparity[:4], head.disparity, rtol=0, atol=1e-10)


@pytest.mark.parametrize("workers, batch_size", [(1, 4), (2, 1), (3, 2)])
@pytest.mark.parametrize("prior", ["time", "gyro"])
def test_filter_latents_equal_causal_dense_posterior(model64, prior, workers, batch_size):
    seq = make_sequence()
    est = SequenceEstimator(model64, prior=prior, mode="filter", keep_latents=True, workers=workers,
                            batch_size=batch_size)
    result = est.run(seq)
    distance = distance_matrix(seq, prior)
    for i in range(len(seq)):
        expected = dense_reference(result.latents[: i + 1], distance[: i + 1, : i + 1], est.gp_prior)[-1]
        np.testing.assert_allclose(result.fused_latents[i], expected, rtol=1e-7, atol=1e-9)


def test_iter_frames_with_workers_yields_in_order_and_leaves_no_thread_when_stopped(model64):
    seq = make_sequence(n=7)
    est = SequenceEstimator(model64, prior="gyro", mode="filter", batch_size=1, workers=2)
    assert [frame.index for frame in est.iter_frames(seq)] == list(range(len(seq)))
    frames = est.iter_frames(seq)
    next(frames)
    frames.close()  # a consumer that stops early
    assert not [t for t in threading.enumerate() if t.name.startswith("network_")]


def test_fixed_lag_spans_filter_and_smoother(model64):
    seq = make_sequence()
    filt = SequenceEstimator(model64, prior="gyro", mode="filter").run(seq)
    lag0 = SequenceEstimator(model64, prior="gyro", mode="fixed-lag", lag=0).run(seq)
    smooth = SequenceEstimator(model64, prior="gyro", mode="smoother").run(seq)
    lag_all = SequenceEstimator(model64, prior="gyro", mode="fixed-lag", lag=len(seq)).run(seq)
    np.testing.assert_allclose(lag0.disparity, filt.disparity, atol=1e-10)
    np.testing.assert_allclose(lag_all.disparity, smooth.disparity, atol=1e-10)


def test_prior_none_equals_network_per_frame(model64):
    seq = make_sequence()
    result = SequenceEstimator(model64, prior="none", batch_size=4).run(seq)
    for i in range(len(seq)):
        left = torch.from_numpy(seq.left[i]).permute(2, 0, 1)[None].double() / 255
        right = torch.from_numpy(seq.right[i]).permute(2, 0, 1)[None].double() / 255
        pad_h, pad_w = -seq.size[0] % 8, -seq.size[1] % 8
        left = F.pad(left, (0, pad_w, 0, pad_h), mode="replicate")
        right = F.pad(right, (0, pad_w, 0, pad_h), mode="replicate")
        with torch.no_grad():
            expected = model64(left, right)[0, : seq.size[0], : seq.size[1]].numpy()
        np.testing.assert_allclose(result.disparity[i], expected, rtol=0, atol=1e-12)


def test_spilling_to_disk_gives_the_same_result(model64, tmp_path):
    seq = make_sequence()
    ram = SequenceEstimator(model64, prior="gyro", mode="smoother").run(seq)
    disk = SequenceEstimator(model64, prior="gyro", mode="smoother", spill_dir=str(tmp_path)).run(seq)
    np.testing.assert_array_equal(ram.disparity, disk.disparity)
    assert list(tmp_path.iterdir()) == []  # the spill folder is cleaned up


def gyro_since_last(seq: Sequence) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per frame, the gyro samples after the previous frame's time, up to its own."""
    t_g, w_g = seq.gyro.t, seq.gyro.omega
    times = np.concatenate([[-np.inf], seq.times])
    return [(t_g[(t_g > times[i]) & (t_g <= times[i + 1])], w_g[(t_g > times[i]) & (t_g <= times[i + 1])])
            for i in range(len(seq))]


@pytest.mark.parametrize("prior", ["none", "time", "gyro", "time*gyro"])
def test_streaming_estimator_equals_filter_mode(model64, prior):
    seq = make_sequence()
    batch = SequenceEstimator(model64, prior=prior, mode="filter").run(seq)
    stream = StreamingEstimator(model64, prior=prior)
    for i, gyro in enumerate(gyro_since_last(seq)):
        out = stream.push(seq.left[i], seq.right[i], seq.times[i], gyro)
        np.testing.assert_allclose(out, batch.disparity[i], rtol=0, atol=1e-8)


def test_both_estimators_take_one_fusion_config_and_refuse_it_beside_loose_keywords(model64):
    seq = make_sequence()
    config = FusionConfig(levels="latent", compensate="none", noise="pixel")
    batch = SequenceEstimator(model64, prior="gyro", mode="filter", fusion=config).run(seq)
    loose = SequenceEstimator(model64, prior="gyro", mode="filter", levels="latent", compensate="none",
                              noise="pixel").run(seq)
    np.testing.assert_array_equal(batch.disparity, loose.disparity)
    stream = StreamingEstimator(model64, prior="gyro", fusion=config)
    for i, gyro in enumerate(gyro_since_last(seq)):
        out = stream.push(seq.left[i], seq.right[i], seq.times[i], gyro)
        np.testing.assert_allclose(out, batch.disparity[i], rtol=0, atol=1e-8)
    with pytest.raises(ValueError, match="fusion=FusionConfig.*noise=, not both"):
        SequenceEstimator(model64, prior="gyro", fusion=config, noise="robust")
    with pytest.raises(ValueError, match="not both"):
        StreamingEstimator(model64, prior="gyro", fusion=config, levels="all")


class SlowDecoder(ToyStereo):
    """ToyStereo whose decode sleeps a varying time, so that two workers finish frames out of order."""

    def decode(self, latent, skips, multiscale=False):
        time.sleep(0.02 * (float(latent.abs().sum()) * 1000 % 3))
        return super().decode(latent, skips, multiscale)


@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.parametrize("prior", ["none", "gyro"])
def test_push_async_equals_filter_mode_in_frame_order(prior, workers):
    torch.manual_seed(0)
    model = SlowDecoder().double()
    seq = make_sequence()
    batch = SequenceEstimator(model, prior=prior, mode="filter", keep_latents=True).run(seq)
    delivered = []
    with StreamingEstimator(model, prior=prior, workers=workers) as stream:
        futures = []
        for i, gyro in enumerate(gyro_since_last(seq)):
            futures.append(stream.push_async(seq.left[i], seq.right[i], seq.times[i], gyro))
            futures[-1].add_done_callback(lambda done: delivered.append(done.result().index))
        frames = [future.result() for future in futures]
        stream.wait()
        assert stream.in_flight == 0
    assert delivered == list(range(len(seq)))  # callbacks in frame order, although decodes finish out of order
    assert [frame.index for frame in frames] == list(range(len(seq)))
    np.testing.assert_allclose(np.stack([f.disparity for f in frames]), batch.disparity, rtol=0, atol=1e-8)
    np.testing.assert_allclose([f.variance for f in frames], batch.variance, rtol=1e-10)  # per frame, not the last
    np.testing.assert_allclose([f.noise_var for f in frames], batch.noise_var, rtol=1e-10)
    assert not [t for t in threading.enumerate() if t.name.startswith(("network_", "fusion_"))]


class DecodeDelays(ToyStereo):
    """ToyStereo whose decode of frame k (counted in call order) sleeps delays[k] s."""

    def __init__(self, delays):
        super().__init__()
        self.delays, self.calls = list(delays), 0

    def decode(self, latent, skips, multiscale=False):
        k, self.calls = self.calls, self.calls + 1
        time.sleep(self.delays[k] if k < len(self.delays) else 0.0)
        return super().decode(latent, skips, multiscale)


def test_push_async_callbacks_stay_in_frame_order_when_one_is_slow():
    """Frame 1 is ready first, frame 0 next, and frame 2 while frame 0's (slow) callback still runs."""
    torch.manual_seed(0)
    model = DecodeDelays([0.3, 0.0, 0.4, 0.0]).double()
    seq = make_sequence(n=4)
    order = []

    def slow(done):
        time.sleep(0.5 if done.result().index == 0 else 0.0)
        order.append(done.result().index)

    with StreamingEstimator(model, prior="gyro", workers=2) as stream:
        for i, gyro in enumerate(gyro_since_last(seq)):
            stream.push_async(seq.left[i], seq.right[i], seq.times[i], gyro).add_done_callback(slow)
        stream.wait()
    time.sleep(0.1)  # the last callbacks run just after the futures are done
    assert order == [0, 1, 2, 3]


def test_push_async_failures_do_not_hold_up_later_frames(model64, monkeypatch):
    seq = make_sequence()
    gyro = gyro_since_last(seq)
    stream = StreamingEstimator(model64, prior="gyro", workers=2)  # closed only if nothing hangs
    first = stream.push_async(seq.left[0], seq.right[0], seq.times[0], gyro[0])
    assert not first.cancel()  # running from the start: every future gets its result
    with pytest.raises(ValueError):  # a ragged image fails at once, before the frame counts
        stream.push_async([[1, 2], [3]], seq.right[1], seq.times[1], gyro[1])
    fuse = stream._fuse

    def failing_fuse(latent, skips, x, rotation):
        failing_fuse.calls += 1
        if failing_fuse.calls == 1:  # the frame pushed next
            raise FloatingPointError("fusion failed")
        return fuse(latent, skips, x, rotation)

    first.result(timeout=10)
    failing_fuse.calls = 0
    monkeypatch.setattr(stream, "_fuse", failing_fuse)
    bad = stream.push_async(seq.left[1], seq.right[1], seq.times[1], gyro[1])

    def refuse(*args):
        raise RuntimeError("cannot schedule new futures after shutdown")

    stream._fusion_thread.submit = refuse  # as at interpreter shutdown
    with pytest.raises(RuntimeError, match="cannot schedule"):  # raised here, and its ticket is filled
        stream.push_async(seq.left[2], seq.right[2], seq.times[2], gyro[2])
    del stream._fusion_thread.submit
    last = stream.push_async(seq.left[3], seq.right[3], seq.times[3], gyro[3])
    with pytest.raises(FloatingPointError, match="fusion failed"):
        bad.result(timeout=10)
    assert stream.wait(timeout=10)  # nothing is held up behind the failed frames
    assert first.result().index == 0 and last.result().index == 3 and stream.in_flight == 0
    stream.close()


def test_push_async_copies_the_images(model64):
    seq = make_sequence()
    batch = SequenceEstimator(model64, prior="gyro", mode="filter").run(seq)
    left, right = np.empty_like(seq.left[0]), np.empty_like(seq.right[0])  # one buffer, as a camera driver
    with StreamingEstimator(model64, prior="gyro", workers=2) as stream:
        futures = []
        for i, gyro in enumerate(gyro_since_last(seq)):
            left[:], right[:] = seq.left[i], seq.right[i]
            futures.append(stream.push_async(left, right, seq.times[i], gyro))
        out = np.stack([future.result().disparity for future in futures])
    np.testing.assert_allclose(out, batch.disparity, rtol=0, atol=1e-8)


def test_push_and_push_async_mix_in_frame_order(model64):
    seq = make_sequence()
    batch = SequenceEstimator(model64, prior="gyro", mode="filter").run(seq)
    with StreamingEstimator(model64, prior="gyro", workers=2) as stream:
        out = []
        for i, gyro in enumerate(gyro_since_last(seq)):
            args = (seq.left[i], seq.right[i], seq.times[i], gyro)
            out.append(stream.push(*args) if i % 3 == 2 else stream.push_async(*args))
        stream.wait()
        assert stream.variance > 0
        out = [o if isinstance(o, np.ndarray) else o.result() for o in out]
        assert [o.index for o in out if not isinstance(o, np.ndarray)] == [i for i in range(len(seq)) if i % 3 != 2]
        stream.reset()  # after a reset the frames count from 0 again, and equal a fresh estimator's
        again = [stream.push_async(seq.left[i], seq.right[i], seq.times[i], gyro).result()
                 for i, gyro in enumerate(gyro_since_last(seq))]
    out = [o if isinstance(o, np.ndarray) else o.disparity for o in out]
    np.testing.assert_allclose(np.stack(out), batch.disparity, rtol=0, atol=1e-8)
    assert [f.index for f in again] == list(range(len(seq)))
    np.testing.assert_allclose(np.stack([f.disparity for f in again]), batch.disparity, rtol=0, atol=1e-8)


def test_workers_leave_new_threads_the_callers_torch_thread_count(model64):
    seq = make_sequence()
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        SequenceEstimator(model64, prior="gyro", mode="smoother", workers=2).run(seq)
        with StreamingEstimator(model64, prior="gyro", workers=2) as stream:
            stream.push_async(seq.left[0], seq.right[0], seq.times[0], gyro_since_last(seq)[0]).result()
        seen = []
        thread = threading.Thread(target=lambda: seen.append(torch.get_num_threads()))
        thread.start()
        thread.join()
        assert seen == [2] and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_push_async_errors(model64):
    seq = make_sequence()
    gyro = gyro_since_last(seq)
    with StreamingEstimator(model64, prior="gyro", workers=2) as stream:
        with pytest.raises(ValueError, match="needs gyro samples at or before the first frame"):
            stream.push_async(seq.left[0], seq.right[0], seq.times[0])  # raised at once
        stream.push_async(seq.left[0], seq.right[0], seq.times[0], gyro[0])
        with pytest.raises(ValueError, match="before the previous frame's"):
            stream.push_async(seq.left[1], seq.right[1], seq.times[0] - 1.0, gyro[1])
        bad = stream.push_async(seq.left[1], seq.right[1][:, :-8], seq.times[1], gyro[1])  # views differ in size
        with pytest.raises(RuntimeError, match="Sizes of tensors must match"):  # the network's error, from result()
            bad.result()
        frame = stream.push_async(seq.left[2], seq.right[2], seq.times[2], gyro[2]).result()
        assert frame.index == 2 and np.all(np.isfinite(frame.disparity))


def test_float32_run_on_available_device(device):
    torch.manual_seed(0)
    model = ToyStereo().to(device)
    seq = make_sequence()
    result = SequenceEstimator(model, prior="gyro", mode="smoother").run(seq)
    assert result.disparity.dtype == np.float32 and np.all(np.isfinite(result.disparity))


def test_gyro_prior_without_gyro_is_a_clear_error(model64):
    seq = make_sequence()
    seq.gyro = None
    with pytest.raises(ValueError, match="gyroscope"):
        SequenceEstimator(model64, prior="gyro").run(seq)


@pytest.mark.parametrize("kwargs, match", [({"prior": "lidar"}, "unknown prior"),
                                           ({"mode": "batch"}, "unknown mode"),
                                           ({"mode": "fixed-lag"}, "lag"),
                                           ({"workers": 0}, "workers must be an integer >= 1, got 0")])
def test_bad_arguments_are_clear_errors(model64, kwargs, match):
    with pytest.raises(ValueError, match=match):
        SequenceEstimator(model64, **kwargs)


def test_rotation_distance_input_matches_scipy(model64):
    """The gyro prior's input is the cumulative geodesic-chord distance of the true rotations."""
    seq = make_sequence()
    s = prior_inputs(seq, "gyro")
    rel = Rotation.from_matrix(seq.poses.R[:-1]).inv() * Rotation.from_matrix(seq.poses.R[1:])
    steps = np.sqrt(2 - 2 * np.cos(rel.magnitude()))  # tr(I - R) = 3 - (1 + 2 cos θ)
    np.testing.assert_allclose(s, np.concatenate([[0], np.cumsum(steps)]), atol=1e-9)


# -- levels, compensation and per-frame noise through the estimators ----------------------------------


def tiny_dispnetc():
    from mipstereo.models import DispNetC

    torch.manual_seed(0)
    return DispNetC(width=0.125, max_displacement=4).double()


CONFIGS = [dict(levels="all", compensate="rotation", noise="robust"),
           dict(levels="all", compensate="rotation", noise="pixel"),
           dict(levels=("latent", "conv2", "conv1"), compensate="none", noise="robust"),
           dict(levels="all", compensate="rotation", noise="fixed")]


@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: "-".join(str(v) for v in c.values()))
def test_streaming_and_offline_causal_paths_agree(config, workers):
    net = tiny_dispnetc()
    seq = make_sequence(n=5, size=(64, 128), seed=3)
    offline = SequenceEstimator(net, "gyro", "filter", workers=workers, batch_size=2, **config)
    encoded = offline.encode(seq)
    from_store = offline.decode_encoded(seq, encoded)
    encoded.close()
    one_pass = offline.run(seq)
    with StreamingEstimator(net, "gyro", K=seq.calib.K, workers=workers, **config) as stream:
        push = stream.push if workers == 1 else stream.push_async  # 2 workers: the pipelined live path
        pushed = [push(seq.left[i], seq.right[i], seq.times[i], gyro) for i, gyro in enumerate(gyro_since_last(seq))]
        pushed = [p if isinstance(p, np.ndarray) else p.result().disparity for p in pushed]
    np.testing.assert_allclose(one_pass.disparity, from_store.disparity, atol=1e-6, rtol=0)
    np.testing.assert_allclose(np.stack(pushed), from_store.disparity, atol=1e-6, rtol=0)
    np.testing.assert_allclose(one_pass.noise_var, from_store.noise_var, rtol=1e-9)


def test_all_levels_fuse_every_declared_skip():
    net = tiny_dispnetc()
    seq = make_sequence(n=4, size=(64, 128))
    latent_only = SequenceEstimator(net, "time", "smoother", levels="latent").run(seq)
    every = SequenceEstimator(net, "time", "smoother").run(seq)  # every level: the library's default
    assert set(every.level_variance) == set(net.fusion_levels)
    assert set(latent_only.level_variance) == {"conv6b"}
    assert np.abs(every.disparity - latent_only.disparity).max() > 1e-6


def test_a_level_set_without_the_latent_is_refused_and_the_latent_is_read_first():
    net = tiny_dispnetc()
    skip = next(name for name in net.fusion_levels if name != "conv6b")
    with pytest.raises(ValueError, match=f"leave out the latent 'conv6b'.*conv6b, {skip}"):
        SequenceEstimator(net, "time", levels=(skip,))
    seq = make_sequence(n=4, size=(64, 128))
    listed_first = SequenceEstimator(net, "time", "smoother", levels=(skip, "conv6b")).run(seq)
    latent_first = SequenceEstimator(net, "time", "smoother", levels=("conv6b", skip)).run(seq)
    assert list(listed_first.level_variance) == ["conv6b", skip]
    np.testing.assert_array_equal(listed_first.disparity, latent_first.disparity)


def test_estimator_restores_the_callers_training_mode():
    net = tiny_dispnetc().train()
    SequenceEstimator(net, "time", "smoother", levels="all").run(make_sequence(n=4, size=(64, 128)))
    assert net.training


def test_unknown_level_and_learned_noise_without_heads_are_clear_errors():
    net = tiny_dispnetc()
    with pytest.raises(ValueError, match="unknown level.*conv9.*conv6b"):
        SequenceEstimator(net, "time", levels=("conv9",))
    with pytest.raises(ValueError, match="noise 'learned' needs trained noise heads"):
        SequenceEstimator(net, "time", noise="learned")
    with pytest.raises(ValueError, match="compensate 'rotation' needs a gyroscope stream or poses"):
        seq = make_sequence(n=4, size=(64, 128))
        SequenceEstimator(net, "time", compensate="rotation").run(
            Sequence(seq.left, seq.right, seq.times, seq.calib, name="bare"))


class FailingOnThirdBatch(ToyStereo):
    """ToyStereo whose encoder fails on a batch that holds a white left view."""

    def encode(self, left, right):
        if bool((left.flatten(1).amin(dim=1) == 1).any()):
            raise RuntimeError("unreadable frame")
        return super().encode(left, right)


@pytest.mark.parametrize("mode", ["filter", "smoother"])
def test_a_failing_batch_with_workers_raises_and_leaves_no_thread(mode):
    torch.manual_seed(0)
    model = FailingOnThirdBatch().double().train()
    seq = make_sequence()
    seq.left = np.asarray(seq.left).copy()
    seq.left[4:] = 255  # the third batch of 2 fails, while the workers run others
    with pytest.raises(RuntimeError, match="unreadable frame"):
        SequenceEstimator(model, prior="gyro", mode=mode, batch_size=2, workers=2).run(seq)
    assert model.training  # the caller's mode is restored
    assert not [t for t in threading.enumerate() if t.name.startswith("network_")]
