"""Numba kernels of ``carve`` and ``select_rays``: the reference's operations in its order
(``reference``), one pass over the rays; the same grids bit for bit."""

from __future__ import annotations

import math

import numpy as np

from pipeline.numba_kernels import jit, jit_inline

from .bins import az_bin, wrap


@jit_inline
def _paint(p0x, p0y, p1x, p1y, az0, inv_step, bc, bs, inv_res, diff) -> None:
    """Kernel twin of ``paint_segments_reference`` for one segment."""
    A = bc.size
    n_bins = diff.shape[0] - 1
    a1 = az_bin(p1x, p1y, az0, inv_step, bc, bs)
    a0 = a1 if (p0x == 0.0 and p0y == 0.0) else az_bin(p0x, p0y, az0, inv_step, bc, bs)
    dpos, dneg = wrap(a1 - a0, A), wrap(a0 - a1, A)
    n, d = (dpos, 1) if dpos <= dneg else (dneg, -1)
    Dx, Dy = p1x - p0x, p1y - p0y
    DD = Dx * Dx + Dy * Dy
    C = p0x * Dy - p0y * Dx
    r0s, r1s = math.sqrt(p0x * p0x + p0y * p0y), math.sqrt(p1x * p1x + p1y * p1y)
    sstar = -(p0x * Dx + p0y * Dy) / DD if DD > 0.0 else 0.0
    astar, rs, rlo = -1, 0.0, min(r0s, r1s)
    if 0.0 < sstar < 1.0:
        xs, ys = p0x + sstar * Dx, p0y + sstar * Dy
        rs = math.sqrt(xs * xs + ys * ys)
        astar, rlo = az_bin(xs, ys, az0, inv_step, bc, bs), rs
    rhi = max(r0s, r1s)
    a, ra = a0, r0s
    for j in range(n + 1):
        rb = r1s
        if j < n:
            k = a if d > 0 else wrap(a - 1, A)
            den = bc[k] * Dy - bs[k] * Dx
            rb = C / den if den != 0.0 else rhi
            rb = min(max(rb, rlo), rhi)
        lo_r, hi_r = min(ra, rb), max(ra, rb)
        if a == astar:
            lo_r = rs
        u0 = lo_r * inv_res
        if u0 < n_bins:
            b1 = min(int(math.floor(min(hi_r * inv_res, float(n_bins)))), n_bins - 1)
            diff[int(math.floor(u0)), a] += 1
            diff[b1 + 1, a] -= 1
        ra = rb
        a = wrap(a + d, A)


@jit
def block_kernel(pts, M, K, use_K, az0, inv_step, bc, bs, lo, hi, inv_res, blocked) -> None:
    """Kernel twin of the blocking half of ``carve_reference``."""
    n_bins = blocked.shape[1]
    for i in range(pts.shape[1]):
        x, y, z = np.float64(pts[0, i]), np.float64(pts[1, i]), np.float64(pts[2, i])
        ex = M[0, 0] * x + M[0, 1] * y + M[0, 2] * z + M[0, 3]
        ey = M[1, 0] * x + M[1, 1] * y + M[1, 2] * z + M[1, 3]
        ez = M[2, 0] * x + M[2, 1] * y + M[2, 2] * z + M[2, 3]
        if use_K:
            a = az_bin(ex, ey, az0, inv_step, bc, bs)
            ex, ey, ez = (K[a, 0, 0] * ex + K[a, 0, 1] * ey + K[a, 0, 2] * ez + K[a, 0, 3],
                          K[a, 1, 0] * ex + K[a, 1, 1] * ey + K[a, 1, 2] * ez + K[a, 1, 3],
                          K[a, 2, 0] * ex + K[a, 2, 1] * ey + K[a, 2, 2] * ez + K[a, 2, 3])
        u = math.sqrt(ex * ex + ey * ey) * inv_res
        if -ez >= lo and -ez <= hi and u < n_bins:
            blocked[az_bin(ex, ey, az0, inv_step, bc, bs), int(math.floor(u))] = 1


@jit_inline
def _ray_in_frame(end, frac, i, M, O, s):
    """Ray i's return moved by M (4x4) and its origin blended from the knots O[s] (3, 3) by
    its firing fraction (fuse's quadratic model): (ex, ey, ez, ox, oy, oz), frame M's."""
    x, y, z = np.float64(end[0, i]), np.float64(end[1, i]), np.float64(end[2, i])
    ex = M[0, 0] * x + M[0, 1] * y + M[0, 2] * z + M[0, 3]
    ey = M[1, 0] * x + M[1, 1] * y + M[1, 2] * z + M[1, 3]
    ez = M[2, 0] * x + M[2, 1] * y + M[2, 2] * z + M[2, 3]
    f = np.float64(frac[i])
    w0, wm, w1 = (1.0 - f) * (1.0 - 2.0 * f), 4.0 * f * (1.0 - f), f * (2.0 * f - 1.0)
    ox = O[s, 0, 0] * w0 + O[s, 1, 0] * wm + O[s, 2, 0] * w1
    oy = O[s, 0, 1] * w0 + O[s, 1, 1] * wm + O[s, 2, 1] * w1
    oz = O[s, 0, 2] * w0 + O[s, 1, 2] * wm + O[s, 2, 2] * w1
    return ex, ey, ez, ox, oy, oz


@jit
def carve_kernel(end, frac, scan, O, M, K, use_K, az0, inv_step, bc, bs, lo, hi, slope, margin, r0,
                  inv_res, diff) -> None:
    """Kernel twin of the carving half of ``carve_reference`` (the same operations in the same
    order; K[a, i, j] indexed directly: a view K[a] costs refcounting)."""
    for i in range(end.shape[1]):
        ex, ey, ez, ox, oy, oz = _ray_in_frame(end, frac, i, M, O, scan[i])
        if use_K:
            a = az_bin(ex, ey, az0, inv_step, bc, bs)
            ox, oy, oz = (K[a, 0, 0] * ox + K[a, 0, 1] * oy + K[a, 0, 2] * oz + K[a, 0, 3],
                          K[a, 1, 0] * ox + K[a, 1, 1] * oy + K[a, 1, 2] * oz + K[a, 1, 3],
                          K[a, 2, 0] * ox + K[a, 2, 1] * oy + K[a, 2, 2] * oz + K[a, 2, 3])
            ex, ey, ez = (K[a, 0, 0] * ex + K[a, 0, 1] * ey + K[a, 0, 2] * ez + K[a, 0, 3],
                          K[a, 1, 0] * ex + K[a, 1, 1] * ey + K[a, 1, 2] * ez + K[a, 1, 3],
                          K[a, 2, 0] * ex + K[a, 2, 1] * ey + K[a, 2, 2] * ez + K[a, 2, 3])
        t0, t1, dx, dy = _clip(ox, oy, -oz, ex, ey, -ez, lo, hi, slope, margin)
        if not t1 > t0:
            continue
        p0x, p0y, p1x, p1y = ox + t0 * dx, oy + t0 * dy, ox + t1 * dx, oy + t1 * dy
        c = p0x * p0x + p0y * p0y - r0 * r0
        if c < 0.0:                                   # starts inside the near disc
            if not p1x * p1x + p1y * p1y - r0 * r0 > 0.0:
                continue
            Dx, Dy = p1x - p0x, p1y - p0y
            qa, qb = Dx * Dx + Dy * Dy, p0x * Dx + p0y * Dy
            sd = (-qb + math.sqrt(max(qb * qb - qa * c, 0.0))) / qa
            p0x, p0y = p0x + sd * Dx, p0y + sd * Dy
        _paint(p0x, p0y, p1x, p1y, az0, inv_step, bc, bs, inv_res, diff)


@jit_inline
def _clip(ox, oy, ho, ex, ey, he, lo, hi, slope, margin):
    """Kernel twin of ``clip_to_band`` for one segment: (t0, t1, dx, dy), the in-band part
    stopped ``margin`` short of the end (empty: not t1 > t0) and the segment in the plane."""
    t0, t1 = _in_band(ox, oy, ho, ex, ey, he, lo, hi, slope)
    dx, dy = ex - ox, ey - oy
    if not t1 > t0:
        return t0, t1, dx, dy
    L = math.sqrt(dx * dx + dy * dy)
    if not L > margin:
        return 0.0, 0.0, dx, dy
    return t0, min(t1, 1.0 - margin / L), dx, dy


@jit_inline
def _in_band(ox, oy, ho, ex, ey, he, lo, hi, slope):
    """Kernel twin of ``clip_to_band``'s interval (t0, t1), before the margin: h >= lo and
    h + slope * r <= hi along the segment (empty: t1 <= t0)."""
    t0, t1 = 0.0, 1.0
    dh = he - ho
    if dh == 0.0:
        if ho < lo:
            return 0.0, 0.0
    elif dh > 0.0:
        t0 = max(t0, (lo - ho) / dh)
    else:
        t1 = min(t1, (lo - ho) / dh)
    go = ho + slope * math.sqrt(ox * ox + oy * oy)
    dg = (he + slope * math.sqrt(ex * ex + ey * ey)) - go
    if dg == 0.0:
        if go > hi:
            return 0.0, 0.0
    elif dg > 0.0:
        t1 = min(t1, (hi - go) / dg)
    else:
        t0 = max(t0, (hi - go) / dg)
    return t0, t1


@jit
def select_kernel(end, frac, M, O, lo, hi, slope, margin, best, best_reach) -> None:
    """Kernel twin of ``select_rays_reference``: per column (best.size of them) the first ray
    of largest positive reach (the stable sort's pick); O (1, 3, 3): the scan's origin knots."""
    columns = best.size
    for i in range(end.shape[1]):
        ex, ey, ez, ox, oy, oz = _ray_in_frame(end, frac, i, M, O, 0)
        f = np.float64(frac[i])
        t0, t1, dx, dy = _clip(ox, oy, -oz, ex, ey, -ez, lo, hi, slope, margin)
        if not t1 > t0:
            continue
        rx, ry = (ox + t1 * dx) - ox, (oy + t1 * dy) - oy
        reach = math.sqrt(rx * rx + ry * ry)
        key = int(round(f * columns)) % columns
        if reach > best_reach[key]:
            best_reach[key], best[key] = reach, i
