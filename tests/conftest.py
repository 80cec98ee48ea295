"""Shared fixtures: seeded RNG, and dtype/device parametrisation as kornia does."""

from __future__ import annotations

import numpy as np
import pytest
import torch

torch.set_num_threads(max(1, min(2, torch.get_num_threads())))

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=DEVICES)
def device(request) -> torch.device:
    return torch.device(request.param)


@pytest.fixture(params=[torch.float32, torch.float64], ids=["float32", "float64"])
def dtype(request) -> torch.dtype:
    return request.param


@pytest.fixture
def one_torch_thread():
    """Tiny tensors run fastest on one thread on a 2-core machine; the setting is restored afterwards."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory):
    """A random tiny DispNetC saved as a mipstereo checkpoint: the CLI tests' --model."""
    from mipstereo import models

    torch.manual_seed(0)
    return models.save_checkpoint(tmp_path_factory.mktemp("model") / "tiny.pt",
                                  models.build("dispnetc", width=0.0625, max_displacement=8))
