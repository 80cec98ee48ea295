"""Flags and outputs the new-user trial found checked only after the work (or never): each is now
refused before any work, with one line naming the flag and the value or path."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from cli_testing import fails
from mipstereo.cli import main

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SEQ = "synthetic:handheld:0:4:32x64"


def parse_error(capsys, argv: list[str], *expected: str) -> None:
    """An argparse refusal: exit 2 at parse time, the flag and value named, no traceback."""
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    line = err.strip().splitlines()[-1]
    for text in expected:
        assert text in line, (text, err)




@pytest.mark.parametrize("command", [["bench", "--quick"], ["evaluate", SEQ], ["infer", SEQ]])
def test_batch_size_zero_is_refused_at_parse_time(tmp_path, capsys, command):
    out = tmp_path / "b"
    parse_error(capsys, [*command, "--batch-size", "0", "--out", str(out)],
                "argument --batch-size: expected an integer >= 1, got '0'")
    assert not out.exists()  # so the retry into it is not refused as "not empty"


@pytest.mark.parametrize(("flag", "value", "expected"), [
    ("--temporal-weight", "-1", "expected a finite number >= 0, got '-1'"),
    ("--smoothness-weight", "nan", "expected a finite number >= 0, got 'nan'"),
    ("--lr", "0", "expected a finite number > 0, got '0'"),
    ("--threads", "-1", "expected an integer >= 1, got '-1'"),
    ("--crop", "64", "size must look like HxW"),
])
def test_adapt_names_the_flag_of_a_bad_number(tmp_path, capsys, flag, value, expected):
    parse_error(capsys, ["adapt", SEQ, "--out", str(tmp_path / "a.pt"), flag, value], f"argument {flag}:",
                expected)
    assert list(tmp_path.iterdir()) == []


def test_adapt_crop_larger_than_the_frames_is_refused(checkpoint, tmp_path, capsys):
    fails(capsys, ["adapt", SEQ, "--model", str(checkpoint), "--device", "cpu", "--out", str(tmp_path / "a.pt"),
                   "--crop", "64x64"], "--crop 64x64 is larger than the 32x64 frames of handheld-s0")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", ["adapt", "interpolate"])
def test_a_file_out_that_is_an_existing_folder_is_refused_before_any_work(checkpoint, tmp_path, capsys, command):
    folder = tmp_path / "DIR"
    folder.mkdir()
    (folder / "notes.txt").write_text("x")
    argv = (["adapt", SEQ, "--model", str(checkpoint), "--device", "cpu", "--steps", "1"] if command == "adapt"
            else ["interpolate", str(checkpoint), str(checkpoint), "--alpha", "0.5"])
    fails(capsys, [*argv, "--out", str(folder), "--force"], f"--out {folder} is a folder")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["DIR"]  # no DIR.md beside it
    assert (folder / "notes.txt").read_text() == "x"


@pytest.mark.parametrize("command", ["adapt", "fit-prior", "bench"])
def test_an_unwritable_out_is_refused_before_any_work_naming_the_users_path(checkpoint, tmp_path, capsys,
                                                                          monkeypatch, command):
    readonly = tmp_path / "readonly"
    readonly.mkdir()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda path, mode: False if Path(path) == readonly else real_access(path, mode))
    out = readonly / ("b" if command == "bench" else "x.pt" if command == "adapt" else "x.prior.json")
    model = ["--model", str(checkpoint), "--device", "cpu"]
    argv = {"adapt": ["adapt", SEQ, *model, "--steps", "1"], "fit-prior": ["fit-prior", SEQ, *model],
            "bench": ["bench", "--quick", *model]}[command]
    line = fails(capsys, [*argv, "--out", str(out)], f"--out {out}: cannot write in {readonly}", "permission")
    assert ".partial" not in line and f"{os.getpid()}." not in line
    assert list(readonly.iterdir()) == []


def test_adapt_on_a_full_disk_says_so_and_leaves_neither_card_nor_checkpoint(checkpoint, tmp_path, capsys,
                                                                            monkeypatch):
    import shutil
    from collections import namedtuple

    real_save, real_usage = torch.save, shutil.disk_usage

    def full_disk_save(obj, stream, *args, **kwargs):
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 64 vs 0")

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(torch, "save", full_disk_save)
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(2**30, 2**30, 0))
    out = tmp_path / "a.pt"
    argv = ["adapt", SEQ, "--model", str(checkpoint), "--device", "cpu", "--steps", "1", "--out", str(out)]
    line = fails(capsys, argv, "No space left on device", "a.pt")
    assert "enforce fail" not in line
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith(".")) == []
    monkeypatch.setattr(torch, "save", real_save)
    monkeypatch.setattr(shutil, "disk_usage", real_usage)
    assert main(argv) == 0  # the retry, once there is room
    assert out.is_file() and out.with_suffix(".md").is_file()


@pytest.fixture(scope="module")
def train_config(tmp_path_factory):
    from train_fixtures import toml_config, write_sequences

    root = tmp_path_factory.mktemp("train")
    path = root / "tiny.toml"
    path.write_text(toml_config(root / "unused", write_sequences(root / "data"), stage2={"steps": 1}))
    return path


def test_train_out_unwritable_is_refused_before_any_work(train_config, tmp_path, capsys, monkeypatch):
    readonly = tmp_path / "readonly"
    readonly.mkdir()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda path, mode: False if Path(path) == readonly else real_access(path, mode))
    out = readonly / "run"
    fails(capsys, ["train", "--config", str(train_config), "--out", str(out)],
          f"--out {out}: cannot write in {readonly}", "permission")
    assert list(readonly.iterdir()) == []


def test_train_on_a_full_disk_says_so_naming_the_file_and_the_retry_runs(train_config, tmp_path, capsys,
                                                                        monkeypatch):
    import shutil
    from collections import namedtuple

    def full_disk_save(obj, stream, *args, **kwargs):
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 64 vs 0")

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(torch, "save", full_disk_save)
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(2**30, 2**30, 0))
    out = tmp_path / "run"
    argv = ["train", "--config", str(train_config), "--out", str(out)]
    line = fails(capsys, argv, "No space left on device", str(out / "checkpoints" / "step-00000002"))
    assert "enforce fail" not in line and f".{os.getpid()}." not in line
    assert not (out / "checkpoints").exists() or list((out / "checkpoints").iterdir()) == []  # no half file
    monkeypatch.undo()
    assert main(argv) == 0  # the retry, once there is room: nothing the failed run left blocks it
    assert (out / "model.pt").is_file()
