"""`mipstereo evaluate` end to end on a rendered sequence, and the pooling of the ALL rows."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from PIL import Image

from mipstereo import metrics, models
from mipstereo.cli import main
from mipstereo.evaluate import RESULT_FIELDS, _aggregate, _pixel_counts, fusion_fields, row_key


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    model = models.build("dispnetc", width=0.0625, max_displacement=8)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    models.save_checkpoint(path, model, priors={}, metadata={"note": "random init, for tests"})
    return path


def test_evaluate_command_writes_table_json_csv_and_figures(checkpoint, tmp_path, capsys):
    out = tmp_path / "eval"
    code = main(["evaluate", "synthetic:handheld:3:6:64x128", "--model", str(checkpoint),
                 "--priors", "none,time,gyro,time*gyro,pose,output-gp,output-ema,sgbm", "--out", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "| gyro | smoother |" in printed and "| sgbm |" in printed
    rows = json.loads((out / "results.json").read_text())
    priors = {r["prior"] for r in rows if r["sequence"] == "ALL"}
    assert priors == {"none", "time", "gyro", "time*gyro", "pose", "output-gp", "output-ema", "sgbm"}
    for row in rows:
        assert set(row) == set(RESULT_FIELDS)
        for key in ("d1_all", "epe", "ssim", "psnr", "tepe"):  # synthetic data has GT: nothing is null
            assert isinstance(row[key], float) and math.isfinite(row[key]), (row["prior"], key)
        assert 0 <= row["d1_all"] <= 100 and row["fps"] > 0 and row["n_frames"] == 6
    assert (out / "results.csv").read_text().splitlines()[0].split(",") == list(RESULT_FIELDS)
    figures = sorted((out / "figures").rglob("*.png"))
    names = {p.name for p in figures}
    assert {"distance_covariance.png", "latent_correlation.png", "per_frame_d1.png", "frames.png"} <= names
    for path in figures:
        with Image.open(path) as image:
            assert image.size[0] > 100 and image.size[1] > 100


def test_broken_sequence_is_reported_and_skipped(checkpoint, tmp_path, capsys):
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "frames.csv").write_text("index,timestamp_s,left,right\n0,abc,left/0.png,right/0.png\n")
    code = main(["evaluate", str(broken), "synthetic:driving:4:4:64x128", "--model", str(checkpoint),
                 "--priors", "none,gyro", "--no-figures", "--out", str(tmp_path / "o")])
    assert code == 1  # something failed
    assert "skipped broken" in capsys.readouterr().err
    rows = json.loads((tmp_path / "o" / "results.json").read_text())
    assert {r["sequence"] for r in rows} == {"driving-s4", "ALL"}


def test_all_rows_pool_pixels_across_sequences():
    """D1/EPE of ALL = over the union of pixels, not the mean of per-sequence values."""
    rng = np.random.default_rng(0)
    gts = [rng.uniform(5, 50, (2, 8, 8)), rng.uniform(5, 50, (3, 8, 8))]
    gts[1][:, :4] = 0  # half the second sequence has no GT
    preds = [g + rng.normal(0, 3, g.shape) for g in gts]
    rows = [{"sequence": f"s{k}", "prior": "none", "mode": "smoother", "n_frames": len(g), "ssim": 0.5,
             "psnr": 30.0, "tepe": 1.0, "flicker": 1.0, "fps": 10.0, "fps_encoder": 20.0, "fps_fusion": None,
             "fps_decoder": 20.0, **fusion_fields(None)} for k, g in enumerate(gts)]
    pooled = [{row_key(rows[0]): _pixel_counts(p, g)} for p, g in zip(preds, gts, strict=True)]
    (agg,) = _aggregate(rows, pooled)
    all_pred, all_gt = np.concatenate(preds), np.concatenate(gts)  # one 5-frame sequence
    assert agg["d1_all"] == pytest.approx(metrics.d1_all(all_pred, all_gt))
    assert agg["epe"] == pytest.approx(metrics.epe(all_pred, all_gt))
    assert agg["fps"] == pytest.approx(10.0) and agg["fps_fusion"] is None


def test_torchrun_shards_sequences_and_rank0_merges(checkpoint, tmp_path):
    """Two gloo processes: each evaluates its share; rank 0's table equals a 1-process run's."""
    import subprocess
    import sys

    sources = [f"synthetic:handheld:{s}:3:64x128" for s in (5, 6, 7)]
    args = [*sources, "--model", str(checkpoint), "--priors", "none,gyro", "--no-figures"]
    single = tmp_path / "single"
    assert main(["evaluate", *args, "--out", str(single)]) == 0
    env = {**__import__("os").environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "mipstereo", "evaluate", *args, "--out", str(tmp_path / "multi")]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    one = json.loads((single / "results.json").read_text())
    two = json.loads((tmp_path / "multi" / "results.json").read_text())
    key = lambda r: (r["sequence"], r["prior"])  # noqa: E731
    assert sorted(map(key, one)) == sorted(map(key, two))
    for a, b in zip(sorted(one, key=key), sorted(two, key=key), strict=True):
        for field in ("d1_all", "epe", "ssim", "psnr", "tepe"):
            assert a[field] == pytest.approx(b[field], rel=1e-5, abs=1e-6), (a["sequence"], a["prior"], field)


def _saved(tmp_path, name: str, seed: int = 1, **changes):
    """A rendered 4-frame 64x128 sequence saved in the folder format at tmp_path/name."""
    import dataclasses

    from mipstereo.data import folder, synthetic

    seq = dataclasses.replace(synthetic.render("handheld", 4, size=(64, 128), seed=seed), **changes)
    return folder.save(seq, tmp_path / name)


def test_a_defect_in_a_later_frame_fails_that_sequence_only(checkpoint, tmp_path, capsys):
    broken = _saved(tmp_path, "broken")
    png = broken / "left" / "000002.png"
    png.write_bytes(png.read_bytes()[:100])  # truncated: found only when frame 2 is read
    out = tmp_path / "o"
    code = main(["evaluate", str(broken), "synthetic:driving:4:4:64x128", "--model", str(checkpoint),
                 "--priors", "none,gyro", "--no-figures", "--out", str(out)])
    assert code == 1
    err = capsys.readouterr().err
    assert "skipped broken:" in err and "000002.png" in err and "Traceback" not in err
    rows = json.loads((out / "results.json").read_text())
    assert {r["sequence"] for r in rows} == {"driving-s4", "ALL"}  # the good sequence's rows are kept
    failures = json.loads((out / "failures.json").read_text())
    assert [f["sequence"] for f in failures] == ["broken"] and "000002.png" in failures[0]["error"]


def test_a_prior_a_sequence_cannot_run_is_reported_not_dropped(checkpoint, tmp_path, capsys):
    plain = _saved(tmp_path, "no-motion", gyro=None, poses=None)
    out = tmp_path / "o"
    code = main(["evaluate", str(plain), "--model", str(checkpoint), "--priors", "none,gyro,pose",
                 "--no-figures", "--out", str(out)])
    assert code == 1
    err = capsys.readouterr().err
    assert "skipped no-motion: prior 'gyro' needs a gyroscope stream, and sequence 'no-motion' has none" in err
    assert "skipped no-motion: prior 'pose' needs camera poses, and sequence 'no-motion' has none" in err
    assert {r["prior"] for r in json.loads((out / "results.json").read_text())} == {"none"}
    assert len(json.loads((out / "failures.json").read_text())) == 2


def test_a_non_empty_out_or_a_file_is_refused_before_any_work(checkpoint, tmp_path, capsys):
    out = tmp_path / "used"
    out.mkdir()
    (out / "notes.txt").write_text("keep")
    args = ["evaluate", "synthetic:handheld:0:3:64x128", "--model", str(checkpoint), "--priors", "none"]
    assert main([*args, "--out", str(out)]) == 2
    assert "--out " + str(out) + " is not empty" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["notes.txt"]
    assert main([*args, "--out", str(out / "notes.txt")]) == 2
    assert "is a file; give a folder" in capsys.readouterr().err


def test_two_sequences_with_the_same_folder_name_are_told_apart(checkpoint, tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    first, second = _saved(tmp_path / "a", "seq", seed=1), _saved(tmp_path / "b", "seq", seed=2)
    out = tmp_path / "o"
    assert main(["evaluate", str(first), str(second), "--model", str(checkpoint), "--priors", "none",
                 "--no-figures", "--out", str(out)]) == 0
    rows = json.loads((out / "results.json").read_text())
    assert [r["sequence"] for r in rows] == ["seq", "seq#2", "ALL"]
    assert rows[0]["epe"] != rows[1]["epe"] and rows[2]["n_frames"] == 8


def test_a_gyro_that_stops_early_skips_the_gyro_priors_only(checkpoint, tmp_path, capsys):
    seq = _saved(tmp_path, "short-imu")
    lines = (seq / "imu.csv").read_text().splitlines()
    (seq / "imu.csv").write_text("\n".join(lines[: len(lines) // 2]) + "\n")  # stops before the last frame
    out = tmp_path / "o"
    code = main(["evaluate", str(seq), "--model", str(checkpoint), "--priors", "none,time,gyro,output-gp",
                 "--no-figures", "--out", str(out)])
    assert code == 1
    err = capsys.readouterr().err
    assert "skipped short-imu: prior 'gyro': the gyroscope stream of sequence 'short-imu' (imu.csv) covers [0, " in err
    rows = json.loads((out / "results.json").read_text())
    assert {r["prior"] for r in rows if r["sequence"] == "short-imu"} == {"none", "time", "output-gp"}
