"""The motion-compensated search: for each Cartesian pixel, the polar cell whose point, moved
by its azimuth's pose, lands on it (numpy reference, and its driver of the kernels).

``azimuth_poses`` (A, 4, 4) = T_target_radar(t_a) moves the radar frame at azimuth a's own time
into the target frame. For each target pixel p we look for the cell (a, r) whose point, moved
by T_target_radar(t_a), lands on p: start from p's own angle, map p back through inv(T(a))
(linear: pose interpolated between neighbouring azimuths; nearest: the nearest azimuth's own
pose), recompute the angle, three fixed-point iterations; planar (x, y) only, z ignored. The
search runs in float32 on the small displacement q - p and its result is added to the pixels'
float64 range and angle (errors ~1e-6 m, far below a bin; tested against the float64 search).

Kernels (``search_kernels``; unless ``RSS_NUMBA=0`` or ``kernels=False``) run the search's
gathers and float32 arithmetic per pixel in the numpy code's order, with numpy's arctan2
between them (its SIMD float32 results are not libm's): the same bits (tested).
"""

from __future__ import annotations

import numpy as np

from pipeline.numba_kernels import use_kernels

from .grid import TWO_PI, Pixels, StaticGrid
from .search_kernels import (change_terms_kernel, range_change_kernel, start_linear_kernel,
                             start_nearest_kernel, step_linear_kernel, step_nearest_kernel)

_FIXED_POINT_ITERATIONS = 3
_KERNEL_BLOCK = 1 << 17       # pixels per kernel block: fewer calls (a 320 px grid is one)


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


def _search_row(s: _Search, pix: Pixels, az0: float, step: float) -> None:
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


def _displacement(s: _Search, T: np.ndarray, pix: Pixels, A: int, nearest: bool,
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


def compensated_polar(grid: StaticGrid, azimuths: np.ndarray, step: float,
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


def compensated_polar_at(grid: StaticGrid, flat: np.ndarray, step: float,
                          azimuth_poses: np.ndarray, az0: float) -> tuple[np.ndarray, np.ndarray]:
    """The nearest search's (range change, angle change) float32 of the pixels ``flat`` only,
    by the kernels (flat (n,) indices into the grid)."""
    pix = Pixels(grid, flat, grid.n_azimuths)
    d_range, d_angle = np.empty(pix.size, np.float32), np.empty(pix.size, np.float32)
    if pix.size:
        s = _Search(pix.size)
        _search_block_kernels(s, _pose_table(azimuth_poses, True), pix, az0, step, True)
        _polar_change(s, pix, d_range, d_angle, True)
    return d_range, d_angle


def _search_block_kernels(s: _Search, T: np.ndarray, pix: Pixels, az0: float, step: float,
                          nearest: bool) -> None:
    """The reference's fixed-point iterations on one block by kernels (the same float32
    operations in the same order; numpy's arctan2 between them): (s.dx, s.dy) = q - p."""
    A = T.shape[1]
    T = np.ascontiguousarray(T.T)          # (A, rows): one azimuth's pose rows side by side
    row = (np.float32(1.0 / step), np.float32(-az0 / step), np.float32(TWO_PI / step))
    if nearest:
        start_nearest_kernel(T, pix.start_nearest, pix.x, pix.y, s.dx, s.dy, s.qx, s.qy)
    else:
        start_linear_kernel(T, pix.start_index, pix.start_frac, pix.x, pix.y, s.dx, s.dy,
                            s.qx, s.qy)
    for _ in range(1, _FIXED_POINT_ITERATIONS):
        np.arctan2(s.qy, s.qx, out=s.tmp)
        if nearest:
            step_nearest_kernel(s.tmp, *row, T, pix.x, pix.y, s.dx, s.dy, s.qx, s.qy)
        else:
            step_linear_kernel(s.tmp, *row, np.float32(A - 1.0), T, pix.x, pix.y, s.dx, s.dy,
                           s.qx, s.qy)


def _polar_change(s: _Search, pix: Pixels, d_range: np.ndarray, d_angle: np.ndarray,
                  fast: bool = False) -> None:
    """(range change m, angle change rad) from each pixel p to q = p + (s.dx, s.dy) into the
    float32 outputs, computed from the small displacement so that float32 keeps ~1e-6 m.
    ``fast``: the elementwise parts by kernels (the same operations)."""
    # angle p -> q: atan2(p x d, p . p + p . d); range: |q| - |p| = (2 p.d + d.d) / (|q| + |p|)
    px, py = pix.x, pix.y
    dx, dy, pd, cross, num = s.dx, s.dy, s.qx, s.qy, s.tmp
    i = pix.at_sensor
    if fast:
        change_terms_kernel(px, py, dx, dy, pix.range2, cross, pd, num)
        np.arctan2(cross, pd, out=d_angle)
        range_change_kernel(num, pix.range2, pix.range, d_range)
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


def compensated_rows(grid: StaticGrid, d_angle: np.ndarray, az0: float,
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

