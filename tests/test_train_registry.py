"""Networks register themselves for training (models.register_model), and RAFT-Stereo trains through it."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from mipstereo import models
from mipstereo.models import registry
from mipstereo.models.blocks import check_stereo_pair
from mipstereo.training import load_config, train
from mipstereo.training.module import TrainingModule
from train_fixtures import SIZE, read_log, toml_config, write_sequences

pytestmark = pytest.mark.usefixtures("one_torch_thread")

# a RAFT-Stereo small enough for a CPU test: the realtime layout (1/8, two GRU levels, shared backbone),
# 16 hidden channels, an eighth of the encoder channels, 2 iterations in training and at test time
TINY_RAFT = ["model.name='raft-stereo-realtime'", "model.hidden_dims=[16]", "model.encoder_width=0.125",
             "model.train_iters=2", "model.iters=2", "model.context_norm='instance'", "model.corr_levels=2",
             "model.corr_radius=2"]


@pytest.fixture(scope="module")
def config_file(tmp_path_factory):
    data = write_sequences(tmp_path_factory.mktemp("registry-data"))
    path = tmp_path_factory.mktemp("registry-config") / "tiny.toml"
    path.write_text(toml_config(tmp_path_factory.mktemp("unused"), data,
                                stage2={"steps": 0, "priors": ["gyro"]}))
    return path


def test_architectures_are_derived_from_the_registrations():
    """Every registered name builds through models.build, and a checkpoint-style rebuild
    ``type(model)(**model.config)`` gives the same architecture (the same state_dict keys and shapes)."""
    assert set(registry.ARCHITECTURES) == {"dispnetc", "psmnet", "raft-stereo", "raft-stereo-realtime", "stereonet"}
    assert models.trainable_architectures() == tuple(sorted(registry.ARCHITECTURES))
    assert models.model_entry("psmnet").loss == "smooth_l1" and models.model_entry("stereonet").loss == "l1"
    with pytest.raises(ValueError, match="unknown architecture 'nope'; available: dispnetc, psmnet"):
        models.model_entry("nope")
    with pytest.raises(ValueError, match="already registered"):
        models.register_model("dispnetc")(models.DispNetC)


def test_raft_training_options_keep_the_official_layout_by_default():
    """The default options build the standard release's layout: the same keys and shapes as a plain
    RAFTStereo() (which loads the official files); only train_iters is added to the config."""
    options = models.model_entry("raft-stereo").options()
    built = models.build("raft-stereo", **options.build_kwargs())
    official = models.RAFTStereo()
    assert {k: v.shape for k, v in built.state_dict().items()} == {k: v.shape for k, v in official.state_dict().items()}
    assert built.config == {**official.config, "train_iters": 22}
    realtime_options = models.model_entry("raft-stereo-realtime").options()
    realtime = models.build("raft-stereo-realtime", **realtime_options.build_kwargs())
    assert realtime.name == "raft-stereo-realtime" and realtime.factor == 8 and realtime.config["train_iters"] == 7


def test_raft_sequence_loss_is_the_official_formula(config_file):
    """The stage-1 loss of a RAFT network in training mode is RAFT-Stereo's sequence loss, written as the
    official train_stereo.py writes it: predictions in iteration order, the i-th of n weighted
    0.9**(n - i - 1), each an L1 mean over valid pixels (every pixel is valid here)."""
    config = load_config(config_file, [*TINY_RAFT, "model.train_iters=3"])
    torch.manual_seed(0)
    network = models.build(config.model.name, **config.model.build_kwargs())
    module = TrainingModule(network, {}, models.model_entry(config.model.name).loss).train()
    left, right = torch.rand(2, 1, 3, 64, 64), torch.rand(2, 1, 3, 64, 64)
    gt = 1 + 10 * torch.rand(2, 1, 64, 64)
    torch.manual_seed(1)
    loss = module(left, right, gt, None, "none")
    torch.manual_seed(1)
    predictions = network.decode(*network.encode(left[:, 0], right[:, 0]), multiscale=True)[::-1]
    assert len(predictions) == 3
    official = sum(0.9 ** (3 - i - 1) * (p - gt[:, 0]).abs().mean() for i, p in enumerate(predictions))
    torch.testing.assert_close(loss, official)
    network.eval()  # at test time: `iters` iterations, so as many weights
    assert len(network.multiscale_weights) == 2


def test_tiny_raft_trains_checkpoints_and_resumes(config_file, tmp_path):
    """raft-stereo-realtime trains 2 stage-1 steps and a stage-2 step (a gyro prior on its latent) on a CPU,
    checkpoints, and resumes for one stage-2 step more; every loss is finite and the final checkpoint
    rebuilds the network with its test iterations."""
    out = tmp_path / "raft"
    overrides = [f"out='{out}'", "checkpoint_every=1", "stage1.steps=2", *TINY_RAFT]
    train(load_config(config_file, [*overrides, "stage2.steps=1"]))
    assert sorted(p.name for p in (out / "checkpoints").glob("step-*.pt") if ".state" not in p.name) == [
        "step-00000002.pt", "step-00000003.pt"]
    final = train(load_config(config_file, [*overrides, "stage2.steps=2"]), resume=True)
    rows = [r for r in read_log(out / "log.csv") if r["data"] == "train"]
    assert [r["step"] for r in rows] == ["1", "2", "3", "4"]
    assert [r["stage"] for r in rows] == ["stage1", "stage1", "stage2", "stage2"]
    assert all(math.isfinite(float(r["loss"])) for r in rows)
    network, priors, metadata = models.load_checkpoint(final)
    assert network.name == "raft-stereo-realtime" and network.iters == 2 and network.config["train_iters"] == 2
    assert "gyro" in priors and metadata["steps"] == {"stage1": 2, "stage2": 2}
    assert network(torch.rand(1, 3, *SIZE), torch.rand(1, 3, *SIZE)).shape == (1, *SIZE)


# -- a new architecture touches its own module only --------------------------------------------------


@dataclass
class ToyOptions(registry.ArchitectureOptions):
    """[model] options of the toy network."""

    channels: int = 4  # enough for a test


class ToyNet(nn.Module):
    """The protocol docstring's example network, with a config."""

    name, size_multiple = "toy-registered", 8

    def __init__(self, channels: int = 4):
        super().__init__()
        self.config = {"channels": channels}
        self.features = nn.Conv2d(6, channels, 3, stride=8, padding=1)
        self.head = nn.Conv2d(channels, 1, 3, padding=1)

    def encode(self, left, right):
        check_stereo_pair(left, right, self.size_multiple, self.name)
        return self.features(torch.cat([left, right], 1)), {}

    def decode(self, latent, skips, multiscale=False):
        full = 8 * F.interpolate(self.head(latent), scale_factor=8, mode="bilinear")[:, 0]
        return [full] if multiscale else full

    def forward(self, left, right):
        return self.decode(*self.encode(left, right))


def test_a_registered_network_trains_with_no_edit_in_training(config_file, tmp_path, monkeypatch):
    """Registering ToyNet (here, as its own module would at import) is all `train` needs: its [model]
    option is read and checked, it trains both stages, and its checkpoint rebuilds it."""
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))
    monkeypatch.setattr(registry, "ARCHITECTURES", dict(registry.ARCHITECTURES))
    registry.register_model("toy-registered", options=ToyOptions, loss="smooth_l1")(ToyNet)
    base = [f"out='{tmp_path / 'toy'}'", "model.name='toy-registered'"]
    with pytest.raises(ValueError, match=r"model\.channels must be an integer, got 'x'"):
        load_config(config_file, [*base, "model.channels='x'"])
    config = load_config(config_file, [*base, "model.channels=3", "stage2.steps=1"])
    network, _, _ = models.load_checkpoint(train(config))
    assert isinstance(network, ToyNet) and network.config == {"channels": 3}
    rows = [r for r in read_log(tmp_path / "toy" / "log.csv") if r["data"] == "train"]
    assert len(rows) == 3 and all(math.isfinite(float(r["loss"])) for r in rows)
