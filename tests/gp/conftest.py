"""Tests of the GP run without autograd unless they ask for it (``with torch.enable_grad():``).

The kernels' parameters require grad, so outside ``no_grad`` every posterior would take the autograd
path; inference — the in-place path — is what most tests check, and the autograd path has its own
tests (gradcheck, equal values, fitting).
"""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _no_autograd():
    with torch.no_grad():
        yield
