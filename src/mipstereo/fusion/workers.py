"""Network workers: the encoder and decoder of several frame batches at once, on threads of their own.

A small stereo network does not keep two CPU cores busy: its convolutions on 1/8-resolution maps
split poorly between two intra-op threads. Two workers of one torch thread each, every one running
a whole batch, use the cores better (``benchmarks/network_workers.py``). PyTorch releases the GIL
inside its operators and its thread count is per thread, so the workers need no processes.

``NetworkWorkers(1)`` runs every job at once in the caller's thread: the estimators then behave
exactly as without workers.
"""

from __future__ import annotations

import contextlib
import numbers
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, TypeVar

import torch

__all__ = ["NetworkWorkers", "checked_workers", "default_batch_size", "default_workers", "set_thread_count"]

T = TypeVar("T")


def checked_workers(value: object, what: str = "workers") -> int:
    """``value`` as a count of threads, or a ValueError that names ``what`` and the value."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"{what} must be an integer >= 1, got {value!r}")
    return int(value)


def default_workers(device: torch.device | str) -> int:
    """The workers an estimator on ``device`` runs by default: 2 on a CPU where torch has at least 2
    threads (each worker gets half of them), else 1 (a GPU runs one batch at a time anyway)."""
    return 2 if torch.device(device).type == "cpu" and torch.get_num_threads() >= 2 else 1


def default_batch_size(workers: int) -> int:
    """Frames per batch with ``workers`` workers by default: 4 / workers (4 with one, 2 with two)."""
    return max(1, 4 // checked_workers(workers))


class NetworkWorkers:
    """``workers`` threads that run jobs (``submit``), each with ``threads // workers`` torch threads.

    threads: the torch threads to share out (default: the caller's ``torch.get_num_threads()``).
    Use as a context manager: leaving it cancels the jobs not started and waits for the running ones,
    so a consumer that stops early leaves no thread behind.
    """

    def __init__(self, workers: int, threads: int | None = None):
        self.workers = checked_workers(workers)
        threads = torch.get_num_threads() if threads is None else checked_workers(threads, "threads")
        self.threads_per_worker = max(1, threads // self.workers)
        self._pool = None
        if self.workers > 1:
            self._pool = ThreadPoolExecutor(self.workers, thread_name_prefix="network",
                                            initializer=set_thread_count, initargs=(self.threads_per_worker,))

    def submit(self, job: Callable[..., T], *args: Any) -> Future[T]:
        """Run ``job(*args)`` on a free worker (jobs start in the order submitted); one worker runs it now."""
        if self._pool is not None:
            return self._pool.submit(_no_grad, job, *args)
        done: Future[T] = Future()
        try:
            done.set_result(_no_grad(job, *args))
        except Exception as error:  # raised by result(), as a worker's would be
            done.set_exception(error)
        return done

    def ordered(self, jobs: Iterable[tuple]) -> Iterator[Any]:
        """``job(*args)`` for each ``(job, *args)`` of ``jobs``, run on the workers, results in order.

        At most ``workers`` jobs are in flight: the next is taken from ``jobs`` (lazily, in the caller's
        thread) when the oldest result is handed out.
        """
        pending: deque[Future] = deque()
        for job, *args in jobs:
            pending.append(self.submit(job, *args))
            if len(pending) >= self.workers:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()

    @contextlib.contextmanager
    def threads(self) -> Iterator[None]:
        """The caller's thread runs the block with a worker's torch threads (with W workers busy, W + 1
        such threads share the cores, not W + 1 times the caller's count); its own count is restored after."""
        before = torch.get_num_threads()
        torch.set_num_threads(self.threads_per_worker if self._pool is not None else before)
        try:
            yield
        finally:
            torch.set_num_threads(before)

    def close(self) -> None:
        """Cancel the jobs not started, wait for the running ones, and give threads started later the
        caller's torch thread count again (a worker's ``set_num_threads`` also sets the count that new
        threads start with)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
            torch.set_num_threads(torch.get_num_threads())

    def __enter__(self) -> NetworkWorkers:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def set_thread_count(threads: int) -> None:
    """A new thread's torch thread count: read first (a thread takes the process's count at its first
    torch call, which another thread may be changing), then set."""
    torch.get_num_threads()
    torch.set_num_threads(threads)


def _no_grad(job: Callable[..., T], *args: Any) -> T:
    # grad mode is per thread: a worker does not inherit the caller's torch.no_grad()
    with torch.no_grad():
        return job(*args)
