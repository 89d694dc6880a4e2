"""Camera-frame polygons to the screen: the pinhole projection, the near-plane clip and the
pixel polygons (cv2 fixed point) with their boxes that camera.py hands to raster.py's kernels.

Speed: one numba kernel (``_screen_polys_kernel``) does per frame what the numpy reference
(``_screen_polys_reference``, ``RSS_NUMBA=0``) does with ~20 array operations per call plus a
Python loop over the faces crossing the near plane (~2-3 ms a frame, ground and objects): the
same operations on the same float64 values in the same order, so the same output bit for bit
(tests compare them on random polygons)."""

from __future__ import annotations

import numpy as np

from pipeline.numba_kernels import jit, use_kernels
from pipeline.sim.raster import SHIFT

NEAR_M = 0.1
_LIM = 1 << 26                     # _fixed's clamp (cv2 rejects larger fixed-point coordinates)


def clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon (n,3) to x >= NEAR_M."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[0] >= NEAR_M, b[0] >= NEAR_M
        if ina:
            out.append(a)
        if ina != inb:
            f = (NEAR_M - a[0]) / (b[0] - a[0])
            out.append(a + f * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


def project(pc: np.ndarray, cam) -> np.ndarray:
    """Camera-frame points (..., 3) -> pixel coordinates (..., 2) (u = fx y / x + cx, v = fy z / x + cy)."""
    return np.stack([cam.fx * pc[..., 1] / pc[..., 0] + cam.cx, cam.fy * pc[..., 2] / pc[..., 0] + cam.cy], -1)


def fixed(uv: np.ndarray) -> np.ndarray:
    """Pixel coordinates -> cv2 fixed point (SHIFT fractional bits), int32, clamped."""
    return np.clip(np.round(uv * float(1 << SHIFT)), -_LIM, _LIM).astype(np.int32)


def screen_polys(faces_c: np.ndarray, cam, kernel: bool | None = None) -> tuple:
    """Camera-frame faces (F, n, 3) -> face indices, min depths, pixel bounding boxes (lo, hi)
    and pixel polygons (fixed point, all vertices in one (P, 2) int32 array; polygon j is
    pts[start[j]:start[j] + count[j]]), for faces in front of the near plane whose box meets
    the image (the faces wholly in front first, then those crossing the near plane, clipped;
    each group in index order). kernel None = RSS_NUMBA."""
    if not use_kernels(kernel):
        return _screen_polys_reference(faces_c, cam)
    return _screen_polys_kernel(np.ascontiguousarray(faces_c, dtype=np.float64), float(cam.fx), float(cam.fy),
                                float(cam.cx), float(cam.cy), float(cam.width), float(cam.height), NEAR_M)


def _screen_polys_reference(faces_c: np.ndarray, cam) -> tuple:
    x = faces_c[..., 0]
    n = faces_c.shape[1]
    xmin, xmax = x.min(axis=1), x.max(axis=1)
    idx, dmin, los, his, pts, counts = [], [], [], [], [], []
    inside = np.nonzero(xmin >= NEAR_M)[0]
    if len(inside):
        uv = project(faces_c[inside], cam)
        lo, hi = uv.min(axis=1), uv.max(axis=1)
        vis = (hi[:, 0] >= -0.5) & (hi[:, 1] >= -0.5) & (lo[:, 0] <= cam.width - 0.5) & (lo[:, 1] <= cam.height - 0.5)
        k = np.nonzero(vis)[0]
        idx.append(inside[k])
        dmin.append(xmin[inside[k]])
        los.append(lo[k])
        his.append(hi[k])
        pts.append(fixed(uv[k]).reshape(-1, 2))
        counts.append(np.full(len(k), n, np.int64))
    for i in np.nonzero((xmin < NEAR_M) & (xmax > NEAR_M))[0]:
        pc = clip_near(faces_c[i])
        if len(pc) >= 3:
            uv = project(pc, cam)
            idx.append(np.array([i]))
            dmin.append(np.array([NEAR_M]))
            los.append(uv.min(axis=0)[None])
            his.append(uv.max(axis=0)[None])
            pts.append(fixed(uv))
            counts.append(np.array([len(uv)], np.int64))
    count = np.concatenate(counts) if counts else np.zeros(0, np.int64)
    if not len(count):
        return (np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2)),
                np.zeros((0, 2), np.int32), count, count)
    start = np.r_[0, np.cumsum(count)[:-1]].astype(np.int64)
    return (np.concatenate(idx), np.concatenate(dmin), np.concatenate(los), np.concatenate(his),
            np.concatenate(pts), start, count)


@jit
def _emit(u, v, m, k, dm, idx, dmin, lo, hi, pts, start, count, npts, face):
    """Append polygon (u, v)[:m] as entry k (box, fixed-point vertices from npts); returns npts."""
    ulo, uhi, vlo, vhi = u[0], u[0], v[0], v[0]
    for j in range(1, m):
        ulo, uhi = min(ulo, u[j]), max(uhi, u[j])
        vlo, vhi = min(vlo, v[j]), max(vhi, v[j])
    idx[k], dmin[k] = face, dm
    lo[k, 0], lo[k, 1], hi[k, 0], hi[k, 1] = ulo, vlo, uhi, vhi
    start[k], count[k] = npts, m
    scale, lim = np.float64(1 << SHIFT), np.float64(_LIM)
    for j in range(m):
        pts[npts + j, 0] = np.int32(min(max(np.rint(u[j] * scale), -lim), lim))
        pts[npts + j, 1] = np.int32(min(max(np.rint(v[j] * scale), -lim), lim))
    return npts + m


@jit
def _screen_polys_kernel(fc, fx, fy, cx, cy, width, height, near):
    """_screen_polys_reference face by face: the faces wholly in front of the near plane (kept
    when their box meets the image), then the clipped ones (Sutherland-Hodgman, as clip_near)."""
    F, n = fc.shape[0], fc.shape[1]
    idx = np.empty(F, np.int64)
    dmin = np.empty(F)
    lo, hi = np.empty((F, 2)), np.empty((F, 2))
    pts = np.empty((F * 2 * n, 2), np.int32)
    start, count = np.empty(F, np.int64), np.empty(F, np.int64)
    u, v = np.empty(2 * n), np.empty(2 * n)
    cl = np.empty((2 * n, 3))
    k, npts = 0, 0
    for f in range(F):
        xmin = fc[f, 0, 0]
        for j in range(1, n):
            xmin = min(xmin, fc[f, j, 0])
        if not xmin >= near:
            continue
        for j in range(n):
            u[j] = fx * fc[f, j, 1] / fc[f, j, 0] + cx
            v[j] = fy * fc[f, j, 2] / fc[f, j, 0] + cy
        ulo, uhi, vlo, vhi = u[0], u[0], v[0], v[0]
        for j in range(1, n):
            ulo, uhi = min(ulo, u[j]), max(uhi, u[j])
            vlo, vhi = min(vlo, v[j]), max(vhi, v[j])
        if uhi >= -0.5 and vhi >= -0.5 and ulo <= width - 0.5 and vlo <= height - 0.5:
            npts = _emit(u, v, n, k, xmin, idx, dmin, lo, hi, pts, start, count, npts, f)
            k += 1
    for f in range(F):
        xmin, xmax = fc[f, 0, 0], fc[f, 0, 0]
        for j in range(1, n):
            xmin, xmax = min(xmin, fc[f, j, 0]), max(xmax, fc[f, j, 0])
        if not (xmin < near and xmax > near):
            continue
        m = 0
        for i in range(n):
            i2 = (i + 1) % n
            ina, inb = fc[f, i, 0] >= near, fc[f, i2, 0] >= near
            if ina:
                cl[m, 0], cl[m, 1], cl[m, 2] = fc[f, i, 0], fc[f, i, 1], fc[f, i, 2]
                m += 1
            if ina != inb:
                t = (near - fc[f, i, 0]) / (fc[f, i2, 0] - fc[f, i, 0])
                for d in range(3):
                    cl[m, d] = fc[f, i, d] + t * (fc[f, i2, d] - fc[f, i, d])
                m += 1
        if m < 3:
            continue
        for j in range(m):
            u[j] = fx * cl[j, 1] / cl[j, 0] + cx
            v[j] = fy * cl[j, 2] / cl[j, 0] + cy
        npts = _emit(u, v, m, k, near, idx, dmin, lo, hi, pts, start, count, npts, f)
        k += 1
    return idx[:k], dmin[:k], lo[:k], hi[:k], pts[:npts], start[:k], count[:k]
