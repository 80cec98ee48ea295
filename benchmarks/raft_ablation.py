"""A short ablation of a small RAFT-style model on a CPU: width, iterations and crop at equal wall time.

Each setting changes one thing from the base (``configs/raft-stereo-small-flying.toml``'s [model] and
[data], overridden by the setting's ``--set``-style entries). Per setting:

- *train step*: mean seconds of a stage-1 step (batch of ``stage1.batch_size`` crops, ``train_iters``
  unrolled), over every step after the first;
- *infer 256x512*: median seconds of one 256x512 forward in eval mode at the setting's test iterations,
  after one warm-up run (3 runs);
- *val D1 / EPE*: after ``--minutes`` of stage-1 training (the same wall time for every setting, the same
  seed, the recipe's schedule shape: linear warm-up, then constant ``stage1.lr``), D1-all (%) and EPE (px) of
  the per-frame network (no prior) on held-out synthetic validation sequences (seeds 100,000 + k, never
  trained on) of every preset of the recipe at 256x512, scored as ``mipstereo train`` validates.

    PYTHONPATH=src OMP_NUM_THREADS=1 python benchmarks/raft_ablation.py --minutes 8 --threads 1

The train loss is the sum over iterations of 0.9**k x the mean L1 error (px), so about 3.4x the final
iteration's mean error at 4 training iterations and 5.7x at 8: compare it within a row's iterations only.

Steps run at ``--threads`` torch threads; the scene renderer prefetches in a background thread.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from pathlib import Path

import torch
from torch import nn

from mipstereo import models
from mipstereo.provenance import git_commit
from mipstereo.training import load_config
from mipstereo.training.data import SampleStream
from mipstereo.training.loop import _validate
from mipstereo.training.module import TrainingModule

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "raft-stereo-small-flying.toml"
BASE = ["model.hidden_dims=[32]", "model.encoder_width=0.25", "model.train_iters=4", "model.iters=7",
        "data.crop_size=[128, 256]", "data.extra_crop_sizes=[]"]
SETTINGS: dict[str, list[str]] = {
    "base: hidden 32, encoder 0.25, iters 4/7, crop 128x256": [],
    "hidden 64": ["model.hidden_dims=[64]"],
    "iters 8/12": ["model.train_iters=8", "model.iters=12"],
    "crop 192x384": ["data.crop_size=[192, 384]"],
}
INFER_SIZE = (256, 512)


def run_setting(overrides: list[str], minutes: float, validation_frames: int) -> dict[str, float]:
    """Train one setting for ``minutes`` and score it (see the module docstring)."""
    config = load_config(CONFIG, [*BASE, *overrides, "out='/tmp/raft-ablation-unused'",
                                  f"validation.frames={validation_frames}", "validation.sequences=1",
                                  "data.render_size=[256, 512]"])
    torch.manual_seed(config.seed)
    network = models.build(config.model.name, **config.model.build_kwargs())
    module = TrainingModule(network, {}, models.model_entry(config.model.name).loss)
    optimizer = torch.optim.Adam(network.parameters(), lr=config.stage1.lr)
    stream = SampleStream(config)
    times, losses = [], []
    started = time.perf_counter()
    step = 0
    module.train()
    try:
        while time.perf_counter() - started < 60 * minutes:
            batch = stream.batch(1, step, 0, 1)
            tick = time.perf_counter()
            for group in optimizer.param_groups:
                group["lr"] = config.stage1.lr * min(1.0, (step + 1) / (config.stage1.warmup_steps + 1))
            loss = module(batch.left, batch.right, batch.disparity, None, "none")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(network.parameters(), config.stage1.grad_clip)
            optimizer.step()
            times.append(time.perf_counter() - tick)
            losses.append(float(loss.detach()))
            step += 1
    finally:
        stream.close()
    network.eval()
    left, right = torch.rand(1, 3, *INFER_SIZE), torch.rand(1, 3, *INFER_SIZE)
    runs = []
    with torch.no_grad():
        network(left, right)
        for _ in range(3):
            tick = time.perf_counter()
            network(left, right)
            runs.append(time.perf_counter() - tick)
    from mipstereo.training.data import validation_sequences

    config.data.crop_size = list(INFER_SIZE)  # validation renders at the crop size: score at 256x512
    scores = _validate(network, nn.ModuleDict(), validation_sequences(config), ["none"], torch.device("cpu"))
    return {"steps": step, "step_s": statistics.mean(times[1:]) if len(times) > 1 else float("nan"),
            "infer_s": statistics.median(runs), "loss_end": statistics.mean(losses[-20:]),
            "d1": scores["none"]["all"]["d1_all"], "epe": scores["none"]["all"]["epe"],
            "params_m": sum(p.numel() for p in network.parameters()) / 1e6}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=8.0, help="training wall time per setting")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--frames", type=int, default=4, help="frames per validation sequence (one per preset)")
    parser.add_argument("--only", default="", help="run only the settings whose name contains this")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"# raft ablation: {args.minutes} min per setting, {args.threads} thread(s), commit {git_commit()}, "
          f"{platform.node()} {platform.processor() or platform.machine()}, {time.strftime('%Y-%m-%d %H:%M')}")
    print("| setting | params (M) | steps | train step (s) | infer 256x512 (s) | train loss (last 20) | "
          "val D1 (%) | val EPE (px) |")
    print("|---|---|---|---|---|---|---|---|")
    for name, overrides in SETTINGS.items():
        if args.only and args.only not in name:
            continue
        r = run_setting(overrides, args.minutes, args.frames)
        print(f"| {name} | {r['params_m']:.2f} | {r['steps']} | {r['step_s']:.2f} | {r['infer_s']:.2f} | "
              f"{r['loss_end']:.2f} | {r['d1']:.1f} | {r['epe']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
