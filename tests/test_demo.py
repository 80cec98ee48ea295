"""`mipstereo demo`: a short run of the bench suite with its headline table, figures and a video."""

from __future__ import annotations

import json

import imageio.v3 as iio
import pytest
import torch

from mipstereo import bench, models
from mipstereo.cli import main
from mipstereo.evaluate import method_key
from mipstereo.fusion import DEFAULT_FUSION
from mipstereo.infer import InferConfig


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
    conditions = [c.name for c in bench.V1.conditions if not c.full_only]
    result = json.loads((out / "results.json").read_text())
    assert {r["condition"] for r in result["rows"]} == set(conditions)
    assert {r["seed"] for r in result["rows"]} == {0}  # the demo's seed, not the suite's
    # What `mipstereo infer` runs by default, spelled out from its own config, not from the bench module
    infer = InferConfig()
    default = method_key(infer.prior, infer.mode, {"levels": infer.levels, "compensate": infer.compensate,
                                                   "noise": infer.noise})
    assert default == method_key("gyro", "filter", DEFAULT_FUSION.as_dict())
    rows = {(r["condition"], r["method"]): r for r in result["rows"]}  # one sequence per condition
    lines = printed.splitlines()
    for condition in conditions:  # the default row beside no prior and output-gp/filter, with the run's numbers
        for label, method in (("none", "none"), ("default fusion", default), ("output-gp/filter", "output-gp/filter")):
            line = next(x for x in lines if x.startswith(f"| {condition} | {label} |"))
            row = rows[(condition, method)]
            cells = [c.strip() for c in line.strip("|").split("|")]
            assert float(cells[2]) == pytest.approx(row["epe"], abs=5e-4)
            assert float(cells[8]) == pytest.approx(row["tepe"], abs=5e-4)
            if method != "none":  # its change against no prior on the same sequence
                change = 100 * (row["epe"] - rows[(condition, "none")]["epe"]) / rows[(condition, "none")]["epe"]
                assert float(cells[3].rstrip(" %")) == pytest.approx(change, abs=0.051)
    headline = next(x for x in lines if x.startswith("default fusion ("))
    assert default in headline and "against no prior" in headline and "TEPE" in headline
    summary = (out / "summary.md").read_text()  # the best-of search stays there, marked as optimistic
    assert "| condition | best fused |" in summary and "picked on these same sequences" in summary
    assert "| condition | best fused |" not in printed
    assert len(list((out / "figures").glob("*.png"))) == 2 * len(conditions)
    video = iio.imread(out / "video.mp4", index=None)
    assert video.shape[0] == 3 and video.shape[2] >= 4 * 64 and video.shape[1] > 32  # 4 panels under captions

    other = tmp_path / "mine"  # any other non-empty folder is refused
    other.mkdir()
    (other / "notes.txt").write_text("keep")
    assert main(["demo", "--model", str(ckpt), "--out", str(other)]) == 2
    assert (other / "notes.txt").read_text() == "keep"
