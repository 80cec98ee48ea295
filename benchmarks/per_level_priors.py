"""Test-time per-level priors: does fusing every level pay once each level has its own prior?

Fits every level's GP prior by marginal likelihood on one unlabelled calibration sequence per scene
type (held-out seed 900, 40 frames; what `mipstereo fit-prior --levels all` does), then fuses every
level of held-out test sequences (seeds 3, 4 handheld; 0, 5 driving; 30 frames at 128x256, clean,
and with frames 7, 15, 16, 24 forced to glare/dropout) and compares with no prior and the model's
own latent prior. Prints D1-all %, EPE px, TEPE px and the faulty frames' EPE, per scene type.

    OMP_NUM_THREADS=1 python benchmarks/per_level_priors.py [--model M]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from mipstereo import metrics, models
from mipstereo.data.synthetic import render
from mipstereo.fit_prior import FitPriorConfig, fit_priors
from mipstereo.fusion import SequenceEstimator

FRAMES, SIZE, FAULTY = 30, (128, 256), (7, 15, 16, 24)
TESTS = [("handheld", 3), ("driving", 0), ("handheld", 4), ("driving", 5)]
KINDS = ("gyro", "pose", "time")


def calibrate(model) -> dict[str, dict]:
    """preset -> kind -> fitted prior dict (every level)."""
    fitted = {}
    for preset in ("handheld", "driving"):
        cal = render(preset, 40, size=SIZE, seed=900)
        config = FitPriorConfig(priors=KINDS, levels="all", steps=150, progress=False, max_dims=4096)
        fitted[preset] = fit_priors(model, cal, config, models.trained_priors(model)).priors
    return fitted


def methods() -> list[tuple[str, str, dict, bool]]:
    """(prior, mode, fusion keywords, use the calibrated priors)."""
    out = [("none", "smoother", {}, False)]
    for kind in KINDS:
        for mode in ("smoother", "filter"):
            out += [(kind, mode, {"levels": "latent"}, False), (kind, mode, {"levels": "all"}, True),
                    (kind, mode, {"levels": "all", "compensate": "rotation"}, True),
                    (kind, mode, {"levels": "all", "noise": "robust"}, True)]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="dispnetc-small-flying-wise")
    args = parser.parse_args()
    torch.set_num_threads(1)
    model = models.load(args.model)
    fitted = calibrate(model)
    rows: dict[tuple, list[dict]] = {}
    for preset, seed in TESTS:
        for faulty in (False, True):
            options = {"corruptions": {"bad_frames": FAULTY, "bad_frame_prob": 0.0}} if faulty else {}
            seq = render(preset, FRAMES, size=SIZE, seed=seed, clean=not faulty, **options)
            gt, mask = np.asarray(seq.disparity), np.isin(np.arange(FRAMES), FAULTY if faulty else ())
            encoded = SequenceEstimator(model, "none").encode(seq)
            for prior, mode, fusion, calibrated in methods():
                gp_prior = fitted[preset][prior] if calibrated else None
                d = SequenceEstimator(model, prior, mode, gp_prior=gp_prior, **fusion).decode_encoded(seq, encoded)
                key = (prior, mode, "fit" if calibrated else "model", *fusion.values())
                rows.setdefault((faulty, preset, key), []).append({
                    "d1": metrics.d1_all(d.disparity, gt), "epe": metrics.epe(d.disparity, gt),
                    "tepe": metrics.tepe(d.disparity, gt),
                    "epe_faulty": metrics.epe(d.disparity[mask], gt[mask]) if faulty else np.nan})
            encoded.close()
    print(f"# per-level priors at test time — model {args.model}; D1-all % | EPE px | TEPE px | EPE faulty px\n")
    for faulty in (False, True):
        for preset in ("handheld", "driving"):
            print(f"\n### {preset}, {'faulty' if faulty else 'clean'}\n")
            for (f, p, key), values in rows.items():
                if (f, p) == (faulty, preset):
                    m = {k: np.mean([v[k] for v in values]) for k in values[0]}
                    print(" ".join(map(str, key)), f"| {m['d1']:.2f} | {m['epe']:.3f} | {m['tepe']:.3f} | "
                          f"{m['epe_faulty']:.3f}")


if __name__ == "__main__":
    main()
