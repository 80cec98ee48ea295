"""Cost of all evaluation metrics per frame, next to a DispNetC forward pass at the same size.

Issue 5 asks that computing every metric (D1-all, EPE, SSIM, PSNR, TEPE, flicker) cost < 10 % of the
network's time per frame. Prints a markdown table: min and median ms/frame over repeats (the machine
is shared, so the min is the less disturbed figure), and the metrics/network ratio.

    python benchmarks/metrics_overhead.py [--height 256 --width 512 --frames 16 --repeats 5]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from mipstereo import metrics
from mipstereo.models.dispnetc import DispNetC


def _times_ms(fn, frames: int, repeats: int) -> np.ndarray:
    fn()  # warm-up: allocator, thread pool, lazy imports
    out = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        out.append((time.perf_counter() - start) * 1e3 / frames)
    return np.array(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--frames", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--net-width", type=float, default=0.5, help="DispNetC channel multiplier")
    args = parser.parse_args()
    n, h, w = args.frames, args.height, args.width
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
    right = np.roll(left, -8, axis=2)
    gt = rng.uniform(1, 80, (n, h, w)).astype(np.float32)
    gt[rng.random(gt.shape) < 0.7] = 0.0  # KITTI-like sparse ground truth
    pred = (np.where(gt > 0, gt, 30.0) + rng.normal(0, 2, gt.shape)).astype(np.float32)

    rows = {
        "evaluate_sequence (all 6 metrics)": lambda: metrics.evaluate_sequence(pred, left, right, gt),
        "d1_all + epe": lambda: metrics.d1_all(pred, gt),
        "photometric_ssim (warp + SSIM)": lambda: metrics.photometric_ssim(left, right, pred),
        "flicker (with left images)": lambda: metrics.flicker(pred, left),
        "tepe": lambda: metrics.tepe(pred, gt),
    }
    results = {name: _times_ms(fn, n, args.repeats) for name, fn in rows.items()}

    net = DispNetC(width=args.net_width).eval()
    batch = 4
    l_t = torch.rand(batch, 3, h, w)
    r_t = torch.rand(batch, 3, h, w)

    def forward() -> None:
        with torch.inference_mode():
            net(l_t, r_t)

    net_row = f"DispNetC(width={args.net_width}) forward, batch {batch}"
    results[net_row] = _times_ms(forward, batch, args.repeats)
    net_ms = float(results[net_row].min())

    print(f"{n} frames of {h}x{w}, torch {torch.__version__}, {torch.get_num_threads()} threads\n")
    print("| work | min ms/frame | median ms/frame | min / network |")
    print("|---|---:|---:|---:|")
    for name, t in results.items():
        print(f"| {name} | {t.min():.2f} | {np.median(t):.2f} | {t.min() / net_ms:.1%} |")


if __name__ == "__main__":
    main()
