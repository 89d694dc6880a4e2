"""The simulator's fast paths against the plain computations they replace, on random inputs:
the Bayer mosaic looked up from the render code (vs mosaicking the 3-channel colour image) and
the per-face z-buffer loop (vs the numpy loop it replaced). Both must agree bit for bit, since
the default drive's files must not change."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.robotcar.camera import mosaic
from pipeline.sim import camera
from pipeline.sim.camera import _CODE_RGB, _draw_faces, bayer_from_code
from pipeline.sim.raster import SHIFT


@pytest.mark.parametrize("pattern", ["gbrg", "rggb", "grbg", "bggr"])
@pytest.mark.parametrize("shape", [(960, 1280), (7, 5), (1, 1), (2, 3)])
def test_bayer_from_code_equals_mosaic_of_the_colour_image(pattern: str, shape: tuple[int, int]):
    rng = np.random.default_rng(hash((pattern, shape)) % 2**32)
    code = rng.integers(0, 256, size=shape, dtype=np.uint8)
    rgb = cv2.LUT(cv2.merge([code, code, code]), _CODE_RGB)
    np.testing.assert_array_equal(bayer_from_code(code, pattern), mosaic(rgb, pattern))


def _draw_faces_reference(zbuf, code, box, cmax, coeffs, polys, fcode, ok) -> None:
    """The loop of render before it moved into _draw_faces (numpy scalars, .min(), boolean indexing)."""
    A, B, C = coeffs
    X0, X1, Y0, Y1 = box
    uu = np.arange(zbuf.shape[1], dtype=np.float32)
    vv = np.arange(zbuf.shape[0], dtype=np.float32)
    for q in np.nonzero(ok)[0]:
        x0, x1, y0, y1 = X0[q], X1[q], Y0[q], Y1[q]
        sub = zbuf[y0:y1, x0:x1]
        if cmax[q] <= sub.min():
            continue
        inv = A[q] * uu[x0:x1][None, :] + B[q] * vv[y0:y1][:, None]
        inv += C[q]
        m = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.fillPoly(m, [polys[q] - np.array([x0 << SHIFT, y0 << SHIFT], np.int32)], 1,
                     lineType=cv2.LINE_8, shift=SHIFT)
        upd = m.view(bool)
        upd &= inv > sub
        sub[upd] = inv[upd]
        code[y0:y1, x0:x1][upd] = fcode[q]


def _random_faces(rng: np.random.Generator, n: int, W: int, H: int):
    """Random screen polygons, boxes clamped like render's, planes A u + B v + C (float32) and
    the corner bound cmax computed as render does (sometimes nudged onto the z-buffer)."""
    polys, lo, hi = [], [], []
    for _ in range(n):
        c = rng.uniform(-20, [W + 20, H + 20])
        k = rng.integers(3, 7)
        uv = c + rng.uniform(-1, 1, (k, 2)) * rng.uniform(1, 60, 2)
        polys.append(np.clip(np.round(uv * (1 << SHIFT)), -(1 << 26), 1 << 26).astype(np.int32))
        lo.append(uv.min(0))
        hi.append(uv.max(0))
    lo, hi = np.array(lo), np.array(hi)
    X0 = np.maximum(np.floor(lo[:, 0]), 0).astype(np.int64)
    X1 = np.minimum(np.ceil(hi[:, 0]) + 1, W).astype(np.int64)
    Y0 = np.maximum(np.floor(lo[:, 1]), 0).astype(np.int64)
    Y1 = np.minimum(np.ceil(hi[:, 1]) + 1, H).astype(np.int64)
    A = rng.normal(0, 1e-3, n).astype(np.float32)
    B = rng.normal(0, 1e-3, n).astype(np.float32)
    C = rng.uniform(0.0, 1.0, n).astype(np.float32)
    cmax = np.maximum.reduce([A * X0 + B * Y0, A * (X1 - 1) + B * Y0, A * X0 + B * (Y1 - 1),
                              A * (X1 - 1) + B * (Y1 - 1)]) + C
    return (X0, X1, Y0, Y1), cmax, (A, B, C), polys, rng.integers(0, 256, n).astype(np.uint8)


@pytest.mark.parametrize("seed", range(6))
def test_draw_faces_equals_the_numpy_loop(seed: int):
    rng = np.random.default_rng(seed)
    W, H = 97, 64
    box, cmax, coeffs, polys, fcode = _random_faces(rng, 120, W, H)
    z0 = rng.uniform(0.0, 0.6, (H, W)).astype(np.float32)
    z0[rng.random((H, W)) < 0.2] = 0.0
    ok = (box[1] > box[0]) & (box[3] > box[2])
    # some bounds exactly on the z-buffer's minimum over their box (the skip test's edge)
    for q in np.nonzero(ok)[0][::7]:
        cmax[q] = float(z0[box[2][q]:box[3][q], box[0][q]:box[1][q]].min())
    c0 = rng.integers(0, 256, (H, W), dtype=np.uint8)
    z_ref, c_ref, z_new, c_new = z0.copy(), c0.copy(), z0.copy(), c0.copy()
    _draw_faces_reference(z_ref, c_ref, box, cmax, coeffs, polys, fcode, ok)
    _draw_faces(z_new, c_new, box, cmax, coeffs, polys, fcode, ok)
    assert not np.array_equal(c_ref, c0)                      # the faces did draw something
    np.testing.assert_array_equal(z_new, z_ref)
    np.testing.assert_array_equal(c_new, c_ref)


def test_render_is_its_code_image():
    """render's (label, rgb) are the code image's look-ups (what drive.py writes from the code)."""
    from pipeline.sim.drive import T0_US, build_scene
    from pipeline.sim import calib
    route, world = build_scene(0, 2.0)
    model, pattern, stem, *_ = calib.CAMERA_RIG["mono_left"]
    cam = camera.Pinhole(*calib.camera_intrinsics(model, 0.25), 256, 256)
    T_wc = route.poses(np.array([T0_US]))[0] @ calib.T_vehicle_sensor(stem)
    label, rgb = camera.render(world, T_wc, T0_US, cam)
    code = camera.render_code(world, T_wc, T0_US, cam)
    np.testing.assert_array_equal(label, camera.label_from_code(code))
    np.testing.assert_array_equal(mosaic(rgb, pattern), bayer_from_code(code, pattern))
    assert len(np.unique(label)) > 3
