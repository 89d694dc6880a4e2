"""The cameras' rasteriser: numba kernels that reproduce cv2.fillPoly(img, [pts], 1, LINE_8,
shift=SHIFT) pixel for pixel (OpenCV's CollectPolyEdges: the 8-connected outline through the
rounded vertices, then FillEdgeCollection: the scanline spans between the sorted edge crossings
of each row, in 16-bit fixed point), so that one kernel call draws every face of a frame without
a mask image per face. Each covered pixel is z-tested against the face's inverse depth (affine
in the pixel coordinates), or, for the ground, painted where the ground is, or, for a window,
painted where the code shows its face; the update is idempotent, so a pixel met twice (outline
and span) is updated once. camera.py prepares the faces and calls faces_kernel / ground_kernel
/ windows_kernel."""

from __future__ import annotations

import numba
import numpy as np

SHIFT = 3                                     # fractional bits of the fixed-point polygon vertices
_XY = 16                                      # OpenCV's XY_SHIFT
jit = numba.njit(cache=True, nogil=True, error_model="numpy")
_jit_inline = numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")


@_jit_inline
def _tdiv(a, b):
    """C (truncating) integer division."""
    q = abs(a) // abs(b)
    return q if (a >= 0) == (b >= 0) else -q


@_jit_inline
def _put(zbuf, code, x, y, ox, oy, mode, a, b, c, fc, mt, uu, vv):
    gx, gy = x + ox, y + oy
    if mode == 0:                              # ground: paint the code where the ground is (not sky)
        if zbuf[gy, gx] != 0.0:
            code[gy, gx] = fc
    elif mode == 2:                            # decal: paint the code over the pixels showing mt
        if code[gy, gx] == mt:
            code[gy, gx] = fc
    else:                                      # face: z-test against the inverse depth a u + b v + c
        inv = a * uu[gx] + b * vv[gy]
        inv += c
        if inv > zbuf[gy, gx]:
            zbuf[gy, gx] = inv
            code[gy, gx] = fc


@_jit_inline
def _span(zbuf, code, y, xa, xb, ox, oy, mode, a, b, c, fc, mt, uu, vv):
    """_put over the pixels xa..xb of row y, written without branches (every pixel stored, with
    its old or new value) so that the loop vectorises."""
    gy = y + oy
    lo, hi = xa + ox, xb + ox + 1
    # row slices indexed from 0: numba's wraparound of a possibly negative index (range from
    # lo) kept the loops scalar, ~2.6 ns a pixel instead of ~0.4
    zr, cr = zbuf[gy, lo:hi], code[gy, lo:hi]
    if mode == 0:
        for k in range(hi - lo):
            cr[k] = fc if zr[k] != 0.0 else cr[k]
    elif mode == 2:
        for k in range(hi - lo):
            cr[k] = fc if cr[k] == mt else cr[k]
    else:
        bv = b * vv[gy]
        ur = uu[lo:hi]
        for k in range(hi - lo):
            inv = a * ur[k] + bv
            inv += c
            z = zr[k]
            m = inv > z
            zr[k] = inv if m else z
            cr[k] = fc if m else cr[k]


@_jit_inline
def _clip_line(w, h, x1, y1, x2, y2):
    """cv::clipLine to a w x h image: (x1, y1, x2, y2, inside)."""
    right, bottom = w - 1, h - 1
    c1 = (x1 < 0) + (x1 > right) * 2 + (y1 < 0) * 4 + (y1 > bottom) * 8
    c2 = (x2 < 0) + (x2 > right) * 2 + (y2 < 0) * 4 + (y2 > bottom) * 8
    if (c1 & c2) == 0 and (c1 | c2) != 0:
        if c1 & 12:
            t = 0 if c1 < 8 else bottom
            x1 += np.int64(np.float64(t - y1) * (x2 - x1) / (y2 - y1))
            y1 = t
            c1 = (x1 < 0) + (x1 > right) * 2
        if c2 & 12:
            t = 0 if c2 < 8 else bottom
            x2 += np.int64(np.float64(t - y2) * (x2 - x1) / (y2 - y1))
            y2 = t
            c2 = (x2 < 0) + (x2 > right) * 2
        if (c1 & c2) == 0 and (c1 | c2) != 0:
            if c1:
                t = 0 if c1 == 1 else right
                y1 += np.int64(np.float64(t - x1) * (y2 - y1) / (x2 - x1))
                x1 = t
                c1 = 0
            if c2:
                t = 0 if c2 == 1 else right
                y2 += np.int64(np.float64(t - x2) * (y2 - y1) / (x2 - x1))
                x2 = t
                c2 = 0
    return x1, y1, x2, y2, (c1 | c2) == 0


@_jit_inline
def _outside(w, h, x1, y1, x2, y2):
    return x1 < 0 or x1 >= w or x2 < 0 or x2 >= w or y1 < 0 or y1 >= h or y2 < 0 or y2 >= h


@jit
def _line(zbuf, code, x1, y1, x2, y2, w, h, ox, oy, mode, a, b, c, fc, mt, uu, vv):
    """cv::Line (LineIterator, 8-connected, left to right, clipped to w x h)."""
    if _outside(w, h, x1, y1, x2, y2):
        x1, y1, x2, y2, inside = _clip_line(w, h, x1, y1, x2, y2)
        if not inside:
            return
    dx, dy = x2 - x1, y2 - y1
    if dx < 0:
        dx, dy = -dx, -dy
        x1, y1 = x2, y2
    sy = 1
    if dy < 0:
        dy, sy = -dy, -1
    vert = dy > dx
    if vert:
        dx, dy = dy, dx
    err = dx - (dy + dy)
    x, y = x1, y1
    if vert:
        for _ in range(dx + 1):
            _put(zbuf, code, x, y, ox, oy, mode, a, b, c, fc, mt, uu, vv)
            minor = err < 0
            err -= dy + dy
            if minor:
                err += dx + dx
                x += 1
            y += sy
        return
    # mostly horizontal: the pixels come in runs along a row, each drawn as one span (the same
    # pixels as one _put each; 400 wide thin quads, like window bands, filled ~20 % faster)
    run = x
    for _ in range(dx + 1):
        minor = err < 0
        err -= dy + dy
        if minor:
            err += dx + dx
            _span(zbuf, code, y, run, x, ox, oy, mode, a, b, c, fc, mt, uu, vv)
            y += sy
            run = x + 1
        x += 1
    if run < x:
        _span(zbuf, code, y, run, x - 1, ox, oy, mode, a, b, c, fc, mt, uu, vv)


@jit
def fill_poly(zbuf, code, pts, n, w, h, ox, oy, mode, a, b, c, fc, mt, uu, vv, ey0, ey1, ex, edx, xs):
    """cv::fillPoly of the polygon pts[:n] (fixed point, SHIFT bits, coordinates relative to
    a w x h image placed at (ox, oy) of zbuf / code), each covered pixel passed to _put (mode
    0 ground, 1 z-tested face, 2 decal over the pixels of code mt).
    ey0, ey1, ex, edx, xs: scratch arrays of at least n entries."""
    sh = _XY - SHIFT
    half = (1 << SHIFT) >> 1
    px = np.int64(pts[n - 1, 0]) << sh
    py = (np.int64(pts[n - 1, 1]) + half) >> SHIFT
    ne = 0
    for i in range(n):
        qx = np.int64(pts[i, 0]) << sh
        qy = (np.int64(pts[i, 1]) + half) >> SHIFT
        tx0, tx1 = (px + (1 << (_XY - 1))) >> _XY, (qx + (1 << (_XY - 1))) >> _XY
        _line(zbuf, code, tx0, py, tx1, qy, w, h, ox, oy, mode, a, b, c, fc, mt, uu, vv)
        # OpenCV >= 4.9: the edge runs through the (clipped) rounded outline end points
        cy0, cy1 = py, qy
        if _outside(w, h, tx0, py, tx1, qy):
            tx0, ty0, tx1, ty1, _ = _clip_line(w, h, tx0, py, tx1, qy)
            if ty0 != ty1:
                cy0, cy1 = ty0, ty1
        if py != qy:
            cx0, cx1 = tx0 << _XY, tx1 << _XY
            d = _tdiv(cx1 - cx0, cy1 - cy0)
            if py < qy:
                ey0[ne], ey1[ne], ex[ne] = py, qy, cx0 + (py - cy0) * d
            else:
                ey0[ne], ey1[ne], ex[ne] = qy, py, cx1 + (qy - cy1) * d
            edx[ne] = d
            ne += 1
        px, py = qx, qy
    if ne < 2:
        return
    ylo, yhi = ey0[0], ey1[0]
    for k in range(1, ne):
        ylo = min(ylo, ey0[k])
        yhi = max(yhi, ey1[k])
    for y in range(max(ylo, 0), min(yhi, h)):
        m = 0
        for k in range(ne):
            if ey0[k] <= y < ey1[k]:
                v = ex[k] + (y - ey0[k]) * edx[k]
                j = m
                while j > 0 and xs[j - 1] > v:
                    xs[j] = xs[j - 1]
                    j -= 1
                xs[j] = v
                m += 1
        for k in range(0, m - 1, 2):
            x1 = (xs[k] + (1 << _XY) - 1) >> _XY
            x2 = xs[k + 1] >> _XY
            if x1 < w and x2 >= 0:
                _span(zbuf, code, y, max(x1, 0), min(x2, w - 1), ox, oy, mode, a, b, c, fc, mt, uu, vv)


@jit
def faces_kernel(zbuf, code, X0, X1, Y0, Y1, cm, A, B, C, pts, start, count, order, fcode, ok):
    """camera._draw_faces' loop (z-buffered faces, near to far): face q's polygon is pts[start[order[q]]:][:count[order[q]]]."""
    H, W = zbuf.shape
    uu = np.arange(W).astype(np.float32)
    vv = np.arange(H).astype(np.float32)
    nmax = 1
    for k in range(len(count)):
        nmax = max(nmax, count[k])
    loc = np.empty((nmax, 2), np.int64)
    ey0, ey1 = np.empty(nmax, np.int64), np.empty(nmax, np.int64)
    ex, edx, xs = np.empty(nmax, np.int64), np.empty(nmax, np.int64), np.empty(nmax, np.int64)
    for q in range(len(order)):
        if not ok[q]:
            continue
        x0, x1, y0, y1 = X0[q], X1[q], Y0[q], Y1[q]
        c = cm[q]
        hit = False                             # not (cm <= min of the box): some pixel is farther
        for y in range(y0, y1):
            zr = zbuf[y, x0:x1]                 # indexed from 0: vectorises (see _span)
            for x in range(x1 - x0):
                hit |= not c <= zr[x]
            if hit:
                break
        if not hit:
            continue                            # fully behind what is drawn already
        s, n = start[order[q]], count[order[q]]
        for i in range(n):
            loc[i, 0] = np.int64(pts[s + i, 0]) - (x0 << SHIFT)
            loc[i, 1] = np.int64(pts[s + i, 1]) - (y0 << SHIFT)
        fill_poly(zbuf, code, loc, n, x1 - x0, y1 - y0, x0, y0, 1, A[q], B[q], C[q], fcode[q], fcode[q], uu, vv,
                   ey0, ey1, ex, edx, xs)


@jit
def ground_kernel(zbuf, code, ga, gb, gc, thr, road, sky, pts, start, count, order, gcode):
    """zbuf = inverse depth of the ground (0 for sky, where it is <= thr), code = road / sky,
    then the ground polygons order[j] painted gcode[j] where the ground is."""
    H, W = zbuf.shape
    uu = np.arange(W).astype(np.float32)
    vv = np.arange(H).astype(np.float32)
    f0 = np.float32(0.0)
    for y in range(H):
        bv = gb * vv[y]
        zr, cr = zbuf[y], code[y]
        for x in range(W):
            z = ga * uu[x] + bv
            z += gc
            s = z <= thr
            zr[x] = f0 if s else z
            cr[x] = sky if s else road
    nmax = 1
    for k in range(len(count)):
        nmax = max(nmax, count[k])
    ey0, ey1 = np.empty(nmax, np.int64), np.empty(nmax, np.int64)
    ex, edx, xs = np.empty(nmax, np.int64), np.empty(nmax, np.int64), np.empty(nmax, np.int64)
    for j in range(len(order)):
        s, n = start[order[j]], count[order[j]]
        fill_poly(zbuf, code, pts[s:s + n], n, W, H, 0, 0, 0, f0, f0, f0, gcode[j], gcode[j], uu, vv,
                   ey0, ey1, ex, edx, xs)


@jit
def windows_kernel(zbuf, code, R, t, fx, fy, cx, cy, near, a, b, zb, n_col, n_row, du, dh, frac, match, paint):
    """Paint the windows of decals.Windows (a, b, zb, n_col, n_row, du, dh, frac per face) in
    paint[f] over the pixels that show match[f]: window (i, k) of face f is the quad of
    decals.window_quads, taken to the camera frame (R, t: world -> camera), projected by the
    pinhole (fx, fy, cx, cy), rounded to fixed point like screen.fixed and filled like
    cv2.fillPoly; a window reaching in front of `near` is left out. zbuf is not used."""
    H, W = code.shape
    uu = np.zeros(1, np.float32)
    f0 = np.float32(0.0)
    pts = np.empty((4, 2), np.int64)
    ey0, ey1 = np.empty(4, np.int64), np.empty(4, np.int64)
    ex, edx, xs = np.empty(4, np.int64), np.empty(4, np.int64), np.empty(4, np.int64)
    corner = np.empty((4, 3))
    lim, scale = np.float64(1 << 26), np.float64(1 << SHIFT)
    for f in range(len(a)):
        d0, d1 = b[f, 0] - a[f, 0], b[f, 1] - a[f, 1]
        nrm = np.sqrt(d0 * d0 + d1 * d1)
        t0, t1 = d0 / nrm, d1 / nrm
        for k in range(n_row[f]):
            z_top, z_foot = zb[f] - (k + frac[f, 3]) * dh[f], zb[f] - (k + frac[f, 2]) * dh[f]
            for i in range(n_col[f]):
                u0, u1 = (i + frac[f, 0]) * du[f], (i + frac[f, 1]) * du[f]
                corner[0, 0], corner[0, 1], corner[0, 2] = a[f, 0] + u0 * t0, a[f, 1] + u0 * t1, z_top
                corner[1, 0], corner[1, 1], corner[1, 2] = a[f, 0] + u1 * t0, a[f, 1] + u1 * t1, z_top
                corner[2, 0], corner[2, 1], corner[2, 2] = corner[1, 0], corner[1, 1], z_foot
                corner[3, 0], corner[3, 1], corner[3, 2] = corner[0, 0], corner[0, 1], z_foot
                ok = True
                for c in range(4):
                    X, Y, Z = corner[c, 0], corner[c, 1], corner[c, 2]
                    x = R[0, 0] * X + R[0, 1] * Y + R[0, 2] * Z + t[0]
                    y = R[1, 0] * X + R[1, 1] * Y + R[1, 2] * Z + t[1]
                    z = R[2, 0] * X + R[2, 1] * Y + R[2, 2] * Z + t[2]
                    if not x >= near:
                        ok = False
                        break
                    pts[c, 0] = np.int64(min(max(np.rint((fx * y / x + cx) * scale), -lim), lim))
                    pts[c, 1] = np.int64(min(max(np.rint((fy * z / x + cy) * scale), -lim), lim))
                if ok:
                    fill_poly(zbuf, code, pts, 4, W, H, 0, 0, 2, f0, f0, f0, paint[f], match[f], uu, uu,
                              ey0, ey1, ex, edx, xs)
