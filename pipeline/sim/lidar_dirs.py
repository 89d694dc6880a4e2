"""The LiDAR's laser directions per firing in the world frame, dirs_s @ R.T per firing, with
their horizontal norms and slopes, in one numba pass (``laser_dirs``; ``RSS_NUMBA=0``: numpy's
batched matmul and norm, the reference). numpy's (N, 32, 3) @ (N, 3, 3) product runs a BLAS
dgemm per firing (~0.6 ms a scan of call overhead); the kernel rounds each entry as that BLAS
does (one FMA chain over k ascending, as pipeline.geometry.transform_fast), which
``matmul_is_fused`` checks once per process on probes (where it fails, numpy's product is
used), so the directions are the same bits either way."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from pipeline.numba_kernels import fma_dot3, jit, use_kernels


@jit
def _dirs_kernel(dirs_s, R, fused):
    """(dirs_w (N, L, 3) = dirs_s @ R.T per firing, entries as numba_kernels.fma_dot3, or
    dirs_s's own values when not fused (the caller passes numpy's product), hor = sqrt(x x + y y)
    as np.linalg.norm, slope = dz / hor, slope as float32)."""
    N, L = dirs_s.shape[0], dirs_s.shape[1]
    dirs_w = np.empty((N, L, 3))
    hor, slope = np.empty((N, L)), np.empty((N, L))
    slope32 = np.empty((N, L), np.float32)
    for i in range(N):
        for j in range(L):
            for c in range(3):
                if fused:
                    dirs_w[i, j, c] = fma_dot3(dirs_s[i, j, 0], dirs_s[i, j, 1], dirs_s[i, j, 2],
                                               R[i, c, 0], R[i, c, 1], R[i, c, 2])
                else:
                    dirs_w[i, j, c] = dirs_s[i, j, c]
            x, y = dirs_w[i, j, 0], dirs_w[i, j, 1]
            h = np.sqrt(x * x + y * y)
            hor[i, j] = h
            slope[i, j] = dirs_w[i, j, 2] / h
            slope32[i, j] = np.float32(slope[i, j])
    return dirs_w, hor, slope, slope32


@lru_cache(maxsize=1)
def matmul_is_fused() -> bool:
    """Whether this process's np.matmul(d, R.transpose(0, 2, 1)) (d (N, L, 3) C-contiguous, R
    (N, 3, 3) views of (N, 4, 4) poses, float64: simulate_scan's call) equals the kernel's FMA
    chains on random probes of several sizes (most entries round differently without FMA)."""
    rng = np.random.default_rng(0)
    for n, L in ((1, 1), (2, 32), (7, 5), (64, 33), (1085, 32)):
        d = rng.standard_normal((n, L, 3))
        R = rng.standard_normal((n, 4, 4))[:, :3, :3]
        if not np.array_equal(_dirs_kernel(d, R, True)[0], np.matmul(d, R.transpose(0, 2, 1))):
            return False
    return True


def laser_dirs(dirs_s: np.ndarray, R: np.ndarray, kernel: bool | None = None) -> tuple:
    """(dirs_w (N, L, 3) = dirs_s @ R[n].T per firing, hor (N, L) = |dirs_w[..., :2]|, slope =
    dirs_w[..., 2] / hor, slope as float32) for unit directions dirs_s (N, L, 3) and rotations R
    (N, 3, 3) (kernel None = RSS_NUMBA)."""
    if not use_kernels(kernel):
        dirs_w = np.matmul(dirs_s, R.transpose(0, 2, 1))
        hor = np.linalg.norm(dirs_w[..., :2], axis=-1)           # horizontal part per unit range
        slope = dirs_w[..., 2] / hor                             # dz per horizontal metre
        return dirs_w, hor, slope, slope.astype(np.float32)
    if matmul_is_fused():
        return _dirs_kernel(dirs_s, R, True)
    return _dirs_kernel(np.matmul(dirs_s, R.transpose(0, 2, 1)), R, False)
