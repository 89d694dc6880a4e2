"""Which polar cell a point in the radar frame falls in: the nearest azimuth row and the range
bin floor(range / resolution).

``points_to_polar`` is the general rule (any increasing azimuths, by a search). Accumulate bins
millions of points a scan, so for evenly spaced azimuths (every real and simulated scan:
encoder step 14 of 5600) ``azimuth_index`` rounds (angle - az0) / step instead, in the points'
own precision (float32 in, float32 arctan2: half the traffic), and ``fast_azimuth_index`` /
``fast_cells`` do the steps after numpy's arctan2 in one numba pass (arctan2 stays numpy: its
SIMD float32 version is 10-20x faster than a scalar libm call, and the kernels must round
exactly like the reference; they use only the reference's operations in its order, so they give
the same cells bit for bit, tested).
"""

from __future__ import annotations

import numpy as np

from pipeline.numba_kernels import jit, jit_inline

from ..scratch import scratch

from .grid import N_BINS, RADAR_RESOLUTION_M, TWO_PI, azimuth_angle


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
    ang = azimuth_angle(p[:, 0], p[:, 1])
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


def uniform_azimuths(azimuths: np.ndarray) -> tuple[float, float] | None:
    """(first azimuth, step) when the azimuths are evenly spaced (every real and simulated
    scan: encoder step 14 of 5600), else None."""
    az = np.asarray(azimuths, dtype=np.float64)
    step = (az[-1] - az[0]) / (az.size - 1)
    if step > 0 and np.allclose(np.diff(az), step, atol=1e-9, rtol=0):
        return float(az[0]), float(step)
    return None


def azimuth_index(x: np.ndarray, y: np.ndarray, azimuths: np.ndarray) -> np.ndarray:
    """Nearest azimuth row (int64) of points (x, y) in the radar frame (0 = forward, clockwise
    towards +y), wrapping at 2π. Fast path for evenly spaced azimuths."""
    A = azimuths.size
    uni = uniform_azimuths(azimuths)
    if uni is not None:
        az0, step = uni
        ang = np.arctan2(y, x)                       # float32 in, float32 out: half the traffic
        ang -= np.asarray(az0, ang.dtype)
        ang *= np.asarray(1.0 / step, ang.dtype)
        idx = np.rint(ang, out=ang).astype(np.int32)
        # arctan2 spans (-π, π]: one wrap at most, done with arithmetic on the comparison
        # (masked adds and integer modulo branch per element: 3-4x slower on points in no
        # particular order)
        idx += (idx < 0) * np.int32(A)
        idx -= (idx >= A) * np.int32(A)
        return idx
    pts = np.stack([x, y, np.zeros_like(x)], axis=1).astype(np.float64)
    a, r = points_to_polar(pts, azimuths, n_bins=np.iinfo(np.int32).max)
    return a


def range_bin(x: np.ndarray, y: np.ndarray, range_resolution_m: float) -> np.ndarray:
    """floor(range / resolution) as int32 (computed in the inputs' precision)."""
    r = np.hypot(x, y)
    r *= np.asarray(1.0 / range_resolution_m, r.dtype)
    return np.floor(r, out=r).astype(np.int32)


def fast_azimuth_index(x: np.ndarray, y: np.ndarray, azimuths: np.ndarray,
                       out: np.ndarray | None = None) -> np.ndarray:
    """``azimuth_index`` with the steps after numpy's arctan2 in one kernel pass (evenly spaced
    azimuths; else the numpy function itself). ``out``: an int32 array of x's size to fill and
    return instead of a new one."""
    uni = uniform_azimuths(azimuths)
    if uni is None:
        return azimuth_index(x, y, azimuths)
    ang = _angles(x, y)
    out = np.empty(ang.size, np.int32) if out is None else out
    _azimuth_kernel(ang, np.asarray(uni[0], ang.dtype), np.asarray(1.0 / uni[1], ang.dtype),
                    azimuths.size, out)
    return out


def fast_cells(x: np.ndarray, y: np.ndarray, r: np.ndarray, azimuths: np.ndarray, n_bins: int,
               out: np.ndarray | None = None) -> np.ndarray:
    """Flat cells azimuth_index(x, y) * n_bins + r (int64), the azimuth as ``fast_azimuth_index``
    (``out``: an int64 array of x's size to fill and return instead of a new one)."""
    uni = uniform_azimuths(azimuths)
    if uni is None:
        return azimuth_index(x, y, azimuths).astype(np.intp) * n_bins + r
    ang = _angles(x, y)
    out = np.empty(ang.size, np.int64) if out is None else out
    _cells_kernel(ang, r, np.asarray(uni[0], ang.dtype), np.asarray(1.0 / uni[1], ang.dtype),
                  azimuths.size, n_bins, out)
    return out


def _angles(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """np.arctan2(y, x); for float32 arrays on this thread's scratch (``geometry.scratch``; the
    angles never leave the fast functions that take them)."""
    if isinstance(x, np.ndarray) and isinstance(y, np.ndarray) and x.dtype == y.dtype == np.float32 \
            and x.shape == y.shape:
        return np.arctan2(y, x, out=scratch("cells.angles", x.shape, np.float32))
    return np.arctan2(y, x)


@jit_inline
def _azimuth_of(ang, az0, inv_step, A: int) -> int:
    """``azimuth_index``'s steps after arctan2, in the input's precision: (ang - az0) * inv_step,
    rounded half to even, wrapped once."""
    a = round((ang - az0) * inv_step)
    return a + A * (a < 0) - A * (a >= A)


@jit
def _azimuth_kernel(ang, az0, inv_step, A, out) -> None:
    """``fast_azimuth_index`` after arctan2."""
    for i in range(ang.size):
        out[i] = _azimuth_of(ang[i], az0, inv_step, A)


@jit
def _cells_kernel(ang, r, az0, inv_step, A, n_bins, out) -> None:
    """``fast_cells`` after arctan2."""
    for i in range(ang.size):
        out[i] = _azimuth_of(ang[i], az0, inv_step, A) * n_bins + r[i]

