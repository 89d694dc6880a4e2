"""The camera's geometry kernels against their numpy references (RSS_NUMBA=0 paths), bit for
bit: screen.screen_polys (projection, near-plane clip, fixed point) on random polygons and
prisms.visible_faces on random worlds seen from random points (below and above the prisms)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.sim import camera, prisms, screen
from tests.test_sim_raycast_kernels import _random_world

CAM = camera.Pinhole(983.0, 983.0, 643.6, 493.4, 1280, 960)


def _same(a, b) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_screen_polys_kernel_equals_reference(seed: int):
    rng = np.random.default_rng(seed)
    for trial in range(60):
        F, n = int(rng.integers(0, 50)), int(rng.integers(3, 9))
        fc = rng.normal(0, 5, (F, n, 3))
        fc[..., 0] = rng.uniform(-2, 30, (F, n))
        if trial % 3 == 0:                       # many faces crossing the near plane
            fc[..., 0] = screen.NEAR_M + rng.uniform(-0.2, 0.2, (F, n))
        if trial % 5 == 0 and F:                  # vertices exactly on it
            fc[0, 0, 0] = screen.NEAR_M
        _same(screen.screen_polys(fc, CAM, kernel=True), screen.screen_polys(fc, CAM, kernel=False))


@pytest.mark.parametrize("seed", [0, 1])
def test_visible_faces_kernel_equals_reference(seed: int):
    world = _random_world(seed)
    rng = np.random.default_rng(seed)
    planes = camera._view_planes(CAM)
    for trial in range(20):
        o_w = np.r_[rng.uniform(-50, 50, 2), rng.uniform(-15, 3)]
        yaw = rng.uniform(-np.pi, np.pi)
        R_wc = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1.0]])
        R_cw = R_wc.T
        view = (R_cw, -R_cw @ o_w, planes) if trial % 2 else None
        t = world.t0_us + int(rng.integers(-2_000_000, 2_000_000))
        a = prisms.visible_faces(world, t, o_w, 60.0, view, kernel=True)
        b = prisms.visible_faces(world, t, o_w, 60.0, view, kernel=False)
        _same([*a[0], *a[1:]], [*b[0], *b[1:]])
