"""The camera's numba rasteriser against cv2.fillPoly (which it reproduces pixel for pixel, so
the default drive's images do not depend on which one drew them; the frame look-ups are in
test_sim_fast.py). A failure here after an OpenCV upgrade means its polygon edge rules
changed: the kernel (pipeline/sim/raster.py, fill_poly) must follow them."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.sim.raster import SHIFT, fill_poly


def _polygon(rng: np.random.Generator, kind: int, w: int, h: int) -> np.ndarray:
    n = int(rng.integers(3, 9))
    if kind == 0:                                  # vertices around the image
        pts = rng.integers(-80, (max(w, h) + 20) * 8, size=(n, 2))
    elif kind == 1:                                # far outside, up to render's clamp
        pts = rng.normal(0, 1, (n, 2)) * rng.choice([8, 100, 1000, 1e6, 1e8], p=[0.3, 0.3, 0.2, 0.17, 0.03])
    elif kind == 2:                                # repeated vertices (padded prism caps)
        pts = rng.integers(-24, max(w, h) * 8 + 24, size=(n, 2))
        pts[rng.integers(0, n)] = pts[0]
    else:                                          # convex, any size
        c, r = rng.uniform(0, max(w, h) * 8, 2), rng.uniform(1, 600)
        a = np.sort(rng.uniform(0, 2 * np.pi, n))
        pts = np.c_[c[0] + r * np.cos(a), c[1] + r * np.sin(a)]
    return np.clip(np.round(pts), -(1 << 26), 1 << 26).astype(np.int32)


@pytest.mark.parametrize("kind", range(4))
def test_fill_poly_is_cv2_fillpoly(kind: int):
    rng = np.random.default_rng(kind)
    uu = np.arange(64, dtype=np.float32)
    scratch = [np.zeros(16, np.int64) for _ in range(5)]
    f0 = np.float32(0.0)
    for _ in range(400):
        w, h = int(rng.integers(1, 50)), int(rng.integers(1, 50))
        pts = _polygon(rng, kind, w, h)
        ref = np.zeros((h, w), np.uint8)
        cv2.fillPoly(ref, [pts], 1, lineType=cv2.LINE_8, shift=SHIFT)
        # drawn at an offset into a larger image, nothing may land outside the w x h window
        code = np.zeros((h + 5, w + 7), np.uint8)
        zbuf = np.ones(code.shape, np.float32)
        fill_poly(zbuf, code, pts.astype(np.int64), len(pts), w, h, 3, 2, 0, f0, f0, f0, np.uint8(1), np.uint8(1), uu, uu,
                  *scratch)
        np.testing.assert_array_equal(code[2:2 + h, 3:3 + w], ref, err_msg=str(pts.tolist()))
        assert code.sum() == ref.sum()
