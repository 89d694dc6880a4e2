"""lidar_dirs.laser_dirs' kernel against its numpy reference (RSS_NUMBA=0: batched np.matmul and
np.linalg.norm), bit for bit, on random rotations and the drive's own laser directions; and its
fallback (numpy's product, then the kernel's norms and slopes) where the BLAS does not fuse."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.sim import lidar_dirs
from pipeline.sim.calib import HDL32E_ELEVATIONS


def _inputs(rng: np.random.Generator, n: int):
    az = rng.uniform(0, 2 * np.pi, n)
    el = HDL32E_ELEVATIONS
    dirs_s = np.stack([np.cos(el)[None, :] * np.sin(az)[:, None], -np.cos(el)[None, :] * np.cos(az)[:, None],
                       np.broadcast_to(np.sin(el)[None, :], (n, len(el)))], axis=-1)
    T = np.tile(np.eye(4), (n, 1, 1))
    q = rng.standard_normal((n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T                                          # random rotations from unit quaternions
    T[:, :3, :3] = np.stack([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                             [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                             [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]).transpose(2, 0, 1)
    return dirs_s, T[:, :3, :3]


@pytest.mark.parametrize("n", [1, 2, 17, 1085])
def test_laser_dirs_kernel_equals_reference(n: int):
    rng = np.random.default_rng(n)
    for _ in range(3):
        dirs_s, R = _inputs(rng, n)
        got = lidar_dirs.laser_dirs(dirs_s, R, kernel=True)
        ref = lidar_dirs.laser_dirs(dirs_s, R, kernel=False)
        assert len(got) == len(ref) == 4
        for a, b in zip(got, ref):
            assert a.dtype == b.dtype and a.shape == b.shape
            np.testing.assert_array_equal(a, b)
        assert ref[0].shape == (n, 32, 3) and ref[3].dtype == np.float32


def test_fallback_takes_numpys_product():
    rng = np.random.default_rng(7)
    dirs_s, R = _inputs(rng, 50)
    prod = np.matmul(dirs_s, R.transpose(0, 2, 1))
    got = lidar_dirs._dirs_kernel(prod, R, False)
    ref = lidar_dirs.laser_dirs(dirs_s, R, kernel=False)
    for a, b in zip(got, ref):
        np.testing.assert_array_equal(a, b)
    assert isinstance(lidar_dirs.matmul_is_fused(), bool)
