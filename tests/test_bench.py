"""`mipstereo bench`: the suite's conditions, the faulty/clean split, the intervals, and a --quick run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from mipstereo import bench, models
from mipstereo.cli import main
from mipstereo.data import synthetic
from mipstereo.data.synthetic.imu import clean_rates


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    models.save_checkpoint(path, models.build("dispnetc", width=0.0625, max_displacement=8))
    return path


def test_split_scores_against_numpy(rng):
    gt = rng.uniform(2, 40, (5, 6, 7)).astype(np.float32)
    gt[:, 0] = 0  # no ground truth on the first row
    pred = gt + rng.normal(0, 4, gt.shape).astype(np.float32)
    bad = np.array([False, True, False, False, True])
    got = bench._split_scores(pred, gt, bad)
    for part, frames in (("faulty", bad), ("clean", ~bad)):
        p, g = pred[frames][:, 1:], gt[frames][:, 1:]
        err = np.abs(p - g)
        assert got[f"epe_{part}"] == pytest.approx(err.mean(), rel=1e-5)
        assert got[f"d1_{part}"] == pytest.approx(100 * np.mean((err > 3) & (err > 0.05 * g)), rel=1e-5)
    none = bench._split_scores(pred, gt, np.zeros(5, bool))
    assert none["epe_faulty"] is None and none["d1_faulty"] is None and none["epe_clean"] is not None
    assert all(v is None for v in bench._split_scores(pred, None, bad).values())


def test_t_interval_uses_the_student_quantile():
    values = [1.0, 2.0, 4.0, 3.0, 5.0]
    half = 2.7764451052 * np.std(values, ddof=1) / np.sqrt(5)  # t_{0.975, 4} from the tables
    low, high = bench.t_interval(values)
    assert (low, high) == pytest.approx((3.0 - half, 3.0 + half))
    assert bench.t_interval([1.0]) is None


def test_aggregate_means_intervals_and_missing_faulty_frames():
    def row(seq: str, epe: float, faulty: float | None) -> dict:
        return {"suite": "v1", "condition": "faults", "sequence": seq, "method": "gyro/smoother", "prior": "gyro",
                "mode": "smoother", "levels": "latent", "compensate": "none", "noise": "fixed", "n_frames": 10,
                "n_faulty": 0 if faulty is None else 1, "epe": epe, "epe_faulty": faulty,
                **dict.fromkeys(("d1_all", "tepe", "flicker", "ssim", "psnr", "fps", "d1_faulty", "d1_clean",
                                 "epe_clean"))}

    (agg,) = bench.aggregate([row("a", 1.0, 2.0), row("b", 2.0, None), row("c", 3.0, 4.0)])
    assert agg["sequence"] == "ALL" and agg["n_sequences"] == 3 and agg["n_faulty"] == 2
    assert agg["epe"] == pytest.approx(2.0) and agg["epe_ci95"] == pytest.approx(list(bench.t_interval([1, 2, 3])))
    assert agg["epe_faulty"] == pytest.approx(3.0) and agg["n_epe_faulty"] == 2  # b had no faulty frames
    assert agg["d1_all"] is None and agg["d1_all_ci95"] is None


def _render(name: str, preset: str = "handheld", frames: int = 10):
    cond = next(c for c in bench.V1.conditions if c.name == name)
    return bench.SequenceSpec(cond, preset, 101, frames, (32, 64)).render()


def test_conditions_render_what_they_claim():
    faults = _render("faults", frames=20)
    assert faults.extras["bad_frames"].sum() == 2  # 10 % of 20 frames; too short for the occluder
    assert set(faults.extras["bad_kind"][faults.extras["bad_frames"]]) <= {"glare", "dropout"}
    long_faults = _render("faults", frames=40)
    kinds = list(long_faults.extras["bad_kind"][long_faults.extras["bad_frames"]])
    assert kinds.count("occluder") in range(3, 7) and len(kinds) - kinds.count("occluder") == 1  # 10 % in all
    clean = _render("clean")
    assert not clean.extras["bad_frames"].any() and np.all(clean.extras["exposure_gain"] == 1.0)
    degraded = _render("gyro-degraded")
    assert np.diff(degraded.gyro.t) == pytest.approx(np.full(len(degraded.gyro.t) - 1, 0.02))  # 50 Hz
    default = synthetic.PRESETS["handheld"]
    options = bench._gyro_degraded(default, 10, 101)["gyro_noise"]
    noise = default.gyro_noise
    assert options == {"bias_std": 5 * noise.bias_std, "noise_density": 5 * noise.noise_density}
    low = bench._low_light(default, 10, 101)["corruptions"]
    assert np.sqrt(low["shot_noise"]) == pytest.approx(4 * np.sqrt(default.corruptions.shot_noise))
    assert low["exposure_s"] == pytest.approx(4 * default.corruptions.exposure_s)
    exposure = _render("exposure", frames=20)
    assert np.std(np.log(exposure.extras["exposure_gain"][:, 0])) > 0.1  # strong flicker (default: 0.03)
    assert _render("unseen", preset="orbit").name == "orbit-s101"


def test_shaky_adds_fast_bursts_to_the_same_scene():
    duration = 4.0
    shaky = bench._shaky(synthetic.PRESETS["handheld"], 41, 101)["world"]
    scene_a, path_a = synthetic.PRESETS["handheld"].world(np.random.default_rng([101, 0]), duration)
    scene_b, path_b = shaky(np.random.default_rng([101, 0]), duration)
    assert len(scene_a.planes) == len(scene_b.planes) and path_a.bursts is None and path_b.bursts is not None
    np.testing.assert_array_equal([p.origin for p in scene_a.planes], [p.origin for p in scene_b.planes])
    t = np.arange(0, duration, 0.005)
    calm, jerky = (np.linalg.norm(clean_rates(p, t), axis=1).max() for p in (path_a, path_b))
    assert calm < 0.8 < jerky  # rad/s: bursts of fast rotation
    assert jerky <= path_b.bursts.peak_rate() + calm + 1e-6
    outside = t < path_b.bursts.start_s.min()
    np.testing.assert_allclose(path_a.pose(t[outside])[1], path_b.pose(t[outside])[1])


def test_quick_selects_one_short_sequence_per_condition_and_skips_long():
    quick = bench.V1.sequences(quick=True)
    assert [s.condition.name for s in quick] == [c.name for c in bench.V1.conditions if not c.full_only]
    assert {s.preset for s in quick} == {"handheld", "driving", "orbit"} and {s.frames for s in quick} == {10}
    full = bench.V1.sequences()
    assert len([s for s in full if s.condition.name == "long"]) == 1 and len(full) == 7 * 2 * 3 + 3 + 1
    assert all(0 <= s.seed <= 999 and s.seed != 0 for s in full)  # test seeds; 0 is the demo's


@pytest.mark.slow  # 8 small sequences through every method: ~15 s
def test_quick_bench_through_the_cli(checkpoint, tmp_path, capsys):
    out = tmp_path / "bench"
    code = main(["bench", "--quick", "--model", str(checkpoint), "--size", "48x96", "--frames", "5",
                 "--out", str(out)])
    assert code == 0  # its time is measured in benchmarks/RESULTS.md, not asserted here
    printed = capsys.readouterr().out
    assert "Best fused configuration per condition" in printed and "| faults |" in printed
    result = json.loads((out / "results.json").read_text())
    assert result["suite"] == "v1" and result["quick"] and result["failures"] == []
    conditions = [c.name for c in bench.V1.conditions if not c.full_only]
    from mipstereo.evaluate import method_key, split_fusion

    engine = [split_fusion(f)[0] for f in bench.runnable_fusions(models.load(checkpoint), bench.FUSIONS) if f]
    assert {"levels": "all"} in engine and all(f.get("noise") != "learned" for f in engine)  # no heads
    methods = {"none", "output-gp/smoother", "output-gp/filter", "output-ema", "sgbm"} | {
        f"{p}/{m}" for p in bench.V1.priors if p != "none" for m in bench.V1.modes} | {
        method_key("gyro", "filter", f) for f in engine}
    for condition in conditions:
        rows = [r for r in result["rows"] if r["condition"] == condition]
        assert {r["method"] for r in rows} == methods
        assert {a["method"] for a in result["aggregated"] if a["condition"] == condition} == methods
        assert (out / "tables" / f"{condition}.md").read_text().startswith(f"### {condition}")
        for figure in (f"{condition}_epe_bars.png", f"{condition}_per_frame_epe.png"):
            with Image.open(out / "figures" / figure) as image:
                assert image.size[0] > 300
    for r in result["rows"]:
        assert r["fps"] > 0 and 0 <= r["d1_all"] <= 100 and r["n_frames"] == 5
        fused = r["prior"] not in ("none", "output-gp", "output-ema", "sgbm")
        paper = "/levels=" not in r["method"] and "/noise=" not in r["method"]
        expected = ("latent", "none", "fixed") if fused and paper else ("-",) * 3 if not fused else None
        assert expected is None or (r["levels"], r["compensate"], r["noise"]) == expected
        if r["condition"] == "faults":  # 10 % of 5 frames rounds to one faulty frame
            assert r["n_faulty"] == 1 and r["epe_faulty"] is not None and r["epe_clean"] is not None
        if r["condition"] == "clean":
            assert r["n_faulty"] == 0 and r["epe_faulty"] is None and r["epe_clean"] == pytest.approx(r["epe"])
    assert json.loads((out / "failures.json").read_text()) == []
    # A second run into the same folder is refused before any work, and leaves it alone.
    assert main(["bench", "--quick", "--model", str(checkpoint), "--out", str(out)]) == 2
    assert "is not empty" in capsys.readouterr().err
    assert json.loads((out / "results.json").read_text()) == result


def test_bench_rejects_an_unknown_suite(tmp_path, capsys):
    assert main(["bench", "--suite", "v0", "--out", str(tmp_path / "o")]) == 2
    assert "--suite 'v0' is not a suite; choose one of v1" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_paired_change_against_none_is_per_sequence():
    def row(seq: str, method: str, epe: float) -> dict:
        prior = method.split("/")[0]
        return {"suite": "v1", "condition": "c", "sequence": seq, "method": method, "prior": prior,
                "mode": "smoother" if "/" in method else "-", "levels": "-", "compensate": "-", "noise": "-",
                "n_frames": 4, "n_faulty": 0, "epe": epe,
                **dict.fromkeys(("d1_all", "tepe", "flicker", "ssim", "psnr", "fps", "d1_faulty", "epe_faulty",
                                 "d1_clean", "epe_clean"))}

    # Scenes differ by 1-5 px, the method lowers each by 0.2-0.3 px: only the paired interval sees it.
    base, better = [1.0, 3.0, 5.0], [0.8, 2.75, 4.7]
    rows = [row(s, "none", b) for s, b in zip("abc", base, strict=True)]
    rows += [row(s, "gyro/smoother", v) for s, v in zip("abc", better, strict=True)]
    agg = {a["method"]: a for a in bench.aggregate(rows)}["gyro/smoother"]
    diffs = [v - b for v, b in zip(better, base, strict=True)]
    assert agg["epe_vs_none"] == pytest.approx(np.mean(diffs))
    assert agg["epe_vs_none_ci95"] == pytest.approx(list(bench.t_interval(diffs)))
    assert agg["epe_vs_none_ci95"][1] < 0  # the change is significant ...
    assert agg["epe_ci95"][1] - agg["epe_ci95"][0] > 5.0  # ... while the per-method interval spans the scenes
    assert agg["epe_faulty_vs_none"] is None
