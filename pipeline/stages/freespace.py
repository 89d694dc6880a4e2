"""Observed free space: which polar cells a LiDAR ray crossed inside the radar's height band.

A cell is *observed free* when some ray, from the LiDAR's origin at the return's firing time to
the return, passed through the band [lo, hi] (heights -z in the radar frame) above it without a
return there; a cell no ray crossed was never observed and stays unknown (ignore). Each ray is
moved into the target radar frame like a labelled point: the scan's mid-time pose first, then
the pose of the azimuth its return falls in (``mid_to_azimuth``), the origin with the same pose.
Its in-band part is clipped from the band crossing to ``margin`` short of the return (in the
plane: the return's own cell is not carved), split into one piece per azimuth it sweeps (a ray
from an origin near the radar is radial, one piece; a ray seen from far off sweeps several) and
each piece's range interval is painted into a per-azimuth difference array (+1 at the first
bin, -1 after the last; the cumulative sum along range is how many rays crossed a cell):
O(rays + pieces + cells), no per-cell loops.

Below the beam. The band may also carry a slope k (``carve_slope``): a ray then carves only
where h + k r <= hi, i.e. (with hi = 0) at least atan(k) below the radar's beam centre. Objects
stand on the ground, so a ray passing below the lowest elevation at which the radar still
sees an object would have hit any object the radar sees there; a ray passing higher may fly
over a car the radar sees in its beam's lower flank, and proves nothing about it.

Returns without a radar class that lie in the band mark their cell *blocked* (something was
there, we do not know what): carving never makes such a cell Empty.

Work. A ray costs one piece per azimuth it crosses, and seen from the radar a ray sweeps
azimuths fastest near its own origin: from a scan 2.5 m off the radar, 80 pieces a ray on the
default drive, so carving every return of the 20 scans within 1 s cost ~0.9 s a radar scan.
The rays of one firing column start at one origin along nearly one line (the lasers differ in
elevation), so the one reaching furthest inside the band covers the others' carves:
``select_rays`` keeps it per column (1/2048 of a revolution) when the scan is cached (0.01 %
fewer free cells, 1/20 of the rays; dropping a ray only ever leaves a cell unobserved). Rays
start carving where they leave the disc of ``r0`` around the radar (the ego vehicle and the
radar's near-field clutter; from the LiDAR, 0.5 m off the radar, a ray sweeps 92 azimuths in
its first 2 m). The diff array is range-major (a ray's pieces are neighbours in azimuth at
nearly one range). Cost then grows with how far the scans' origins are from the radar, i.e.
with the free window times the speed (accumulate's ``free_window_s``).

Azimuth bins: a point (x, y) is in bin a when it lies counter-clockwise of boundary a-1 (or on
it) and clockwise of boundary a, the boundaries being the mid-angles between neighbouring
azimuths (for evenly spaced azimuths: nearest azimuth, as ``binning.azimuth_index``). The test
uses only products and differences of the boundaries' cos/sin, so the numba kernels and the
numpy reference (``*_reference``, kept for tests and as a fallback: ``RSS_NUMBA=0``) give the
same grids bit for bit; a first guess (numpy's arctan2, or a cheap polynomial in the kernel,
error < 0.004 rad against a 0.0157 rad bin) is corrected by at most one bin. A piece ends where
the segment crosses a boundary, r = cross(P0, D) / cross(u_k, D) (``paint_segments_reference``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from pipeline.classes import EMPTY, IGNORE
from pipeline.geometry.polar import N_BINS, RADAR_RESOLUTION_M, azimuth_index, uniform_azimuths
from pipeline.numba_kernels import jit as _kernel, jit_inline as _inline, use_kernels

COLUMNS = 2048            # firing columns a revolution is cut into for select_rays
INV_RES = 1.0 / RADAR_RESOLUTION_M


@dataclass(frozen=True)
class RayScan:
    """One LiDAR scan's rays, for carving, and its unlabelled returns, for blocking.

    end (3, N) float32: the carving rays' returns in world coordinates minus the sequence
    origin (as the cached labelled points); frac (N,) float32: their firing fractions of the
    revolution (``fuse``'s time model); block (3, M) float32: every return without a radar
    class; knots (3, 3) float64: rows = the sensor origin (world minus origin) at the
    revolution's start, middle and end. The origin of ray i is the quadratic through the knots
    at frac[i], as ``fuse.points_to_world`` blends the poses for the points themselves."""

    end: np.ndarray
    frac: np.ndarray
    block: np.ndarray
    knots: np.ndarray

    @property
    def nbytes(self) -> int:
        return self.end.nbytes + self.frac.nbytes + self.block.nbytes + self.knots.nbytes


def blend_weights(f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quadratic blend weights (start, middle, end) at firing fraction f (float64)."""
    return (1.0 - f) * (1.0 - 2.0 * f), 4.0 * f * (1.0 - f), f * (2.0 * f - 1.0)


def ray_scan(end: np.ndarray, frac: np.ndarray, unlabelled: np.ndarray, knots: np.ndarray,
             T_own: np.ndarray, band: tuple[float, float], margin: float,
             columns: int | None = COLUMNS) -> RayScan:
    """A scan's RayScan from all its returns: end (3, N) float32 (world minus origin), frac (N,),
    unlabelled (N,) bool, knots (3, 3). With ``columns``, only the rays ``select_rays`` keeps
    (chosen in the scan's own radar frame ``T_own``, world minus origin -> radar, 4x4)."""
    end = np.ascontiguousarray(end, np.float32)
    frac = np.ascontiguousarray(frac, np.float32)
    keep = slice(None) if columns is None else select_rays(end, frac, knots, T_own, band, margin,
                                                           columns)
    return RayScan(np.ascontiguousarray(end[:, keep]), np.ascontiguousarray(frac[keep]),
                   np.ascontiguousarray(end[:, np.asarray(unlabelled, bool)]),
                   np.asarray(knots, np.float64))


def select_rays_reference(end: np.ndarray, frac: np.ndarray, knots: np.ndarray, T_own: np.ndarray,
                          band: tuple[float, float], margin: float, columns: int) -> np.ndarray:
    """Indices of the rays that carve: per firing column (frac in ``columns`` bins) the one
    whose in-band part reaches furthest from its origin in ``T_own``'s frame. Dropping a ray
    only ever leaves a cell unobserved (ignore), never makes one Empty."""
    M = np.asarray(T_own, np.float64)
    o, e = _rays_in_frame(end, frac, knots_in_frame(knots, M), M, None, None)
    keep, _, _, p1x, p1y = clip_to_band(o, e, float(band[0]), float(band[1]), float(margin),
                                        carve_slope(band))
    rx, ry = p1x - o[0], p1y - o[1]
    reach = np.where(keep, np.sqrt(rx * rx + ry * ry), -1.0)
    key = np.rint(np.asarray(frac, np.float64) * columns).astype(np.int64) % columns
    order = np.lexsort((-reach, key))
    k = key[order]
    first = np.ones(k.size, bool)
    first[1:] = k[1:] != k[:-1]
    best = order[first]
    return np.sort(best[reach[best] > 0.0])


def select_rays(end: np.ndarray, frac: np.ndarray, knots: np.ndarray, T_own: np.ndarray,
                band: tuple[float, float], margin: float, columns: int,
                kernel: bool | None = None) -> np.ndarray:
    """``select_rays_reference`` (the doc) by one kernel pass unless ``kernel`` is False."""
    if not use_kernels(kernel):
        return select_rays_reference(end, frac, knots, T_own, band, margin, columns)
    M = np.ascontiguousarray(T_own, np.float64)
    best = np.full(int(columns), -1, np.int64)
    _select_kernel(np.ascontiguousarray(end, np.float32), np.ascontiguousarray(frac, np.float32), M,
                   knots_in_frame(knots, M)[None], float(band[0]), float(band[1]), carve_slope(band),
                   float(margin), best,
                   np.zeros(int(columns)))
    return np.sort(best[best >= 0])


@lru_cache(maxsize=8)
def _boundaries(az_bytes: bytes) -> tuple[np.ndarray, np.ndarray]:
    az = np.frombuffer(az_bytes, np.float64)
    nxt = np.append(az[1:], az[0] + 2.0 * np.pi)
    beta = 0.5 * (az + nxt)                    # boundary a: between azimuth a and a + 1
    return np.cos(beta), np.sin(beta)


def boundaries(azimuths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(cos, sin) (A,) float64 of the bin boundaries: boundary a lies between azimuths a, a+1."""
    return _boundaries(np.ascontiguousarray(azimuths, np.float64).tobytes())


# ------------------------------------------------------------------ numpy reference
def azimuth_bins_reference(x: np.ndarray, y: np.ndarray, azimuths: np.ndarray) -> np.ndarray:
    """Bin (int64) of points (x, y) float64 by the boundary test (module docstring). The first
    guess is within one bin of the truth (numpy's arctan2: ulps off; the kernel's polynomial:
    0.004 rad against a 0.0157 rad bin), so one round against both neighbours gives the exact
    bin in both implementations."""
    bc, bs = boundaries(azimuths)
    A = azimuths.size
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    a = azimuth_index(x, y, azimuths).astype(np.int64)
    am = (a - 1) % A
    up = bc[a] * y - bs[a] * x >= 0.0
    down = (bc[am] * y - bs[am] * x < 0.0) & ~up
    return (a + up - down) % A


def _moved(M: np.ndarray, x, y, z):
    """Rows of the affine map M (4x4, or (n, 4, 4) per point) applied element by element (no
    BLAS: the kernels and the reference must round alike)."""
    M = np.asarray(M, np.float64)
    return tuple(M[..., i, 0] * x + M[..., i, 1] * y + M[..., i, 2] * z + M[..., i, 3] for i in range(3))


def _points_in_frame(pts: np.ndarray, M: np.ndarray, K: np.ndarray | None, azimuths) -> tuple:
    """Points (3, n) float32 into the mid frame (M), then (K) each into the frame of the azimuth
    it falls in there; also returns that azimuth's K (or None)."""
    e = _moved(M, *(pts[i].astype(np.float64) for i in range(3)))
    if K is None:
        return e, None
    Ka = K[azimuth_bins_reference(e[0], e[1], azimuths)]
    return _moved(Ka, *e), Ka


def _rays_in_frame(end: np.ndarray, frac: np.ndarray, O: np.ndarray, M: np.ndarray,
                   K: np.ndarray | None, azimuths):
    """Origins and returns (each x, y, z float64 arrays) in the target frame (reference); O:
    the origin knots in the mid frame, (3, 3) for all rays or (n, 3, 3) per ray."""
    e, Ka = _points_in_frame(end, M, K, azimuths)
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
    (bx, by, bz), _ = _points_in_frame(block, M, K, azimuths)
    u = np.sqrt(bx * bx + by * by) * INV_RES
    mark = (-bz >= lo) & (-bz <= hi) & (u < blocked.shape[1])
    blocked[azimuth_bins_reference(bx[mark], by[mark], azimuths), np.floor(u[mark]).astype(np.int64)] = 1
    o, e = _rays_in_frame(end, frac, O[scan], M, K, azimuths)
    keep, p0x, p0y, p1x, p1y = clip_to_band(o, e, float(carve_band[0]), float(carve_band[1]), float(margin),
                                            carve_slope(carve_band))
    p0x, p0y, p1x, p1y = p0x[keep], p0y[keep], p1x[keep], p1y[keep]
    keep, p0x, p0y = leave_disc(p0x, p0y, p1x, p1y, float(r0))
    paint_segments_reference(p0x[keep], p0y[keep], p1x[keep], p1y[keep], azimuths, diff)


def shadow_sources(label: np.ndarray, count: np.ndarray, blocked: np.ndarray) -> np.ndarray:
    """Cells that cast a shadow (``compose``): an object-labelled cell, or a blocked one."""
    obj = (count > 0) & (label != EMPTY) & (label != IGNORE)
    return obj | (blocked > 0)


def shadow_reference(src: np.ndarray, shadow_bins: int, shadow_azimuths: int) -> np.ndarray:
    """(A, B) bool: cells up to ``shadow_bins`` range bins beyond a source cell of ``src`` on
    the same azimuth or one up to ``shadow_azimuths`` away (azimuth wraps around)."""
    if shadow_bins <= 0:
        return np.zeros(src.shape, bool)
    near = src.copy()
    for d in range(1, shadow_azimuths + 1):
        near |= np.roll(src, d, axis=0) | np.roll(src, -d, axis=0)
    b = np.arange(src.shape[1])
    last = np.maximum.accumulate(np.where(near, b, -(1 << 30)), axis=1)
    return (b - last) <= shadow_bins


def compose_reference(label: np.ndarray, count: np.ndarray, diff: np.ndarray,
                      blocked: np.ndarray, shadow_bins: int = 0, shadow_azimuths: int = 0) -> np.ndarray:
    """The final grid: cells with labelled points keep their label; of the rest, a cell crossed
    by a ray, not blocked and not in an object's shadow is EMPTY, any other IGNORE."""
    free = (np.cumsum(diff[:-1], axis=0) > 0).T
    free &= ~shadow_reference(shadow_sources(label, count, blocked), shadow_bins, shadow_azimuths)
    out = np.where(count > 0, label, np.where(free & (blocked == 0), EMPTY, IGNORE))
    return out.astype(np.uint8)


# ------------------------------------------------------------------ numba kernels
@_inline
def _fast_atan2(y: float, x: float) -> float:
    """atan2 within 0.004 rad (a first guess for the bin; the boundary test decides)."""
    ax, ay = abs(x), abs(y)
    t = min(ax, ay) / max(max(ax, ay), 1e-300)
    r = t * (0.25 * math.pi + 0.273 * (1.0 - t))
    r = 0.5 * math.pi - r if ay > ax else r
    r = math.pi - r if x < 0.0 else r
    return -r if y < 0.0 else r


@_inline
def _wrap(a: int, A: int) -> int:
    """a mod A for a in [-A, 2A) without an integer division (~30 cycles each, per piece)."""
    return a + A * (a < 0) - A * (a >= A)


@_inline
def _az_bin(x: float, y: float, az0: float, inv_step: float, bc, bs) -> int:
    """Bin of (x, y): first guess for evenly spaced azimuths, then one round of the boundary
    test against both neighbours (independent loads: a short dependency chain)."""
    A = bc.size
    a = _wrap(int(math.floor((_fast_atan2(y, x) - az0) * inv_step + 0.5)), A)
    am = _wrap(a - 1, A)
    up = bc[a] * y - bs[a] * x >= 0.0
    down = (bc[am] * y - bs[am] * x < 0.0) and not up
    return _wrap(a + up - down, A)


@_inline
def _paint(p0x, p0y, p1x, p1y, az0, inv_step, bc, bs, inv_res, diff) -> None:
    """Kernel twin of ``paint_segments_reference`` for one segment."""
    A = bc.size
    n_bins = diff.shape[0] - 1
    a1 = _az_bin(p1x, p1y, az0, inv_step, bc, bs)
    a0 = a1 if (p0x == 0.0 and p0y == 0.0) else _az_bin(p0x, p0y, az0, inv_step, bc, bs)
    dpos, dneg = _wrap(a1 - a0, A), _wrap(a0 - a1, A)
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
        astar, rlo = _az_bin(xs, ys, az0, inv_step, bc, bs), rs
    rhi = max(r0s, r1s)
    a, ra = a0, r0s
    for j in range(n + 1):
        rb = r1s
        if j < n:
            k = a if d > 0 else _wrap(a - 1, A)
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
        a = _wrap(a + d, A)


@_kernel
def _block_kernel(pts, M, K, use_K, az0, inv_step, bc, bs, lo, hi, inv_res, blocked) -> None:
    """Kernel twin of the blocking half of ``carve_reference``."""
    n_bins = blocked.shape[1]
    for i in range(pts.shape[1]):
        x, y, z = np.float64(pts[0, i]), np.float64(pts[1, i]), np.float64(pts[2, i])
        ex = M[0, 0] * x + M[0, 1] * y + M[0, 2] * z + M[0, 3]
        ey = M[1, 0] * x + M[1, 1] * y + M[1, 2] * z + M[1, 3]
        ez = M[2, 0] * x + M[2, 1] * y + M[2, 2] * z + M[2, 3]
        if use_K:
            a = _az_bin(ex, ey, az0, inv_step, bc, bs)
            ex, ey, ez = (K[a, 0, 0] * ex + K[a, 0, 1] * ey + K[a, 0, 2] * ez + K[a, 0, 3],
                          K[a, 1, 0] * ex + K[a, 1, 1] * ey + K[a, 1, 2] * ez + K[a, 1, 3],
                          K[a, 2, 0] * ex + K[a, 2, 1] * ey + K[a, 2, 2] * ez + K[a, 2, 3])
        u = math.sqrt(ex * ex + ey * ey) * inv_res
        if -ez >= lo and -ez <= hi and u < n_bins:
            blocked[_az_bin(ex, ey, az0, inv_step, bc, bs), int(math.floor(u))] = 1


@_inline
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


@_kernel
def _carve_kernel(end, frac, scan, O, M, K, use_K, az0, inv_step, bc, bs, lo, hi, slope, margin, r0,
                  inv_res, diff) -> None:
    """Kernel twin of the carving half of ``carve_reference`` (the same operations in the same
    order; K[a, i, j] indexed directly: a view K[a] costs refcounting)."""
    for i in range(end.shape[1]):
        ex, ey, ez, ox, oy, oz = _ray_in_frame(end, frac, i, M, O, scan[i])
        if use_K:
            a = _az_bin(ex, ey, az0, inv_step, bc, bs)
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


@_inline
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


@_inline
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


@_kernel
def _select_kernel(end, frac, M, O, lo, hi, slope, margin, best, best_reach) -> None:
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


@_kernel
def _compose_kernel(label, count, diff, blocked, shadow_bins, shadow_azimuths, out) -> None:
    """Kernel twin of ``compose_reference``: per azimuth a running sum along range (the grids'
    rows read in order, diff's column strided: 2.5x faster than range-major here) and the
    range bin of the last shadow source on this or a neighbouring azimuth."""
    A, B = label.shape
    for a in range(A):
        run = 0
        last = -(1 << 30)
        for b in range(B):
            run += diff[b, a]
            if shadow_bins > 0:
                if shadow_azimuths == 0:
                    if blocked[a, b] > 0 or (count[a, b] > 0 and label[a, b] != EMPTY
                                             and label[a, b] != IGNORE):
                        last = b
                else:
                    for d in range(-shadow_azimuths, shadow_azimuths + 1):
                        r = (a + d) % A
                        if blocked[r, b] > 0 or (count[r, b] > 0 and label[r, b] != EMPTY
                                                 and label[r, b] != IGNORE):
                            last = b
                            break
            if count[a, b] > 0:
                out[a, b] = label[a, b]
            elif run > 0 and blocked[a, b] == 0 and b - last > shadow_bins:
                out[a, b] = EMPTY
            else:
                out[a, b] = IGNORE


# ------------------------------------------------------------------ entry points
def new_grids(n_azimuths: int, n_bins: int = N_BINS) -> tuple[np.ndarray, np.ndarray]:
    """(diff (n_bins + 1, A) int32, blocked (A, n_bins) uint8), zeroed. diff is range-major:
    the pieces of one ray lie in neighbouring azimuths at nearly the same range, so its
    updates share cache lines (1.4x faster than azimuth-major on real rays)."""
    return np.zeros((n_bins + 1, n_azimuths), np.int32), np.zeros((n_azimuths, n_bins), np.uint8)


def carve(rays: list[RayScan], M: np.ndarray, K: np.ndarray | None, azimuths: np.ndarray,
          band: tuple[float, float], carve_band: tuple[float, float], margin: float, r0: float,
          n_bins: int = N_BINS, kernel: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(diff, blocked) (``new_grids``) of the LiDAR scans' rays and unlabelled returns.

    M (4x4): world (minus the sequence origin) -> the target radar frame at the scan's mid
    time; K (A, 4, 4) or None: mid frame -> each azimuth's own frame (``mid_to_azimuth``);
    band (lo, hi): heights (-z) in the radar frame where unlabelled returns block; carve_band:
    the heights where a ray's crossing carves (the band itself by default); margin: how far
    (m, in the plane) short of its return a ray stops carving; r0: rays carve from where they
    leave the disc of this radius around the radar. One kernel call for all scans (a call
    costs ~0.2 ms of Python); the kernels run for evenly spaced azimuths, the reference
    otherwise (or with ``kernel=False`` / RSS_NUMBA=0)."""
    M = np.ascontiguousarray(M, np.float64)
    diff, blocked = new_grids(azimuths.size, n_bins)
    if not rays:
        return diff, blocked
    end = np.concatenate([r.end for r in rays], axis=1)
    frac = np.concatenate([r.frac for r in rays])
    scan = np.repeat(np.arange(len(rays), dtype=np.int32), [r.frac.size for r in rays])
    O = np.stack([knots_in_frame(r.knots, M) for r in rays])
    block = np.concatenate([r.block for r in rays], axis=1)
    uni = uniform_azimuths(azimuths)
    if not use_kernels(kernel) or uni is None:
        carve_reference(end, frac, scan, O, block, M, K, azimuths, band, carve_band, margin, r0,
                        diff, blocked)
        return diff, blocked
    bc, bs = boundaries(azimuths)
    use_K = K is not None
    Kk = np.ascontiguousarray(K, np.float64) if use_K else np.eye(4)[None]
    az0, inv_step = uni[0], 1.0 / uni[1]
    _block_kernel(block, M, Kk, use_K, az0, inv_step, bc, bs, float(band[0]), float(band[1]),
                  INV_RES, blocked)
    _carve_kernel(end, frac, scan, O, M, Kk, use_K, az0, inv_step, bc, bs, float(carve_band[0]),
                  float(carve_band[1]), carve_slope(carve_band), float(margin), float(r0), INV_RES, diff)
    return diff, blocked


def compose(label: np.ndarray, count: np.ndarray, diff: np.ndarray, blocked: np.ndarray,
            shadow_bins: int = 0, shadow_azimuths: int = 0, kernel: bool | None = None) -> np.ndarray:
    """Labelled cells as they are; the others EMPTY where observed free, else IGNORE.

    Shadow: a free cell up to ``shadow_bins`` beyond an object-labelled or blocked cell on its
    azimuth (or ``shadow_azimuths`` either side) stays IGNORE. The radar's echo of an object
    spans its depth behind the surface LiDAR hit, and rays from other positions, past the
    object's edge, carve cells there that the radar sees as object."""
    shadow_bins, shadow_azimuths = int(shadow_bins), int(shadow_azimuths)
    if not use_kernels(kernel):
        return compose_reference(label, count, diff, blocked, shadow_bins, shadow_azimuths)
    out = np.empty(label.shape, np.uint8)
    _compose_kernel(np.ascontiguousarray(label), np.ascontiguousarray(count), diff, blocked,
                    shadow_bins, shadow_azimuths, out)
    return out
