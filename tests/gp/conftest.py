"""Tests of the GP run without autograd unless they ask for it (``with torch.enable_grad():``), on one
thread.

The kernels' parameters require grad, so outside ``no_grad`` every posterior would take the autograd
path; inference — the in-place path — is what most tests check, and the autograd path has its own
tests (gradcheck, equal values, fitting). The tensors here are tiny: a second OpenMP thread buys nothing
and, on a loaded machine, makes every parallel operation wait for a descheduled thread.
"""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _no_autograd_one_thread(one_torch_thread):
    with torch.no_grad():
        yield
