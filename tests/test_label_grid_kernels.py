"""accumulate's label grid: the kernel path (band and beam gates in one pass; the per-azimuth
move and exact band, the range bin, the compress in branch-free passes) gives the numpy reference's grids bit for
bit, on random points seen from a pitched, moving radar, with and without the beam gate and the
per-azimuth poses."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.geometry.se3 import se3_from_xyzrpy
from pipeline.stages.binning import keep_kernel, range_bin_kernel
from pipeline.stages.label_grid import accumulate_points
from pipeline.stages.point_groups import PointGroup


def _az() -> np.ndarray:
    return (np.arange(400) * 14 + 13) / 5600 * 2 * np.pi


def _azimuth_poses(rng: np.random.Generator, n: int = 400) -> np.ndarray:
    s = np.linspace(-0.5, 0.5, n)
    tilt = rng.uniform(-0.08, 0.08, 2)
    rows = np.column_stack([s * 3.0, s * 0.9, s * 0.2, np.full(n, tilt[0]), tilt[1] + s * 0.01,
                            s * rng.uniform(-0.1, 0.1)])
    return np.stack([se3_from_xyzrpy(r) for r in rows])


def _parts(rng: np.random.Generator, T_mid: np.ndarray, groups: bool) -> list:
    parts = []
    for _ in range(4):
        n = int(rng.integers(5000, 20000))
        p = np.column_stack([rng.uniform(-170, 170, (n, 2)), rng.uniform(-6, 6, n)])
        p[: n // 10, :2] *= 0.02                           # some points near the radar (beam gate)
        cls = rng.integers(0, 8, n).astype(np.uint8)       # 7: a class the grid only counts
        if groups:
            W = se3_from_xyzrpy(np.r_[rng.uniform(-30, 30, 2), 0, 0, 0, rng.uniform(-0.3, 0.3)])
            parts.append(PointGroup.of_points(p, cls, T_mid @ W))
        else:
            parts.append((np.ascontiguousarray(p.T, np.float32), cls))
    return parts


@pytest.mark.parametrize("seed", range(4))
def test_kernel_grid_equals_the_reference(seed: int):
    rng = np.random.default_rng(seed)
    C = _azimuth_poses(rng)
    for groups in (False, True):
        parts = _parts(rng, C[200], groups)
        for az_poses in (C, None):
            for gate in (4.6, None):
                for rule in ("random", "vote"):
                    args = (parts, _az(), C[200], az_poses, (-1.0, 2.5))
                    got = accumulate_points(*args, np.random.default_rng(1), rule, "ignore", kernel=True,
                                            beam_elevation_deg=gate)
                    want = accumulate_points(*args, np.random.default_rng(1), rule, "ignore", kernel=False,
                                             beam_elevation_deg=gate)
                    assert want[1].sum() > 1000, "the test must bin something"
                    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1]), \
                        (seed, groups, az_poses is None, gate, rule)


def test_range_bin_kernel_is_numpys_float32_hypot():
    """The kernel's range bin floor(hypot * inv_res) equals numpy's float32 hypot's on points
    spread over many magnitudes, bins at the grid's edge included; keep_kernel compacts."""
    rng = np.random.default_rng(5)
    n = 400_000
    x = (rng.standard_normal(n) * 10.0 ** rng.uniform(-3, 2.3, n)).astype(np.float32)
    y = (rng.standard_normal(n) * 10.0 ** rng.uniform(-3, 2.3, n)).astype(np.float32)
    inv = np.float32(1 / 0.0438)
    want = np.floor(np.hypot(x, y) * inv).astype(np.int64)
    band = rng.random(n) < 0.9
    keep, r = band.copy(), np.empty(n, np.int32)
    range_bin_kernel(x, y, inv, 3768, keep, r)
    assert np.array_equal(keep, band & (want >= 0) & (want < 3768)) and 0 < keep.sum() < band.sum()
    assert np.array_equal(r[keep], want[keep])
    cls = np.arange(n).astype(np.uint8)
    xs, ys, rs, cs = x.copy(), y.copy(), r.copy(), cls.copy()
    k = keep_kernel(keep, xs, ys, cs, rs)
    assert k == int(keep.sum())
    assert np.array_equal(xs[:k], x[keep]) and np.array_equal(ys[:k], y[keep])
    assert np.array_equal(cs[:k], cls[keep]) and np.array_equal(rs[:k], want[keep])
