"""Radar polar grid <-> Cartesian images, with the dataset SDK's conventions.

Polar grid: row = azimuth (0 = forward, clockwise seen from above, i.e. towards +y), column =
range bin k centred at (k + 0.5) * range_resolution_m.
Cartesian image: ``coords = linspace(-R, R, W)`` with R = (W/2 - 0.5)*res for even W and
(W//2)*res for odd W; ``Y, X = meshgrid(coords, -coords)``: row 0 is +x (ahead), columns grow
with +y (right), the sensor sits at the centre pixel.

Sampling (as the SDK's ``radar_polar_to_cartesian``): u = (range - rres/2) / rres,
v = (angle - az[0]) / (az[1] - az[0]); bilinear with cv2.remap, the last and first azimuth rows
copied around the grid so the seam interpolates. ``interpolation="nearest"`` (label grids)
takes the polar cell the pixel centre falls in: bin floor(range / rres), the nearest azimuth,
no blending across azimuths.

Motion compensation: ``azimuth_poses`` (A, 4, 4) = T_target_radar(t_a) moves the radar frame at
azimuth a's own time into the target frame. For each target pixel p we look for the cell
(a, r) whose point, moved by T_target_radar(t_a), lands on p: start from p's own angle, map p
back through inv(T(a)) (linear: pose interpolated between neighbouring azimuths; nearest: the
nearest azimuth's own pose), recompute the angle, three fixed-point iterations; planar (x, y)
only, z ignored. The search runs in float32 on the small displacement q - p and its result is
added to the pixels' float64 range and angle (errors ~1e-6 m, far below a bin; tested against
the float64 search). ``PolarResampler`` keeps one scan's searches for several of its grids.

Label grids can also be sampled by footprint (``PolarResampler.footprint``, ``footprint.py``):
every cell whose moved centre lies in a pixel counts, not only the cell under its centre.

Kernels: unless ``RSS_NUMBA=0`` (or ``kernels=False``), numba kernels run the search's
gathers and float32 arithmetic per pixel in the numpy code's order, with numpy's arctan2
between them (its SIMD float32 results are not libm's), and turn the changes into the remap
maps and cells in one pass; the footprint's nearest fallback is searched only at the pixels
that hold no cell centre. The numpy code is the reference: the same bits (tested).
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from pipeline.stages.binning import jit, jit_inline, use_kernels

from . import footprint as _footprint

RADAR_RESOLUTION_M = 0.0432   # metres per range bin (the SDK's value)
N_AZIMUTHS = 400
N_BINS = 3768
ENCODER_SIZE = 5600           # encoder ticks per revolution
TWO_PI = 2.0 * np.pi
_FIXED_POINT_ITERATIONS = 3
_BLOCK = 16384                # pixels per search block: its float32 buffers stay in cache
_KERNEL_BLOCK = 1 << 17       # pixels per kernel block: fewer calls (a 320 px grid is one)


def cartesian_grid(resolution_m: float, width_px: int) -> tuple[np.ndarray, np.ndarray]:
    """(X, Y) metres in the sensor frame of each Cartesian pixel centre, both (W, W) float64."""
    width_px = int(width_px)
    if width_px < 1 or resolution_m <= 0:
        raise ValueError(f"cartesian_grid: need width_px >= 1 and resolution_m > 0, "
                         f"got {width_px}, {resolution_m}")
    if width_px % 2 == 0:
        R = (width_px / 2 - 0.5) * resolution_m
    else:
        R = (width_px // 2) * resolution_m
    coords = np.linspace(-R, R, width_px)
    Y, X = np.meshgrid(coords, -coords)
    return X, Y


def _azimuth_step(azimuths: np.ndarray) -> float:
    if azimuths.ndim != 1 or azimuths.size < 2:
        raise ValueError(f"azimuths must be 1-D with at least 2 entries, got shape {azimuths.shape}")
    step = float(azimuths[1] - azimuths[0])
    if step <= 0:
        raise ValueError("azimuths must increase")
    return step


def _angle(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Angle of (x, y) in [0, 2π): arctan2 with 2π added in place where it is negative."""
    a = np.arctan2(y, x)
    np.add(a, TWO_PI, out=a, where=a < 0)
    return a


class _StaticGrid:
    """Everything about a Cartesian grid that does not depend on the scan's data or motion:
    pixel coordinates, the remap grids, the nearest cells and the float32 inputs of the
    motion-compensated search (cached: the hot path)."""

    def __init__(self, resolution_m: float, width_px: int, az0: float, step: float,
                 range_resolution_m: float, n_azimuths: int):
        self.X, self.Y = cartesian_grid(resolution_m, width_px)
        self.range = np.sqrt(self.X * self.X + self.Y * self.Y)
        self.v = (_angle(self.X, self.Y) - az0) / step          # fractional azimuth row
        # remap grids: u clamped at 0 as the SDK does (the centre pixel's half bin); v + 1
        # because the polar grid gets its last row copied in front (the seam)
        self.u32 = np.maximum((self.range - range_resolution_m / 2) / range_resolution_m,
                              0.0).astype(np.float32)
        self.v32 = (self.v + 1.0).astype(np.float32)
        self.azimuth_index = np.mod(np.rint(self.v).astype(np.intp), n_azimuths)
        self.range_bin = np.floor(self.range / range_resolution_m).astype(np.intp)
        for a in vars(self).values():
            a.setflags(write=False)
        # the motion-compensated search's inputs, in blocks of pixels that stay in cache
        self.n_azimuths = n_azimuths
        self._blocks: dict[int, list[_Pixels]] = {}
        self.blocks = self.blocks_of(_BLOCK)

    def blocks_of(self, size: int) -> list["_Pixels"]:
        """The search's inputs in blocks of ``size`` pixels (kept: a grid serves many scans)."""
        if size not in self._blocks:
            n = self.X.size
            self._blocks[size] = [_Pixels(self, slice(i, min(i + size, n)), self.n_azimuths)
                                  for i in range(0, n, size)]
        return self._blocks[size]


class _Pixels:
    """One block of a grid's pixels as the search wants them: flat float32 coordinates, range
    and squared range, the first step's gather indices (the pixel's own row), the pixels at the
    sensor (local indices)."""

    def __init__(self, grid: "_StaticGrid", block: slice, n_azimuths: int):
        self.block = block
        self.x = grid.X.ravel()[block].astype(np.float32)
        self.y = grid.Y.ravel()[block].astype(np.float32)
        rng = grid.range.ravel()[block]
        self.range = rng.astype(np.float32)
        self.range2 = (rng * rng).astype(np.float32)
        self.at_sensor = np.flatnonzero(rng == 0)
        self.angle_at_sensor = _angle(grid.X.ravel()[block][self.at_sensor],
                                      grid.Y.ravel()[block][self.at_sensor])
        v_start = grid.v.ravel()[block].astype(np.float32)
        held = np.clip(v_start, 0.0, n_azimuths - 1.0)
        self.start_index = np.floor(held).astype(np.intp)
        self.start_frac = held - np.floor(held)
        self.start_nearest = np.rint(v_start).astype(np.intp)
        self.size = self.x.size
        for a in vars(self).values():
            if isinstance(a, np.ndarray):
                a.setflags(write=False)


@lru_cache(maxsize=16)
def _static_grid(resolution_m: float, width_px: int, az0: float, step: float,
                 range_resolution_m: float, n_azimuths: int) -> _StaticGrid:
    return _StaticGrid(resolution_m, width_px, az0, step, range_resolution_m, n_azimuths)


def _inverse_planar(azimuth_poses: np.ndarray) -> np.ndarray:
    """inv(T_target_radar(t_a)) reduced to the plane: (A, 6) rows of the rotation entries
    r00, r01, r10, r11 and the translation tx, ty."""
    P = np.asarray(azimuth_poses, dtype=np.float64)
    Rt = np.swapaxes(P[:, :2, :2], 1, 2)
    t = -np.einsum("aij,aj->ai", Rt, P[:, :2, 3])
    return np.stack([Rt[:, 0, 0], Rt[:, 0, 1], Rt[:, 1, 0], Rt[:, 1, 1], t[:, 0], t[:, 1]], axis=1)


def _pose_table(azimuth_poses: np.ndarray, nearest: bool) -> np.ndarray:
    """The planar inverse poses minus the identity (the displacement q - p = (R - I) p + t is
    small, so float32 keeps it to ~1e-6 m) as float32 gather rows, one column per azimuth.

    nearest: (6, A) = x row (r00 - 1, r01, tx), y row (r10, r11 - 1, ty). linear: (12, A), each
    triple followed by its step to the next azimuth (zero at the last one: the pose is held)."""
    P = _inverse_planar(azimuth_poses)[:, [0, 1, 4, 2, 3, 5]]
    P[:, 0] -= 1.0
    P[:, 4] -= 1.0
    if nearest:
        rows = P.T
    else:
        D = np.zeros_like(P)
        D[:-1] = np.diff(P, axis=0)
        rows = np.concatenate([P[:, :3], D[:, :3], P[:, 3:], D[:, 3:]], axis=1).T
    return np.ascontiguousarray(rows, dtype=np.float32)


def _affine(c: np.ndarray, px: np.ndarray, py: np.ndarray, out: np.ndarray,
            tmp: np.ndarray) -> None:
    """out = c[0] * px + c[1] * py + c[2] (per pixel coefficients)."""
    np.multiply(c[0], px, out=out)
    np.multiply(c[1], py, out=tmp)
    out += tmp
    out += c[2]


def _interpolated_affine(c: np.ndarray, frac: np.ndarray, px: np.ndarray, py: np.ndarray,
                         out: np.ndarray) -> None:
    """out = (c[0:3] + frac * c[3:6]) . (px, py, 1); overwrites c[3:6]."""
    for k in range(3):
        d = c[3 + k]
        d *= frac
        d += c[k]
    np.multiply(c[3], px, out=out)
    c[4] *= py
    out += c[4]
    out += c[5]


class _Search:
    """Buffers of one fixed-point search over a grid's pixels (flat float32)."""

    def __init__(self, n: int):
        self.H = np.empty((6, n), np.float32)
        self.dx, self.dy, self.qx, self.qy, self.v, self.tmp, self.frac = (
            np.empty(n, np.float32) for _ in range(7))
        self.neg = np.empty(n, bool)


def _search_row(s: _Search, pix: _Pixels, az0: float, step: float) -> None:
    """s.v = fractional azimuth row of q = p + d, the angle in [0, 2π) (float32)."""
    np.add(pix.x, s.dx, out=s.qx)
    np.add(pix.y, s.dy, out=s.qy)
    np.arctan2(s.qy, s.qx, out=s.tmp)
    np.less(s.tmp, 0, out=s.neg)
    np.multiply(s.tmp, np.float32(1.0 / step), out=s.v)
    s.v += np.float32(-az0 / step)
    np.add(s.v, np.float32(TWO_PI / step), out=s.v, where=s.neg)


def _displacement_at(s: _Search, T: np.ndarray, index: np.ndarray, px: np.ndarray,
                     py: np.ndarray) -> None:
    """(s.dx, s.dy) = q - p for the pose of azimuth ``index`` per pixel (nearest table;
    -1 wraps to the last azimuth)."""
    np.take(T, index, axis=1, out=s.H[:6], mode="wrap")
    _affine(s.H[0:3], px, py, s.dx, s.tmp)
    _affine(s.H[3:6], px, py, s.dy, s.tmp)


def _displacement(s: _Search, T: np.ndarray, pix: _Pixels, A: int, nearest: bool,
                  start: bool) -> None:
    """(s.dx, s.dy) = q - p for the pose at row s.v (or at the pixels' own row: ``start``): the
    nearest azimuth's, or interpolated between neighbouring azimuths (held at the ends)."""
    px, py = pix.x, pix.y
    if nearest:
        index = pix.start_nearest if start else np.rint(s.v, out=s.tmp).astype(np.intp)
        _displacement_at(s, T, index, px, py)
        return
    if start:
        index, frac = pix.start_index, pix.start_frac
    else:
        frac = np.clip(s.v, 0.0, A - 1.0, out=s.frac)
        np.floor(frac, out=s.tmp)
        index = s.tmp.astype(np.intp)
        frac -= s.tmp                                    # fraction towards the next azimuth
    for rows, out in ((slice(0, 6), s.dx), (slice(6, 12), s.dy)):   # x, then y: 6 rows each
        np.take(T[rows], index, axis=1, out=s.H[:6], mode="wrap")
        _interpolated_affine(s.H[:6], frac, px, py, out)


def _compensated_polar(grid: _StaticGrid, azimuths: np.ndarray, step: float,
                       azimuth_poses: np.ndarray, nearest: bool,
                       kernels: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Fixed-point search of each target pixel's polar source, starting from the pixel's own
    azimuth row: (range change m, angle change rad), float32 (H, W), relative to the pixel's own.

    The search runs in float32 on the displacement q - p (small), block by block, and the
    result is returned as changes to add to the float64 static grid: errors ~1e-6 m (up to
    ~1e-4 m right by the sensor in fast turns), far below a bin (0.0432 m)."""
    A = azimuths.size
    az0 = float(azimuths[0])
    T = _pose_table(azimuth_poses, nearest)
    d_range = np.empty(grid.X.size, np.float32)
    d_angle = np.empty(grid.X.size, np.float32)
    fast = use_kernels(kernels)
    blocks = grid.blocks_of(_KERNEL_BLOCK) if fast else grid.blocks
    s = _Search(blocks[0].size)
    for pix in blocks:
        b = s if pix.size == s.dx.size else _Search(pix.size)
        if fast:
            _search_block_kernels(b, T, pix, az0, step, nearest)
        else:
            for it in range(_FIXED_POINT_ITERATIONS):
                if it:
                    _search_row(b, pix, az0, step)
                _displacement(b, T, pix, A, nearest, start=not it)
        _polar_change(b, pix, d_range[pix.block], d_angle[pix.block], fast)
    return d_range.reshape(grid.X.shape), d_angle.reshape(grid.X.shape)


def _compensated_polar_at(grid: _StaticGrid, flat: np.ndarray, step: float,
                          azimuth_poses: np.ndarray, az0: float) -> tuple[np.ndarray, np.ndarray]:
    """The nearest search's (range change, angle change) float32 of the pixels ``flat`` only,
    by the kernels (flat (n,) indices into the grid)."""
    pix = _Pixels(grid, flat, grid.n_azimuths)
    d_range, d_angle = np.empty(pix.size, np.float32), np.empty(pix.size, np.float32)
    if pix.size:
        s = _Search(pix.size)
        _search_block_kernels(s, _pose_table(azimuth_poses, True), pix, az0, step, True)
        _polar_change(s, pix, d_range, d_angle, True)
    return d_range, d_angle


def _search_block_kernels(s: _Search, T: np.ndarray, pix: _Pixels, az0: float, step: float,
                          nearest: bool) -> None:
    """The reference's fixed-point iterations on one block by kernels (the same float32
    operations in the same order; numpy's arctan2 between them): (s.dx, s.dy) = q - p."""
    A = T.shape[1]
    T = np.ascontiguousarray(T.T)          # (A, rows): one azimuth's pose rows side by side
    row = (np.float32(1.0 / step), np.float32(-az0 / step), np.float32(TWO_PI / step))
    if nearest:
        _start_nearest_kernel(T, pix.start_nearest, pix.x, pix.y, s.dx, s.dy, s.qx, s.qy)
    else:
        _start_linear_kernel(T, pix.start_index, pix.start_frac, pix.x, pix.y, s.dx, s.dy,
                             s.qx, s.qy)
    for _ in range(1, _FIXED_POINT_ITERATIONS):
        np.arctan2(s.qy, s.qx, out=s.tmp)
        if nearest:
            _step_nearest_kernel(s.tmp, *row, T, pix.x, pix.y, s.dx, s.dy, s.qx, s.qy)
        else:
            _step_linear_kernel(s.tmp, *row, np.float32(A - 1.0), T, pix.x, pix.y, s.dx, s.dy,
                                s.qx, s.qy)


@jit_inline
def _wrap(j, n):
    """j modulo n for the azimuth index (np.take's mode="wrap"), cheap for -1 and n."""
    if j < 0:
        j += n
    elif j >= n:
        j -= n
    if j < 0 or j >= n:
        j %= n
    return j


@jit_inline
def _affine_at(T, r, j, x, y):
    """(T[r] x + T[r + 1] y) + T[r + 2] at azimuth j (as ``_affine``; T (A, rows))."""
    return (T[j, r] * x + T[j, r + 1] * y) + T[j, r + 2]


@jit_inline
def _interpolated_at(T, r, j, f, x, y):
    """The pose rows r..r+2 stepped by f towards the next azimuth, applied to (x, y) (as
    ``_interpolated_affine``)."""
    c0 = T[j, r + 3] * f + T[j, r]
    c1 = T[j, r + 4] * f + T[j, r + 1]
    c2 = T[j, r + 5] * f + T[j, r + 2]
    return (c0 * x + c1 * y) + c2


@jit
def _start_linear_kernel(T, index, frac, px, py, dx, dy, qx, qy):
    """First step at the pixels' own rows (linear table); q = p + d for the next angle. The
    rows are in [0, A) (clipped: no wrap)."""
    for i in range(px.size):
        j = index[i]
        dx[i] = _interpolated_at(T, 0, j, frac[i], px[i], py[i])
        dy[i] = _interpolated_at(T, 6, j, frac[i], px[i], py[i])
        qx[i] = px[i] + dx[i]
        qy[i] = py[i] + dy[i]


@jit
def _start_nearest_kernel(T, index, px, py, dx, dy, qx, qy):
    """First step at the pixels' own nearest rows (nearest table)."""
    A = T.shape[0]
    for i in range(px.size):
        j = _wrap(index[i], A)
        dx[i] = _affine_at(T, 0, j, px[i], py[i])
        dy[i] = _affine_at(T, 3, j, px[i], py[i])
        qx[i] = px[i] + dx[i]
        qy[i] = py[i] + dy[i]


@jit_inline
def _row_of(angle, inv_step, offset, period):
    """Fractional azimuth row of an arctan2 angle, as ``_search_row`` (float32)."""
    v = angle * inv_step
    v = v + offset
    if angle < 0:
        v = v + period
    return v


@jit
def _step_linear_kernel(angle, inv_step, offset, period, last, T, px, py, dx, dy, qx, qy):
    """One fixed-point step from the angles of q (linear table; rows held at the ends, so
    in [0, A): no wrap)."""
    zero = np.float32(0.0)
    for i in range(px.size):
        v = _row_of(angle[i], inv_step, offset, period)
        f = min(max(v, zero), last)
        fl = np.floor(f)
        j = np.intp(fl)
        f = f - fl
        dx[i] = _interpolated_at(T, 0, j, f, px[i], py[i])
        dy[i] = _interpolated_at(T, 6, j, f, px[i], py[i])
        qx[i] = px[i] + dx[i]
        qy[i] = py[i] + dy[i]


@jit
def _step_nearest_kernel(angle, inv_step, offset, period, T, px, py, dx, dy, qx, qy):
    """One fixed-point step from the angles of q (nearest table: the nearest row's pose)."""
    for i in range(px.size):
        v = _row_of(angle[i], inv_step, offset, period)
        j = _wrap(np.intp(np.rint(v)), T.shape[0])
        dx[i] = _affine_at(T, 0, j, px[i], py[i])
        dy[i] = _affine_at(T, 3, j, px[i], py[i])
        qx[i] = px[i] + dx[i]
        qy[i] = py[i] + dy[i]


@jit
def _change_terms_kernel(px, py, dx, dy, range2, cross, pq, num):
    """p x d, p . q and |q|^2 - |p|^2 per pixel, as ``_polar_change`` (float32)."""
    for i in range(px.size):
        pd = px[i] * dx[i] + py[i] * dy[i]
        cross[i] = px[i] * dy[i] - py[i] * dx[i]
        num[i] = ((dx[i] * dx[i] + dy[i] * dy[i]) + pd) + pd
        pq[i] = pd + range2[i]


@jit
def _range_change_kernel(num, range2, rng, out):
    """|q| - |p| = (|q|^2 - |p|^2) / (|q| + |p|) (the pixels at the sensor are redone)."""
    for i in range(num.size):
        out[i] = num[i] / (np.sqrt(range2[i] + num[i]) + rng[i])


def _polar_change(s: _Search, pix: _Pixels, d_range: np.ndarray, d_angle: np.ndarray,
                  fast: bool = False) -> None:
    """(range change m, angle change rad) from each pixel p to q = p + (s.dx, s.dy) into the
    float32 outputs, computed from the small displacement so that float32 keeps ~1e-6 m.
    ``fast``: the elementwise parts by kernels (the same operations)."""
    # angle p -> q: atan2(p x d, p . p + p . d); range: |q| - |p| = (2 p.d + d.d) / (|q| + |p|)
    px, py = pix.x, pix.y
    dx, dy, pd, cross, num = s.dx, s.dy, s.qx, s.qy, s.tmp
    i = pix.at_sensor
    if fast:
        _change_terms_kernel(px, py, dx, dy, pix.range2, cross, pd, num)
        np.arctan2(cross, pd, out=d_angle)
        _range_change_kernel(num, pix.range2, pix.range, d_range)
        if i.size:
            d_range[i] = np.hypot(dx[i], dy[i])
            d_angle[i] = np.arctan2(dy[i], dx[i]) - pix.angle_at_sensor
        return
    np.multiply(px, dx, out=pd)
    np.multiply(py, dy, out=s.frac)
    pd += s.frac
    np.multiply(px, dy, out=cross)
    np.multiply(py, dx, out=s.frac)
    cross -= s.frac
    np.multiply(dx, dx, out=num)
    np.multiply(dy, dy, out=s.frac)
    num += s.frac
    num += pd
    num += pd                                          # |q|^2 - |p|^2
    pd += pix.range2                                   # p . q
    np.arctan2(cross, pd, out=d_angle)
    np.add(pix.range2, num, out=s.frac)
    np.sqrt(s.frac, out=s.frac)
    s.frac += pix.range                                # |q| + |p|
    s.frac[i] = 1.0                                    # (0 / 0 there: set below)
    np.divide(num, s.frac, out=d_range)
    if i.size:                                         # p = 0: q = d
        d_range[i] = np.hypot(dx[i], dy[i])
        d_angle[i] = np.arctan2(dy[i], dx[i]) - pix.angle_at_sensor


def _compensated_rows(grid: _StaticGrid, d_angle: np.ndarray, az0: float,
                      step: float) -> np.ndarray:
    """Fractional azimuth row (float64) of the compensated sources, wrapped as the static grid's
    ([0, 2π) of angle)."""
    v = d_angle.astype(np.float64)
    v *= 1.0 / step
    v += grid.v
    period = TWO_PI / step
    lo = -az0 / step
    v[v < lo] += period
    v[v >= lo + period] -= period
    return v


@jit_inline
def _wrapped_row(v0, d_angle, inv_step, lo, period):
    """``_compensated_rows`` of one pixel (float64)."""
    v = np.float64(d_angle) * inv_step
    v = v + v0
    if v < lo:
        v = v + period
    if v >= lo + period:
        v = v - period
    return v


@jit
def _maps_kernel(g_range, g_v, d_range, d_angle, inv_step, lo, period, rres, u, v):
    """``remap_grids``' (u, v) from the search's changes: the same float64 steps per pixel."""
    half = rres / 2
    for i in range(u.size):
        r = (g_range[i] + np.float64(d_range[i]) - half) / rres
        u[i] = np.float32(max(r, 0.0))
        v[i] = np.float32(_wrapped_row(g_v[i], d_angle[i], inv_step, lo, period) + 1.0)


@jit
def _cells_kernel(g_range, g_v, d_range, d_angle, inv_step, lo, period, rres, n_az, a, b):
    """``cells``' (azimuth index, range bin) from the nearest search's changes."""
    for i in range(a.size):
        row = np.intp(np.rint(_wrapped_row(g_v[i], d_angle[i], inv_step, lo, period)))
        a[i] = row % n_az
        b[i] = np.intp(np.floor((g_range[i] + np.float64(d_range[i])) / rres))


def _sample_nearest(polar: np.ndarray, a: np.ndarray, b: np.ndarray, fill) -> np.ndarray:
    """polar[a, b] per pixel, ``fill`` where b is beyond the last bin (a, b: int arrays)."""
    B = polar.shape[1]
    flat = a * B
    flat += np.minimum(b, B - 1)
    vals = np.ascontiguousarray(polar).ravel().take(flat)
    return np.where(b < B, vals, np.array(fill, dtype=polar.dtype))


def _check_polar(polar: np.ndarray, n_azimuths: int) -> np.ndarray:
    polar = np.asarray(polar)
    if polar.ndim != 2 or polar.shape[0] != n_azimuths:
        raise ValueError(f"polar_to_cartesian: polar {polar.shape} does not match "
                         f"{n_azimuths} azimuths")
    return polar


def _seam_padded(polar: np.ndarray) -> np.ndarray:
    """The polar grid with its last row copied in front and its first row behind (the seam)."""
    return np.concatenate([polar[-1:], polar, polar[:1]], axis=0)


class PolarResampler:
    """Where each pixel of the (W, W) Cartesian grid samples one scan's polar grids, as
    ``polar_to_cartesian`` does: the motion-compensated searches (see the module docstring)
    run once per scan, on first use, and serve every grid of that scan sampled the same way.

    ``linear`` is ``polar_to_cartesian(..., interpolation="linear")``, ``nearest`` the same with
    ``"nearest"`` (its search follows each azimuth's own pose: a cell belongs to one azimuth),
    ``linear_uint8`` is ``clip(rint(linear))`` as uint8 for a uint8 grid, done by OpenCV's
    8-bit bilinear without the float32 copy of the grid (the same values: tested).
    ``footprint`` samples a label grid from every cell centre inside each pixel, moved by its
    azimuth's pose (``geometry.footprint``), falling back to ``nearest`` where a pixel holds none.
    """

    def __init__(self, azimuths: np.ndarray, resolution_m: float, width_px: int, *,
                 azimuth_poses: np.ndarray | None = None,
                 range_resolution_m: float = RADAR_RESOLUTION_M,
                 kernels: bool | None = None):
        self.azimuths = np.asarray(azimuths, dtype=np.float64)
        self.kernels = kernels                  # numba kernels (None: RSS_NUMBA) or the reference
        self._step = _azimuth_step(self.azimuths)
        A = self.azimuths.size
        self.range_resolution_m = float(range_resolution_m)
        self.resolution_m, self.width_px = float(resolution_m), int(width_px)
        self._grid = _static_grid(float(resolution_m), int(width_px), float(self.azimuths[0]),
                                  self._step, self.range_resolution_m, A)
        if azimuth_poses is not None:
            azimuth_poses = np.asarray(azimuth_poses, dtype=np.float64)
            if azimuth_poses.shape != (A, 4, 4):
                raise ValueError(f"azimuth_poses must be ({A}, 4, 4), got {azimuth_poses.shape}")
        self._poses = azimuth_poses
        self._maps: tuple[np.ndarray, np.ndarray] | None = None
        self._cells: tuple[np.ndarray, np.ndarray] | None = None
        self._footprints: dict[int, _footprint.CellPixels] = {}
        self._fallback_cells: dict[int, tuple[np.ndarray, np.ndarray]] = {}   # per n_bins

    def _changes(self, nearest: bool) -> tuple[np.ndarray, np.ndarray]:
        """(range change m, angle change rad) float32 (W, W) of the compensated sources."""
        return _compensated_polar(self._grid, self.azimuths, self._step, self._poses, nearest,
                                  self.kernels)

    def _search(self, nearest: bool) -> tuple[np.ndarray, np.ndarray]:
        """(source range m, fractional azimuth row), both float64 (W, W)."""
        g = self._grid
        d_range, d_angle = self._changes(nearest)
        return g.range + d_range, _compensated_rows(g, d_angle, float(self.azimuths[0]), self._step)

    def _wrap_constants(self) -> tuple[float, float, float]:
        """(1 / step, first row, rows per turn) of ``_compensated_rows``."""
        return 1.0 / self._step, -float(self.azimuths[0]) / self._step, TWO_PI / self._step

    def remap_grids(self) -> tuple[np.ndarray, np.ndarray]:
        """cv2.remap maps (u, v) float32 (W, W) into the seam-padded grid (bilinear)."""
        if self._maps is None:
            if self._poses is None:
                self._maps = (self._grid.u32, self._grid.v32)
            elif use_kernels(self.kernels):
                g, (d_range, d_angle) = self._grid, self._changes(nearest=False)
                u, v = np.empty(g.X.shape, np.float32), np.empty(g.X.shape, np.float32)
                _maps_kernel(g.range.ravel(), g.v.ravel(), d_range.ravel(), d_angle.ravel(),
                             *self._wrap_constants(), self.range_resolution_m, u.ravel(), v.ravel())
                self._maps = (u, v)
            else:
                rng, rows = self._search(nearest=False)
                rng -= self.range_resolution_m / 2
                rng /= self.range_resolution_m
                u = np.maximum(rng, 0.0, out=rng).astype(np.float32)   # clamped as the SDK
                rows += 1.0
                self._maps = (u, rows.astype(np.float32))
        return self._maps

    def cells(self) -> tuple[np.ndarray, np.ndarray]:
        """(azimuth index, range bin) intp (W, W) of each pixel's nearest cell."""
        if self._cells is None:
            if self._poses is None:
                self._cells = (self._grid.azimuth_index, self._grid.range_bin)
            elif use_kernels(self.kernels):
                g, (d_range, d_angle) = self._grid, self._changes(nearest=True)
                a, b = np.empty(g.X.shape, np.intp), np.empty(g.X.shape, np.intp)
                _cells_kernel(g.range.ravel(), g.v.ravel(), d_range.ravel(), d_angle.ravel(),
                              *self._wrap_constants(), self.range_resolution_m, self.azimuths.size,
                              a.ravel(), b.ravel())
                self._cells = (a, b)
            else:
                rng, rows = self._search(nearest=True)
                a = np.mod(np.rint(rows).astype(np.intp), self.azimuths.size)
                self._cells = (a, np.floor(rng / self.range_resolution_m).astype(np.intp))
        return self._cells

    def _cells_at(self, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``cells()`` of the pixels ``flat`` (flat indices) only: the kernels search just
        those (each pixel's search is its own: the same cells)."""
        if self._cells is not None or self._poses is None or not use_kernels(self.kernels):
            return tuple(c.ravel()[flat] for c in self.cells())
        g = self._grid
        d_range, d_angle = _compensated_polar_at(g, flat, self._step, self._poses,
                                                 float(self.azimuths[0]))
        a, b = np.empty(flat.size, np.intp), np.empty(flat.size, np.intp)
        _cells_kernel(g.range.ravel()[flat], g.v.ravel()[flat], d_range, d_angle,
                      *self._wrap_constants(), self.range_resolution_m, self.azimuths.size, a, b)
        return a, b

    def linear(self, polar: np.ndarray, fill: float = 0) -> np.ndarray:
        """Bilinear, float32 (W, W) in the input's units; ``fill`` beyond the last bin."""
        src = _check_polar(polar, self.azimuths.size).astype(np.float32, copy=False)
        u, v = self.remap_grids()
        # cv2.remap needs columns < 32767 px: true for every radar (3768 bins).
        return cv2.remap(_seam_padded(src), u, v, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=float(fill))

    def linear_uint8(self, polar: np.ndarray, fill: int = 0) -> np.ndarray:
        """``clip(rint(linear(polar, fill)), 0, 255)`` as uint8, for a uint8 grid."""
        polar = _check_polar(polar, self.azimuths.size)
        if polar.dtype != np.uint8:
            raise ValueError(f"linear_uint8 wants a uint8 polar grid, got {polar.dtype}")
        u, v = self.remap_grids()
        return cv2.remap(_seam_padded(polar), u, v, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=int(fill))

    def nearest(self, polar: np.ndarray, fill: float = 0) -> np.ndarray:
        """The one polar cell each pixel centre falls in (input dtype, no blending)."""
        polar = _check_polar(polar, self.azimuths.size)
        return _sample_nearest(polar, *self.cells(), fill)

    def footprint(self, polar: np.ndarray, *, resolve: _footprint.Resolve = "vote",
                  rng: np.random.Generator | None = None, fill: int = 255) -> np.ndarray:
        """A uint8 label grid by its cells' footprints (``geometry.footprint``): each pixel
        from every cell centre inside it, moved by its azimuth's pose; pixels with none take
        ``nearest(polar, fill)``. The cell geometry is kept for the scan's other label grids."""
        polar = _check_polar(polar, self.azimuths.size)
        B = polar.shape[1]
        if B not in self._footprints:
            self._footprints[B] = _footprint.cell_pixels(
                self.azimuths, self.resolution_m, self.width_px, azimuth_poses=self._poses,
                range_resolution_m=self.range_resolution_m, n_bins=B, kernels=self.kernels)
            self._fallback_cells[B] = self._cells_at(self._footprints[B].uncovered)
        cells = self._footprints[B]
        a, b = self._fallback_cells[B]
        return _footprint.footprint_labels(polar, cells, _sample_nearest(polar, a, b, fill),
                                           resolve=resolve, rng=rng, kernels=self.kernels)


def polar_to_cartesian(polar: np.ndarray, azimuths: np.ndarray, resolution_m: float,
                       width_px: int, *, azimuth_poses: np.ndarray | None = None,
                       interpolation: str = "linear",
                       range_resolution_m: float = RADAR_RESOLUTION_M,
                       fill: float = 0) -> np.ndarray:
    """Resample a polar grid (A, B) onto the (W, W) Cartesian grid.

    linear: bilinear, float32 output in the input's units. nearest: the input dtype, each pixel
    takes exactly one polar cell's value. Pixels beyond the last range bin get ``fill``.
    """
    azimuths = np.asarray(azimuths, dtype=np.float64)
    polar = _check_polar(polar, azimuths.size)
    if interpolation not in ("linear", "nearest"):
        raise ValueError(f"interpolation must be 'linear' or 'nearest', got {interpolation!r}")
    sampler = PolarResampler(azimuths, resolution_m, width_px, azimuth_poses=azimuth_poses,
                             range_resolution_m=range_resolution_m)
    if interpolation == "linear":
        return sampler.linear(polar, fill)
    return sampler.nearest(polar, fill)


def points_to_polar(points_radar: np.ndarray, azimuths: np.ndarray, *,
                    n_bins: int = N_BINS,
                    range_resolution_m: float = RADAR_RESOLUTION_M) -> tuple[np.ndarray, np.ndarray]:
    """Polar cell of each point (N, 3) in the radar frame (z ignored).

    Returns (azimuth_index, range_bin) int64 (N,): the nearest azimuth (wrapping at 2π) and
    bin floor(range / range_resolution_m); both -1 where the range is beyond the last bin.
    """
    p = np.asarray(points_radar, dtype=np.float64)
    azimuths = np.asarray(azimuths, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < 2:
        raise ValueError(f"points_to_polar wants points (N, 3), got shape {p.shape}")
    A = azimuths.size
    ang = _angle(p[:, 0], p[:, 1])
    # nearest azimuth with wrap-around: search in the azimuths extended by one on each side
    ext = np.concatenate([[azimuths[-1] - TWO_PI], azimuths, [azimuths[0] + TWO_PI]])
    j = np.clip(np.searchsorted(ext, ang), 1, ext.size - 1)
    left_closer = (ang - ext[j - 1]) <= (ext[j] - ang)
    k = np.where(left_closer, j - 1, j) - 1          # index into azimuths, may be -1 or A
    az_idx = np.mod(k, A)
    rb = np.floor(np.hypot(p[:, 0], p[:, 1]) / range_resolution_m).astype(np.int64)
    bad = rb >= n_bins
    rb[bad] = -1
    az_idx = np.where(bad, -1, az_idx)
    return az_idx.astype(np.int64), rb
