"""Warm start of an iterative decoder in the causal path (mipstereo.fusion.warm_start), on tiny random RAFTs."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
import torch

from mipstereo import models
from mipstereo.cli import main
from mipstereo.data import folder, synthetic
from mipstereo.fusion import SequenceEstimator, StreamingEstimator, WarmStart
from mipstereo.fusion.compensation import level_intrinsics
from mipstereo.fusion.warm_start import WarmStarter, checked_warm_start, move_disparity, rotate_disparity
from mipstereo.models.protocol import warm_start_stride_of

SIZE = (64, 128)  # a multiple of the realtime model's 32


def tiny_raft(seed: int = 0, iters: int = 2) -> torch.nn.Module:
    torch.manual_seed(seed)
    return models.build("raft-stereo-realtime", hidden_dims=[16], encoder_width=0.125, iters=iters,
                        context_norm="instance").eval()


def gyro_since_last(seq) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per frame, the gyro samples after the previous frame's time, up to its own."""
    t_g, w_g = seq.gyro.t, seq.gyro.omega
    times = np.concatenate([[-np.inf], seq.times])
    return [(t_g[(t_g > times[i]) & (t_g <= times[i + 1])], w_g[(t_g > times[i]) & (t_g <= times[i + 1])])
            for i in range(len(seq))]


def codes(model, seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    left, right = (torch.rand(1, 3, *SIZE, generator=generator) for _ in range(2))
    with torch.no_grad():
        return model.encode(left, right)


def test_raft_declares_its_warm_start_and_others_do_not():
    assert warm_start_stride_of(tiny_raft()) == 8
    assert warm_start_stride_of(models.build("raft-stereo")) == 4
    assert warm_start_stride_of(models.build("dispnetc", width=0.0625, max_displacement=8)) is None
    with pytest.raises(ValueError, match="no iterative decoder"):
        checked_warm_start(models.build("stereonet"), True, None)
    with pytest.raises(ValueError, match="no iterative decoder"):
        checked_warm_start(models.build("stereonet"), None, 3)
    with pytest.raises(ValueError, match="iters must be an integer >= 1"):
        checked_warm_start(tiny_raft(), None, 0)
    assert checked_warm_start(tiny_raft(), "state", 3) == (WarmStart.STATE, 3)


@pytest.mark.parametrize("kind", ["disparity", "state"])
def test_zero_motion_and_a_zero_init_are_the_cold_start_exactly(kind):
    model = tiny_raft()
    latent, skips = codes(model)
    with torch.no_grad():
        cold = model.decode(latent, skips)
        warm = WarmStarter(model, kind, K=np.array([[100.0, 0, 64], [0, 100.0, 32], [0, 0, 1]]), fx_baseline=10.0)
        # the previous frame: zero disparity and, as state, the frame's own initial GRU states
        warm.record({"disparity": torch.zeros(1, 8, 16), "hidden0": skips["hidden0"], "hidden1": skips["hidden1"]})
        for motion in (None, (np.eye(3), None), (np.eye(3), np.zeros(3))):
            init, started = warm.start(motion, dict(skips))
            assert torch.equal(init, torch.zeros(8, 16))
            assert torch.equal(model.decode(latent, started, init_disparity=init[None]), cold)


def test_a_carried_state_of_a_static_scene_continues_the_iterations():
    """Same frame again, no motion: m cold iterations, then k warm ones from their final state = m + k cold."""
    model = tiny_raft(seed=3)
    latent, skips = codes(model, seed=1)
    warm = WarmStarter(model, "state", K=None)
    with torch.no_grad():
        first, state = model.decode(latent, skips, iters=3, return_state=True)
        warm.record(state)
        init, started = warm.start(None, dict(skips))
        continued = model.decode(latent, started, iters=2, init_disparity=init[None])
        reference = model.decode(latent, skips, iters=5)
        assert not torch.allclose(first, reference, atol=1e-3)  # the iterations do move the estimate
        torch.testing.assert_close(continued, reference, atol=1e-5, rtol=0)
        # without the state (disparity only) the GRU restarts: not the continued iteration
        only_disparity = WarmStarter(model, "disparity", K=None)
        only_disparity.record(state)
        init, started = only_disparity.start(None, dict(skips))
        assert not torch.allclose(model.decode(latent, started, iters=2, init_disparity=init[None]), reference,
                                  atol=1e-3)


def test_the_rotated_init_is_opencv_warp_perspective_of_the_homography():
    h, w = 24, 40
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    previous = 5.0 + 0.3 * xs + 0.2 * ys + 2.0 * np.sin(xs / 6.0) * np.cos(ys / 5.0)  # smooth, gradient < 1 px/px
    K_s = level_intrinsics(np.array([[400.0, 0, 159.5], [0, 400.0, 95.5], [0, 0, 1]]), 8)
    R, _ = cv2.Rodrigues(np.array([0.01, -0.03, 0.02]))
    ours = rotate_disparity(torch.as_tensor(previous), R, K_s).numpy()
    H = K_s @ R @ np.linalg.inv(K_s)  # target pixel -> source pixel
    reference = cv2.warpPerspective(previous, H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    source = H @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    u, v = (source[:2] / source[2]).reshape(2, h, w)
    interior = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    outside = (u < -0.5) | (u > w - 0.5) | (v < -0.5) | (v > h - 0.5)
    assert interior.mean() > 0.5 and outside.any()
    np.testing.assert_allclose(ours[interior], reference[interior], atol=0.05)  # OpenCV's 1/32 px weights
    assert np.all(ours[outside] == 0)  # no source: cold


def test_the_moved_init_of_a_plane_approached_is_its_nearer_disparity():
    h, w, depth, forward, fx_baseline = 16, 32, 10.0, 1.0, 40.0
    K_s = level_intrinsics(np.array([[200.0, 0, 127.5], [0, 200.0, 63.5], [0, 0, 1]]), 8)
    previous = torch.full((h, w), fx_baseline / depth, dtype=torch.float64)
    moved = move_disparity(previous, np.eye(3), np.array([0.0, 0.0, forward]), K_s, fx_baseline).numpy()
    # X_prev = X_t + t: the camera moved 1 m forward, the plane is 9 m away; the view magnifies about the centre
    np.testing.assert_allclose(moved[4:-4, 8:-8], fx_baseline / (depth - forward), rtol=1e-12)
    sideways = move_disparity(previous, np.eye(3), np.array([depth / K_s[0, 0], 0.0, 0.0]), K_s, fx_baseline).numpy()
    # one grid pixel to the right: the view shifts one pixel left; the last column, with no source, takes its
    # neighbours'
    np.testing.assert_allclose(sideways, fx_baseline / depth, rtol=1e-12)


@pytest.fixture(scope="module")
def sequence():
    return synthetic.render("handheld", 6, size=SIZE, seed=5)


def test_a_warm_start_is_causal(sequence):
    model = tiny_raft(seed=1)
    other = synthetic.render("driving", 6, size=SIZE, seed=6)
    changed = dataclasses.replace(sequence, left=np.concatenate([np.asarray(sequence.left[:4]), other.left[4:]]),
                                  right=np.concatenate([np.asarray(sequence.right[:4]), other.right[4:]]))
    outputs = [SequenceEstimator(model, "gyro", "filter", batch_size=2, warm_start="state", compensate="rotation",
                                 iters=1).run(seq).disparity for seq in (sequence, changed)]
    np.testing.assert_array_equal(outputs[0][:4], outputs[1][:4])
    assert not np.allclose(outputs[0][4:], outputs[1][4:])


@pytest.mark.parametrize("kind, prior", [("disparity", "gyro"), ("state", "gyro"), ("state", "none")])
def test_warm_frames_start_from_the_previous_frame_and_streaming_agrees(sequence, kind, prior):
    model = tiny_raft(seed=2)
    cold = SequenceEstimator(model, prior, "filter", batch_size=1, iters=1, warm_start=False).run(sequence)
    warm = SequenceEstimator(model, prior, "filter", batch_size=3, iters=1, warm_start=kind).run(sequence)
    # frame 0 has no previous frame (batches of 3 and 1 frames through the encoder: float32 rounding)
    np.testing.assert_allclose(warm.disparity[0], cold.disparity[0], atol=1e-5, rtol=0)
    assert not np.allclose(warm.disparity[1:], cold.disparity[1:], atol=1e-3)
    with StreamingEstimator(model, prior, K=sequence.calib.K, iters=1, warm_start=kind, workers=2) as stream:
        pushed = [stream.push_async(sequence.left[i], sequence.right[i], sequence.times[i], gyro)
                  for i, gyro in enumerate(gyro_since_last(sequence))]
        pushed = np.stack([p.result().disparity for p in pushed])
    np.testing.assert_allclose(pushed, warm.disparity, atol=1e-4, rtol=0)


@pytest.mark.parametrize("prior", ["none", "time"])
def test_a_streaming_full_motion_warm_start_takes_the_pushed_poses_as_iter_frames_does(sequence, prior):
    """compensate "motion": the streaming warm start moves the previous frame by the pushed poses' full motion,
    as iter_frames does by the sequence's (sequence_motion); the rotation alone gives other frames."""
    model = tiny_raft(seed=3)
    motion = SequenceEstimator(model, prior, "filter", batch_size=2, iters=1, warm_start="state",
                               compensate="motion").run(sequence).disparity
    rotation = SequenceEstimator(model, prior, "filter", batch_size=2, iters=1, warm_start="state",
                                 compensate="rotation").run(sequence).disparity
    with StreamingEstimator(model, prior, K=sequence.calib.K, baseline_m=sequence.calib.baseline_m, iters=1,
                            warm_start="state", compensate="motion", workers=2) as stream:
        pushed = [stream.push_async(sequence.left[i], sequence.right[i], sequence.times[i], gyro,
                                    pose=(sequence.poses.R[i], sequence.poses.p[i]))
                  for i, gyro in enumerate(gyro_since_last(sequence))]
        pushed = np.stack([p.result().disparity for p in pushed])
    np.testing.assert_allclose(pushed, motion, atol=1e-4, rtol=0)
    assert not np.allclose(motion[1:], rotation[1:], atol=1e-3)


def test_a_warm_start_outside_the_causal_path_or_for_a_network_without_one_is_refused(sequence):
    with pytest.raises(ValueError, match="causal path"):
        SequenceEstimator(tiny_raft(), "gyro", "smoother", warm_start=True)
    assert SequenceEstimator(tiny_raft(), "gyro", "smoother").warm_start is WarmStart.OFF
    with pytest.raises(ValueError, match="no iterative decoder"):
        SequenceEstimator(models.build("dispnetc", width=0.0625, max_displacement=8), "gyro", warm_start="state")
    with pytest.raises(ValueError, match="unknown warm start 'hot'"):
        SequenceEstimator(tiny_raft(), "gyro", warm_start="hot")


@pytest.fixture(scope="module")
def cli_setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("warm")
    raft = models.save_checkpoint(root / "raft.pt", tiny_raft(seed=4))
    seq_dir = folder.save(synthetic.render("handheld", 4, size=SIZE, seed=7), root / "seq")
    return raft, seq_dir


def test_infer_warm_start_and_iters_flags(cli_setup, checkpoint, tmp_path, capsys):
    raft, seq_dir = cli_setup
    out = tmp_path / "out"
    assert main(["infer", str(seq_dir), "--model", str(raft), "--warm-start", "--iters", "1", "--out", str(out),
                 "--no-video", "--no-previews", "--depth", "npy"]) == 0
    seq = folder.load(seq_dir)
    expected = SequenceEstimator(models.load(raft), "gyro", "filter", iters=1, warm_start="state").run(seq).disparity
    depth = np.load(out / "depth" / "000003.npy")
    valid = expected[3] > 0
    np.testing.assert_allclose(depth[valid], seq.calib.fx * seq.calib.baseline_m / expected[3][valid], rtol=1e-5)
    assert main(["infer", str(seq_dir), "--model", str(checkpoint), "--warm-start", "--out", str(tmp_path / "b")]) != 0
    assert "no iterative decoder" in capsys.readouterr().err
    assert main(["infer", str(seq_dir), "--model", str(checkpoint), "--no-warm-start", "--no-video", "--no-previews",
                 "--out", str(tmp_path / "c")]) == 0
    with pytest.raises(SystemExit):
        main(["infer", str(seq_dir), "--model", str(raft), "--iters", "0", "--out", str(tmp_path / "d")])
    with pytest.raises(SystemExit):
        main(["infer", str(seq_dir), "--model", str(raft), "--warm-start", "hot", "--out", str(tmp_path / "e")])


class FailingOnce(torch.nn.Module):
    """A tiny RAFT whose decode fails on its third call only (a transient fault: an out-of-memory, say)."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model, self.calls = model, 0
        self.name, self.warm_start_stride = model.name, model.warm_start_stride
        self.fusion_levels, self.size_multiple = model.fusion_levels, model.size_multiple

    def encode(self, left, right):
        return self.model.encode(left, right)

    def decode(self, *args, **kwargs):
        self.calls += 1
        if self.calls == 3:
            raise RuntimeError("transient decoder fault")
        return self.model.decode(*args, **kwargs)


def test_a_failed_warm_decode_fails_its_frame_only_and_the_next_starts_cold(sequence):
    model = tiny_raft(seed=4)
    with StreamingEstimator(FailingOnce(model), "none", iters=1, warm_start="state", workers=2) as stream:
        pushed = [stream.push_async(sequence.left[i], sequence.right[i], sequence.times[i]) for i in range(5)]
        with pytest.raises(RuntimeError, match="transient"):
            pushed[2].result()
        after = [pushed[i].result().disparity for i in (3, 4)]
    # frame 3 starts cold (nothing carried across the failure), then frame 4 warm from frame 3, as a
    # fresh warm-started stream pushed frames 3 and 4 alone
    with StreamingEstimator(model, "none", iters=1, warm_start="state") as fresh:
        expected = [fresh.push(sequence.left[i], sequence.right[i], sequence.times[i]) for i in (3, 4)]
    np.testing.assert_allclose(np.stack(after), np.stack(expected), atol=1e-5, rtol=0)


def test_a_warm_start_turns_with_the_gyro_only_where_its_samples_cover_the_frames(sequence):
    """prior "time" reads no gyro: samples that start after the first frame make the warm start stay in place
    for that frame instead of failing."""
    model = tiny_raft(seed=5)
    gyro = gyro_since_last(sequence)
    late = [(np.empty(0), np.empty((0, 3)))] + gyro[2:3] + gyro[3:]  # nothing up to frame 1, then from frame 2
    with StreamingEstimator(model, "time", K=sequence.calib.K, iters=1, warm_start="state") as stream:
        outputs = [stream.push(sequence.left[i], sequence.right[i], sequence.times[i], late[i] if i else None)
                   for i in range(4)]
    assert all(np.isfinite(out).all() for out in outputs)
