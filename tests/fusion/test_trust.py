"""Trust maps at the image's size (mipstereo.fusion.trust) and on the causal paths.

Reference for the upsampling: OpenCV's ``cv2.resize(INTER_LINEAR)`` of each level's map to its
stride times its size, cropped to the image (the network pads at the bottom and right), then the
minimum over levels, in a plain loop.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from test_estimators import gyro_since_last, make_sequence, tiny_dispnetc

from mipstereo.fusion import Noise, SequenceEstimator, StreamingEstimator
from mipstereo.fusion.trust import image_trust


def reference_image_trust(level_trust: dict[str, np.ndarray], strides: dict[str, int | None],
                          size: tuple[int, int]) -> np.ndarray:
    """[N, H, W] from level maps [N, h, w] with OpenCV, frame by frame."""
    height, width = size
    n = len(next(iter(level_trust.values())))
    out = np.ones((n, height, width))
    for name, maps in level_trust.items():
        for i, level in enumerate(np.asarray(maps, np.float32)):
            s = strides[name]
            if s is None:
                up = np.full((height, width), level[0, 0])
            else:
                up = cv2.resize(level, (level.shape[1] * s, level.shape[0] * s), interpolation=cv2.INTER_LINEAR)
            out[i] = np.minimum(out[i], up[:height, :width])
    return out


def test_image_trust_matches_opencv_resize_and_takes_the_minimum_over_levels(rng):
    size = (45, 61)  # padded to 48 x 64 by a network of size multiple 16
    strides = {"latent": None, "coarse": 16, "mid": 4, "fine": 2, "full": 1}
    shapes = {"latent": (1, 1), "coarse": (3, 4), "mid": (12, 16), "fine": (24, 32), "full": (48, 64)}
    level_trust = {name: rng.uniform(0.05, 1.0, (3, *shape)).astype(np.float32) for name, shape in shapes.items()}
    got = image_trust(level_trust, strides, size)
    assert got.shape == (3, *size) and got.dtype == np.float32
    np.testing.assert_allclose(got, reference_image_trust(level_trust, strides, size), rtol=0, atol=1e-6)
    for name in ("coarse", "fine"):  # one level: its own map, upsampled
        one = image_trust({name: level_trust[name]}, strides, size)
        np.testing.assert_allclose(one, reference_image_trust({name: level_trust[name]}, strides, size), atol=1e-6)
    frame = image_trust({k: v[1] for k, v in level_trust.items()}, strides, size)  # one frame's maps [h, w]
    np.testing.assert_array_equal(frame, got[1])


def test_image_trust_refuses_maps_it_cannot_place():
    with pytest.raises(ValueError, match="at least one level"):
        image_trust({}, {"a": 2}, (4, 4))
    with pytest.raises(ValueError, match="'b' has no stride"):
        image_trust({"b": np.ones((2, 2))}, {"a": 2}, (4, 4))
    with pytest.raises(ValueError, match="covers 4x4 px, not the 5x4 image"):
        image_trust({"a": np.ones((2, 2))}, {"a": 2}, (5, 4))
    with pytest.raises(ValueError, match="expected 1x1"):
        image_trust({"a": np.ones((2, 2))}, {"a": None}, (4, 4))


def test_per_pixel_is_asked_of_the_noise_model():
    assert Noise.PIXEL.per_pixel
    assert not any(noise.per_pixel for noise in (Noise.FIXED, Noise.ROBUST, Noise.LEARNED))


@pytest.mark.parametrize("workers", [1, 2])
def test_causal_paths_give_the_offline_trust_maps(workers):
    """The filter's trust maps are the forward pass's: iter_frames, StreamingEstimator.push / push_async and
    the offline smoother (whose forward pass is the same filter, in one batch) give the same maps."""
    net = tiny_dispnetc()
    seq = make_sequence(n=5, size=(64, 128), seed=3)
    config = dict(levels="all", compensate="rotation", noise="pixel")
    smoother = SequenceEstimator(net, "gyro", "smoother", **config).run(seq)
    streamed = SequenceEstimator(net, "gyro", "filter", workers=workers, batch_size=2, **config).run(seq)
    assert set(streamed.level_trust) == set(smoother.level_trust) == set(net.fusion_levels)
    assert min(t.min() for t in smoother.level_trust.values()) < 0.9  # some pixel took a jump
    for name, maps in smoother.level_trust.items():
        np.testing.assert_allclose(streamed.level_trust[name], maps, rtol=1e-9, atol=1e-12)
    with StreamingEstimator(net, "gyro", K=seq.calib.K, workers=workers, **config) as stream:
        for i, gyro in enumerate(gyro_since_last(seq)):
            if workers == 1:
                stream.push(seq.left[i], seq.right[i], seq.times[i], gyro)
                trust = stream.trust
            else:
                trust = stream.push_async(seq.left[i], seq.right[i], seq.times[i], gyro).result().trust
            assert set(trust) == set(smoother.level_trust)
            for name, maps in smoother.level_trust.items():
                np.testing.assert_allclose(trust[name], maps[i], rtol=1e-9, atol=1e-12)
        assert stream.level_strides == net.fusion_levels


@pytest.mark.parametrize("mode", ["filter", "smoother"])
def test_no_trust_maps_without_a_per_pixel_noise_model(mode):
    net = tiny_dispnetc()
    seq = make_sequence(n=4, size=(64, 128), seed=3)
    estimator = SequenceEstimator(net, "gyro", mode, noise="robust")
    assert not estimator.gives_trust and SequenceEstimator(net, "gyro", mode, noise="pixel").gives_trust
    assert not SequenceEstimator(net, "none", mode, noise="pixel").gives_trust  # nothing fused: no trust
    assert estimator.run(seq).level_trust == {}
    if mode == "filter":
        assert all(frame.trust == {} for frame in estimator.iter_frames(seq))


def test_trust_maps_come_back_as_numpy_on_any_device(device):
    net = tiny_dispnetc()
    seq = make_sequence(n=4, size=(64, 128), seed=3)
    on_cpu = SequenceEstimator(net, "gyro", "filter", noise="pixel", device="cpu").run(seq).level_trust
    estimator = SequenceEstimator(tiny_dispnetc(), "gyro", "filter", noise="pixel", device=device)
    for frame in estimator.iter_frames(seq):
        for name, trust in frame.trust.items():
            assert isinstance(trust, np.ndarray)
            np.testing.assert_allclose(trust, on_cpu[name][frame.index], rtol=1e-6, atol=1e-9)
