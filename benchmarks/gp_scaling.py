"""GP fusion cost against sequence length (issue 2): linear-time smoother vs dense solve, streaming filter.

For D latent dims (default 122,880 = DispNetC's 1024×6×20 at KITTI size) and N frames it prints the
smoother's and the dense solve's time, time per frame and peak extra memory (each N runs in its own
subprocess so the peak RSS belongs to that run alone; on CUDA torch.cuda.max_memory_allocated), and the
streaming filter's update time next to one elementwise pass over a tensor of the same size
(``torch.add(a, b, out=c)``, the memory-bandwidth floor), with the issue's target ratios.

    python benchmarks/gp_scaling.py                      # full size (needs ~2×4.9 GB at N = 10000)
    python benchmarks/gp_scaling.py --n 100 1000 --d 12288 --repeats 2
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

import torch

from mipstereo.gp import PUBLISHED_HYPERPARAMETERS, Matern32, StreamingFilter, posterior

FRAME_INTERVAL_S = 0.1  # KITTI's 10 Hz


def _kernel() -> tuple[Matern32, float]:
    hp = PUBLISHED_HYPERPARAMETERS
    return Matern32(hp["magnitude"], hp["lengthscale"]), hp["noise_var"]


def _latents(n: int, d: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    # Uniform values: as good as any for timing and much cheaper to draw than normals for 10^9 of them.
    return torch.empty(n, d, dtype=dtype, device=device).uniform_(-1.0, 1.0)


def _times(n: int) -> torch.Tensor:
    jitter = torch.rand(n, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 1e-3
    return torch.arange(n, dtype=torch.float64) * FRAME_INTERVAL_S + jitter


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_bytes(device: torch.device) -> int:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device)
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # KiB on Linux


def worker(method: str, n: int, d: int, dtype: torch.dtype, device: torch.device, repeats: int) -> dict:
    """Time one method at one N in this process; memory is the peak above the state after y exists."""
    kernel, noise = _kernel()
    y, t = _latents(n, d, dtype, device), _times(n)
    _sync(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    before = _peak_bytes(device)
    seconds = []
    with torch.no_grad():
        for _ in range(repeats):
            start = time.perf_counter()
            mean, var = posterior(y, t, kernel, noise, method=method)
            _sync(device)
            seconds.append(time.perf_counter() - start)
            del mean, var
    return {"seconds": min(seconds), "peak_extra_mb": (_peak_bytes(device) - before) / 2**20}


def _run_worker(method: str, n: int, args: argparse.Namespace) -> dict:
    command = [
        sys.executable,
        os.path.abspath(__file__),
        "--worker",
        method,
        "--n",
        str(n),
        "--d",
        str(args.d),
        "--dtype",
        args.dtype,
        "--device",
        args.device,
        "--repeats",
        str(args.dense_repeats if method == "dense" else args.repeats),
    ]
    if args.threads:
        command += ["--threads", str(args.threads)]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        return {
            "error": done.stderr.strip().splitlines()[-1]
            if done.stderr.strip()
            else f"exit {done.returncode}"
        }
    return json.loads(done.stdout.strip().splitlines()[-1])


def _best_per_call(fn, calls: int, repeats: int, device: torch.device) -> float:
    fn()
    best = float("inf")
    for _ in range(repeats):
        _sync(device)
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        _sync(device)
        best = min(best, (time.perf_counter() - start) / calls)
    return best


def streaming(d: int, frames: int, dtype: torch.dtype, device: torch.device, repeats: int) -> dict:
    """StreamingFilter.update per frame (writing into ``out``) and the elementwise floor, in µs."""
    kernel, noise = _kernel()
    # A few distinct codes, cycled: each y_t is as warm in cache as an encoder output just written.
    pool = _latents(4, d, dtype, device)
    out = torch.empty(d, dtype=dtype, device=device)
    stream, clock = StreamingFilter(kernel, noise), [0]

    def update() -> None:
        i = clock[0]
        stream.update(pool[i % 4], i * FRAME_INTERVAL_S, out=out)
        clock[0] += 1

    a, b, c = (torch.empty(d, dtype=dtype, device=device).uniform_() for _ in range(3))
    update_s = _best_per_call(update, frames, repeats, device)
    floor_s = _best_per_call(lambda: torch.add(a, b, out=c), frames, repeats, device)
    return {"update_us": update_s * 1e6, "floor_us": floor_s * 1e6}


def _machine(device: torch.device) -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as info:
            cpu = next(line.split(":", 1)[1].strip() for line in info if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else f"{os.cpu_count()} logical CPUs"
    load = f", load average {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else ""
    return (
        f"{platform.platform()}; {cpu}; {where}; torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads{load}"
    )


def _available_bytes() -> int | None:
    try:
        with open("/proc/meminfo") as info:
            return next(int(line.split()[1]) * 1024 for line in info if line.startswith("MemAvailable"))
    except (OSError, StopIteration):
        return None


def _threads(text: str) -> int:
    """argparse type of --threads: an integer >= 0 (0: torch's default)."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--n", type=int, nargs="+", default=[100, 1000, 10000], help="sequence lengths")
    parser.add_argument("--d", type=int, default=122_880, help="latent dims (DispNetC at KITTI size)")
    parser.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    parser.add_argument("--dense-max-n", type=int, default=1000, help="largest N for the dense solve")
    parser.add_argument("--repeats", type=int, default=3, help="smoother/streaming: best of this many runs")
    parser.add_argument("--dense-repeats", type=int, default=1, help="dense: best of this many runs")
    parser.add_argument("--stream-frames", type=int, default=200)
    parser.add_argument("--threads", type=_threads, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--worker", choices=["smoother", "dense"], help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device, dtype = torch.device(args.device), getattr(torch, args.dtype)
    if args.worker:
        print(json.dumps(worker(args.worker, args.n[0], args.d, dtype, device, args.repeats)))
        return 0

    item = torch.empty((), dtype=dtype).element_size()
    print(
        f"GP scaling: D = {args.d}, {args.dtype}, device {args.device}; best of {args.repeats} runs "
        f"(dense: {args.dense_repeats}); inputs at {1 / FRAME_INTERVAL_S:g} Hz, published hyperparameters"
    )
    print(f"machine: {_machine(device)}")
    print()
    print(
        "| N | smoother s | smoother µs/frame | smoother peak extra MB | dense s | dense µs/frame "
        "| dense peak extra MB | dense / smoother |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    per_frame, ratio_at = {}, {}
    for n in args.n:
        need = 2 * n * args.d * item  # y and the output
        available = _available_bytes() if device.type == "cpu" else None
        if available is not None and need > 0.9 * available:
            gib = f"needs {need / 2**30:.1f} GiB, {available / 2**30:.1f} GiB available"
            print(f"| {n} | skipped: {gib} | | | | | | |")
            continue
        smooth = _run_worker("smoother", n, args)
        dense = _run_worker("dense", n, args) if n <= args.dense_max_n else None
        if "error" in smooth:
            print(f"| {n} | error: {smooth['error']} | | | | | | |")
            continue
        per_frame[n] = smooth["seconds"] / n
        cells = [f"{smooth['seconds']:.3f}", f"{per_frame[n] * 1e6:.0f}", f"{smooth['peak_extra_mb']:.0f}"]
        if dense is None:
            cells += ["not run (N > --dense-max-n)", "", "", ""]
        elif "error" in dense:
            cells += [f"error: {dense['error']}", "", "", ""]
        else:
            ratio_at[n] = dense["seconds"] / smooth["seconds"]
            cells += [
                f"{dense['seconds']:.3f}",
                f"{dense['seconds'] / n * 1e6:.0f}",
                f"{dense['peak_extra_mb']:.0f}",
                f"{ratio_at[n]:.1f}×",
            ]
        print(f"| {n} | " + " | ".join(cells) + " |")

    stream = streaming(args.d, args.stream_frames, dtype, device, args.repeats)
    stream_ratio = stream["update_us"] / stream["floor_us"]
    print()
    print(
        f"streaming: StreamingFilter.update {stream['update_us']:.1f} µs/frame; "
        f"floor torch.add(a, b, out=c) on {args.d} values {stream['floor_us']:.1f} µs; "
        f"ratio {stream_ratio:.1f}×"
    )
    print()

    def verdict(ok: bool) -> str:
        return "met" if ok else "NOT met"

    if len(per_frame) >= 2:
        low, high = min(per_frame), max(per_frame)
        flat = max(per_frame.values()) / min(per_frame.values())
        print(
            f"target per-frame time flat in N (≤ 1.5× from N={low} to N={high}): "
            f"max/min = {flat:.2f}× — {verdict(flat <= 1.5)}"
        )
    if 1000 in ratio_at:
        print(
            f"target smoother ≥ 50× faster than dense at N=1000: {ratio_at[1000]:.1f}× — "
            f"{verdict(ratio_at[1000] >= 50)}"
        )
    print(f"target streaming update ≤ 5× the floor: {stream_ratio:.1f}× — {verdict(stream_ratio <= 5)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
