"""The batched small-system solver behind the covariance scans, against LAPACK (torch.linalg.solve)."""

from __future__ import annotations

import pytest
import torch

from mipstereo.gp.statespace import small_solve


@pytest.mark.parametrize("s", [2, 4])
def test_small_solve_matches_lapack_including_pivoting(s):
    generator = torch.Generator().manual_seed(s)
    a = torch.randn(200, s, s, dtype=torch.float64, generator=generator)
    b = torch.randn(200, s, 3, dtype=torch.float64, generator=generator)
    a[:20, 0, 0] = 0.0  # a zero leading entry: only row pivoting gets these right
    a[20:40] *= 1e6
    ours, reference = small_solve(a, b), torch.linalg.solve(a, b)
    scale = reference.abs().amax((1, 2), keepdim=True)
    assert float(((ours - reference).abs() / scale).max()) < 1e-9


def test_small_solve_is_differentiable():
    generator = torch.Generator().manual_seed(1)
    a = torch.randn(4, 2, 2, dtype=torch.float64, generator=generator) + 2 * torch.eye(2, dtype=torch.float64)
    b = torch.randn(4, 2, 3, dtype=torch.float64, generator=generator)
    with torch.enable_grad():
        assert torch.autograd.gradcheck(small_solve, (a.requires_grad_(), b.requires_grad_()))
