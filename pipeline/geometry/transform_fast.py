"""``se3.transform_points`` of one pose by a numba kernel, the same bits as numpy's.

numpy computes ``p @ R.T + t`` by a BLAS dgemm with an inner dimension of 3, where the BLAS's
packing costs more than the products: 170 µs for a 21 000-point LiDAR scan, which fuse
transforms seven times (firing-time knots, cameras). The kernel does it in one pass (~30 µs)
with each product entry rounded as this BLAS rounds it, one FMA chain over k ascending
(``_row``: OpenBLAS's and MKL's x86-64 kernels), checked once per process on probes of many
sizes (``dgemm_is_fused``; where it fails, numpy's product is used); the translation is then
added as numpy adds it.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from pipeline.numba_kernels import fma_dot3, jit, jit_inline, use_kernels

from .se3 import transform_points


@jit_inline
def _row(p, i, R, j):
    """(p @ R.T)[i, j] as the BLAS computes it (``fma_dot3``)."""
    return fma_dot3(p[i, 0], p[i, 1], p[i, 2], R[j, 0], R[j, 1], R[j, 2])


@jit
def _product_kernel(p, R, out) -> None:
    """out (N, 3) = p @ R.T, entry by entry as ``_row`` (``dgemm_is_fused``'s probe)."""
    for i in range(p.shape[0]):
        for j in range(3):
            out[i, j] = _row(p, i, R, j)


@jit
def _transform_kernel(p, R, t, out) -> None:
    """out (N, 3) = p @ R.T + t: the product as ``_row``, then the float64 add."""
    for i in range(p.shape[0]):
        for j in range(3):
            out[i, j] = _row(p, i, R, j) + t[j]


@lru_cache(maxsize=1)
def dgemm_is_fused() -> bool:
    """Whether this process's numpy gives ``p @ T[:3, :3].T`` (T a 4x4 float64, p (N, 3)
    C-contiguous float64, N >= 2: ``transform_points``' call) as ``_row`` for every entry, on
    random probes of every size to 40 and larger ones (the BLAS kernels' tile tails), whose
    entries mostly round differently without FMA. (One row goes another way in numpy: the
    kernel never takes it.)"""
    rng = np.random.default_rng(0)
    for size in list(range(2, 41)) + [63, 64, 65, 257, 1000, 4099, 21_115, 70_001]:
        for _ in range(2):
            T = rng.standard_normal((4, 4))
            p = rng.uniform(-200.0, 200.0, (size, 3))
            got = np.empty((size, 3))
            _product_kernel(p, np.ascontiguousarray(T[:3, :3]), got)
            if not np.array_equal(p @ T[:3, :3].T, got):
                return False
    return True


def transform_points_fast(T: np.ndarray, points: np.ndarray, kernel: bool | None = None) -> np.ndarray:
    """``transform_points(T, points)`` for one pose T (4, 4) and points (N, 3): by the kernel
    where the points are C-contiguous float64 (what BLAS sees unchanged), at least 2 of them,
    and this BLAS is ``dgemm_is_fused``; else by numpy. ``kernel``: None = RSS_NUMBA (default
    on)."""
    T = np.asarray(T, np.float64)
    p = np.asarray(points, np.float64)
    if (not use_kernels(kernel) or T.shape != (4, 4) or p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 2
            or not p.flags.c_contiguous or not dgemm_is_fused()):
        return transform_points(T, p)
    out = np.empty(p.shape, np.float64)
    _transform_kernel(p, np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]), out)
    return out
