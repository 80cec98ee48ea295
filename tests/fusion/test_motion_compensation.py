"""Full-motion compensation (compensate="motion") against references written out here.

The geometry is checked against a scene whose image motion is known by construction: a
fronto-parallel plane at depth Z seen by a camera translating along x by k Z / f_s per frame moves
every point by exactly k pixels of a level of focal length f_s, so fusing with compensation must
equal fusing the field shifted back into frame 0's grid (the pre-aligned field) along every track
that stays in view; a point behind a nearer surface in the previous frame must restart.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_estimators import gyro_since_last, make_sequence, tiny_dispnetc

from mipstereo import gp
from mipstereo.data.sequence import Sequence
from mipstereo.fusion import SequenceEstimator, StreamingEstimator, engine
from mipstereo.fusion.compensation import level_depth, level_intrinsics, level_motion_warps, motion_grid
from mipstereo.fusion.engine import fuse_offline

K = np.array([[40.0, 0.0, 19.5], [0.0, 40.0, 11.5], [0.0, 0.0, 1.0]])  # a 40 x 24 image
STRIDE, H, W, N, DEPTH_M = 4, 6, 10, 5, 2.0


def make_prior() -> gp.GPPrior:
    return gp.GPPrior.from_dict({"kernel": "matern32", "magnitude": 1.7, "lengthscale": 0.8,
                                 "noise_var": 0.25}).double()


def test_zero_motion_samples_every_pixel_at_itself():
    depth = np.full((H, W), DEPTH_M)
    grid, inside, scale = motion_grid(depth, depth, np.eye(3), np.zeros(3), level_intrinsics(K, STRIDE),
                                      torch.device("cpu"), torch.float64)
    u = (grid[0, ..., 0].numpy() + 1.0) * W / 2 - 0.5  # back from grid_sample coordinates
    v = (grid[0, ..., 1].numpy() + 1.0) * H / 2 - 0.5
    ys, xs = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    np.testing.assert_allclose(u, xs, atol=1e-12)
    np.testing.assert_allclose(v, ys, atol=1e-12)
    assert inside.all() and (scale == 1.0).all()


@pytest.mark.parametrize("mode", ["filter", "smoother", "fixed-lag"])
def test_zero_motion_with_motion_warps_equals_no_compensation(mode):
    depth = np.full((H, W), DEPTH_M)
    identity = motion_grid(depth, depth, np.eye(3), np.zeros(3), level_intrinsics(K, STRIDE),
                           torch.device("cpu"), torch.float64)[:2]
    warps = {"l": type(level_motion_warps(np.stack([depth] * 2), np.stack([np.eye(3)] * 2), np.zeros((2, 3)), K,
                                          STRIDE, torch.device("cpu"), torch.float64))(
        [None, *[identity] * (N - 1)], [*[identity] * (N - 1), None])}
    y = torch.randn(N, 2, H, W, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    inputs = torch.as_tensor(np.cumsum(np.full(N, 0.2)))
    with torch.no_grad():
        compensated = fuse_offline({"l": y}, inputs, {"l": make_prior()}, mode, lag=2, warps=warps)["l"]
        plain = fuse_offline({"l": y}, inputs, {"l": make_prior()}, mode, lag=2)["l"]
    torch.testing.assert_close(compensated.mean, plain.mean, atol=1e-12, rtol=0)


def test_a_translation_over_a_plane_moves_every_pixel_by_the_known_shift():
    k = 2
    fx_s = level_intrinsics(K, STRIDE)[0, 0]
    t = np.array([k * DEPTH_M / fx_s, 0.0, 0.0])  # X_src = X_tgt + t: target pixel u sees source u + k
    depth = np.full((H, W), DEPTH_M)
    grid, inside, _ = motion_grid(depth, depth, np.eye(3), t, level_intrinsics(K, STRIDE), torch.device("cpu"),
                                  torch.float64)
    u = (grid[0, ..., 0].numpy() + 1.0) * W / 2 - 0.5
    ys, xs = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    np.testing.assert_allclose(u, xs + k, atol=1e-9)
    np.testing.assert_array_equal(inside.numpy(), xs + k <= W - 1)


@pytest.mark.parametrize("mode", ["filter", "smoother", "fixed-lag"])
def test_a_field_moved_by_a_known_pose_over_a_known_depth_fuses_like_the_prealigned_field(mode):
    """Frame t sees world column c = j + t at its pixel j (k = 1): compensation must fuse each column's
    track as a plain GP over the frames, where the track stayed in view throughout."""
    fx_s = level_intrinsics(K, STRIDE)[0, 0]
    step = np.array([DEPTH_M / fx_s, 0.0, 0.0])
    positions = np.stack([t * step for t in range(N)])  # camera-to-world: p_t = p_{t-1} + t_x
    rotations = np.stack([np.eye(3)] * N)
    depths = np.full((N, H, W), DEPTH_M)
    warps = {"l": level_motion_warps(depths, rotations, positions, K, STRIDE, torch.device("cpu"), torch.float64)}
    gen = torch.Generator().manual_seed(1)
    scene = torch.randn(2, H, W + N - 1, generator=gen, dtype=torch.float64)
    observed = torch.stack([scene[..., t:t + W] for t in range(N)])
    observed = observed + 0.3 * torch.randn(observed.shape, generator=gen, dtype=torch.float64)
    aligned = torch.zeros(N, 2, H, W + N - 1, dtype=torch.float64)  # frame 0's grid, widened
    for t in range(N):
        aligned[t, ..., t:t + W] = observed[t]
    inputs = torch.as_tensor(np.cumsum(np.full(N, 0.2)))
    with torch.no_grad():
        compensated = fuse_offline({"l": observed}, inputs, {"l": make_prior()}, mode, lag=2, warps=warps)["l"]
        reference = fuse_offline({"l": aligned}, inputs, {"l": make_prior()}, mode, lag=2)["l"]
    always_seen = range(N - 1, W)  # world columns in view in every frame
    for t in range(N):
        for c in always_seen:
            torch.testing.assert_close(compensated.mean[t, ..., c - t], reference.mean[t, ..., c], atol=1e-9, rtol=0)


def test_a_point_hidden_behind_a_nearer_surface_in_the_previous_frame_restarts():
    """Background at 4 m; in the source frame a near card at 1 m covers columns 3-5: the target pixels
    that project there were hidden, and only they restart."""
    K_s = level_intrinsics(K, STRIDE)
    target = np.full((H, W), 4.0)
    source = np.full((H, W), 4.0)
    source[:, 3:6] = 1.0
    _, inside, _ = motion_grid(target, source, np.eye(3), np.zeros(3), K_s, torch.device("cpu"), torch.float64)
    expected = np.ones((H, W), bool)
    expected[:, 3:6] = False
    np.testing.assert_array_equal(inside.numpy(), expected)
    _, seen_in_front, _ = motion_grid(source, target, np.eye(3), np.zeros(3), K_s, torch.device("cpu"),
                                      torch.float64)
    assert seen_in_front.all()  # a nearer point in front of the old background is not hidden


def test_level_depth_averages_the_disparity_of_each_cell():
    disparity = np.arange(8 * 12, dtype=np.float64).reshape(8, 12) + 1.0
    depth = level_depth(disparity, fx_baseline=6.0, stride=4, height=2, width=3)
    cell = disparity[4:8, 8:12].mean()
    assert depth.shape == (2, 3)
    np.testing.assert_allclose(depth[1, 2], 6.0 / cell)
    disparity[:4, :4] = 0.0
    assert level_depth(disparity, 6.0, 4, 2, 3)[0, 0] == 0.0  # no valid disparity: unknown depth


def test_the_estimator_fuses_with_motion_causally_and_names_what_is_missing():
    net = tiny_dispnetc()
    seq = make_sequence(n=6, size=(64, 128), seed=2)
    est = SequenceEstimator(net, "time", "filter", compensate="motion", noise="fixed")
    out = est.run(seq).disparity
    changed = Sequence(seq.left.copy(), seq.right.copy(), seq.times, seq.calib, gyro=seq.gyro, poses=seq.poses,
                       name=seq.name)
    changed.left[4:] = 255 - changed.left[4:]
    np.testing.assert_array_equal(est.run(changed).disparity[:4], out[:4])
    assert not np.allclose(est.run(changed).disparity[4:], out[4:])
    none = SequenceEstimator(net, "time", "filter", compensate="none", noise="fixed").run(seq).disparity
    assert not np.allclose(out[1:], none[1:])  # the camera moved: the warps changed the fusion
    no_poses = Sequence(seq.left, seq.right, seq.times, seq.calib, gyro=seq.gyro, name=seq.name)
    with pytest.raises(ValueError, match="compensate 'motion' needs camera poses"):
        est.run(no_poses)


def test_a_cost_volume_moved_towards_the_camera_shifts_its_disparity_axis():
    """The camera advances 0.5 m towards a plane 2.5 m away: the pixel at the principal point stays put, and
    its disparity grows by 2.5 / 2.0, so the moved cost profile at hypothesis c is the old one at
    c · 2.0 / 2.5 (NumPy's linear interpolation); a level without a disparity axis keeps its channels."""
    K_pp = np.array([[40.0, 0.0, 17.5], [0.0, 40.0, 9.5], [0.0, 0.0, 1.0]])  # level principal point (4, 2)
    K_s = level_intrinsics(K_pp, STRIDE)
    assert K_s[0, 2] == 4.0 and K_s[1, 2] == 2.0
    target, source = np.full((H, W), 2.0), np.full((H, W), 2.5)
    grid, inside, scale = motion_grid(target, source, np.eye(3), np.array([0.0, 0.0, 0.5]), K_s,
                                      torch.device("cpu"), torch.float64)
    np.testing.assert_allclose(scale[2, 4].item(), 0.8)
    D = 12
    m = torch.randn(2, D, H, W, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    P = torch.eye(2, dtype=torch.float64)[:, :, None, None].expand(2, 2, H, W).clone()
    A, Q, pinf = torch.eye(2, dtype=torch.float64), torch.zeros(2, 2, dtype=torch.float64), torch.eye(2)
    moved, _ = engine._predict(m, P, A, Q, pinf.double(), (grid, inside, scale))
    expected = np.interp(np.arange(D) * 0.8, np.arange(D), m[0, :, 2, 4].numpy())
    np.testing.assert_allclose(moved[0, :, 2, 4].numpy(), expected, atol=1e-12)
    kept, _ = engine._predict(m, P, A, Q, pinf.double(), (grid, inside))
    np.testing.assert_allclose(kept[0, :, 2, 4].numpy(), m[0, :, 2, 4].numpy(), atol=1e-12)


def test_the_default_models_cost_volume_is_declared_a_disparity_axis():
    from mipstereo import models
    from mipstereo.models.protocol import disparity_levels_of, fusion_levels_of

    net = models.build("stereonet")
    assert disparity_levels_of(net) == ("cost",) and "cost" in fusion_levels_of(net)
    assert disparity_levels_of(tiny_dispnetc()) == ()


def test_motion_compensation_frame_by_frame_equals_the_offline_filter():
    """iter_frames (batch by batch, constant memory) and the offline filter make the same warps from the same
    depths: the same disparity."""
    from mipstereo import models

    torch.manual_seed(0)
    net = models.build("stereonet", maxdisp=32).double()
    seq = make_sequence(n=5, size=(32, 64), seed=4)
    est = SequenceEstimator(net, "time", "filter", compensate="motion", noise="pixel", batch_size=2)
    frames = np.stack([f.disparity for f in est.iter_frames(seq)])
    encoded = est.encode(seq)
    offline = est.decode_encoded(seq, encoded).disparity
    encoded.close()
    np.testing.assert_allclose(frames, offline, atol=1e-9, rtol=0)
    none = SequenceEstimator(net, "time", "filter", compensate="none", noise="pixel", batch_size=2).run(seq)
    assert not np.allclose(frames[1:], none.disparity[1:])


def pose_matrix(seq: Sequence, i: int) -> np.ndarray:
    """Frame i's camera-to-world pose as a 4 x 4 matrix [[R, p], [0, 0, 0, 1]]."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = seq.poses.R[i], seq.poses.p[i]
    return T


STREAM_CONFIGS = [dict(prior="time", levels="all", noise="fixed", workers=1),
                  dict(prior="gyro", levels="all", noise="pixel", workers=2),
                  dict(prior="time", levels="latent", noise="robust", workers=2)]


@pytest.mark.parametrize("config", STREAM_CONFIGS, ids=lambda c: "-".join(str(v) for v in c.values()))
def test_streaming_with_poses_equals_iter_frames_and_the_offline_filter(config):
    """push (4 x 4 poses) and push_async ((R, p) poses) make the warps of iter_frames and of the offline filter
    (every frame's warps from the whole sequence, level_motion_warps) from the same depths."""
    config = dict(config)
    prior, workers = config.pop("prior"), config.pop("workers")
    net = tiny_dispnetc()
    seq = make_sequence(n=5, size=(64, 128), seed=3)
    est = SequenceEstimator(net, prior, "filter", compensate="motion", batch_size=2, workers=workers, **config)
    frames = np.stack([f.disparity for f in est.iter_frames(seq)])
    encoded = est.encode(seq)
    offline = est.decode_encoded(seq, encoded).disparity
    encoded.close()
    with StreamingEstimator(net, prior, compensate="motion", K=seq.calib.K, baseline_m=seq.calib.baseline_m,
                            workers=workers, **config) as stream:
        gyro = gyro_since_last(seq)
        if workers == 1:
            pushed = [stream.push(seq.left[i], seq.right[i], seq.times[i], gyro[i], pose=pose_matrix(seq, i))
                      for i in range(len(seq))]
        else:
            pushed = [stream.push_async(seq.left[i], seq.right[i], seq.times[i], gyro[i],
                                        pose=(seq.poses.R[i], seq.poses.p[i])) for i in range(len(seq))]
            pushed = [p.result().disparity for p in pushed]
        stream.reset()  # after a reset the first frame has no warp again
        again = stream.push(seq.left[0], seq.right[0], seq.times[0], gyro[0], pose=pose_matrix(seq, 0))
    np.testing.assert_allclose(np.stack(pushed), frames, atol=1e-5, rtol=0)
    np.testing.assert_allclose(np.stack(pushed), offline, atol=1e-5, rtol=0)
    np.testing.assert_allclose(again, frames[0], atol=1e-5, rtol=0)
    with StreamingEstimator(net, prior, compensate="none", **config) as plain:
        none = [plain.push(seq.left[i], seq.right[i], seq.times[i], gyro[i]) for i in range(len(seq))]
    assert not np.allclose(np.stack(pushed)[1:], np.stack(none)[1:], atol=1e-4)  # the camera moved


@pytest.mark.parametrize("noise", ["robust", "pixel"])
def test_streaming_motion_with_a_still_camera_is_no_compensation_exactly(noise):
    net = tiny_dispnetc()
    seq = make_sequence(n=4, size=(64, 128), seed=5)
    still = pose_matrix(seq, 2)
    with StreamingEstimator(net, "time", compensate="motion", K=seq.calib.K, baseline_m=0.1, levels="all",
                            noise=noise) as moving, \
            StreamingEstimator(net, "time", compensate="none", levels="all", noise=noise) as plain:
        for i in range(len(seq)):
            np.testing.assert_array_equal(moving.push(seq.left[i], seq.right[i], seq.times[i], pose=still),
                                          plain.push(seq.left[i], seq.right[i], seq.times[i]))


def test_streaming_motion_names_what_is_missing():
    net = tiny_dispnetc()
    seq = make_sequence(n=4, size=(64, 128), seed=6)
    with pytest.raises(ValueError, match=r"needs the camera intrinsics K"):
        StreamingEstimator(net, "time", compensate="motion", baseline_m=0.1)
    for baseline in (None, 0.0, float("nan")):
        with pytest.raises(ValueError, match=r"needs the stereo baseline in metres.*baseline_m=") as error:
            StreamingEstimator(net, "time", compensate="motion", K=seq.calib.K, baseline_m=baseline)
        assert repr(baseline) in str(error.value)
    with StreamingEstimator(net, "time", compensate="motion", K=seq.calib.K, baseline_m=0.1, workers=2) as stream:
        stream.push(seq.left[0], seq.right[0], seq.times[0], pose=pose_matrix(seq, 0))
        t = seq.times[1]
        with pytest.raises(ValueError, match=rf"frame at timestamp {t} s \(frame 1 since the last reset\) has none"):
            stream.push(seq.left[1], seq.right[1], t)
        with pytest.raises(ValueError, match=r"pose of the frame at timestamp .* must be a camera-to-world 4 x 4"):
            stream.push_async(seq.left[1], seq.right[1], t, pose=np.eye(3))
        with pytest.raises(ValueError, match=r"last row"):
            stream.push(seq.left[1], seq.right[1], t, pose=np.ones((4, 4)))
        with pytest.raises(ValueError, match=r"R \[3, 3\] and p \[3\]"):
            stream.push(seq.left[1], seq.right[1], t, pose=(np.eye(3), np.zeros(4)))
        with pytest.raises(ValueError, match=r"needs a rotation R"):
            stream.push(seq.left[1], seq.right[1], t, pose=(2 * np.eye(3), np.zeros(3)))
        with pytest.raises(ValueError, match=r"not finite"):
            stream.push(seq.left[1], seq.right[1], t, pose=(np.eye(3), np.array([0.0, np.nan, 0.0])))
        assert stream.in_flight == 0  # nothing was queued by the refused frames
        stream.push_async(seq.left[1], seq.right[1], t, pose=pose_matrix(seq, 1)).result()
