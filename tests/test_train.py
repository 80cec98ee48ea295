"""Training: configs, the sample stream, losses, one step of each stage, and real runs of ``mipstereo train``.

The end-to-end tests start real processes: an uninterrupted run is the reference; a second run is
killed with SIGKILL once a checkpoint exists and resumed, a third runs under ``torchrun`` with two
gloo processes; both must reproduce the reference's loss curve (log.csv) to float tolerance.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import tomllib
import torch

from mipstereo import gp, models
from mipstereo.data import folder
from mipstereo.models import CheckpointError
from mipstereo.training import TRAIN_SEED_START, VALIDATION_SEED_START, TrainingModule, load_config, train
from mipstereo.training import run_state as ckpt
from mipstereo.training.config import config_from_dict, config_to_dict, dump_toml
from mipstereo.training.data import SampleStream, scene_seed
from mipstereo.training.loop import _build_network, _initial_priors
from mipstereo.training.losses import downsample_ground_truth, multiscale_loss
from train_fixtures import SIZE, cli, read_log, shifted_sequence, toml_config, write_sequences

# ----------------------------------------------------------------------------------------------------
# fixtures


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    return write_sequences(tmp_path_factory.mktemp("train-data"))


@pytest.fixture(scope="module")
def val_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("val-data")
    folder.save(shifted_sequence(7, n=4), root / "val7")
    return root / "val7"


@pytest.fixture(scope="module")
def config_file(tmp_path_factory, data_dir, val_dir) -> Path:
    path = tmp_path_factory.mktemp("config") / "tiny.toml"
    path.write_text(toml_config(Path("unused"), data_dir, val_dir))
    return path


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory, config_file) -> Path:
    """An uninterrupted single-process run, in this process: 2 stage-1 and 5 stage-2 steps,
    checkpoints every 2 steps, validation at steps 4 and 7."""
    out = tmp_path_factory.mktemp("runs") / "reference"
    threads = torch.get_num_threads()
    try:
        train(load_config(config_file, [f"out='{out}'"]), command="reference run")
    finally:
        torch.set_num_threads(threads)
    return out


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _curve(rows: list[dict[str, str]]) -> list[tuple]:
    """The comparable part of log.csv: labels exactly, numbers as floats (seconds left out)."""
    numeric = ("loss", "lr", "gp_lr", "noise_var", "d1_all", "epe")
    out = []
    for row in rows:
        numbers = [float(row[k]) if row[k] else np.nan for k in numeric]
        for key in ("magnitude", "lengthscale"):
            if row[key]:
                numbers.extend(float(v) for v in row[key].split(";"))
            else:
                numbers.append(np.nan)
        out.append(((row["step"], row["stage"], row["prior"], row["data"]), np.array(numbers)))
    return out


def _assert_same_curve(rows, reference, rtol: float) -> None:
    got, want = _curve(rows), _curve(reference)
    assert [g[0] for g in got] == [w[0] for w in want]
    for (label, a), (_, b) in zip(got, want, strict=True):
        np.testing.assert_allclose(a, b, rtol=rtol, atol=1e-7, equal_nan=True, err_msg=f"row {label}")


# ----------------------------------------------------------------------------------------------------
# config


@pytest.mark.parametrize(("text", "message"), [
    ("seed = 1\n[stage1]\nstepz = 10\n", r"bad\.toml: unknown key 'stage1\.stepz' \(known in \[stage1\]: steps"),
    ("sede = 1\n", r"bad\.toml: unknown key 'sede'"),
    ("[stage1]\nsteps = 'ten'\n", r"bad\.toml: stage1\.steps must be an integer, got 'ten'"),
    ("[stage2]\npriors = ['gyro', 'pose-full']\n", r"bad\.toml: stage2\.priors has 'pose-full'"),
    ("[data]\nzoom = 1.5\n", r"bad\.toml: data\.zoom must be a probability in \[0, 1\], got 1\.5"),
    ("[data]\nzoom_max = 0.5\n", r"bad\.toml: data\.zoom_max must be in \[1, 4\], got 0\.5"),
    ("[data]\nvertical = 2\n", r"bad\.toml: data\.vertical must be a probability in \[0, 1\], got 2"),
    ("[data]\nvertical_max_px = -1\n", r"bad\.toml: data\.vertical_max_px must be in \[0, 8\] px, got -1"),
    ("[model]\nwidth = -1\n", r"bad\.toml: model\.width must be > 0, or 0 for the architecture's default, got -1"),
    ("[data]\nnoise_max = 0.5\n", r"bad\.toml: data\.noise_max must be in \[1, 64\] grey levels, got 0\.5"),
    ("[stage2]\ntrain_network = false\npriors = ['none', 'gyro']\n",
     r"bad\.toml: stage2\.priors cannot hold 'none' with stage2\.train_network = false"),
    ("[model]\nname = 'psmnet'\ncorrelation_skip = true\n",
     r"bad\.toml: model\.correlation_skip is a dispnetc option; model\.name is 'psmnet'"),
    ("[model]\ncorrelation_skip = 1\n", r"bad\.toml: model\.correlation_skip must be true or false, got 1"),
    ("[model]\nfine_radius = 2\n", r"bad\.toml: model\.fine_radius is a stereonet option; model\.name is 'dispnetc'"),
    ("[model]\nname = 'stereonet'\nfine_radius = -1\n", r"bad\.toml: model\.fine_radius must be >= 0, got -1"),
    ("[model]\ndepth = { tower = 2 }\n", r"bad\.toml: model\.depth is a stereonet option; model\.name is 'dispnetc'"),
    ("[model]\nname = 'stereonet'\ndepth = { aggregation = 1 }\n",
     r"bad\.toml: model\.depth\.aggregation must be an integer >= 2, got 1"),
    ("[model]\nname = 'stereonet'\ndepth = { stem = 1 }\n",
     r"bad\.toml: model\.depth has unknown depth stage\(s\) \['stem'\]"),
    ("[model]\nname = 'raft-stereo-huge'\n",
     r"bad\.toml: model\.name must be one of dispnetc, psmnet, raft-stereo, raft-stereo-realtime, stereonet "
     r"\(the architectures training supports\), got 'raft-stereo-huge'"),
    ("[model]\nname = 'stereonet'\nmax_dispz = 3\n", r"bad\.toml: unknown key 'model\.max_dispz' \(known in \[model\] "
     r"for stereonet: name, depth, fine_radius, groups, maxdisp, width, init\)"),
    ("[model]\nname = 'raft-stereo'\nhidden_dims = [64, 64, 64, 64]\n",
     r"bad\.toml: model\.hidden_dims must list 1-3 sizes"),
    ("[stage1\n", r"bad\.toml: not valid TOML"),
])
def test_a_bad_config_names_the_file_the_key_and_what_was_expected(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        load_config(path)


def test_overrides_and_toml_round_trip(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[stage1]\nsteps = 3\n")
    config = load_config(path, ["stage1.steps=7", "stage2.priors=['gyro']", "out=runs/x y", "data.presets.orbit=0.5",
                                "model.name='stereonet'", "model.depth.tower=2"])
    assert config.model.depth == {"tower": 2}
    assert (config.stage1.steps, config.stage2.priors, config.out) == (7, ["gyro"], "runs/x y")
    assert config.data.presets == {"handheld": 0.5, "driving": 0.5, "orbit": 0.5}
    # dump_toml is read back by the standard library's TOML parser (an independent reader)
    assert config_from_dict(tomllib.loads(dump_toml(config))) == config
    with pytest.raises(ValueError, match="--set expects key=value"):
        load_config(path, ["stage1.steps"])


def test_repository_configs_load():
    root = Path(__file__).resolve().parents[1] / "configs"
    files = sorted(root.glob("*.toml"))
    assert files, f"no configs in {root}"
    for path in files:
        config = load_config(path)
        raw = tomllib.loads(path.read_text())  # the file itself, read without mipstereo
        assert (config.stage1.steps, config.stage2.steps) == (raw["stage1"]["steps"], raw["stage2"]["steps"]), path
        assert config.total_steps == raw["stage1"]["steps"] + raw["stage2"]["steps"] > 0, path


# ----------------------------------------------------------------------------------------------------
# sample stream


def test_stream_is_a_pure_function_of_seed_and_index(tmp_path, data_dir, config_file):
    config = load_config(config_file, [f"out='{tmp_path}'"])
    a, b = SampleStream(config), SampleStream(config)
    for stage, index in ((1, 5), (2, 3), (1, 0)):  # b draws them in another order: no hidden state
        first = a.sample(stage, index)
        second = b.sample(stage, index) if stage != 1 or index != 0 else SampleStream(config).sample(1, 0)
        for x, y in zip(first[:3], second[:3], strict=True):
            assert torch.equal(x, y)
    # a process's share of a step is its slice of the single-process batch
    whole = a.batch(2, 4, rank=0, world_size=1)
    halves = [b.batch(2, 4, rank=r, world_size=2) for r in (0, 1)]
    assert torch.equal(torch.cat([h.left for h in halves]), whole.left)
    assert torch.equal(torch.cat([h.disparity for h in halves]), whole.disparity)
    for prior in ("gyro", "time*gyro"):
        np.testing.assert_array_equal(np.stack(halves[0].inputs[prior] + halves[1].inputs[prior]),
                                      np.stack(whole.inputs[prior]))


def test_synthetic_scenes_rendered_ahead_in_the_background_are_the_same(tmp_path):
    overrides = [f"out='{tmp_path}'", "data.source='synthetic'", "data.render_size=[64, 64]", "data.crop_size=[64, 64]",
                 "data.scene_frames=4",
                 "data.samples_per_scene=2", "stage2.steps=0"]
    config_file = _write(tmp_path, "")
    background = SampleStream(load_config(config_file, overrides))
    inline = SampleStream(load_config(config_file, [*overrides, "data.prefetch=false"]))
    try:
        for stage, step in ((1, 0), (1, 2)):  # step 2 uses the scenes rendered ahead at step 0
            a, b = background.batch(stage, step), inline.batch(stage, step)
            assert torch.equal(a.left, b.left) and torch.equal(a.disparity, b.disparity) and a.names == b.names
            assert all(name.rsplit("-s", 1)[0] in ("handheld", "driving") for name in a.names)
            assert all(int(name.rsplit("-s", 1)[1]) >= TRAIN_SEED_START for name in a.names)
        assert background._pending  # the next block was being rendered ahead
    finally:
        background.close()


def test_training_seeds_are_disjoint_from_validation_and_test():
    seeds = [scene_seed(s, stage, i) for s in (0, 1, 2**31) for stage in (1, 2) for i in range(200)]
    assert min(seeds) >= TRAIN_SEED_START > VALIDATION_SEED_START + 999 and VALIDATION_SEED_START > 999
    assert len(set(seeds)) == len(seeds)


def test_mini_sequences_have_random_gaps_and_their_frames_inputs(tmp_path, config_file):
    config = load_config(config_file, [f"out='{tmp_path}'", "stage2.max_gap=3"])
    stream = SampleStream(config)
    gaps = set()
    for index in range(24):
        inputs = stream.sample(2, index)[3]
        t = inputs["time"] * 10.0  # frame i is at i / 10 s: the time input counts frames
        np.testing.assert_allclose(t, np.round(t), atol=1e-9)
        step = np.diff(np.round(t)).astype(int)
        assert len(t) == 3 and t[0] == 0 and np.all((step >= 1) & (step <= 3))
        gaps.update(step.tolist())
        assert np.all(np.diff(inputs["gyro"]) > 0) and inputs["time*gyro"].shape == (3, 2)
    assert gaps == {1, 2, 3}


def test_crop_and_colour_jitter_keep_the_stereo_geometry(tmp_path):
    root = tmp_path / "data"
    folder.save(shifted_sequence(3, n=4, size=(80, 96), disparity=5), root / "s")
    overrides = [f"out='{tmp_path}'", "data.asymmetric=0.0", "data.brightness=0.3", "data.gamma=0.3"]
    config = load_config(_write(tmp_path, toml_config(tmp_path, root)), overrides)
    stream = SampleStream(config)
    seen = set()
    for index in range(6):
        left, right, disparity = stream.sample(2, index)[:3]
        assert left.shape == (3, 3, *SIZE) and torch.all(disparity == 5.0)
        # the right view is still the left one shifted by the disparity, pixel for pixel
        assert torch.equal(right[..., :-5], left[..., 5:])
        seen.add(round(float(left.mean()), 3))
    assert len(seen) > 1  # jitter and crops do change the images


def test_zoomed_samples_scale_disparity_and_intrinsics_with_the_images(tmp_path):
    """data.zoom: the views enlarged by z in [1, zoom_max], the GT and fx multiplied by the same z, so the
    right view is still the left one resampled at x + d (np.interp as the reference), and not at the
    unzoomed x + 5."""
    root = tmp_path / "data"
    folder.save(shifted_sequence(3, n=4, size=(80, 96), disparity=5), root / "s")
    overrides = [f"out='{tmp_path}'", "data.asymmetric=0.0", "data.zoom=1.0", "data.zoom_max=2.0"]
    stream = SampleStream(load_config(_write(tmp_path, toml_config(tmp_path, root)), overrides))
    zooms = []
    for index in range(6):
        left, right, disparity, *_, K = stream.sample(1, index)
        d = float(disparity[0, 0, 0])
        assert torch.all(disparity == d) and 5.0 <= d <= 10.0
        zooms.append(d / 5.0)
        assert K[0, 0] == pytest.approx(60.0 * d / 5.0) and K[1, 1] == pytest.approx(60.0 * d / 5.0)
        L, R = left[0].numpy(), right[0].numpy()
        assert _shift_error(L, R, d) < 0.3 * _shift_error(L, R, 5.0) if d > 6.0 else _shift_error(L, R, d) < 0.05
    assert max(zooms) - min(zooms) > 0.2  # the factor is drawn per sample
    # data.zoom = 0 draws nothing: the stream without zoom is the one it always was
    plain = SampleStream(load_config(_write(tmp_path, toml_config(tmp_path, root)), [f"out='{tmp_path}'"]))
    assert torch.all(plain.sample(1, 0)[2] == 5.0)


def test_misrectified_samples_shift_the_right_view_vertically_by_a_sub_pixel_amount(tmp_path):
    """data.vertical: the right view moved down by dy in [-max, max] px (the same in every frame), the
    left view and the GT untouched: right(x, y) = left(x + 5, y - dy), with np.interp as the reference."""
    root = tmp_path / "data"
    folder.save(shifted_sequence(3, n=4, size=(80, 96), disparity=5), root / "s")
    still = ["data.brightness=0.0", "data.contrast=0.0", "data.saturation=0.0", "data.gamma=0.0"]
    config = _write(tmp_path, toml_config(tmp_path, root))
    stream = SampleStream(load_config(config, [f"out='{tmp_path}'", *still, "data.vertical=1.0",
                                               "data.vertical_max_px=2.0"]))
    plain = SampleStream(load_config(config, [f"out='{tmp_path}'", *still]))
    candidates = np.linspace(-2.0, 2.0, 81)
    shifts = []
    for index in range(5):
        left, right, disparity, *_ = stream.sample(1, index)
        reference = plain.sample(1, index)
        assert torch.equal(left, reference[0]) and torch.equal(disparity, reference[2])
        L, R = left.numpy()[..., 5:], right.numpy()[..., :-5]  # [F, 3, H, W'], R(x) = L(y - dy)
        errors = [_vertical_shift_error(L, R, dy) for dy in candidates]
        best = int(np.argmin(errors))
        assert errors[best] < 0.01, f"sample {index}: no vertical shift explains the right view"
        for frame in range(1, len(L)):  # one dy for the whole sample
            assert _vertical_shift_error(L[frame:frame + 1], R[frame:frame + 1], candidates[best]) < 0.01
        shifts.append(candidates[best])
    assert max(shifts) - min(shifts) > 0.3 and max(np.abs(shifts)) > 0.2  # drawn per sample, not zero


@pytest.mark.parametrize(("name", "width", "built"), [("dispnetc", None, 0.25), ("stereonet", None, 1.0),
                                                    ("psmnet", None, 1.0), ("stereonet", 0.5, 0.5)])
def test_model_width_zero_builds_the_architectures_default(tmp_path, name, width, built):
    """[model] width left out (0): dispnetc at a quarter of its channels, the cost-volume networks at
    their own; a given width is kept."""
    overrides = [f"out='{tmp_path}'", f"model.name='{name}'"] + ([] if width is None else [f"model.width={width}"])
    config = load_config(_write(tmp_path, "seed = 1\n"), overrides)
    assert config.model.build_kwargs()["width"] == built


def test_sensor_noise_std_is_drawn_up_to_noise_max(tmp_path):
    """data.noise = 1, data.noise_max = 16: each view's noise (the sample minus the same sample
    without noise, in grey levels) has a std drawn in [1, 16]: above the default's 6 for some views,
    never above 16 (its sample std, measured by np.std over ~23,000 pixels, is within 3 % of the draw)."""
    root = tmp_path / "data"
    folder.save(shifted_sequence(3, n=4, size=(80, 96), disparity=5), root / "s")
    still = ["data.brightness=0.0", "data.contrast=0.0", "data.saturation=0.0", "data.gamma=0.0"]
    config = _write(tmp_path, toml_config(tmp_path, root))
    noisy = SampleStream(load_config(config, [f"out='{tmp_path}'", *still, "data.noise=1.0", "data.noise_max=16.0"]))
    plain = SampleStream(load_config(config, [f"out='{tmp_path}'", *still]))
    stds = []
    for index in range(12):
        sample, reference = noisy.sample(1, index), plain.sample(1, index)
        for view in (0, 1):
            difference = 255.0 * (sample[view] - reference[view]).numpy()
            stds.append(float(np.std(difference)))
    assert min(stds) > 0.9 and max(stds) < 16.0 * 1.03
    assert sum(s > 6.5 for s in stds) >= 6  # of 24 views: ~2/3 expected above the default's range


def _vertical_shift_error(left: np.ndarray, right: np.ndarray, dy: float) -> float:
    """Mean |right(y) - left(y - dy)| over rows whose source lies inside, left resampled by np.interp."""
    y = np.arange(left.shape[-2], dtype=float)
    inside = (y - dy >= 0) & (y - dy <= y[-1])
    columns = np.moveaxis(left, -2, -1).reshape(-1, len(y))  # every column as one row of values
    resampled = np.array([np.interp(y[inside] - dy, y, column) for column in columns])
    target = np.moveaxis(right, -2, -1).reshape(-1, len(y))[:, inside]
    return float(np.abs(resampled - target).mean())


def _shift_error(left: np.ndarray, right: np.ndarray, shift: float) -> float:
    """Mean |right(x) - left(x + shift)| [C, H, W] with the left view resampled by np.interp (linear)."""
    x = np.arange(left.shape[-1], dtype=float)
    inside = x + shift <= x[-1]
    resampled = np.array([[np.interp(x[inside] + shift, x, row) for row in channel] for channel in left])
    return float(np.abs(resampled - right[..., inside]).mean())


def _write(folder_: Path, text: str) -> Path:
    path = folder_ / "c.toml"
    path.write_text(text)
    return path


# ----------------------------------------------------------------------------------------------------
# losses


def test_ground_truth_downsampling_averages_valid_pixels_only():
    gt = torch.tensor([[[1.0, 3.0, 0.0, 0.0], [5.0, float("nan"), 0.0, 0.0]]])  # [1, 2, 4]
    valid = (gt > 0) & torch.isfinite(gt)
    coarse, mask = downsample_ground_truth(gt, valid, (1, 2))
    # block 0 holds 1, 3, 5 (the NaN is ignored), block 1 no GT
    torch.testing.assert_close(coarse, torch.tensor([[[3.0, 0.0]]]))
    assert mask.tolist() == [[[True, False]]]


def test_multiscale_loss_by_hand():
    gt = torch.zeros(2, 4, 4)
    gt[0] = torch.arange(16.0).view(4, 4) + 1
    gt[0, 0, 0] = 0.0  # no GT there
    full = gt + 0.5
    full[1] = 7.0  # sample 1 has no GT at all: contributes 0
    half = torch.full((2, 2, 2), 4.0)
    weights = (0.7, 0.3)
    loss = multiscale_loss([full, half], gt, weights, "l1")
    blocks = np.array([[np.mean([2, 5, 6]), np.mean([3, 4, 7, 8])],
                       [np.mean([9, 10, 13, 14]), np.mean([11, 12, 15, 16])]])
    expected = 0.7 * 0.5 + 0.3 * np.abs(4.0 - blocks).mean()
    np.testing.assert_allclose(loss.numpy(), [expected, 0.0], rtol=1e-6)
    # smooth L1 (PSMNet): 0.5 x^2 below 1 px, |x| - 0.5 above; masked at maxdisp
    pred = gt.clone()
    pred[0, 1] += torch.tensor([0.4, 2.0, -3.0, 0.0])
    smooth = multiscale_loss([pred], gt, (1.0,), "smooth_l1", max_disparity=12.0)
    count = int(((gt[0] > 0) & (gt[0] < 12)).sum())
    np.testing.assert_allclose(float(smooth[0]), (0.5 * 0.16 + 1.5 + 2.5) / count, rtol=1e-6)


# ----------------------------------------------------------------------------------------------------
# one step of each stage (in process)


def _module_and_batch(config_file, tmp_path, stage: int):
    config = load_config(config_file, [f"out='{tmp_path}'"])
    torch.manual_seed(0)
    network = models.build("dispnetc", **config.model.build_kwargs())
    module = TrainingModule(network, _initial_priors(config, network), "l1", config.stage2.fusion())
    return config, module, SampleStream(config).batch(stage, 0)


def test_a_few_steps_reduce_the_loss(config_file, tmp_path):
    _, module, batch = _module_and_batch(config_file, tmp_path, 1)
    optimizer = torch.optim.Adam(module.network.parameters(), lr=1e-3)
    losses = []
    for _ in range(8):
        loss = module(batch.left, batch.right, batch.disparity, None, "none")
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.8 * losses[0], losses


def test_stage2_step_trains_the_drawn_priors_hyperparameters_only(config_file, tmp_path):
    _, module, batch = _module_and_batch(config_file, tmp_path, 2)
    before = {k: v.detach().clone() for k, v in module.priors.state_dict().items()}
    optimizer = torch.optim.Adam([{"params": list(module.network.parameters())},
                                  {"params": list(module.priors.parameters()), "lr": 0.05}], lr=1e-4)
    loss = module(batch.left, batch.right, batch.disparity, batch.inputs["gyro"], "gyro")
    loss.backward()
    drawn = module.priors["gyro"]
    for name, parameter in drawn.named_parameters():
        assert parameter.grad is not None and float(parameter.grad.abs()) > 0, name
    for kind in ("time", "pose", "time*gyro"):
        assert all(p.grad is None for p in module.priors[kind].parameters()), kind
    optimizer.step()
    after = module.priors.state_dict()
    for key, value in after.items():
        assert torch.equal(value, before[key]) != key.startswith("gyro."), key
    # the GP really sits between encoder and decoder: the loss equals decoding the dense posterior mean of
    # the codes, solved here with NumPy from the prior's hyperparameters (eq. gp-regression)
    with torch.no_grad():
        fused = module(batch.left, batch.right, batch.disparity, batch.inputs["gyro"], "gyro")
        b, frames = batch.left.shape[:2]
        latent, skips = module.network.encode(batch.left.flatten(0, 1), batch.right.flatten(0, 1))
        hyper = module.priors["gyro"].to_dict()
        codes = latent.reshape(b, frames, -1).double().numpy()
        posterior_means = []
        for i in range(b):
            x = np.asarray(batch.inputs["gyro"][i], dtype=np.float64)
            r = np.sqrt(3) * np.abs(x[:, None] - x[None, :]) / hyper["lengthscale"]
            cov = hyper["magnitude"] * (1 + r) * np.exp(-r)
            posterior_means.append(cov @ np.linalg.solve(cov + hyper["noise_var"] * np.eye(frames), codes[i]))
        mean = torch.from_numpy(np.stack(posterior_means)).to(latent.dtype).reshape(latent.shape)
        outputs = module.network.decode(mean, skips, multiscale=True)
        weights = module.weights or (1.0,) * len(outputs)
        expected = multiscale_loss(outputs, batch.disparity.flatten(0, 1), weights, module.loss_kind,
                                   module.max_disparity).mean()
        plain = module(batch.left, batch.right, batch.disparity, None, "none")
    np.testing.assert_allclose(float(fused), float(expected), rtol=1e-4)
    assert abs(float(fused) - float(plain)) > 1e-4 * abs(float(plain))  # the fusion changed the outcome


class _TwoLevels(torch.nn.Module):
    """Stands in for a network that declares a latent and one skip level."""

    fusion_levels = {"latent": None, "skip": 2}


@pytest.mark.parametrize("levels", ["latent", "all"])
def test_fusion_in_training_is_the_gp_posterior_mean(levels):
    """TrainingModule._fuse against a dense GP regression written here (eq. gp-regression), every level."""
    from mipstereo.fusion import FusionConfig, FusionParameters

    prior = gp.GPPrior(gp.Matern32(0.7, 0.3), 0.2).double()
    skip_prior = gp.GPPrior(gp.Matern32(1.3, 0.5), 0.1).double()
    module = TrainingModule(_TwoLevels(), {"time": FusionParameters({"latent": prior, "skip": skip_prior})}, "l1",
                            FusionConfig(levels, noise="fixed"))  # the GP of eq. gp-regression: one noise
    y = torch.randn(2 * 3, 4, 1, 1, dtype=torch.float64)
    skip = torch.randn(2 * 3, 2, 2, 2, dtype=torch.float64)
    inputs = [np.array([0.0, 0.1, 0.4]), np.array([0.0, 0.25, 0.3])]
    with torch.no_grad():
        fused, skips = module._fuse(y, {"skip": skip}, inputs, module.priors["time"], 2, 3, None, None)
    checks = [(fused, y, 0.7, 0.3, 0.2)]
    if levels == "all":
        checks.append((skips["skip"], skip, 1.3, 0.5, 0.1))
    else:
        assert skips["skip"] is skip
    for out, observed, magnitude, lengthscale, noise in checks:
        for i, x in enumerate(inputs):
            r = np.sqrt(3) * np.abs(x[:, None] - x[None, :]) / lengthscale
            cov = magnitude * (1 + r) * np.exp(-r)
            frames = observed.reshape(2, 3, -1)[i].numpy()
            expected = cov @ np.linalg.solve(cov + noise * np.eye(3), frames)
            np.testing.assert_allclose(out.reshape(2, 3, -1)[i].numpy(), expected, rtol=1e-8)


# ----------------------------------------------------------------------------------------------------
# real runs


def test_run_writes_the_final_checkpoint_and_log(reference_run):
    network, priors, metadata = models.load_checkpoint(reference_run / "model.pt")
    assert set(priors) == {"time", "gyro", "time*gyro", "pose"}
    assert priors["time*gyro"]["kernel"] == "product"
    for key in ("config", "command", "seeds", "wall_time_s", "hardware", "git_commit", "validation"):
        assert key in metadata, key
    assert metadata["command"] == "reference run"
    assert set(metadata["validation"]) == {"none", "time", "gyro", "time*gyro", "pose"}
    rows = read_log(reference_run / "log.csv")
    train_rows = [r for r in rows if r["data"] == "train"]
    assert [r["prior"] for r in train_rows] == ["none"] * 2 + ["none", "time", "gyro", "time*gyro", "pose"]
    assert {r["step"] for r in rows if r["stage"] == "val"} == {"4", "7"}
    # the hyperparameters learnt: gyro's after its step differ from the initial ones
    initial = metadata["initial_priors"]["gyro"]
    assert priors["gyro"]["lengthscale"] != initial["lengthscale"]
    assert priors["gyro"]["noise_var"] != initial["noise_var"]
    assert sorted(p.name for p in (reference_run / "checkpoints").iterdir()) == [
        "step-00000006.pt", "step-00000006.state.pt", "step-00000007.pt", "step-00000007.state.pt"]
    assert tomllib.loads((reference_run / "config.toml").read_text())["stage2"]["steps"] == 5


@pytest.mark.slow
def test_best_checkpoint_is_the_lowest_validation_d1_of_the_log(reference_run):
    rows = [r for r in read_log(reference_run / "log.csv") if r["data"] == "all" and r["prior"] == "none"]
    assert [r["step"] for r in rows] == ["4", "7"]
    best_row = min(rows, key=lambda r: float(r["d1_all"]))
    network, _, metadata = models.load_checkpoint(reference_run / "best.pt")
    assert metadata["best_step"] == int(best_row["step"]) and metadata["best_d1_all"] == float(best_row["d1_all"])
    if metadata["best_step"] == 7:  # the last step: the same network as model.pt
        final = models.load_checkpoint(reference_run / "model.pt")[0].state_dict()
        assert all(torch.equal(v, final[k]) for k, v in network.state_dict().items())


def test_resume_after_sigkill_reproduces_the_run(reference_run, config_file, tmp_path):
    out = tmp_path / "killed"
    command = [sys.executable, "-m", "mipstereo", "train", "--config", str(config_file), "--out", str(out)]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 240
    while not (out / "checkpoints" / "step-00000002.pt").exists():
        assert process.poll() is None, process.stderr.read().decode()
        assert time.monotonic() < deadline, "no checkpoint within 240 s"
        time.sleep(0.01)
    process.send_signal(signal.SIGKILL)
    assert process.wait(timeout=60) == -signal.SIGKILL  # it really died mid-run
    assert not (out / "model.pt").exists()
    cli("train", "--config", str(config_file), "--out", str(out), "--resume")
    _assert_same_curve(read_log(out / "log.csv"), read_log(reference_run / "log.csv"), rtol=1e-5)
    _assert_same_weights(out / "model.pt", reference_run / "model.pt", atol=1e-6)


@pytest.mark.slow
def test_two_process_torchrun_matches_one_process(reference_run, config_file, tmp_path):
    out = tmp_path / "ddp"
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
               "-m", "mipstereo", "train", "--config", str(config_file), "--out", str(out)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(command, capture_output=True, text=True, timeout=300, env=env, check=False)
    assert result.returncode == 0, result.stdout + result.stderr
    _assert_same_curve(read_log(out / "log.csv"), read_log(reference_run / "log.csv"), rtol=1e-4)
    # gloo sums the two halves' gradients in another order than one process's batch; Adam divides by
    # sqrt(v), so where a gradient is near zero the float32 rounding moves a weight by a visible fraction
    # of one step (lr 1e-3): 1.5e-5 seen on an AMD EPYC VM. 5e-5 is 5 % of a step; a process that skipped
    # the reduction (half the batch) would be off by about a whole step.
    _assert_same_weights(out / "model.pt", reference_run / "model.pt", atol=5e-5)
    assert models.load_checkpoint(out / "model.pt")[2]["hardware"]["processes"] == 2


def _assert_same_weights(a: Path, b: Path, atol: float) -> None:
    (net_a, priors_a, _), (net_b, priors_b, _) = models.load_checkpoint(a), models.load_checkpoint(b)
    for (key, x), y in zip(net_a.state_dict().items(), net_b.state_dict().values(), strict=True):
        torch.testing.assert_close(x, y, atol=atol, rtol=1e-4, msg=key)
    for kind, values in priors_a.items():
        np.testing.assert_allclose(gp.GPPrior.from_dict(values).state_dict()["raw_noise_var"],
                                   gp.GPPrior.from_dict(priors_b[kind]).state_dict()["raw_noise_var"], rtol=1e-4)


def test_corrupt_checkpoint_is_refused_and_the_previous_one_used(reference_run, config_file, tmp_path):
    out = tmp_path / "corrupt"
    shutil.copytree(reference_run, out)
    (out / "model.pt").unlink()
    newest = out / "checkpoints" / "step-00000007.pt"
    newest.write_bytes(newest.read_bytes()[: newest.stat().st_size // 2])  # truncated, as by a full disk
    with pytest.raises(CheckpointError, match=r"step-00000007\.pt: truncated or corrupt checkpoint file"):
        ckpt.load_training_checkpoint(out / "checkpoints", 7)
    config = load_config(config_file, [f"out='{out}'"])
    with pytest.warns(RuntimeWarning, match="refused checkpoint of step 7"):
        train(config, resume=True)
    assert (out / "checkpoints" / "step-00000007.pt.corrupt").exists()  # kept for inspection
    _assert_same_curve(read_log(out / "log.csv"), read_log(reference_run / "log.csv"), rtol=1e-5)
    # a state file that is garbage is refused too, naming the file
    state = out / "checkpoints" / "step-00000007.state.pt"
    state.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match=r"step-00000007\.state\.pt: truncated or corrupt"):
        ckpt.load_training_checkpoint(out / "checkpoints", 7)


def test_train_resume_warns_in_one_line_naming_the_refused_checkpoint_and_its_corrupt_name(reference_run,
                                                                                             config_file, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(reference_run, out)
    (out / "model.pt").unlink()
    newest = out / "checkpoints" / "step-00000007.pt"
    truncated = newest.read_bytes()[: newest.stat().st_size // 2]
    newest.write_bytes(truncated)
    err = cli("train", "--config", str(config_file), "--out", str(out), "--resume").stderr
    assert "Traceback" not in err and "RuntimeWarning" not in err
    lines = [line for line in err.splitlines() if "refused checkpoint" in line]
    assert len(lines) == 1 and lines[0].startswith("mipstereo train: warning: "), err
    assert f"{newest} -> step-00000007.pt.corrupt" in lines[0]
    assert (out / "checkpoints" / "step-00000007.pt.corrupt").read_bytes() == truncated  # kept, not deleted
    assert (out / "model.pt").is_file()


def test_refuses_to_overwrite_a_run_and_to_resume_nothing(reference_run, config_file, tmp_path):
    config = load_config(config_file, [f"out='{reference_run}'"])
    with pytest.raises(FileExistsError, match="already holds checkpoints"):
        train(config)
    with pytest.raises(FileNotFoundError, match="no checkpoint to resume from"):
        train(load_config(config_file, [f"out='{tmp_path / 'empty'}'"]), resume=True)


def test_resume_takes_a_left_out_width_as_the_architectures_default(tmp_path):
    """A run saved before [model] width defaulted to 0 stored dispnetc's 0.25: resuming it with the
    same config file (width left out) is the same network; another width is refused, naming the key."""
    from mipstereo.training.config import config_to_dict
    from mipstereo.training.loop import _check_resumable

    config = load_config(_write(tmp_path, "seed = 1\n"), [f"out='{tmp_path}'"])
    assert config.model.width == 0.0
    saved = config_to_dict(config)
    saved["model"]["width"] = 0.25
    _check_resumable(config, saved, tmp_path / "state.pt")
    saved["model"]["width"] = 0.5
    with pytest.raises(ValueError, match=r"cannot resume .*state\.pt: model differs .*width=0\.5"):
        _check_resumable(config, saved, tmp_path / "state.pt")


def test_fine_tuning_starts_from_the_checkpoint_and_its_priors(reference_run, config_file, tmp_path):
    start = reference_run / "model.pt"
    out = tmp_path / "fine-tune"
    overrides = [f"out='{out}'", f"model.init='{start}'", "stage1.steps=0", "stage2.steps=1",
                 "stage2.priors=['gyro', 'time']", "validation.sequences=0"]
    network, priors, metadata = models.load_checkpoint(train(load_config(config_file, overrides)))
    assert metadata["initial_priors"] == {kind: priors_of(start)[kind] for kind in ("gyro", "time")}
    assert priors["time"] == metadata["initial_priors"]["time"]  # only gyro's step ran
    with pytest.raises(ValueError, match=r"model.init .* is a dispnetc .* but \[model\] builds"):
        train(load_config(config_file, [f"out='{tmp_path / 'x'}'", f"model.init='{start}'", "model.width=0.25"]))


@pytest.mark.parametrize("grow", [["model.max_displacement=6"], ["model.correlation_skip=true"],
                                  ["model.max_displacement=6", "model.correlation_skip=true"]])
def test_a_grown_network_starts_as_the_function_of_model_init(reference_run, config_file, tmp_path, grow):
    """A wider correlation and/or the correlation skip: the new weights start at zero, so the grown network
    computes model.init's disparities (the checkpoint's own network is the reference) and then trains."""
    start = reference_run / "model.pt"
    config = load_config(config_file, [f"out='{tmp_path / 'grown'}'", f"model.init='{start}'", *grow])
    grown, priors = _build_network(config)
    reference = models.load_checkpoint(start)[0]
    assert priors == priors_of(start) and grown.config != reference.config
    generator = torch.Generator().manual_seed(1)
    left, right = (torch.rand(2, 3, 64, 128, generator=generator) for _ in range(2))
    with torch.no_grad():
        torch.testing.assert_close(grown.eval()(left, right), reference.eval()(left, right), atol=1e-5, rtol=1e-5)
    shrink = load_config(config_file, [f"out='{tmp_path / 'x'}'", "model.max_displacement=2", f"model.init='{start}'"])
    with pytest.raises(ValueError, match="only dispnetc's max_displacement may grow"):
        _build_network(shrink)


def test_growth_refuses_what_would_not_keep_the_function(tmp_path, config_file):
    """Switching the skip off drops trained weights; widening a network with the skip would need iconv2's
    volume channels moved too: both refused, naming what may grow."""
    with_skip = models.save_checkpoint(tmp_path / "skip.pt", models.build("dispnetc", width=0.125, max_displacement=4,
                                                                          correlation_skip=True))
    for overrides in (["model.correlation_skip=false"], ["model.max_displacement=6", "model.correlation_skip=true"]):
        config = load_config(config_file, [f"out='{tmp_path / 'x'}'", f"model.init='{with_skip}'", *overrides])
        with pytest.raises(ValueError, match="max_displacement may grow, while correlation_skip is off"):
            _build_network(config)


def test_a_psmnet_fine_tune_starts_from_model_init(tmp_path, config_file):
    """A PSMNet model.init of the same config loads its weights unchanged (psmnet has no growth path)."""
    tiny = {"maxdisp": 32, "width": 0.25, "spp_pool_sizes": [8, 4, 2, 1]}
    start = models.save_checkpoint(tmp_path / "psmnet.pt", models.build("psmnet", **tiny))
    config = load_config(config_file, [f"out='{tmp_path / 'x'}'", f"model.init='{start}'", "model.name='psmnet'",
                                       "model.maxdisp=32", "model.width=0.25", "model.spp_pool_sizes=[8, 4, 2, 1]"])
    network, _ = _build_network(config)
    reference = models.load_checkpoint(start)[0].state_dict()
    assert all(torch.equal(value, reference[key]) for key, value in network.state_dict().items())


def test_a_shallower_stereonet_fine_tune_starts_from_model_init_s_kept_layers(tmp_path, config_file):
    """[model] depth shallower than model.init's: the init's first blocks per stage and last layers are loaded
    (checked against the init's tower sliced by PyTorch itself); a deeper [model] is refused."""
    tiny = {"maxdisp": 32, "width": 0.5, "groups": 4}
    torch.manual_seed(0)
    start = models.save_checkpoint(tmp_path / "stereonet.pt", models.build("stereonet", **tiny))
    common = [f"out='{tmp_path / 'x'}'", f"model.init='{start}'", "model.name='stereonet'", "model.maxdisp=32",
              "model.width=0.5", "model.groups=4"]
    network, _ = _build_network(load_config(config_file, [*common, "model.depth.tower=1"]))
    reference = models.load_checkpoint(start)[0]
    tower = torch.nn.Sequential(*reference.features[:4], reference.features[-1])
    image = torch.rand(1, 3, 32, 64)
    with torch.no_grad():
        torch.testing.assert_close(network.features(image), tower(image))
    deeper = models.save_checkpoint(tmp_path / "shallow.pt", network)
    with pytest.raises(ValueError, match="or lose depth"):
        _build_network(load_config(config_file, [*common, f"model.init='{deeper}'"]))


def test_a_frozen_network_keeps_its_weights_while_stage2_trains_the_priors(reference_run, config_file, tmp_path):
    start = reference_run / "model.pt"
    overrides = [f"out='{tmp_path / 'frozen'}'", f"model.init='{start}'", "stage1.steps=0", "stage2.steps=2",
                 "stage2.priors=['gyro']", "stage2.train_network=false", "validation.sequences=0"]
    network, priors, _ = models.load_checkpoint(train(load_config(config_file, overrides)))
    initial = models.load_checkpoint(start)[0].state_dict()
    assert all(torch.equal(value, initial[key]) for key, value in network.state_dict().items())
    assert priors["gyro"] != priors_of(start)["gyro"]  # the GP hyperparameters did learn
    overrides[-2] = "stage2.train_network=true"
    overrides[0] = f"out='{tmp_path / 'joint'}'"
    joint = models.load_checkpoint(train(load_config(config_file, overrides)))[0].state_dict()
    assert not all(torch.equal(value, initial[key]) for key, value in joint.items())


def priors_of(path: Path) -> dict:
    return models.load_checkpoint(path)[1]


def test_state_dicts_of_checkpoint_pairs_agree(reference_run):
    loaded = ckpt.load_latest(reference_run / "checkpoints")
    assert loaded.step == 7 and loaded.state["log"][-1]["step"] == "7"
    assert config_to_dict(load_config(reference_run / "config.toml")) == loaded.state["config"]
    assert torch.equal(loaded.network.pr6.weight, models.load_checkpoint(reference_run / "model.pt")[0].pr6.weight)


def test_a_stereonet_trains_from_scratch_and_fuses_every_level(tmp_path, config_file):
    """model.name = 'stereonet' (its maxdisp and groups from the config) trains through both stages with
    every level fused, and its model.pt rebuilds that architecture with trained priors."""
    overrides = [f"out='{tmp_path / 'sn'}'", "model.name='stereonet'", "model.maxdisp=32", "model.width=0.5",
                 "model.groups=4", "stage1.steps=2", "stage2.steps=2", "stage2.priors=['gyro']",
                 "stage2.levels=['all']", "validation.sequences=0"]
    network, priors, _ = models.load_checkpoint(train(load_config(config_file, overrides)))
    assert network.name == "stereonet" and network.config == {"maxdisp": 32, "width": 0.5, "groups": 4}
    # the latent's hyperparameters are the prior's own; every other level has its own entry
    assert set(priors["gyro"]["levels"]) == set(network.fusion_levels) - {"cost"} == {"guide4", "guide2"}
    assert priors["gyro"]["magnitude"] > 0
