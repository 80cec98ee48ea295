"""Runtime per pipeline stage: :class:`StageTimer` (wall-clock seconds, CUDA-synchronised) and
:func:`frames_per_second`."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import torch

__all__ = ["StageTimer", "frames_per_second"]


class StageTimer:
    """Accumulates wall-clock seconds per named stage ("encoder", "fusion", "decoder", ...).

    CUDA runs asynchronously, so when the stage's device is a CUDA device the timer synchronises it
    before starting and before stopping the clock; on CPU nothing is synchronised. Threads may time
    stages at once: each one's seconds are added (then stages overlap in wall-clock time).

    Example:
        >>> timer = StageTimer()
        >>> with timer.stage("encoder"):
        ...     _ = sum(range(1000))
        >>> sorted(timer.seconds)
        ['encoder']
    """

    def __init__(self, device: torch.device | str | None = None) -> None:
        self.device = None if device is None else torch.device(device)
        self.seconds: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self._lock = threading.Lock()

    @contextmanager
    def stage(self, name: str, device: torch.device | str | torch.Tensor | None = None) -> Iterator[None]:
        """Time the ``with`` block as stage ``name``; ``device`` (or a tensor on it) overrides the default."""
        if isinstance(device, torch.Tensor):
            device = device.device
        device = self.device if device is None else torch.device(device)
        sync = device is not None and device.type == "cuda"
        if sync:
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        try:
            yield
        finally:
            if sync:
                torch.cuda.synchronize(device)
            elapsed = time.perf_counter() - start
            with self._lock:
                self.seconds[name] = self.seconds.get(name, 0.0) + elapsed
                self.calls[name] = self.calls.get(name, 0) + 1

    def reset(self) -> None:
        self.seconds.clear()
        self.calls.clear()


def frames_per_second(stage_seconds: dict[str, float], n_frames: int) -> dict[str, float]:
    """Frames/s of each stage alone and of all stages together (key ``"total"``).

    Args:
        stage_seconds: seconds spent per stage over ``n_frames`` frames (e.g. ``StageTimer.seconds``).
        n_frames: number of frames processed, > 0.
    Returns:
        ``{stage: n_frames / seconds, ..., "total": n_frames / sum(seconds)}``; inf for 0 s.
    """
    if n_frames <= 0:
        raise ValueError(f"n_frames must be positive, got {n_frames}")
    if "total" in stage_seconds:
        raise ValueError("'total' is reserved for the sum of all stages; rename that stage")
    for name, seconds in stage_seconds.items():
        if not np.isfinite(seconds) or seconds < 0:
            raise ValueError(f"stage {name!r} has {seconds!r} s; expected a finite number >= 0")

    def rate(seconds: float) -> float:
        return n_frames / seconds if seconds > 0 else float("inf")

    fps = {name: rate(seconds) for name, seconds in stage_seconds.items()}
    fps["total"] = rate(sum(stage_seconds.values()))
    return fps
