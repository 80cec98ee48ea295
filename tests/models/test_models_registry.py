"""build/load: architectures by name, official PSMNet files, our checkpoints, bundled weights."""

from __future__ import annotations

from pathlib import Path

import pytest
import tomllib
import torch
from models_testing import PSMNET_SIZE, PSMNET_TINY, randomise, stereo_pair, tiny_dispnetc, tiny_psmnet

import mipstereo.models as models
import mipstereo.models.weights as weights_module
from mipstereo.models import CheckpointError, DispNetC, PSMNet, StereoNet, build, load, save_checkpoint

REPO = Path(__file__).resolve().parents[2]


def official_file(model: PSMNet, path, drop_num_batches: bool = True, **extra):
    """Write ``model`` as the official release does: nn.DataParallel keys, PyTorch 0.4 era layout."""
    state = {
        f"module.{k}": v
        for k, v in model.state_dict().items()
        if not (drop_num_batches and k.endswith("num_batches_tracked"))
    }
    torch.save({"state_dict": state, **extra}, path, _use_new_zipfile_serialization=False)
    return path


def test_build_by_name_with_config():
    model = build("dispnetc", width=0.25)
    assert isinstance(model, DispNetC) and model.config == {"width": 0.25, "max_displacement": 40}
    assert isinstance(build("psmnet", **PSMNET_TINY), PSMNet)
    assert isinstance(build("stereonet", maxdisp=32), StereoNet)
    with pytest.raises(ValueError, match="available: dispnetc, psmnet, raft-stereo, raft-stereo-realtime, stereonet"):
        build("gcnet")
    assert models.available_models() == {"architectures": ["dispnetc", "psmnet", "raft-stereo",
                                                           "raft-stereo-realtime", "stereonet"],
                                         "bundled": ["dispnetc-small-flying-wise", "stereonet-flying-noise"]}


def test_official_psmnet_checkpoint_loads_and_reproduces_outputs(tmp_path):
    model = randomise(tiny_psmnet()).eval()
    path = official_file(model, tmp_path / "pretrained_model_KITTI2015.tar", epoch=300, train_loss=0.25)
    loaded = load("psmnet", checkpoint=path, **PSMNET_TINY)
    assert isinstance(loaded, PSMNet) and not loaded.training
    weights = models.weights_of(loaded)
    assert weights.priors == {} and weights.metadata == {"source": str(path), "epoch": 300, "train_loss": 0.25}
    assert weights.architecture == "psmnet" and weights.trained_size is None
    left, right = stereo_pair(PSMNET_SIZE, batch=1)
    with torch.no_grad():
        assert torch.equal(loaded(left, right), model(left, right))
    # a fresh model differs, so the equality above means the weights were loaded
    with torch.no_grad():
        assert not torch.equal(tiny_psmnet().eval()(left, right), model(left, right))


def test_official_checkpoint_with_a_missing_weight_is_refused(tmp_path):
    model = tiny_psmnet()
    path = official_file(model, tmp_path / "broken.tar")
    raw = torch.load(path, weights_only=True)
    del raw["state_dict"]["module.classif3.2.weight"]
    torch.save(raw, path)
    with pytest.raises(CheckpointError, match=r"broken\.tar.*1 missing keys: classif3\.2\.weight"):
        load("psmnet", checkpoint=path, **PSMNET_TINY)


def test_official_checkpoint_of_the_wrong_width_lists_shape_mismatches(tmp_path):
    path = official_file(tiny_psmnet(), tmp_path / "small.tar")
    with pytest.raises(CheckpointError, match="shape mismatches: feature_extraction.firstconv.0.0.weight"):
        load("psmnet", checkpoint=path)  # full width expected


def test_our_checkpoint_loads_by_path_and_with_its_architecture_name(tmp_path):
    model = randomise(tiny_dispnetc()).eval()
    path = save_checkpoint(
        tmp_path / "dispnetc.pt", model, priors={"time": {"lengthscale": 2.0}}, metadata={"note": "test"}
    )
    left, right = stereo_pair((64, 128), batch=1)
    for loaded in (load(path), load(str(path)), load("dispnetc", checkpoint=path)):
        weights = models.weights_of(loaded)
        assert weights.priors == {"time": {"lengthscale": 2.0}} and weights.metadata == {"note": "test"}
        assert models.trained_priors(loaded) == weights.priors
        assert loaded.priors == weights.priors  # kept until every caller uses trained_priors
        with torch.no_grad():
            assert torch.equal(loaded(left, right), model(left, right))
    with pytest.raises(CheckpointError, match="holds a 'dispnetc' model, not 'psmnet'"):
        load("psmnet", checkpoint=path)
    with pytest.raises(ValueError, match="its own config"):
        load("dispnetc", checkpoint=path, width=0.5)


def test_unknown_names_and_missing_files_get_helpful_errors(tmp_path):
    with pytest.raises(ValueError, match=r"needs weights: pass --checkpoint FILE.*build\('dispnetc'\)"):
        load("dispnetc")
    with pytest.raises(
        ValueError, match="unknown model 'dispnetc-huge'.*dispnetc-small-flying-wise.*dispnetc, psmnet"
    ):
        load("dispnetc-huge")
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load(tmp_path / "missing.pt")
    with pytest.raises(FileNotFoundError, match="official.tar"):
        load("psmnet", checkpoint=tmp_path / "official.tar")
    with pytest.raises(ValueError, match="needs an architecture name"):
        load("gcnet", checkpoint=tmp_path / "official.tar")


def test_bundled_weights_load_by_name(tmp_path, monkeypatch):
    model = randomise(tiny_dispnetc()).eval()
    save_checkpoint(tmp_path / "tiny.pt", model, metadata={"epochs": 1})
    monkeypatch.setattr(weights_module, "WEIGHTS_DIR", tmp_path)
    entry = models.BundledWeights(file="tiny.pt", description="a test model", metrics={"val/epe_px": 1.5})
    monkeypatch.setitem(models.BUNDLED_WEIGHTS, "dispnetc-tiny", entry)
    loaded = load("dispnetc-tiny")
    weights = models.weights_of(loaded)
    assert weights.metadata == {"bundled": "dispnetc-tiny", "description": "a test model", "epochs": 1}
    assert weights.bundled is entry and weights.metrics == {"val/epe_px": 1.5} and weights.source == "dispnetc-tiny"
    assert models.available_models()["bundled"] == ["dispnetc-small-flying-wise", "dispnetc-tiny",
                                                    "stereonet-flying-noise"]
    left, right = stereo_pair((64, 128), batch=1)
    with torch.no_grad():
        assert torch.equal(loaded(left, right), model(left, right))


BUNDLED = {  # name -> (the config that trained it, its network config, trained sizes)
    "dispnetc-small-flying-wise": ("dispnetc-small-flying-f.toml",
                                   {"width": 0.25, "max_displacement": 40, "correlation_skip": True},
                                   [(256, 512), (128, 256), (64, 128)]),
    "stereonet-flying-noise": ("stereonet-flying-noise.toml", {"maxdisp": 192, "width": 1.0, "groups": 8},
                               [(256, 512), (128, 256), (64, 128)]),
}


@pytest.mark.parametrize("name", sorted(BUNDLED))
def test_the_bundled_models_load_with_their_priors_and_model_cards(name):
    """The shipped weights: the architecture in their card, the priors stored in the file, the trained input
    sizes of the config that trained them (read with tomllib), a card beside them naming the command."""
    assert models.DEFAULT_MODEL == "stereonet-flying-noise" and models.DEFAULT_MODEL in models.BUNDLED_WEIGHTS
    config_file, network_config, sizes = BUNDLED[name]
    model = load(name)
    config = tomllib.loads((REPO / "configs" / config_file).read_text())
    assert model.name == config["model"]["name"] and model.config == network_config
    weights = models.weights_of(model)
    entry = models.BUNDLED_WEIGHTS[name]
    raw = torch.load(entry.path, weights_only=True)
    assert sorted(weights.priors) == ["gyro", "pose", "time", "time*gyro"] and weights.priors == raw["priors"]
    assert models.trained_priors(model) == raw["priors"]
    rotation = [tuple(config["data"]["crop_size"]), *(tuple(s) for s in config["data"].get("extra_crop_sizes", []))]
    assert weights.trained_sizes == list(dict.fromkeys(rotation)) == sizes  # each size once, in order
    card = entry.path.with_name(entry.card)
    assert f"mipstereo train --config configs/{config_file}" in card.read_text()
    left, right = stereo_pair((64, 128), batch=1)
    with torch.no_grad():
        assert torch.isfinite(model(left, right)).all()
