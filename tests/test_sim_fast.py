"""The simulator's fast paths against the plain computations they replace, on random inputs:
the Bayer mosaic looked up from the render's slot image (vs mosaicking the 3-channel colour
image), the label look-up, the per-face z-buffer loop (vs the numpy loop it replaced) and the
windows (vs cv2.fillPoly masks of their projected quads). All must agree bit for bit, since the drives' files must
not depend on which path made them (RSS_NUMBA=0 runs the references)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.robotcar.camera import mosaic
from pipeline.sim import camera, decals, frame as sim_frame, look
from pipeline.sim.camera import _draw_faces, bayer_from_code
from pipeline.sim.raster import SHIFT, windows_kernel


def _random_frame(rng: np.random.Generator, shape: tuple[int, int]) -> sim_frame.Frame:
    """A frame of random slots, colours, ground fade and sky rows (the sky slot among the ground)."""
    H, W = shape
    n = int(rng.integers(3, 3000))
    ground = int(rng.integers(2, min(n, 60) + 1))
    return sim_frame.Frame(code=rng.integers(0, n, size=shape).astype(np.uint16),
                      label=rng.integers(0, 19, n).astype(np.uint8),
                      colour=rng.integers(0, 256, (n, 3)).astype(np.uint8), ground=ground,
                      fade=np.sort(rng.integers(0, 257, H)), horizon=rng.integers(0, 256, 3).astype(np.uint8),
                      sky_slot=int(rng.integers(0, ground)), sky=rng.integers(0, 256, (H, 3)).astype(np.uint8))


@pytest.mark.parametrize("pattern", ["gbrg", "rggb", "grbg", "bggr"])
@pytest.mark.parametrize("shape", [(960, 1280), (7, 5), (1, 1), (2, 3)])
def test_bayer_from_code_equals_mosaic_of_the_colour_image(pattern: str, shape: tuple[int, int]):
    rng = np.random.default_rng(sum(map(ord, pattern)) * 1000 + shape[0] * 7 + shape[1])
    frame = _random_frame(rng, shape)
    tile = np.clip(np.round(rng.normal(0, 3, (int(rng.integers(1, 4)), int(rng.integers(1, 70))))), -8, 8).astype(np.int8)
    for noise in (sim_frame.NO_NOISE, sim_frame.Noise(tile, int(rng.integers(0, tile.shape[0])), int(rng.integers(0, tile.shape[1])))):
        rgb = sim_frame.rgb_from_code(frame, noise, kernel=False)
        np.testing.assert_array_equal(sim_frame.rgb_from_code(frame, noise, kernel=True), rgb)
        ref = mosaic(rgb, pattern)
        np.testing.assert_array_equal(bayer_from_code(frame, pattern, noise, kernel=True), ref)
        np.testing.assert_array_equal(bayer_from_code(frame, pattern, noise, kernel=False), ref)


@pytest.mark.parametrize("pattern", ["gbrg", "rggb"])
@pytest.mark.parametrize("shape", [(960, 1280), (7, 5), (1, 1), (2, 3)])
def test_bayer_label_rows_are_the_png_rows_of_mosaic_and_label(pattern: str, shape: tuple[int, int]):
    """The one-pass kernel (Bayer look-up + noise + label) and its reference give the filter-None
    PNG rows of bayer_from_code and label_from_code, with and without noise."""
    rng = np.random.default_rng(sum(map(ord, pattern)) + shape[0] * 31 + shape[1])
    frame = _random_frame(rng, shape)
    tile = np.clip(np.round(rng.normal(0, 6, (int(rng.integers(1, 4)), int(rng.integers(1, 70))))), -8, 8).astype(np.int8)
    for noise in (sim_frame.NO_NOISE, sim_frame.Noise(tile, int(rng.integers(0, tile.shape[0])), int(rng.integers(0, tile.shape[1])))):
        bayer = bayer_from_code(frame, pattern, noise, kernel=False)
        label = frame.label[frame.code]
        for kernel in (True, False):
            b, lab = sim_frame.bayer_label_rows(frame, pattern, noise, kernel=kernel)
            assert b.shape == lab.shape == (shape[0], shape[1] + 1) and b.dtype == lab.dtype == np.uint8
            assert not b[:, 0].any() and not lab[:, 0].any()
            np.testing.assert_array_equal(b[:, 1:], bayer)
            np.testing.assert_array_equal(lab[:, 1:], label)


@pytest.mark.parametrize("shape", [(960, 1280), (7, 5), (1, 1)])
def test_label_from_code_is_the_table(shape: tuple[int, int]):
    frame = _random_frame(np.random.default_rng(shape[0]), shape)
    ref = frame.label[frame.code]
    np.testing.assert_array_equal(camera.label_from_code(frame, kernel=True), ref)
    np.testing.assert_array_equal(camera.label_from_code(frame, kernel=False), ref)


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


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("seed", range(6))
def test_draw_faces_equals_the_numpy_loop(seed: int, dtype):
    rng = np.random.default_rng(seed)
    W, H = 97, 64
    box, cmax, coeffs, polys, fcode = _random_faces(rng, 120, W, H)
    fcode = (fcode.astype(np.int64) * (1 if dtype == np.uint8 else 251)).astype(dtype)
    z0 = rng.uniform(0.0, 0.6, (H, W)).astype(np.float32)
    z0[rng.random((H, W)) < 0.2] = 0.0
    ok = (box[1] > box[0]) & (box[3] > box[2])
    # some bounds exactly on the z-buffer's minimum over their box (the skip test's edge)
    for q in np.nonzero(ok)[0][::7]:
        cmax[q] = float(z0[box[2][q]:box[3][q], box[0][q]:box[1][q]].min())
    c0 = rng.integers(0, 256, (H, W)).astype(dtype)
    z_ref, c_ref, z_new, c_new = z0.copy(), c0.copy(), z0.copy(), c0.copy()
    _draw_faces_reference(z_ref, c_ref, box, cmax, coeffs, polys, fcode, ok)
    _draw_faces(z_new, c_new, box, cmax, coeffs, polys, fcode, ok)
    assert not np.array_equal(c_ref, c0)                      # the faces did draw something
    np.testing.assert_array_equal(z_new, z_ref)
    np.testing.assert_array_equal(c_new, c_ref)


def _random_windows(rng: np.random.Generator, n: int) -> decals.Windows:
    """Window grids on random vertical faces 1-40 m in front of a camera at the origin looking
    along +x (some reaching behind the near plane), slots 1..n."""
    a = np.c_[rng.uniform(-3, 40, n), rng.uniform(-15, 15, n)]
    ang = rng.uniform(0, 2 * np.pi, n)
    L = rng.uniform(1.5, 25, n)
    b = a + L[:, None] * np.c_[np.cos(ang), np.sin(ang)]
    facade = rng.random(n) < 0.6
    n_col = np.where(facade, rng.integers(1, 8, n), 1)
    return decals.Windows(face=np.arange(n), a=a, b=b, zb=rng.uniform(-0.5, 0.5, n) + 1.7, n_col=n_col,
                          n_row=np.where(facade, rng.integers(1, 5, n), 1), du=L / n_col, dh=rng.uniform(1.0, 3.5, n),
                          frac=np.where(facade[:, None], [0.25, 0.75, 0.3, 0.8], np.sort(rng.random((n, 4)), axis=1)),
                          glass=np.zeros((n, 3)))


@pytest.mark.parametrize("seed", range(4))
def test_windows_kernel_equals_cv2_masks(seed: int):
    """Each window of decals.window_quads, taken to the camera and projected with the same
    operations, filled by cv2.fillPoly: its face's glass slot over the pixels showing the face
    (windows reaching in front of the near plane left out); zbuf untouched."""
    rng = np.random.default_rng(seed)
    W, H, n = 160, 120, 60
    cam = camera.Pinhole(80.0, 80.0, 79.5, 59.5, W, H)
    w = _random_windows(rng, n)
    c, s = np.cos(0.3 * seed), np.sin(0.3 * seed)          # world -> camera: a turn about the vertical
    R = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    t = rng.uniform(-1, 1, 3)
    code0 = rng.integers(0, n + 1, (H, W)).astype(np.uint16)
    match, paint = np.arange(1, n + 1).astype(np.uint16), np.arange(n + 1, 2 * n + 1).astype(np.uint16)
    ref = code0.copy()
    quads, f = decals.window_quads(w)
    X, Y, Z = quads[..., 0], quads[..., 1], quads[..., 2]
    x = R[0, 0] * X + R[0, 1] * Y + R[0, 2] * Z + t[0]
    y = R[1, 0] * X + R[1, 1] * Y + R[1, 2] * Z + t[1]
    z = R[2, 0] * X + R[2, 1] * Y + R[2, 2] * Z + t[2]
    uv = np.stack([(cam.fx * y / x + cam.cx), (cam.fy * z / x + cam.cy)], axis=-1)
    fixed = np.clip(np.rint(uv * float(1 << SHIFT)), -(1 << 26), 1 << 26).astype(np.int32)
    inside = (x >= camera.NEAR_M).all(axis=1)
    for q in np.nonzero(inside)[0]:
        mask = np.zeros((H, W), np.uint8)
        cv2.fillPoly(mask, [fixed[q]], 1, lineType=cv2.LINE_8, shift=SHIFT)
        ref[(mask == 1) & (ref == match[f[q]])] = paint[f[q]]
    got, zbuf = code0.copy(), np.zeros((H, W), np.float32)
    windows_kernel(zbuf, got, R, t, cam.fx, cam.fy, cam.cx, cam.cy, camera.NEAR_M, w.a, w.b, w.zb, w.n_col, w.n_row,
                   w.du, w.dh, w.frac, match, paint)
    assert (~inside).any() and not np.array_equal(ref, code0)
    np.testing.assert_array_equal(got, ref)
    assert not zbuf.any()


def test_render_is_its_code_image():
    """render's (label, rgb) are the code image's look-ups (what drive.py writes from the code)."""
    from pipeline.sim.drive import T0_US, build_scene
    from pipeline.sim import calib
    route, world = build_scene(0, 2.0)
    model, pattern, stem, *_ = calib.CAMERA_RIG["mono_left"]
    cam = camera.Pinhole(*calib.camera_intrinsics(model, 0.25), 256, 256)
    T_wc = route.poses(np.array([T0_US]))[0] @ calib.T_vehicle_sensor(stem)
    noise = look.sensor_noise(0, "mono_left", T0_US)
    label, rgb = camera.render(world, T_wc, T0_US, cam, noise=noise)
    frame = camera.render_code(world, T_wc, T0_US, cam)
    np.testing.assert_array_equal(label, camera.label_from_code(frame))
    np.testing.assert_array_equal(mosaic(rgb, pattern), bayer_from_code(frame, pattern, noise))
    assert len(np.unique(label)) > 3
