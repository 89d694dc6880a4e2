"""Random scenes for the accumulate tests that compare the numba kernels with their numpy
references: points around the radar and the per-azimuth poses of a pitched, moving scan."""

from __future__ import annotations

import numpy as np

from pipeline.geometry.se3 import se3_from_xyzrpy


def random_azimuth_poses(rng: np.random.Generator) -> np.ndarray:
    """(400, 4, 4) poses along one rotation: a few metres of travel, a small random tilt, yaw."""
    s = np.linspace(-0.5, 0.5, 400)
    tilt = rng.uniform(-0.08, 0.08, 2)
    return np.stack([se3_from_xyzrpy(np.r_[v * 3.0, v * 0.9, v * 0.2, tilt[0], tilt[1] + v * 0.01,
                                           v * rng.uniform(-0.1, 0.1)]) for v in s])


def random_scene(rng: np.random.Generator, n: int, reach_m: float, height_m: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xyz (3, n) within ±reach_m in x, y and ±height_m in z, classes uint8 0..6, azimuth poses)."""
    xyz = np.stack([rng.uniform(-reach_m, reach_m, n), rng.uniform(-reach_m, reach_m, n),
                    rng.uniform(-height_m, height_m, n)])
    cls = rng.integers(0, 7, n).astype(np.uint8)
    return xyz, cls, random_azimuth_poses(rng)
