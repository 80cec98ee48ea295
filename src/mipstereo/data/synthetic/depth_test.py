"""The ray caster's depth test, compiled with numba: each sample is tested against the planes it may see.

A plane p is three affine functions of the pixel position (x, y) (``raycast.ViewGeometry.coef``):
inverse depth w, and w times the texture coordinates s, t. A sample hits p where

    w > w_best,  w < 1 / Z_NEAR_M,  0 <= w s <= extent_s w,  0 <= w t <= extent_t w,

and every cut (a, b, r) of p keeps it: a (w s) + b (w t) + r w >= 0. A hit replaces the sample's
nearest surface. Every value is float32 and evaluated in the order written (``(c0 x + c2) + c1 y``;
no fused multiply-adds), so, but for exact ties (the first plane tested stays), the buffer does
not depend on the order in which planes are tested.

Written as one loop because numpy needs a pass over memory per operation and per plane; here a
sample is read once per plane and nothing is allocated. The test is written out once, inside the
loop: a helper function per sample costs numba more than the test itself. numba indexes without
bounds checks: the callers (``raycast.cast_grid``, ``raycast.cast_points``) check the shapes.

Compiled on first use and cached beside this file, or in ``~/.cache/numba`` when the install is
read-only (``NUMBA_CACHE_DIR`` picks another place); where no place is writable it is compiled
anew in each process (~2 s).
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["Z_NEAR_M", "box_tasks", "point_tasks", "depth_test"]

Z_NEAR_M = 0.05  # near clipping distance: nothing closer than 5 cm is drawn
NEAR_W = np.float32(1.0 / Z_NEAR_M)  # its inverse depth (1/m)


def _compiled(function):
    """``function`` compiled by numba (no GIL), cached on disk where numba finds a writable place."""
    try:
        return numba.njit(cache=True, nogil=True)(function)
    except RuntimeError:  # "cannot cache function ...: no locator available": compile per process
        return numba.njit(nogil=True)(function)


def box_tasks(planes: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Tasks [Q, 5] (plane, a0, a1, b0, b1) testing plane ``planes[q]`` on block ``boxes[q]`` (a0, a1,
    b0, b1; exclusive ends) of the buffer: for an [H, W] grid a pixel box (y0, y1, x0, x1); in the
    given order."""
    return np.ascontiguousarray(np.column_stack([planes, boxes]), np.int64)


def point_tasks(planes: np.ndarray, n_samples: int) -> np.ndarray:
    """Tasks [T, 5] (plane, 0, S, k, k + 1) testing planes ``planes[k]`` [K, C] (-1 = none) at the S
    samples of point k of an [S, K] buffer; a point's planes in their column order."""
    k, m = np.nonzero(planes >= 0)  # row-major: by point, then column
    return np.column_stack([planes[k, m], np.zeros_like(k), np.full_like(k, n_samples), k, k + 1]).astype(np.int64)


@_compiled
def depth_test(coef, footprint, extent, cut, has_cut, tasks, grid, x, y, w_best, plane_best, s_best, t_best,
               foot_best):
    """Run depth-test ``tasks`` [T, 5] (plane, a0, a1, b0, b1) on the buffers [A, B] (see ``SurfaceBuffer``).

    Task (p, a0, a1, b0, b1) tests plane p at the samples [a0:a1, b0:b1]. With ``grid`` a sample
    (a, b) is the pixel centre (x, y) = (b, a) (x and y are unused); else it is at (x[a, b], y[a, b])
    px. The geometry arrays are ``raycast.ViewGeometry``'s: coef [P + 1, 3, 3], footprint
    [P + 1, 2, 4], extent [P, 2], cut [P + 1, MAX_CUTS, 3], has_cut [P + 1], all float32 but has_cut.
    """
    for task in range(tasks.shape[0]):
        p, a0, a1, b0, b1 = tasks[task, 0], tasks[task, 1], tasks[task, 2], tasks[task, 3], tasks[task, 4]
        for a in range(a0, a1):
            for b in range(b0, b1):
                if grid:
                    xs, ys = np.float32(b), np.float32(a)
                else:
                    xs, ys = x[a, b], y[a, b]
                w = (coef[p, 0, 0] * xs + coef[p, 0, 2]) + coef[p, 0, 1] * ys
                if not (w > w_best[a, b] and w < NEAR_W):
                    continue
                ws = (coef[p, 1, 0] * xs + coef[p, 1, 2]) + coef[p, 1, 1] * ys
                if not (ws >= 0 and ws <= extent[p, 0] * w):
                    continue
                wt = (coef[p, 2, 0] * xs + coef[p, 2, 2]) + coef[p, 2, 1] * ys
                if not (wt >= 0 and wt <= extent[p, 1] * w):
                    continue
                kept = True
                if has_cut[p]:
                    for k in range(cut.shape[1]):
                        kept = kept and (cut[p, k, 0] * ws + cut[p, k, 1] * wt) + cut[p, k, 2] * w >= 0
                if not kept:
                    continue
                sx = footprint[p, 0, 0] * ys + footprint[p, 0, 1]  # w**2 ds/dx
                tx = footprint[p, 1, 0] * ys + footprint[p, 1, 1]  # w**2 dt/dx
                sy = footprint[p, 0, 2] - footprint[p, 0, 0] * xs  # w**2 ds/dy
                ty = footprint[p, 1, 2] - footprint[p, 1, 0] * xs  # w**2 dt/dy
                w_best[a, b] = w
                plane_best[a, b] = p
                s_best[a, b] = ws
                t_best[a, b] = wt
                foot_best[a, b] = max(sx * sx + tx * tx, sy * sy + ty * ty)
