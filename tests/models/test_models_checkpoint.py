"""Our checkpoint format: round trip, atomic writes, and clear errors for bad files."""

from __future__ import annotations

import ast
import os
import pickle
from pathlib import Path

import pytest
import torch
from models_testing import DISPNETC_SIZE, PSMNET_SIZE, randomise, stereo_pair, tiny_dispnetc, tiny_psmnet

from mipstereo.models import CheckpointError, DispNetC, load_checkpoint, save_checkpoint
from mipstereo.models import checkpoint as checkpoint_module

PRIORS = {"gyro": {"kernel": "matern32", "magnitude": 3.1585, "lengthscale": 1.1634, "noise": 1.2047}}


class RunsShell:
    """A pickle payload that runs a shell command when unpickled (what weights_only must refuse)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("factory, size", [(tiny_dispnetc, DISPNETC_SIZE), (tiny_psmnet, PSMNET_SIZE)])
def test_round_trip_reproduces_outputs_priors_and_metadata(factory, size, tmp_path):
    model = randomise(factory()).eval()
    left, right = stereo_pair(size, batch=1)
    path = save_checkpoint(tmp_path / "model.pt", model, priors=PRIORS, metadata={"epochs": 3, "data": ["a"]})
    loaded, priors, metadata = load_checkpoint(path)
    assert type(loaded) is type(model) and loaded.config == model.config and not loaded.training
    assert priors == PRIORS and metadata == {"epochs": 3, "data": ["a"]}
    with torch.no_grad():
        assert torch.equal(loaded(left, right), model(left, right))
    raw = torch.load(path, weights_only=True)  # only tensors and plain types inside
    assert raw["format"] == "mipstereo-checkpoint" and raw["version"] == 1 and raw["model"] == model.name


def test_save_is_atomic_and_leaves_no_temporary_files(tmp_path, monkeypatch):
    model = tiny_dispnetc()
    path = save_checkpoint(tmp_path / "model.pt", model)
    before = path.read_bytes()

    def failing_save(obj, stream):
        stream.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(checkpoint_module.torch, "save", failing_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, randomise(tiny_dispnetc()))
    assert path.read_bytes() == before  # the old file is intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.pt"]


def test_save_rejects_non_plain_priors_and_missing_folders(tmp_path):
    model = tiny_dispnetc()
    with pytest.raises(TypeError, match="priors.gyro.magnitude"):
        save_checkpoint(tmp_path / "m.pt", model, priors={"gyro": {"magnitude": torch.tensor(1.0)}})
    with pytest.raises(FileNotFoundError, match="does not exist"):
        save_checkpoint(tmp_path / "missing" / "m.pt", model)
    assert list(tmp_path.iterdir()) == []


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.pt"):
        load_checkpoint(tmp_path / "nothing.pt")
    with pytest.raises(CheckpointError, match="expected a checkpoint file"):
        load_checkpoint(tmp_path)


@pytest.mark.parametrize("damage", ["truncated", "empty", "garbage"])
def test_corrupt_file_is_reported_with_its_name(damage, tmp_path):
    path = save_checkpoint(tmp_path / "model.pt", tiny_dispnetc())
    data = path.read_bytes()
    path.write_bytes(
        {"truncated": data[: len(data) // 2], "empty": b"", "garbage": b"not a checkpoint" * 10}[damage]
    )
    with pytest.raises(CheckpointError, match=r"model\.pt: truncated or corrupt"):
        load_checkpoint(path)


def test_other_formats_are_named(tmp_path):
    path = tmp_path / "official.tar"
    torch.save({"state_dict": tiny_dispnetc().state_dict()}, path)
    with pytest.raises(
        CheckpointError, match=r"not a mipstereo checkpoint.*--model psmnet --checkpoint FILE"
    ):
        load_checkpoint(path)
    torch.save({"format": "mipstereo-checkpoint", "version": 99}, path)
    with pytest.raises(CheckpointError, match="version 99"):
        load_checkpoint(path)


def test_mismatch_lists_missing_unexpected_and_shape_mismatched_keys(tmp_path):
    path = save_checkpoint(tmp_path / "model.pt", tiny_dispnetc())
    raw = torch.load(path, weights_only=True)
    state = raw["state_dict"]
    del state["pr1.bias"], state["conv1.0.weight"]
    state["extra.weight"] = torch.zeros(1)
    state["pr2.weight"] = torch.zeros(1, 1, 1, 1)
    torch.save(raw, path)
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    message = str(info.value)
    assert "2 missing keys: conv1.0.weight, pr1.bias" in message
    assert "1 unexpected keys: extra.weight" in message
    assert "1 shape mismatches: pr2.weight: file 1x1x1x1, model 1x8x3x3" in message


def test_long_mismatch_lists_are_truncated_but_counted(tmp_path):
    path = save_checkpoint(tmp_path / "model.pt", DispNetC(width=0.25, max_displacement=4))
    raw = torch.load(path, weights_only=True)
    raw["config"]["width"] = 0.5  # every conv changes shape
    torch.save(raw, path)
    with pytest.raises(CheckpointError, match=r"shape mismatches: .*, \.\.\. and \d+ more"):
        load_checkpoint(path)


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
@pytest.mark.parametrize("writer", ["torch.save", "pickle protocol 2", "pickle protocol 5"])
def test_malicious_pickle_is_refused_and_nothing_runs(writer, tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    payload = {"format": "mipstereo-checkpoint", "version": 1, "state_dict": RunsShell(marker)}
    if writer == "torch.save":
        torch.save(payload, path)
    else:
        path.write_bytes(pickle.dumps(payload, protocol=int(writer[-1])))
    # protocol 5 framing is rejected before the payload is even reached: refused either way
    message = r"evil\.pt: refused to load.*GLOBAL posix\.system" if writer[-1] != "5" else r"evil\.pt"
    with pytest.raises(CheckpointError, match=message):
        load_checkpoint(path)
    assert not marker.exists()
    # the payload really is live: unpickling it without weights_only would have run the command
    pickle.loads(pickle.dumps(RunsShell(marker)))
    assert marker.exists()


def test_a_prior_that_is_not_a_dict_is_named(tmp_path):
    path = save_checkpoint(tmp_path / "model.pt", tiny_dispnetc())
    raw = torch.load(path, weights_only=True)
    raw["priors"] = {"gyro": 3.0}
    torch.save(raw, path)
    with pytest.raises(CheckpointError, match=r"model\.pt: prior 'gyro' must be a dict of hyperparameters, got float"):
        checkpoint_module.read_checkpoint(path)


def test_the_checkpoint_format_does_not_import_the_model_registry():
    """checkpoint.py reads and writes a validated dict; building networks is the registry's job (no import circle)."""
    tree = ast.parse(Path(checkpoint_module.__file__).read_text())
    imported = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    imported |= {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    assert not [name for name in imported if name and name.startswith("mipstereo.models")], imported
