"""Training speed (steps/s) of stage 1 and stage 2 with 1 and 2 processes, at a config's settings.

Runs the real command (``python -m mipstereo train``, and ``torch.distributed.run --standalone
--nproc_per_node 2 -m mipstereo train`` for two gloo processes) with the config's model, data and
batch sizes, ``steps`` steps per stage and no validation or intermediate checkpoints, then reads
log.csv: a stage's rate is (steps - 1) / (seconds of its last step - seconds of its first step), so
the first step of each stage (one-off set-up, stage 2's prior initialisation) is left out while the
rendering of scenes is included (with steps - 1 = samples_per_scene, exactly one block of scenes
is rendered inside the timed span). It then times one validation pass and one checkpoint write in
this process and predicts the wall time of the full recipe::

    stage1.steps / rate1 + stage2.steps / rate2 + validations x t_val + checkpoints x t_ckpt

Usage: python benchmarks/train_speed.py [--config configs/dispnetc-small-synthetic.toml] [--steps 17]
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def _machine() -> str:
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count()
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cores}-core {cpu}, torch {torch.__version__}"


def _run(config: Path, out: Path, layout: tuple[int, int, bool], steps: int) -> list[dict[str, str]]:
    processes, threads, prefetch = layout
    overrides = [f"stage1.steps={steps}", f"stage2.steps={steps}", "validation.every=0", "validation.sequences=0",
                 "checkpoint_every=1000000", "progress=false", f"threads={threads}",
                 f"data.prefetch={'true' if prefetch else 'false'}"]
    args = ["train", "--config", str(config), "--out", str(out), *[a for o in overrides for a in ("--set", o)]]
    launcher = [sys.executable, "-m", "mipstereo"] if processes == 1 else [
        sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={processes}",
        "-m", "mipstereo"]
    result = subprocess.run([*launcher, *args], capture_output=True, text=True, check=False, cwd=ROOT)
    if result.returncode != 0:
        raise RuntimeError(f"training run failed:\n{result.stdout}\n{result.stderr}")
    with (out / "log.csv").open(newline="") as stream:
        return list(csv.DictReader(stream))


def _rate(rows: list[dict[str, str]], stage: str) -> float:
    seconds = [float(r["seconds"]) for r in rows if r["stage"] == stage and r["data"] == "train"]
    return (len(seconds) - 1) / (seconds[-1] - seconds[0])


def _validation_and_checkpoint_seconds(config_path: Path, model_path: Path) -> tuple[float, float, int]:
    from mipstereo import models
    from mipstereo.training import load_config, run_state
    from mipstereo.training.data import validation_sequences
    from mipstereo.training.loop import _initial_priors, _validate
    from mipstereo.training.module import TrainingModule

    config = load_config(config_path)
    network, _, _ = models.load_checkpoint(model_path)
    module = TrainingModule(network, _initial_priors(config), "l1")
    sequences = validation_sequences(config)
    start = time.perf_counter()
    _validate(module.network, module.priors, sequences, ["none", *module.priors], torch.device("cpu"))
    validation = time.perf_counter() - start
    optimizer = torch.optim.Adam(module.parameters())
    optimizer.zero_grad()
    module(*_dummy_batch(config), None, "none").backward()
    optimizer.step()  # so the optimiser state has its moments, as in a real checkpoint
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        run_state.write_checkpoint(Path(folder), module.network, {}, {}, {
            "step": 1, "optimizer": optimizer.state_dict(), "scheduler": {}, "gp_state": module.priors.state_dict(),
            "rng": {}, "log": [], "config": {}})
        checkpoint = time.perf_counter() - start
    return validation, checkpoint, sum(len(s) for s in sequences)


def _cpu_seconds_per_step(config_path: Path) -> dict[str, tuple[float, float, float]]:
    """Per stage: CPU s per step of the network step, of preparing a batch, of rendering (amortised),
    on one thread in this process (``time.thread_time``, so other jobs on the machine do not count)."""
    from mipstereo import models
    from mipstereo.training import load_config
    from mipstereo.training.data import SampleStream
    from mipstereo.training.loop import _initial_priors
    from mipstereo.training.module import TrainingModule

    config = load_config(config_path, ["data.prefetch=false"])
    torch.set_num_threads(1)
    torch.manual_seed(0)
    network = models.build(config.model.name, **config.model.build_kwargs())
    module = TrainingModule(network, _initial_priors(config), "l1")
    optimizer = torch.optim.Adam(module.parameters(), lr=1e-5)
    stream = SampleStream(config)
    every = config.data.samples_per_scene
    out = {}
    for stage, priors in ((1, ["none"]), (2, config.stage2.priors)):
        compute, prepare, render = [], [], []
        for step in range(every + 1):  # steps 0 and `every` render a block of scenes
            start = time.thread_time()
            batch = stream.batch(stage, step)
            loaded = time.thread_time()
            prior = priors[step % len(priors)]
            loss = module(batch.left, batch.right, batch.disparity, batch.inputs.get(prior), prior)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            done = time.thread_time()
            (render if step % every == 0 else prepare).append(loaded - start)
            if step > 0:
                compute.append(done - loaded)
        prep = sum(prepare) / len(prepare)
        out[f"stage{stage}"] = (sum(compute) / len(compute), prep, (sum(render) / len(render) - prep) / every)
    return out


def _dummy_batch(config) -> tuple[torch.Tensor, ...]:
    h, w = config.data.crop_size
    images = torch.rand(1, 1, 3, h, w)
    return images, images, torch.full((1, 1, h, w), 4.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=ROOT / "configs" / "dispnetc-small-synthetic.toml")
    parser.add_argument("--steps", type=int, default=17, help="steps per stage (the first is not timed)")
    args = parser.parse_args()
    from mipstereo.training import load_config

    config = load_config(args.config)
    # (processes, torch threads per process, background rendering) on a 2-core machine
    layouts = [(1, 2, True), (1, 2, False), (1, 1, True), (2, 1, True)]
    results = {}
    with tempfile.TemporaryDirectory(prefix="train-speed-") as tmp:
        for layout in layouts:
            rows = _run(args.config, Path(tmp) / "p{}t{}{}".format(*layout), layout, args.steps)
            results[layout] = (_rate(rows, "stage1"), _rate(rows, "stage2"))
        s1, s2 = config.stage1, config.stage2
        best = min(results, key=lambda k: s1.steps / results[k][0] + s2.steps / results[k][1])
        torch.set_num_threads(best[1])
        model = Path(tmp) / "p{}t{}{}".format(*layouts[0]) / "model.pt"
        validation_s, checkpoint_s, val_frames = _validation_and_checkpoint_seconds(args.config, model)
    cpu = _cpu_seconds_per_step(args.config)

    print(f"machine: {_machine()}")
    print(f"config: {args.config.name}: {config.model.name} width {config.model.resolved_width}, crop "
          f"{config.data.crop_size[0]}x{config.data.crop_size[1]}, stage-1 batch {s1.batch_size} pairs, stage-2 batch "
          f"{s2.batch_size} x {s2.frames} pairs ({', '.join(s2.priors)} round robin), {args.steps - 1} timed steps")
    print()
    print("| processes x threads | rendering | stage 1 steps/s | stage 1 pairs/s | stage 2 steps/s | stage 2 pairs/s |")
    print("|---|---|---|---|---|---|")
    for (processes, threads, prefetch), (r1, r2) in results.items():
        print(f"| {processes} x {threads} | {'background' if prefetch else 'inline'} | {r1:.3f} | "
              f"{r1 * s1.batch_size:.2f} | {r2:.3f} | {r2 * s2.batch_size * s2.frames:.2f} |")
    print()
    r1, r2 = results[best]
    every = config.validation.every
    total_steps = config.total_steps
    validations = (total_steps // every if every else 0) + (0 if every and total_steps % every == 0 else 1)
    saves = math.ceil(total_steps / config.checkpoint_every)
    total = s1.steps / r1 + s2.steps / r2 + validations * validation_s + saves * checkpoint_s
    print("CPU seconds per step on one thread (what an otherwise idle machine takes; rendering runs on the "
          "other core when it is in the background):")
    print()
    print("| stage | network step | batch preparation | rendering (amortised) | idle 1 x 1 background: s/step |")
    print("|---|---|---|---|---|")
    idle = {}
    for stage, (net, prep, render) in cpu.items():
        idle[stage] = max(net + prep, render)
        print(f"| {stage} | {net:.3f} | {prep:.3f} | {render:.3f} | "
              f"{idle[stage]:.3f} ({1 / idle[stage]:.2f} steps/s) |")
    print()
    print(f"one validation pass ({val_frames} frames, {1 + len([p for p in s2.priors if p != 'none'])} priors): "
          f"{validation_s:.1f} s; one checkpoint write: {checkpoint_s:.2f} s")
    print(f"predicted wall time of the recipe ({s1.steps} + {s2.steps} steps, {validations} validations, {saves} "
          f"checkpoints) with the fastest layout, {best[0]} x {best[1]} threads"
          f"{', background rendering' if best[2] else ''}: {total / 60:.1f} min "
          f"(stage 1 {s1.steps / r1 / 60:.1f}, stage 2 {s2.steps / r2 / 60:.1f} min)")
    idle_total = (s1.steps * idle["stage1"] + s2.steps * idle["stage2"] + validations * validation_s
                  + saves * checkpoint_s)
    print(f"predicted on an otherwise idle machine (1 x 1, background rendering, from CPU time): "
          f"{idle_total / 60:.1f} min")
    print(f"load average while measuring: {os.getloadavg()[0]:.2f} (1 min)")


if __name__ == "__main__":
    main()
