"""The new-user trial's data-loss defects through the CLI: an output never replaces an input (even
with --force), nor anything existing without --force; the error is one line naming the flag and the
path, nothing is destroyed, and the corrected command then runs."""

from __future__ import annotations

import hashlib
import json
import shutil
import stat
from pathlib import Path

import numpy as np
import pytest
import torch
from bag_fixtures import BagSpec, write_bag
from fake_trees import kitti_timestamp, make_euroc, make_kitti_drive

from cli_testing import fails
from mipstereo import models
from mipstereo.cli import main
from mipstereo.data import folder, synthetic

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A random tiny DispNetC checkpoint and a 4-frame 32x64 folder sequence (read-only: copy it)."""
    root = tmp_path_factory.mktemp("outputs")
    torch.manual_seed(0)
    checkpoint = models.save_checkpoint(root / "tiny.pt", models.build("dispnetc", width=0.0625,
                                                                       max_displacement=8))
    seq = folder.save(synthetic.render("handheld", 4, size=(32, 64), seed=3), root / "seq")
    return checkpoint, seq


def infer_args(tiny, seq, out, *extra: str) -> list[str]:
    return ["infer", str(seq), "--model", str(tiny[0]), "--device", "cpu", "--prior", "time", "--no-video",
            "--no-previews", "--out", str(out), *extra]




def digest(path: Path) -> dict[str, str]:
    """Every file under ``path`` (or the file itself) -> its SHA-1: what must survive a refused run."""
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    return {str(p.relative_to(path.parent)): hashlib.sha1(p.read_bytes()).hexdigest() for p in files}


# ------------------------------------------------------------------ defect 1: --bag-out destroys inputs


@pytest.mark.parametrize("force", [[], ["--force"]])
def test_bag_out_that_is_the_input_bag_is_refused_and_the_recording_kept(tiny, tmp_path, capsys, force):
    bag = write_bag(tmp_path / "good.bag", synthetic.render("handheld", 4, size=(32, 64), seed=3),
                    BagSpec(kind="ros1"))
    before = digest(bag)
    fails(capsys, infer_args(tiny, bag, tmp_path / "o", "--bag-out", str(bag), *force),
          f"--bag-out {bag} is the input", "never replaces an input")
    assert digest(bag) == before
    assert not (tmp_path / "o").exists()
    assert main(infer_args(tiny, bag, tmp_path / "o", "--bag-out", str(tmp_path / "fused.bag"))) == 0


@pytest.mark.parametrize("force", [[], ["--force"]])
def test_bag_out_an_existing_plain_folder_is_never_deleted(tiny, tmp_path, capsys, force):
    notes = tmp_path / "d" / "notes.txt"
    notes.parent.mkdir()
    notes.write_text("x")
    fails(capsys, infer_args(tiny, tiny[1], tmp_path / "o", "--bag-out", str(notes.parent), *force),
          f"--bag-out {notes.parent}", "not a ROS 2 bag", "never replaced")
    assert notes.read_text() == "x" and list(notes.parent.iterdir()) == [notes]
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("force", [[], ["--force"]])
def test_bag_out_that_is_the_input_sequence_folder_is_refused_before_any_work(tiny, tmp_path, capsys, force):
    before = digest(tiny[1])
    fails(capsys, infer_args(tiny, tiny[1], tmp_path / "o", "--bag-out", str(tiny[1]), *force),
          f"--bag-out {tiny[1]} is the input")
    fails(capsys, infer_args(tiny, tiny[1], tmp_path / "o", "--bag-out", str(tiny[1] / "fused.mcap"), *force),
          f"--bag-out {tiny[1] / 'fused.mcap'} lies inside the input")
    fails(capsys, infer_args(tiny, tiny[1], tmp_path / "o", "--rerun", str(tiny[1] / "run.rrd"), *force),
          "--rerun", "lies inside the input")
    assert digest(tiny[1]) == before
    assert not (tmp_path / "o").exists()


def test_bag_out_that_holds_the_out_folder_is_refused(tiny, tmp_path, capsys):
    fails(capsys, infer_args(tiny, tiny[1], tmp_path / "b" / "o", "--bag-out", str(tmp_path / "b")),
          f"--bag-out {tmp_path / 'b'} holds --out")
    assert not (tmp_path / "b").exists()


# ------------------------------------------------------------------------ defect 2: silent overwrites


@pytest.mark.parametrize("name", ["fused.bag", "fused.mcap", "fused.rrd"])
def test_an_existing_bag_out_or_rerun_file_needs_force(tiny, tmp_path, capsys, name):
    target = tmp_path / name
    target.write_text("mine")
    flag = "--rerun" if name.endswith(".rrd") else "--bag-out"
    fails(capsys, infer_args(tiny, tiny[1], tmp_path / "o", flag, str(target)), f"{flag} {target} exists",
          "--force")
    assert target.read_text() == "mine"
    assert not (tmp_path / "o").exists()
    assert main(infer_args(tiny, tiny[1], tmp_path / "o", flag, str(target), "--force")) == 0
    assert target.read_bytes() != b"mine" and target.stat().st_size > 1000
    assert stat.S_IMODE(target.stat().st_mode) & 0o044 == 0o044  # readable by others, as every output
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


@pytest.mark.parametrize("where", ["same", "inside", "holding"])
def test_out_that_is_the_input_is_refused_even_with_force(tiny, tmp_path, capsys, where):
    seq = Path(shutil.copytree(tiny[1], tmp_path / "p" / "seq"))
    before = digest(seq)
    out = {"same": seq, "inside": seq / "results", "holding": seq.parent}[where]
    relation = {"same": "is", "inside": "lies inside", "holding": "holds"}[where]
    fails(capsys, infer_args(tiny, seq, out, "--force"), f"--out {out} {relation} the input {seq}")
    assert digest(seq) == before  # its ground-truth disparity/*.png too
    assert sorted(p.name for p in seq.parent.iterdir()) == ["seq"]


# ------------------------------------------------------------------------- the ROS 2 bag folder output


def test_ros2_bag_folder_output_names_its_storage_after_the_folder(tiny, tmp_path, capsys):
    from rosbags.highlevel import AnyReader

    bag = tmp_path / "x"
    assert main(infer_args(tiny, tiny[1], tmp_path / "o", "--bag-out", str(bag))) == 0
    assert sorted(p.name for p in bag.iterdir()) == ["metadata.yaml", "x.mcap"]  # no hidden .x.PID.HEX file
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    fails(capsys, infer_args(tiny, tiny[1], tmp_path / "o2", "--bag-out", str(bag)), f"--bag-out {bag} exists",
          "--force")
    assert main(infer_args(tiny, tiny[1], tmp_path / "o2", "--bag-out", str(bag), "--force")) == 0  # a bag: replaced
    assert sorted(p.name for p in bag.iterdir()) == ["metadata.yaml", "x.mcap"]
    with AnyReader([bag]) as reader:
        assert sum(1 for _ in reader.messages()) == 3 * 4  # disparity, depth, variance per frame


def test_bag_out_with_an_unknown_suffix_is_refused(tiny, tmp_path, capsys):
    target = tmp_path / "x.txt"
    fails(capsys, infer_args(tiny, tiny[1], tmp_path / "o", "--bag-out", str(target)),
          f"--bag-out {target}", "unknown bag format '.txt'", ".mcap", ".bag", "ROS 2 bag folder")
    assert not target.exists() and not (tmp_path / "o").exists()


# ------------------------------------------------------------------------------------------- convert


def test_convert_into_a_non_empty_folder_names_the_force_flag(tiny, tmp_path, capsys):
    out = tmp_path / "c"
    out.mkdir()
    (out / "notes.txt").write_text("x")
    line = fails(capsys, ["convert", str(tiny[1]), "--out", str(out)], f"--out {out} is not empty", "--force")
    assert "overwrite=True" not in line
    assert (out / "notes.txt").read_text() == "x"
    assert main(["convert", str(tiny[1]), "--out", str(out), "--force"]) == 0
    assert len(folder.load(out)) == 4


def test_convert_onto_its_own_input_is_refused_even_with_force(tiny, tmp_path, capsys):
    seq = Path(shutil.copytree(tiny[1], tmp_path / "seq"))
    before = digest(seq)
    fails(capsys, ["convert", str(seq), "--out", str(seq), "--force"], f"--out {seq} is the input")
    assert digest(seq) == before


# ------------------------------------------------------------------- defect 3: silent all-invalid output


def test_infer_with_nan_weights_fails_instead_of_writing_all_zero_maps(tiny, tmp_path, capsys):
    model = models.build("dispnetc", width=0.0625, max_displacement=8)
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.fill_(float("nan"))
    broken = models.save_checkpoint(tmp_path / "nan.pt", model)
    out = tmp_path / "o"
    fails(capsys, infer_args(tiny, tiny[1], out, "--model", str(broken)), "frame 0", "NaN/inf pixels",
          str(broken), "not written")
    assert not out.exists()  # nothing that blocks the retry
    assert main(infer_args(tiny, tiny[1], out)) == 0
    # evaluate refuses the same model with the same check
    assert main(["evaluate", str(tiny[1]), "--model", str(broken), "--priors", "none", "--no-figures",
                 "--device", "cpu"]) == 1
    assert "frame 0 has 2048 NaN/inf pixels" in capsys.readouterr().err


@pytest.mark.parametrize(("key", "value"), [("magnitude", 1e40), ("lengthscale", 1e-30), ("noise_var", 1e40)])
def test_a_prior_file_with_absurd_hyperparameters_is_refused(tiny, tmp_path, capsys, key, value):
    prior = {"kernel": "matern32", "magnitude": 0.5, "lengthscale": 0.4, "noise_var": 0.3, key: value}
    path = tmp_path / "prior.json"
    path.write_text(json.dumps({"format": "mipstereo-prior", "version": 1, "priors": {"time": prior}}))
    fails(capsys, infer_args(tiny, tiny[1], tmp_path / "o", "--prior-file", str(path)), str(path), repr(key),
          "between 1e-08 and 1e+08", f"got {value!r}")
    assert not (tmp_path / "o").exists()


# -------------------------------------------------------------------- defect 4: real data as published


def _published_v1_01_excerpt(root: Path, gt_text: str) -> Path:
    """The EuRoC V1_01 excerpt a VIO project ships as a fixture: cam1/data.csv lists four frames whose
    images are absent, and the ground-truth csv is empty."""
    fake = make_euroc(root, np.random.default_rng(0), n_frames=10, size=(64, 32))
    for ns in fake.frame_ns[3:7]:
        (fake.mav0 / "cam1" / "data" / f"{ns}.png").unlink()
    (fake.mav0 / "state_groundtruth_estimate0" / "data.csv").write_text(gt_text)
    return root


@pytest.mark.parametrize("gt_text", ["", "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m]\n"],
                         ids=["zero-bytes", "header-only"])
def test_a_euroc_excerpt_with_unshipped_frames_and_empty_ground_truth_runs(tiny, tmp_path, capsys, gt_text):
    root = _published_v1_01_excerpt(tmp_path / "V1_01", gt_text)
    out = tmp_path / "o"
    assert main(["infer", str(root), "--model", str(tiny[0]), "--device", "cpu", "--no-video", "--no-previews",
                 "--out", str(out)]) == 0  # the default prior (gyro) runs on the IMU
    err = capsys.readouterr().err
    assert "Traceback" not in err and "error" not in err
    missing = [line for line in err.splitlines() if "listed images are missing" in line]
    assert len(missing) == 1 and "4 listed images" in missing[0] and "cam1/data.csv: 4" in missing[0], err
    gt = [line for line in err.splitlines() if "state_groundtruth_estimate0/data.csv" in line]
    assert len(gt) == 1 and "no data rows" in gt[0] and gt[0].startswith("warning: "), err
    assert len(list((out / "disparity").glob("*.png"))) == 10 - 4  # 11 listed in cam1, 10 in cam0, 4 absent
    # where the ground truth is used, it is a clear error naming the file
    fails(capsys, ["infer", str(root), "--model", str(tiny[0]), "--device", "cpu", "--prior", "pose",
                   "--out", str(tmp_path / "o2")], "needs camera poses", "state_groundtruth_estimate0/data.csv",
          "no data rows")
    assert not (tmp_path / "o2").exists()
    evaluate_line = _evaluate_error(capsys, root, tiny)
    assert "state_groundtruth_estimate0/data.csv has no data rows" in evaluate_line


def _evaluate_error(capsys, root: Path, tiny) -> str:
    assert main(["evaluate", str(root), "--model", str(tiny[0]), "--device", "cpu", "--priors", "none,pose",
                 "--no-figures"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return next(line for line in err.splitlines() if "needs camera poses" in line)


def test_a_kitti_drive_whose_last_oxts_packet_precedes_the_last_frame_runs_with_the_default_prior(
        tiny, tmp_path, capsys):
    fake = make_kitti_drive(tmp_path, np.random.default_rng(0), n_frames=4, size=(32, 64), depth_skip=None)
    oxts_ns = fake.image_ns + np.array([1, -2, 2, -3]) * 1_000_000  # the last packet 3 ms before the last frame
    (fake.drive_dir / "oxts" / "timestamps.txt").write_text("".join(kitti_timestamp(t) + "\n" for t in oxts_ns))
    (fake.drive_dir / "image_03" / "data" / "0000000001.png").unlink()  # and a frame without its right image
    out = tmp_path / "o"
    assert main(["infer", str(fake.drive_dir), "--model", str(tiny[0]), "--device", "cpu", "--no-video",
                 "--no-previews", "--out", str(out)]) == 0  # the default prior: gyro
    err = capsys.readouterr().err
    assert "imu.csv" not in err and "Traceback" not in err
    assert [line for line in err.splitlines() if "only one of their two images" in line] != []
    assert len(list((out / "disparity").glob("*.png"))) == 3


def test_resume_rewrites_a_middle_frame_whose_png_was_deleted(tiny, tmp_path):
    out = tmp_path / "o"
    assert main(infer_args(tiny, tiny[1], out)) == 0
    first = (out / "disparity" / "000001.png").read_bytes()
    (out / "disparity" / "000001.png").unlink()
    assert main([*infer_args(tiny, tiny[1], out), "--resume"]) == 0
    assert sorted(p.name for p in (out / "disparity").glob("*.png")) == [f"{i:06d}.png" for i in range(4)]
    assert (out / "disparity" / "000001.png").read_bytes() == first  # the same estimate as the first run


def test_a_repeated_bag_option_is_refused_not_silently_the_last(tiny, tmp_path, capsys):
    bag = write_bag(tmp_path / "run", synthetic.render("handheld", 4, size=(32, 64), seed=3), BagSpec())
    fails(capsys, infer_args(tiny, f"{bag}?imu=none&imu=/imu0", tmp_path / "o"), "bag option imu is given more "
          "than once")
    assert not (tmp_path / "o").exists()
