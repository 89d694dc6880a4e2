"""Numba kernels of the motion-compensated search (``search``) and of the resampler's maps
and cells: the numpy reference's float32 / float64 operations per pixel in its order (the same
bits; tested)."""

from __future__ import annotations

import numpy as np

from pipeline.numba_kernels import jit, jit_inline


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
def start_linear_kernel(T, index, frac, px, py, dx, dy, qx, qy):
    """First step at the pixels' own rows (linear table); q = p + d for the next angle. The
    rows are in [0, A) (clipped: no wrap)."""
    for i in range(px.size):
        j = index[i]
        dx[i] = _interpolated_at(T, 0, j, frac[i], px[i], py[i])
        dy[i] = _interpolated_at(T, 6, j, frac[i], px[i], py[i])
        qx[i] = px[i] + dx[i]
        qy[i] = py[i] + dy[i]


@jit
def start_nearest_kernel(T, index, px, py, dx, dy, qx, qy):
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
def step_linear_kernel(angle, inv_step, offset, period, last, T, px, py, dx, dy, qx, qy):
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
def step_nearest_kernel(angle, inv_step, offset, period, T, px, py, dx, dy, qx, qy):
    """One fixed-point step from the angles of q (nearest table: the nearest row's pose)."""
    for i in range(px.size):
        v = _row_of(angle[i], inv_step, offset, period)
        j = _wrap(np.intp(np.rint(v)), T.shape[0])
        dx[i] = _affine_at(T, 0, j, px[i], py[i])
        dy[i] = _affine_at(T, 3, j, px[i], py[i])
        qx[i] = px[i] + dx[i]
        qy[i] = py[i] + dy[i]


@jit
def change_terms_kernel(px, py, dx, dy, range2, cross, pq, num):
    """p x d, p . q and |q|^2 - |p|^2 per pixel, as ``_polar_change`` (float32)."""
    for i in range(px.size):
        pd = px[i] * dx[i] + py[i] * dy[i]
        cross[i] = px[i] * dy[i] - py[i] * dx[i]
        num[i] = ((dx[i] * dx[i] + dy[i] * dy[i]) + pd) + pd
        pq[i] = pd + range2[i]


@jit
def range_change_kernel(num, range2, rng, out):
    """|q| - |p| = (|q|^2 - |p|^2) / (|q| + |p|) (the pixels at the sensor are redone)."""
    for i in range(num.size):
        out[i] = num[i] / (np.sqrt(range2[i] + num[i]) + rng[i])


@jit_inline
def _wrapped_row(v0, d_angle, inv_step, lo, period):
    """``compensated_rows`` of one pixel (float64)."""
    v = np.float64(d_angle) * inv_step
    v = v + v0
    if v < lo:
        v = v + period
    if v >= lo + period:
        v = v - period
    return v


@jit
def source_maps_kernel(g_range, g_v, d_range, d_angle, inv_step, lo, period, rres, u, v):
    """``remap_grids``' (u, v) from the search's changes: the same float64 steps per pixel."""
    half = rres / 2
    for i in range(u.size):
        r = (g_range[i] + np.float64(d_range[i]) - half) / rres
        u[i] = np.float32(max(r, 0.0))
        v[i] = np.float32(_wrapped_row(g_v[i], d_angle[i], inv_step, lo, period) + 1.0)


@jit
def source_cells_kernel(g_range, g_v, d_range, d_angle, inv_step, lo, period, rres, n_az, a, b):
    """``cells``' (azimuth index, range bin) from the nearest search's changes."""
    for i in range(a.size):
        row = np.intp(np.rint(_wrapped_row(g_v[i], d_angle[i], inv_step, lo, period)))
        a[i] = row % n_az
        b[i] = np.intp(np.floor((g_range[i] + np.float64(d_range[i])) / rres))

