"""The numpy reference of ``carve``: rays moved into the target frame, clipped to the band,
cut at the near disc and painted into the diff array, on all rays at once (the kernels in
``kernels`` are its twins, bit for bit)."""

from __future__ import annotations

import numpy as np

from .bins import INV_RES, azimuth_bins_reference, boundaries


def blend_weights(f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quadratic blend weights (start, middle, end) at firing fraction f (float64)."""
    return (1.0 - f) * (1.0 - 2.0 * f), 4.0 * f * (1.0 - f), f * (2.0 * f - 1.0)



def _moved(M: np.ndarray, x, y, z):
    """Rows of the affine map M (4x4, or (n, 4, 4) per point) applied element by element (no
    BLAS: the kernels and the reference must round alike)."""
    M = np.asarray(M, np.float64)
    return tuple(M[..., i, 0] * x + M[..., i, 1] * y + M[..., i, 2] * z + M[..., i, 3] for i in range(3))


def points_in_frame(pts: np.ndarray, M: np.ndarray, K: np.ndarray | None, azimuths) -> tuple:
    """Points (3, n) float32 into the mid frame (M), then (K) each into the frame of the azimuth
    it falls in there; also returns that azimuth's K (or None)."""
    e = _moved(M, *(pts[i].astype(np.float64) for i in range(3)))
    if K is None:
        return e, None
    Ka = K[azimuth_bins_reference(e[0], e[1], azimuths)]
    return _moved(Ka, *e), Ka


def rays_in_frame(end: np.ndarray, frac: np.ndarray, O: np.ndarray, M: np.ndarray,
                   K: np.ndarray | None, azimuths):
    """Origins and returns (each x, y, z float64 arrays) in the target frame (reference); O:
    the origin knots in the mid frame, (3, 3) for all rays or (n, 3, 3) per ray."""
    e, Ka = points_in_frame(end, M, K, azimuths)
    w0, wm, w1 = blend_weights(np.asarray(frac, np.float64))
    o = tuple(O[..., 0, j] * w0 + O[..., 1, j] * wm + O[..., 2, j] * w1 for j in range(3))
    return (o if Ka is None else _moved(Ka, *o)), e


def knots_in_frame(knots: np.ndarray, M: np.ndarray) -> np.ndarray:
    """The three origin knots (rows) moved by M (4x4)."""
    k = np.asarray(knots, np.float64)
    return np.stack(_moved(M, k[:, 0], k[:, 1], k[:, 2]), axis=1)


def _side(h0, dh, bound: float, above: bool):
    """Where a linear h0 + t dh stays >= bound (``above``) or <= bound: (t from, t to) with
    +-inf for no limit, or an empty interval where it never does."""
    flat = dh == 0.0
    safe = np.where(flat, 1.0, dh)
    t = (bound - h0) / safe
    rising = (dh > 0.0) == above                  # the constraint holds after t
    ok_flat = (h0 >= bound) if above else (h0 <= bound)
    t_from = np.where(flat, np.where(ok_flat, -np.inf, np.inf), np.where(rising, t, -np.inf))
    t_to = np.where(flat, np.inf, np.where(rising, np.inf, t))
    return t_from, t_to


def carve_slope(band) -> float:
    """The slope of a carve band (lo, hi[, slope]): 0 for a plain height band."""
    return float(band[2]) if len(band) > 2 else 0.0


def clip_to_band(o, e, lo: float, hi: float, margin: float, slope: float = 0.0):
    """The in-band part [t0, t1] of each segment o -> e (t along the segment), stopped
    ``margin`` (in the plane) short of e; returns (keep mask, P0 x, P0 y, P1 x, P1 y).
    In band: height h >= lo and h + slope * r <= hi, r the range in the plane interpolated
    linearly between the ends (above the true range: the clip is never wider than exact).
    ``slope`` = tan of how far below the beam a ray must pass (``carve_slope``); 0: h <= hi."""
    ox, oy, oz = o
    ex, ey, ez = e
    ho, he = -oz, -ez
    go = ho + slope * np.sqrt(ox * ox + oy * oy)
    ge = he + slope * np.sqrt(ex * ex + ey * ey)
    a0, a1 = _side(ho, he - ho, lo, True)
    b0, b1 = _side(go, ge - go, hi, False)
    t0 = np.maximum(0.0, np.maximum(a0, b0))
    t1 = np.minimum(1.0, np.minimum(a1, b1))
    inside = np.isfinite(t0) & np.isfinite(t1)
    t0, t1 = np.where(inside, t0, 0.0), np.where(inside, t1, 0.0)
    dx, dy = ex - ox, ey - oy
    L = np.sqrt(dx * dx + dy * dy)
    long_enough = L > margin
    t1 = np.minimum(t1, 1.0 - margin / np.where(long_enough, L, 1.0))
    keep = inside & long_enough & (t1 > t0)
    return keep, ox + t0 * dx, oy + t0 * dy, ox + t1 * dx, oy + t1 * dy


def leave_disc(p0x, p0y, p1x, p1y, r0: float):
    """Segments P0 -> P1 from where they leave the disc of radius r0 around the radar (the
    disc is convex: a segment ending inside it is dropped); returns (keep, P0 x, P0 y)."""
    Dx, Dy = p1x - p0x, p1y - p0y
    c = p0x * p0x + p0y * p0y - r0 * r0
    inside = c < 0.0
    keep = ~inside | (p1x * p1x + p1y * p1y - r0 * r0 > 0.0)
    a = Dx * Dx + Dy * Dy
    b = p0x * Dx + p0y * Dy
    move = inside & keep
    s = np.where(move, (-b + np.sqrt(np.maximum(b * b - a * c, 0.0))) / np.where(move, a, 1.0), 0.0)
    return keep, np.where(move, p0x + s * Dx, p0x), np.where(move, p0y + s * Dy, p0y)


def paint_segments_reference(p0x, p0y, p1x, p1y, azimuths: np.ndarray, diff: np.ndarray) -> None:
    """Add the cells each 2-D segment crosses to ``diff`` (n_bins + 1, A) int32: one piece per
    azimuth bin it sweeps (the shorter way round), each piece's range interval +1 / -1.

    A piece ends where the segment crosses boundary k (unit vector u_k): there X = r u_k and
    cross(X, D) = cross(P0, D) for D = P1 - P0, so r = cross(P0, D) / cross(u_k, D) (one
    division, no root), kept within the segment's range; the piece holding the segment's point
    nearest the radar starts at that point's range."""
    A = azimuths.size
    n_bins = diff.shape[0] - 1
    bc, bs = boundaries(azimuths)
    a1 = azimuth_bins_reference(p1x, p1y, azimuths)
    a0 = np.where((p0x == 0.0) & (p0y == 0.0), a1, azimuth_bins_reference(p0x, p0y, azimuths))
    dpos, dneg = (a1 - a0) % A, (a0 - a1) % A
    fwd = dpos <= dneg
    n = np.where(fwd, dpos, dneg)
    d = np.where(fwd, 1, -1)
    Dx, Dy = p1x - p0x, p1y - p0y
    DD = Dx * Dx + Dy * Dy
    C = p0x * Dy - p0y * Dx
    r0s, r1s = np.sqrt(p0x * p0x + p0y * p0y), np.sqrt(p1x * p1x + p1y * p1y)
    sstar = np.where(DD > 0.0, -(p0x * Dx + p0y * Dy) / np.where(DD > 0.0, DD, 1.0), 0.0)
    inner = (0.0 < sstar) & (sstar < 1.0)
    xs, ys = p0x + sstar * Dx, p0y + sstar * Dy
    rs = np.sqrt(xs * xs + ys * ys)
    astar = np.where(inner, azimuth_bins_reference(xs, ys, azimuths), -1)
    rlo = np.where(inner, rs, np.minimum(r0s, r1s))
    rhi = np.maximum(r0s, r1s)
    # pieces: segment s contributes n[s] + 1 of them, piece j in bin a0 + d j
    seg = np.repeat(np.arange(n.size), n + 1)
    first = np.cumsum(n + 1) - (n + 1)
    j = np.arange(seg.size) - first[seg]
    a = (a0[seg] + d[seg] * j) % A
    k = np.where(d[seg] > 0, a, (a - 1) % A)
    den = bc[k] * Dy[seg] - bs[k] * Dx[seg]
    nz = den != 0.0
    rb = np.where(nz, C[seg] / np.where(nz, den, 1.0), rhi[seg])
    rb = np.minimum(np.maximum(rb, rlo[seg]), rhi[seg])
    rb = np.where(j < n[seg], rb, r1s[seg])
    ra = np.empty_like(rb)
    ra[1:] = rb[:-1]
    ra = np.where(j == 0, r0s[seg], ra)
    lo_r, hi_r = np.minimum(ra, rb), np.maximum(ra, rb)
    lo_r = np.where(a == astar[seg], rs[seg], lo_r)
    u0 = lo_r * INV_RES
    ok = u0 < n_bins
    b0 = np.floor(u0[ok]).astype(np.int64)
    b1 = np.minimum(np.floor(np.minimum(hi_r[ok] * INV_RES, n_bins)).astype(np.int64), n_bins - 1)
    flat = diff.reshape(-1)
    flat += np.bincount(b0 * A + a[ok], minlength=flat.size).astype(np.int32)
    flat -= np.bincount((b1 + 1) * A + a[ok], minlength=flat.size).astype(np.int32)


def carve_reference(end: np.ndarray, frac: np.ndarray, scan: np.ndarray, O: np.ndarray,
                    block: np.ndarray, M: np.ndarray, K: np.ndarray | None, azimuths: np.ndarray,
                    band: tuple[float, float], carve_band: tuple[float, float], margin: float,
                    r0: float, diff: np.ndarray, blocked: np.ndarray) -> None:
    """Numpy reference of ``carve``'s kernels, on the rays of all scans at once: end (3, n),
    frac (n,), scan (n,) the index into O (S, 3, 3) of each ray's origin knots (mid frame),
    block (3, m) the unlabelled returns."""
    lo, hi = float(band[0]), float(band[1])
    (bx, by, bz), _ = points_in_frame(block, M, K, azimuths)
    u = np.sqrt(bx * bx + by * by) * INV_RES
    mark = (-bz >= lo) & (-bz <= hi) & (u < blocked.shape[1])
    blocked[azimuth_bins_reference(bx[mark], by[mark], azimuths), np.floor(u[mark]).astype(np.int64)] = 1
    o, e = rays_in_frame(end, frac, O[scan], M, K, azimuths)
    keep, p0x, p0y, p1x, p1y = clip_to_band(o, e, float(carve_band[0]), float(carve_band[1]), float(margin),
                                            carve_slope(carve_band))
    p0x, p0y, p1x, p1y = p0x[keep], p0y[keep], p1x[keep], p1y[keep]
    keep, p0x, p0y = leave_disc(p0x, p0y, p1x, p1y, float(r0))
    paint_segments_reference(p0x[keep], p0y[keep], p1x[keep], p1y[keep], azimuths, diff)
