"""The processes of a training run: the torchrun process group, each process's device and threads,
the mean of a value over processes, and the hardware a checkpoint records."""

from __future__ import annotations

import os
import platform
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor

from mipstereo.training.config import TrainConfig

__all__ = ["Dist", "setup_distributed", "set_threads", "global_mean", "hardware"]


@dataclass
class Dist:
    """This process's place in the run (one process: rank 0 of 1, on the CPU)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    local_world: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1


def setup_distributed(config: TrainConfig) -> tuple[Dist, bool]:
    """Join the torchrun process group if there is one; returns the layout and whether we created it."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = config.device.startswith("cuda") or (config.device == "auto" and torch.cuda.is_available())
    if use_cuda and not torch.cuda.is_available():
        raise ValueError(f"device {config.device!r}: CUDA is not available on this machine")
    if use_cuda:
        named = config.device not in ("auto", "cuda")
        device = torch.device(config.device) if named else torch.device(f"cuda:{local_rank}")
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    info = Dist(int(os.environ.get("RANK", "0")), world, local_rank,
                 int(os.environ.get("LOCAL_WORLD_SIZE", str(world))), device)
    created = False
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
        created = True
    return info, created


def set_threads(config: TrainConfig, layout: Dist) -> int:
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    threads = config.threads or max(1, cores // layout.local_world)
    torch.set_num_threads(threads)
    return threads


def global_mean(value: Tensor, layout: Dist) -> float:
    value = value.detach()
    if layout.active:
        value = value.clone()
        dist.all_reduce(value)
        value /= layout.world
    return float(value)


def hardware(layout: Dist, threads: int) -> dict[str, Any]:
    info: dict[str, Any] = {
        "platform": platform.platform(), "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(), "threads_per_process": threads, "processes": layout.world,
        "device": str(layout.device), "torch": str(torch.__version__), "python": platform.python_version(),
    }
    if layout.device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(layout.device)
    return info
