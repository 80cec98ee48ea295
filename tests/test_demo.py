"""`mipstereo demo`: the main job writes the evaluate schema, figures and a video."""

from __future__ import annotations

import json

import imageio.v3 as iio
import torch

from mipstereo import models
from mipstereo.cli import main
from mipstereo.evaluate import RESULT_FIELDS


def test_demo_writes_results_figures_and_video(tmp_path, capsys):
    torch.manual_seed(0)
    ckpt = tmp_path / "tiny.pt"
    models.save_checkpoint(ckpt, models.build("dispnetc", width=0.0625, max_displacement=8))
    out = tmp_path / "demo"
    assert main(["demo", "--model", str(ckpt), "--frames", "4", "--size", "64x128", "--out", str(out)]) == 0
    assert "| gyro | filter |" in capsys.readouterr().out
    rows = json.loads((out / "results.json").read_text())
    assert {r["sequence"] for r in rows} == {"handheld-s0", "driving-s0", "ALL"}
    assert {(r["prior"], r["mode"]) for r in rows if r["sequence"] == "ALL"} >= {
        ("none", "-"), ("gyro", "smoother"), ("gyro", "filter"), ("output-gp", "smoother"), ("sgbm", "-")}
    assert all(set(r) == set(RESULT_FIELDS) for r in rows)
    assert len(list((out / "figures").rglob("*.png"))) >= 8
    video = iio.imread(out / "video.mp4", index=None)
    assert video.shape[0] == 4 and video.shape[2] >= 4 * 128  # left | GT | no prior | gyro

    # An earlier demo's folder is replaced; any other non-empty folder is refused.
    assert main(["demo", "--model", str(ckpt), "--frames", "3", "--size", "64x128", "--out", str(out)]) == 0
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep")
    assert main(["demo", "--model", str(ckpt), "--out", str(other)]) == 2
    assert (other / "notes.txt").read_text() == "keep"
