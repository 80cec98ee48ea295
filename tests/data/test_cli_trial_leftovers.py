"""The new-user trial's last defects through the CLI: each error is one line naming the file, topic,
line or flag and what was expected, without a traceback; nothing on disk is lost, and the retry runs."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np
import pytest
from bag_fixtures import T0_NS, BagSpec, write_bag
from scipy.spatial.transform import Rotation

from cli_testing import fails
from mipstereo import models
from mipstereo.cli import main
from mipstereo.data import synthetic

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SEQ = "synthetic:handheld:0:4:32x64"




def full_disk_under(monkeypatch, folder: Path) -> None:
    """Every ``os.write`` into a file under ``folder`` fails as the kernel does on a full disk (ENOSPC)."""
    real_write = os.write

    def write(descriptor, data):
        try:
            target = os.readlink(f"/proc/self/fd/{descriptor}")
        except OSError:
            target = ""
        if target.startswith(str(folder)):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(descriptor, data)

    monkeypatch.setattr(os, "write", write)


# ------------------------------------------------------------------ 1: infer on a full disk


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc to fake a full disk")
def test_infer_on_a_full_disk_says_no_space_left_naming_the_file(checkpoint, tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    argv = ["infer", SEQ, "--model", str(checkpoint), "--device", "cpu", "--prior", "time", "--no-video",
            "--out", str(out)]
    full_disk_under(monkeypatch, tmp_path)
    line = fails(capsys, argv, "No space left on device", str(out / "disparity" / "000000.png"))
    assert f".{os.getpid()}." not in line  # the user's file, not the hidden temporary
    assert not out.exists()  # a run that wrote no frame removes what it made: nothing blocks the retry
    monkeypatch.undo()
    assert main(argv) == 0  # the retry, once there is room
    assert sorted(p.name for p in (out / "disparity").iterdir()) == [f"{i:06d}.png" for i in range(4)]


# ------------------------------------------------------------------ 2: a NaN or inf IMU sample in a bag


def test_a_non_finite_imu_sample_names_bag_topic_stamp_and_the_recorded_values(tmp_path, capsys):
    seq = synthetic.render("handheld", 4, size=(32, 64), seed=3)
    tilted = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix()  # IMU axes off the camera's
    # one axis bad: the rotation into the camera frame would make it [nan, nan, nan]
    spec = BagSpec(imu_from_camera=tilted, imu_recorded={30: (np.inf, 0.25, -0.5)})
    bag = write_bag(tmp_path / "walk", seq, spec)
    before = {p.name: p.read_bytes() for p in bag.iterdir()}
    stamp = T0_NS + int(round(seq.gyro.t[30] * 1e9))  # as bag_fixtures stamps the sample
    out = tmp_path / "seq"
    line = fails(capsys, ["convert", str(bag), "--out", str(out)], str(bag), "/imu0",
                 f"{stamp // 10**9}.{stamp % 10**9:09d}", "[inf, 0.25, -0.5]")
    assert "nan" not in line  # the values as recorded, not after the rotation
    assert not out.exists() and {p.name: p.read_bytes() for p in bag.iterdir()} == before
    assert main(["convert", f"{bag}?imu=none", "--out", str(out)]) == 0  # the way out the message names


# ------------------------------------------------------------------ 3: adapt again after Ctrl-C, without --resume


def test_adapt_rerun_after_ctrl_c_without_resume_keeps_the_checkpoints(checkpoint, tmp_path, capsys, monkeypatch):
    from mipstereo import adapt as adapt_module

    out = tmp_path / "a.pt"
    argv = ["adapt", SEQ, "--model", str(checkpoint), "--device", "cpu", "--steps", "3", "--checkpoint-every", "1",
            "--out", str(out)]
    real_loss, calls = adapt_module.loss_terms, []

    def ctrl_c_at_step_3(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real_loss(*args, **kwargs)

    monkeypatch.setattr(adapt_module, "loss_terms", ctrl_c_at_step_3)
    assert main(argv) == 130
    monkeypatch.setattr(adapt_module, "loss_terms", real_loss)
    work = adapt_module.work_folder(out)
    kept = {p.name: p.read_bytes() for p in work.iterdir()}
    assert any(name.startswith("step-") for name in kept)
    capsys.readouterr()
    fails(capsys, argv, str(work), "interrupted run", "--resume", "--force")
    assert {p.name: p.read_bytes() for p in work.iterdir()} == kept and not out.exists()
    assert main([*argv, "--resume"]) == 0
    assert models.load(out).metadata["adapt"]["steps"] == 3


# ------------------------------------------------------------------ 4: one stereo pair as left.png / right.png


def test_a_left_png_right_png_pair_runs_with_the_default_prior_as_no_prior(checkpoint, tmp_path, capsys):
    import json

    import cv2

    seq = synthetic.render("handheld", 1, size=(32, 64), seed=3)
    pair = tmp_path / "pair"
    pair.mkdir()
    for name, image in (("left.png", seq.left[0]), ("right.png", seq.right[0])):
        cv2.imwrite(str(pair / name), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    before = {p.name: p.read_bytes() for p in pair.iterdir()}
    out = tmp_path / "out"
    assert main(["infer", str(pair), "--model", str(checkpoint), "--device", "cpu", "--no-video",
                 "--out", str(out)]) == 0  # the default --prior gyro: a single pair has no gyro
    err = capsys.readouterr().err
    assert "Traceback" not in err and "error:" not in err
    notes = [line for line in err.splitlines() if "single stereo pair" in line]
    assert len(notes) == 1 and "--prior none" in notes[0], err
    assert json.loads((out / "run.json").read_text())["prior"] == "none"
    assert sorted(p.name for p in (out / "disparity").iterdir()) == ["000000.png"]
    assert {p.name: p.read_bytes() for p in pair.iterdir()} == before


@pytest.mark.parametrize("command", ["infer", "evaluate", "adapt"])
def test_seq_help_names_single_pairs_and_middlebury_scale(capsys, command):
    with pytest.raises(SystemExit):
        main([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for form in ("im0.png + im1.png", "left.png + right.png", "middlebury:DIR:SCALE", "ROS bag"):
        assert form in text, (form, text)


# ------------------------------------------------------------------ 7: --help texts


def _sub_parser(name: str):
    from mipstereo.cli import build_parser

    parser = build_parser(name)
    return next(a for a in parser._actions if a.dest == "command").choices[name]


def _commands() -> list[str]:
    from mipstereo.cli import COMMANDS

    return list(COMMANDS)


@pytest.mark.parametrize("command", _commands())
def test_every_option_has_help_that_shows_its_default(command):
    import argparse

    for action in _sub_parser(command)._actions:
        if action.help == argparse.SUPPRESS or isinstance(action, argparse._HelpAction):
            continue
        name = "/".join(action.option_strings) or action.dest
        assert action.help and action.help.strip(), f"{command} {name} has no help text"
        silent = action.default is None or action.default is False or action.required or action.default == []
        if not silent:
            assert "default" in action.help, f"{command} {name}: default {action.default!r} not in its help"


@pytest.mark.parametrize("argv", [[], *([name] for name in _commands())])
def test_help_shows_no_rst_markup(capsys, argv):
    import re

    with pytest.raises(SystemExit) as exit_info:
        main([*argv, "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    assert not re.search(r"``|:(mod|func|class|data|meth):|`[^`\n]+`", text), text


def test_demo_help_gives_its_defaults(capsys):
    from mipstereo.demo import DemoConfig

    with pytest.raises(SystemExit):
        main(["demo", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    default = DemoConfig()
    for shown in (f"default: {default.frames}", f"default: {default.size[0]}x{default.size[1]}",
                  f"default: {default.seed}", f"default: {default.model}"):
        assert shown in text, (shown, text)


# ------------------------------------------------------------------ 8: what adapt --online, bags and figures say


def test_adapt_online_card_lists_no_unused_steps(checkpoint, tmp_path, capsys):
    out = tmp_path / "online.pt"
    assert main(["adapt", SEQ, "--online", "--model", str(checkpoint), "--device", "cpu", "--out", str(out)]) == 0
    card = out.with_suffix(".md").read_text()
    assert "- steps = " not in card and "checkpoint_every" not in card  # --steps is unused with --online
    assert "online (one causal pass, 1 step(s) per frame), steps: 4" in card  # 4 frames x 1 step
    assert "steps" not in models.load(out).metadata["adapt"]["config"]


def test_a_bag_whose_imu_is_in_the_camera_frame_names_no_tf_static(tmp_path, capsys):
    seq = synthetic.render("handheld", 4, size=(32, 64), seed=3)
    bag = write_bag(tmp_path / "walk", seq, BagSpec(imu_frame="cam_left"))  # no /tf_static in it
    assert main(["convert", str(bag), "--out", str(tmp_path / "seq")]) == 0
    said = [line for line in capsys.readouterr().err.splitlines() if "gyro rotated" in line]
    assert len(said) == 1 and "/tf_static" not in said[0] and "identity" in said[0], said


def test_bench_bar_figure_of_one_sequence_claims_no_interval(checkpoint, tmp_path, monkeypatch):
    from dataclasses import replace

    from mipstereo import bench, viz

    small = replace(bench.V1, conditions=bench.V1.conditions[:1], priors=("none", "time"), modes=("smoother",),
                    fusions=({},), baselines=())
    monkeypatch.setitem(bench.SUITES, "v1", small)
    labels, real_plot_bars = [], viz.plot_bars
    monkeypatch.setattr(viz, "plot_bars", lambda *a, **k: labels.append(k["xlabel"]) or real_plot_bars(*a, **k))
    out = tmp_path / "b"
    assert main(["bench", "--quick", "--model", str(checkpoint), "--device", "cpu", "--size", "32x64",
                 "--frames", "4", "--out", str(out)]) == 0
    assert labels == ["EPE (px), one sequence: no interval"]  # --quick: one sequence per condition
    assert (out / "figures" / "clean_epe_bars.png").is_file()


# ------------------------------------------------------------------ 9: a YAML error in one line


def test_a_calib_yaml_that_does_not_parse_is_one_line_naming_file_and_line(tmp_path, capsys):
    from mipstereo.data import folder

    seq = folder.save(synthetic.render("handheld", 4, size=(32, 64), seed=3), tmp_path / "seq")
    calib = seq / "calib.yaml"
    lines = calib.read_text().splitlines()
    lines[2] = lines[2] + ": : ["  # line 3 broken, as a hand edit might
    calib.write_text("\n".join(lines) + "\n")
    before = calib.read_bytes()
    out = tmp_path / "copy"
    assert main(["convert", str(seq), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err  # PyYAML's own message ran to five lines
    assert err[0].startswith(f"mipstereo convert: error: {calib}: not valid YAML at line 3, column "), err
    assert calib.read_bytes() == before and not out.exists()


def test_a_sensor_yaml_that_does_not_parse_is_one_line_naming_file_and_line(tmp_path):
    from mipstereo.data import euroc

    path = tmp_path / "sensor.yaml"
    path.write_text("%YAML:1.0\nsensor_type: camera\nrate_hz: [20\nresolution: [752, 480]\n")
    with pytest.raises(ValueError) as info:
        euroc.read_sensor_yaml(path)
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"{path}: not valid YAML at line ")


def test_a_ros2_metadata_yaml_that_does_not_parse_is_one_line_naming_its_line(tmp_path, capsys):
    bag = write_bag(tmp_path / "walk", synthetic.render("handheld", 3, size=(32, 64), seed=3), BagSpec())
    metadata = bag / "metadata.yaml"
    lines = metadata.read_text().splitlines()
    lines[2] += ": : ["
    metadata.write_text("\n".join(lines) + "\n")
    line = fails(capsys, ["bag-info", str(bag)], str(bag), "metadata.yaml: not valid YAML at line 3, column")
    assert "^" not in line and "<unicode string>" not in line
