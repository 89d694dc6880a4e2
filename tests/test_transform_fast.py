"""``transform_points_fast``: the one-pose transform by a kernel gives numpy's
``transform_points`` bit for bit (the kernel where this BLAS is ``dgemm_is_fused``, numpy
otherwise), on random poses and points of many sizes, views and dtypes included."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.geometry.se3 import se3_from_xyzrpy, se3_inverse, transform_points
from pipeline.geometry.transform_fast import dgemm_is_fused, transform_points_fast


@pytest.mark.parametrize("seed", range(3))
def test_transform_points_fast_equals_numpy(seed: int):
    rng = np.random.default_rng(seed)
    for n in (0, 1, 2, 3, 17, 1000, 21_115):
        T = se3_inverse(se3_from_xyzrpy(np.r_[rng.uniform(-500, 500, 3), rng.uniform(-3, 3, 3)]))
        p = rng.uniform(-120, 120, (n, 3))
        for points in (p, p.astype(np.float32), p[::-1], np.asfortranarray(p)):
            got = transform_points_fast(T, points)
            want = transform_points(T, points)
            assert got.dtype == want.dtype == np.float64 and got.shape == want.shape
            assert np.array_equal(got, want), (seed, n)
        assert np.array_equal(transform_points_fast(T, p, kernel=False), transform_points(T, p))


def test_the_probe_holds_on_this_machine_and_the_kernel_runs():
    """x86-64 OpenBLAS (what the pipeline's numpy ships): the kernel path is the one taken."""
    import platform
    if platform.machine() not in ("x86_64", "AMD64"):
        pytest.skip("the FMA probe is only expected to hold on x86-64 BLAS kernels")
    assert dgemm_is_fused()
