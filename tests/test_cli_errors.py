"""User errors through the CLI as a user meets them (issue 14): exit code 2, one line naming the file,
line or flag, no traceback, and nothing left behind that blocks the retry."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from matplotlib import colormaps

from cli_testing import fails
from mipstereo import models
from mipstereo.cli import main
from mipstereo.data import folder, synthetic
from mipstereo.data.disparity_png import read_disparity_png

pytestmark = pytest.mark.usefixtures("one_torch_thread")
SRC = Path(__file__).resolve().parents[1] / "src"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A random tiny DispNetC checkpoint and a rendered 4-frame 64x128 folder sequence (read-only: copy it)."""
    root = tmp_path_factory.mktemp("cli")
    torch.manual_seed(0)
    checkpoint = models.save_checkpoint(root / "tiny.pt", models.build("dispnetc", width=0.0625,
                                                                       max_displacement=8))
    seq = folder.save(synthetic.render("handheld", 4, size=(64, 128), seed=3), root / "seq")
    return checkpoint, seq


@pytest.fixture
def seq_copy(tiny, tmp_path):
    return Path(shutil.copytree(tiny[1], tmp_path / "seq"))




def evaluate_reports(capsys, argv: list[str], *expected: str) -> None:
    """``evaluate`` either stops (exit 2) or skips the sequence and exits 1; either way one line names it."""
    assert main(argv) in (1, 2)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert any(all(text in line for text in expected) for line in err.splitlines()), err


def infer_args(tiny, seq, out, *extra: str) -> list[str]:
    return ["infer", str(seq), "--model", str(tiny[0]), "--device", "cpu", "--out", str(out), *extra]


# -------------------------------------------------------------------- tracebacks for user errors (item 2)


def test_a_sequence_that_is_a_regular_file(tiny, tmp_path, capsys):
    file = tmp_path / "notes.txt"
    file.write_text("x")
    fails(capsys, infer_args(tiny, file, tmp_path / "out"), str(file), "is a file")
    evaluate_reports(capsys, ["evaluate", str(file), "--model", str(tiny[0])], str(file), "is a file")
    assert not (tmp_path / "out").exists()


def test_infer_out_that_is_an_existing_file(tiny, tmp_path, capsys):
    out = tmp_path / "out.txt"
    out.write_text("mine")
    fails(capsys, infer_args(tiny, tiny[1], out), f"--out {out} is a file")
    assert out.read_text() == "mine"


def test_a_bogus_device(tiny, tmp_path, capsys):
    fails(capsys, [*infer_args(tiny, tiny[1], tmp_path / "out")[:-4], "--device", "bogus", "--out",
                   str(tmp_path / "out")], "--device 'bogus'", "cpu, cuda or cuda:N")
    assert not (tmp_path / "out").exists()


def test_frames_csv_with_a_header_and_no_rows(tiny, seq_copy, tmp_path, capsys):
    table = seq_copy / "frames.csv"
    table.write_text(table.read_text().splitlines()[0] + "\n")
    fails(capsys, infer_args(tiny, seq_copy, tmp_path / "out"), str(table), "no frame rows")
    evaluate_reports(capsys, ["evaluate", str(seq_copy), "--model", str(tiny[0]), "--priors", "none"], str(table),
                     "no frame rows")


def test_evaluate_sgbm_on_a_sequence_too_small_for_opencv(tiny, tmp_path, capsys):
    seq = folder.save(synthetic.render("handheld", 2, size=(16, 16), seed=0), tmp_path / "s16")
    evaluate_reports(capsys, ["evaluate", str(seq), "--model", str(tiny[0]), "--priors", "none,sgbm", "--no-figures"],
                     "s16", "sgbm needs images wider than 16 px", "got 16 px")


# ------------------------------------------------------------------ leftovers that block the retry (item 3)


# --batch-size 0 is refused by argparse now (tests/test_cli_checks_up_front.py)
@pytest.mark.parametrize("options", [["--mode", "fixed-lag"], ["--prior", "bogus"]])
def test_option_errors_leave_no_out_folder(tiny, tmp_path, capsys, options):
    fails(capsys, infer_args(tiny, tiny[1], tmp_path / "out", *options))
    assert not (tmp_path / "out").exists()
    (tmp_path / "empty").mkdir()
    fails(capsys, infer_args(tiny, tiny[1], tmp_path / "empty", *options))
    assert list((tmp_path / "empty").iterdir()) == []


def test_a_run_that_fails_before_its_first_frame_can_simply_be_run_again(tiny, seq_copy, tmp_path, capsys):
    good = (seq_copy / "left" / "000001.png").read_bytes()
    (seq_copy / "left" / "000001.png").write_bytes(good[: len(good) // 3])  # truncated: fails in batch 1
    out = tmp_path / "out"
    fails(capsys, infer_args(tiny, seq_copy, out, "--no-video"), "000001.png")
    assert not out.exists()
    (seq_copy / "left" / "000001.png").write_bytes(good)
    assert main(infer_args(tiny, seq_copy, out, "--no-video")) == 0  # the retry the message suggests
    assert json.loads((out / "run.json").read_text())["frames_done"] == 4


# ------------------------------------------------------------ SIGKILL during a PNG write (item 4)


def test_resume_removes_the_temp_file_a_sigkill_left(tiny, tmp_path):
    out = tmp_path / "out"
    assert main(infer_args(tiny, tiny[1], out, "--no-video", "--no-previews")) == 0
    run = json.loads((out / "run.json").read_text())
    run["frames_done"] = 2
    (out / "run.json").write_text(json.dumps(run))
    for i in (2, 3):
        (out / "disparity" / f"{i:06d}.png").unlink()
    # A real SIGKILL in the middle of an atomic PNG write: the temporary file exists, empty, when it dies.
    target = out / "disparity" / "000002.png"
    killer = ("import os, signal, sys; from mipstereo.atomic import atomic_path\n"
              "with atomic_path(sys.argv[1]) as tmp:\n    tmp.touch(); os.kill(os.getpid(), signal.SIGKILL)")
    result = subprocess.run([sys.executable, "-c", killer, str(target)], env={**os.environ, "PYTHONPATH": str(SRC)})
    assert result.returncode == -signal.SIGKILL
    leftovers = [p for p in (out / "disparity").iterdir() if p.name.startswith(".")]
    assert len(leftovers) == 1 and leftovers[0].stat().st_size == 0 and leftovers[0].suffix == ".png"
    assert main([*infer_args(tiny, tiny[1], out, "--no-video", "--no-previews"), "--resume"]) == 0
    pngs = sorted((out / "disparity").glob("*.png"))
    assert [p.name for p in pngs] == [f"{i:06d}.png" for i in range(4)]
    for png in pngs:
        read_disparity_png(png)  # every file a glob finds is readable


# ----------------------------------------------------------------- --no-previews with a video (item 5)


def test_no_previews_is_honoured_when_a_video_is_written(tiny, tmp_path):
    out = tmp_path / "out"
    assert main(infer_args(tiny, tiny[1], out, "--no-previews")) == 0
    assert not (out / "preview").exists()
    assert iio.imread(out / "video.mp4", index=None).shape[0] == 4


# --------------------------------------------------------------------- calib.yaml numbers (item 6)


def test_calib_yaml_numbers_in_exponent_form(tiny, seq_copy, tmp_path):
    calib = seq_copy / "calib.yaml"
    original = folder.load(tiny[1]).calib
    text = calib.read_text().replace(f"fx: {original.fx!r}", "fx: 7.04e1").replace(
        f"baseline_m: {original.baseline_m!r}", "baseline_m: 12e-2")
    assert "7.04e1" in text and "12e-2" in text
    calib.write_text(text)
    loaded = folder.load(seq_copy).calib
    assert (loaded.fx, loaded.baseline_m) == (70.4, 0.12)
    assert main(infer_args(tiny, seq_copy, tmp_path / "out", "--no-video", "--depth", "npy")) == 0


# ------------------------------------------------------------------------ poor messages (item 8)


def test_an_implausible_gyro_rate_names_file_and_line(tiny, seq_copy, tmp_path, capsys):
    imu = seq_copy / "imu.csv"
    lines = imu.read_text().splitlines()
    fields = lines[2].split(",")
    fields[1] = "1e308"
    lines[2] = ",".join(fields)
    imu.write_text("\n".join(lines) + "\n")
    fails(capsys, infer_args(tiny, seq_copy, tmp_path / "out"), f"{imu} line 3", "wx = 1e+308 rad/s")


@pytest.mark.parametrize(("spec", "field"), [("synthetic:handheld:x", "SEED"), ("synthetic:handheld:0:0", "FRAMES")])
def test_synthetic_spec_fields_are_named(tiny, tmp_path, capsys, spec, field):
    fails(capsys, infer_args(tiny, spec, tmp_path / "out"), spec, f"{field} must be an integer")


def test_evaluate_out_that_is_a_file_fails_before_the_evaluation(tiny, tmp_path, capsys):
    out = tmp_path / "results"
    out.write_text("mine")
    line = fails(capsys, ["evaluate", str(tiny[1]), "--model", str(tiny[0]), "--out", str(out)],
                 f"--out {out} is a file")
    assert "Errno" not in line and out.read_text() == "mine"


def test_invalid_priors_inside_a_checkpoint_name_the_file(tiny, tmp_path, capsys):
    bad = models.save_checkpoint(tmp_path / "bad-priors.pt", models.load(tiny[0]),
                                 priors={"gyro": {"kernel": "matern32", "magnitude": -1.0, "lengthscale": 1.0,
                                                  "noise_var": 0.1}})
    fails(capsys, [*infer_args(tiny, tiny[1], tmp_path / "out")[:3], str(bad), "--out", str(tmp_path / "out")],
          str(bad), "prior 'gyro'", "magnitude")
    assert not (tmp_path / "out").exists()


def test_psmnet_without_weights_points_at_the_checkpoint_flag(tiny, tmp_path, capsys):
    fails(capsys, ["infer", str(tiny[1]), "--model", "psmnet", "--out", str(tmp_path / "out")], "--checkpoint FILE")


def test_synth_names_the_seed_flag(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["synth", "--seed", "-1", "--out", str(tmp_path / "s")])
    assert exit_info.value.code == 2
    assert "argument --seed: expected an integer >= 0, got '-1'" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_frames_csv_with_a_utf8_byte_order_mark_loads(tiny, seq_copy):
    table = seq_copy / "frames.csv"
    table.write_bytes(b"\xef\xbb\xbf" + table.read_bytes())
    assert len(folder.load(seq_copy)) == 4


# ---------------------------------------------------- colour scale, warnings and help (items 9 and 10)


def test_previews_of_the_bundled_model_off_its_trained_size_do_not_saturate(tmp_path, capsys):
    """Issue 14's case: at 64x128 (then untrained) the bundled model predicted beyond frame 0's GT range,
    which painted 8,187 of 8,192 preview pixels in the top colour. Now a warning names the trained sizes,
    and the colour scale is not saturated, at a size the model was not trained at (64x64)."""
    seq = folder.save(synthetic.render("handheld", 2, size=(64, 64), seed=0), tmp_path / "seq")
    out = tmp_path / "out"
    assert main(["infer", str(seq), "--device", "cpu", "--prior", "none", "--no-video", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert f"warning: model '{models.DEFAULT_MODEL}' was trained on 256x512, 128x256, 64x128 inputs" in err
    top = np.array(colormaps["plasma"](1.0, bytes=True)[:3])
    for i in range(2):
        preview = iio.imread(out / "preview" / f"{i:06d}.png")
        valid = read_disparity_png(out / "disparity" / f"{i:06d}.png") > 0
        assert np.all(preview == top, axis=-1)[valid].mean() < 0.01


def test_no_size_warning_near_the_trained_size():
    model = models.load(models.DEFAULT_MODEL)
    assert models.input_size_warning(model, (128, 256)) is None
    assert models.input_size_warning(model, (160, 320)) is None
    assert "trained on 256x512, 128x256, 64x128" in models.input_size_warning(model, (375, 1242))
    assert models.input_size_warning(model, (64, 128)) is None
    assert models.input_size_warning(model, (256, 512)) is None
    assert models.input_size_warning(models.build("dispnetc", width=0.0625), (16, 16)) is None  # unknown size


def test_infer_help_shows_its_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["infer", "--help"])
    text = "".join(capsys.readouterr().out.split())  # argparse wraps lines, also at hyphens
    for default in ("(default:gyro)", "(default:filter)", f"(default:{models.DEFAULT_MODEL})",
                    "(default:4/--workers)", "(default:2onaCPUwith2ormorethreads,else1)"):
        assert default in text


@pytest.mark.parametrize("value", ["0", "two"])
def test_infer_refuses_a_bad_worker_count(value, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["infer", "synthetic:handheld", "--workers", value, "--out", str(tmp_path / "out")])
    assert f"argument --workers: expected an integer >= 1, got '{value}'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_evaluate_warns_far_from_the_trained_size(tmp_path, capsys):
    seq = folder.save(synthetic.render("handheld", 2, size=(64, 64), seed=0), tmp_path / "small")
    assert main(["evaluate", str(seq), "--device", "cpu", "--priors", "none", "--no-figures"]) == 0
    err = capsys.readouterr().err
    assert f"warning: small: model '{models.DEFAULT_MODEL}' was trained on 256x512, 128x256, 64x128 inputs" in err


@pytest.mark.parametrize("command", ["infer", "evaluate", "synth"])
def test_out_below_a_file_is_refused_before_any_work(tiny, tmp_path, capsys, command):
    blocker = tmp_path / "afile"
    blocker.write_text("mine")
    out = blocker / "sub"
    argv = {"infer": infer_args(tiny, tiny[1], out),
            "evaluate": ["evaluate", str(tiny[1]), "--model", str(tiny[0]), "--out", str(out)],
            "synth": ["synth", "--frames", "2", "--size", "16x16", "--out", str(out)]}[command]
    line = fails(capsys, argv, f"--out {out} cannot be made: {blocker} is a file")
    assert "Errno" not in line and blocker.read_text() == "mine"


def test_synth_says_what_results_call_the_sequence(tmp_path, capsys):
    out = tmp_path / "my-walk"
    assert main(["synth", "--frames", "2", "--size", "32x64", "--seed", "5", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "(handheld, seed 5, 32x64)" in printed and "results call this sequence 'my-walk'" in printed
    assert folder.load(out).name == "my-walk"  # the name evaluate and infer report


def test_dense_only_prior_takes_fixed_noise_by_default_and_refuses_robust(tiny, tmp_path, capsys):
    """pose-full has no state-space form, so no robust (filter-judged) noise: the default says so and
    fuses with fixed noise; asking for robust explicitly is a one-line error that leaves nothing behind."""
    out = tmp_path / "dense"
    assert main(infer_args(tiny, tiny[1], out, "--prior", "pose-full", "--no-video")) == 0
    assert "note: prior 'pose-full' is dense-only: fusing with --noise fixed" in capsys.readouterr().err
    assert json.loads((out / "run.json").read_text())["noise"] == "fixed"
    again = tmp_path / "robust"
    fails(capsys, infer_args(tiny, tiny[1], again, "--prior", "pose-full", "--noise", "robust"),
          "prior 'pose-full' is not Markovian", "noise 'fixed' or 'learned'")
    assert not again.exists()
