"""`mipstereo demo`: a short run of the bench suite with its headline table, figures and a video."""

from __future__ import annotations

import json

import imageio.v3 as iio
import pytest
import torch

from mipstereo import bench, models
from mipstereo.cli import main


@pytest.mark.slow  # 8 tiny sequences through every method: ~8 s, more on a loaded box
def test_demo_writes_headline_results_figures_and_video(tmp_path, capsys):
    torch.manual_seed(0)
    ckpt = tmp_path / "tiny.pt"
    models.save_checkpoint(ckpt, models.build("dispnetc", width=0.0625, max_displacement=8))
    out = tmp_path / "demo"
    out.mkdir()  # an earlier demo's folder (it has the marker) is replaced without asking
    (out / ".mipstereo-demo").write_text("written by mipstereo demo\n")
    (out / "stale.txt").write_text("from an earlier run")
    assert main(["demo", "--model", str(ckpt), "--frames", "3", "--size", "32x64", "--out", str(out)]) == 0
    assert not (out / "stale.txt").exists()
    printed = capsys.readouterr().out
    assert "| condition | best fused |" in printed
    conditions = [c.name for c in bench.V1.conditions if not c.full_only]
    for condition in conditions:  # one headline line per condition, with the sign of each change
        line = next(x for x in printed.splitlines() if x.startswith(f"| {condition} |"))
        assert line.count(" %") >= 2
    result = json.loads((out / "results.json").read_text())
    assert {r["condition"] for r in result["rows"]} == set(conditions)
    assert {r["seed"] for r in result["rows"]} == {0}  # the demo's seed, not the suite's
    assert len(list((out / "figures").glob("*.png"))) == 2 * len(conditions)
    video = iio.imread(out / "video.mp4", index=None)
    assert video.shape[0] == 3 and video.shape[2] >= 4 * 64  # left | GT | no prior | gyro

    other = tmp_path / "mine"  # any other non-empty folder is refused
    other.mkdir()
    (other / "notes.txt").write_text("keep")
    assert main(["demo", "--model", str(ckpt), "--out", str(other)]) == 2
    assert (other / "notes.txt").read_text() == "keep"
