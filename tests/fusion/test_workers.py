"""Network workers: jobs on threads of their own, results in order (reference: Python's ``map``)."""

from __future__ import annotations

import threading
import time

import pytest
import torch

from mipstereo.fusion.workers import NetworkWorkers, default_batch_size, default_workers


def slow_square(x: int) -> int:
    time.sleep(0.01 * (x % 3))  # later jobs may finish first
    return x * x


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_ordered_results_equal_map(workers):
    with NetworkWorkers(workers) as pool:
        assert list(pool.ordered((slow_square, x) for x in range(10))) == list(map(slow_square, range(10)))


def test_jobs_run_on_worker_threads_with_their_share_of_torch_threads():
    def where() -> tuple[str, int, bool]:
        return threading.current_thread().name, torch.get_num_threads(), torch.is_grad_enabled()

    before = torch.get_num_threads()
    with NetworkWorkers(2, threads=4) as pool:
        results = [pool.submit(where).result() for _ in range(4)]
        with pool.threads():
            assert torch.get_num_threads() == 2
    assert torch.get_num_threads() == before  # the caller's own count is untouched
    assert all(name.startswith("network_") and threads == 2 and not grad for name, threads, grad in results)
    with NetworkWorkers(1) as inline:
        name, threads, grad = inline.submit(where).result()
    assert name == threading.current_thread().name and threads == before and not grad


@pytest.mark.parametrize("workers", [1, 2])
def test_a_failing_job_raises_from_result_and_stops_nothing_else(workers):
    def fail() -> None:
        raise RuntimeError("bad batch")

    with NetworkWorkers(workers) as pool:
        with pytest.raises(RuntimeError, match="bad batch"):
            pool.submit(fail).result()
        assert pool.submit(slow_square, 3).result() == 9


def test_closing_early_leaves_no_thread():
    pool = NetworkWorkers(2)
    results = pool.ordered((slow_square, x) for x in range(100))
    next(results)
    pool.close()
    assert not [t for t in threading.enumerate() if t.name.startswith("network_") and t.is_alive()]


@pytest.mark.parametrize("workers", [0, -1, 1.5, True, "2"])
def test_bad_worker_counts_are_clear_errors(workers):
    with pytest.raises((ValueError, TypeError), match="workers must be an integer >= 1"):
        NetworkWorkers(workers)


def test_default_workers():
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert default_workers("cpu") == 2
        torch.set_num_threads(1)
        assert default_workers("cpu") == 1
        assert default_workers("cuda") == 1
    finally:
        torch.set_num_threads(before)


def test_default_batch_size_is_four_over_the_workers():
    assert [default_batch_size(w) for w in (1, 2, 3, 4, 8)] == [4, 2, 1, 1, 1]
    with pytest.raises(ValueError, match="workers must be an integer >= 1, got 0"):
        default_batch_size(0)
