"""Stage timing: seconds per stage and the rates derived from them."""

from __future__ import annotations

import sys
import threading
import time

import pytest
import torch

from mipstereo import timing


def test_stage_timer_accumulates_seconds_per_stage(device):
    timer = timing.StageTimer(device)
    for _ in range(2):
        with timer.stage("encoder"):
            time.sleep(0.01)
    with timer.stage("decoder", device=torch.zeros(1, device=device)):
        pass
    assert timer.seconds["encoder"] >= 0.02 and timer.calls == {"encoder": 2, "decoder": 1}
    assert 0 <= timer.seconds["decoder"] < timer.seconds["encoder"]


def test_frames_per_second():
    fps = timing.frames_per_second({"encoder": 2.0, "fusion": 0.0, "decoder": 3.0}, 10)
    assert fps == pytest.approx({"encoder": 5.0, "fusion": float("inf"), "decoder": 10 / 3, "total": 2.0})
    with pytest.raises(ValueError, match="n_frames"):
        timing.frames_per_second({"encoder": 1.0}, 0)
    with pytest.raises(ValueError, match="'encoder'"):
        timing.frames_per_second({"encoder": -1.0}, 3)


def test_stage_timer_adds_up_stages_timed_from_several_threads():
    timer = timing.StageTimer()

    def work() -> None:
        for _ in range(2000):
            with timer.stage("encoder"):
                pass

    switch = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads often, so that an unlocked read-add-write loses updates
    try:
        threads = [threading.Thread(target=work) for _ in range(4)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    finally:
        sys.setswitchinterval(switch)
    assert timer.calls == {"encoder": 8000}
