"""Internals of the covariance recursions: the batched small-system solver against LAPACK, and the
associative scan against the sequential composition it replaces."""

from __future__ import annotations

import pytest
import torch

from mipstereo.gp.statespace import _scan, small_solve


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


def _affine_then(a_i, b_i, a_j, b_j):
    """x ↦ A_i x + b_i, then x ↦ A_j x + b_j: associative, not commutative."""
    return a_j @ a_i, a_j @ b_i + b_j


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 8, 13, 100])
def test_scan_equals_the_sequential_composition(n):
    generator = torch.Generator().manual_seed(n)
    a = 0.7 * torch.randn(n, 2, 2, dtype=torch.float64, generator=generator)
    b = torch.randn(n, 2, 1, dtype=torch.float64, generator=generator)
    prefix_a, prefix_b = _scan((a, b), _affine_then, reverse=False)
    suffix_a, suffix_b = _scan((a, b), _affine_then, reverse=True)
    pa, pb = a[0], b[0]
    for k in range(n):
        if k:
            pa, pb = a[k] @ pa, a[k] @ pb + b[k]
        torch.testing.assert_close((prefix_a[k], prefix_b[k]), (pa, pb), rtol=1e-12, atol=1e-12)
    sa, sb = a[-1], b[-1]
    for k in range(n - 1, -1, -1):
        if k < n - 1:
            sa, sb = sa @ a[k], sa @ b[k] + sb
        torch.testing.assert_close((suffix_a[k], suffix_b[k]), (sa, sb), rtol=1e-12, atol=1e-12)
