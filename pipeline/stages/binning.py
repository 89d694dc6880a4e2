"""Accumulate's array algorithms: points to polar cells, and one label per cell.

Resolving a cell by "one of its points with equal probability" (the paper) is the same
distribution as drawing a class with probability proportional to how many of the cell's
points carry it; we draw from the per-cell class counts (one bincount), which never sorts
or loops over points.
"""

from __future__ import annotations

import numpy as np

from pipeline.classes import EMPTY, IGNORE, RADAR_CLASSES

N_CLASSES = len(RADAR_CLASSES)
TWO_PI = 2.0 * np.pi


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
    from pipeline.geometry.polar import points_to_polar
    pts = np.stack([x, y, np.zeros_like(x)], axis=1).astype(np.float64)
    a, r = points_to_polar(pts, azimuths, n_bins=np.iinfo(np.int32).max)
    return a


def range_bin(x: np.ndarray, y: np.ndarray, range_resolution_m: float) -> np.ndarray:
    """floor(range / resolution) as int32 (computed in the inputs' precision)."""
    r = np.hypot(x, y)
    r *= np.asarray(1.0 / range_resolution_m, r.dtype)
    return np.floor(r, out=r).astype(np.int32)


def resolve_cells(cell: np.ndarray, cls: np.ndarray, n_cells: int, rule: str,
                  rng: np.random.Generator, unlabelled: str) -> tuple[np.ndarray, np.ndarray]:
    """One radar class per cell from the points in it.

    cell (N,) int flat cell index in [0, n_cells); cls (N,) radar class 0..6.
    rule ``random``: class drawn with probability ∝ its point count in the cell (= one point
    picked with equal probability); ``vote``: the most frequent class (ties: the lower class
    id). Cells without points: EMPTY (``unlabelled="empty"``) or IGNORE. Returns
    (label uint8 (n_cells,), count uint16 (n_cells,) saturating).
    """
    total = np.bincount(cell, minlength=n_cells)
    occ = np.flatnonzero(total.astype(bool))
    compact = np.empty(n_cells, np.intp)            # cell -> index among occupied cells
    compact[occ] = np.arange(occ.size)
    key = compact[cell]
    key *= 8
    key += cls
    per = np.bincount(key, minlength=8 * occ.size).reshape(occ.size, 8)
    if unlabelled == "empty":
        label = np.full(n_cells, EMPTY, dtype=np.uint8)
    elif unlabelled == "ignore":
        label = np.full(n_cells, IGNORE, dtype=np.uint8)
    else:
        raise ValueError(f"unlabelled must be 'empty' or 'ignore', got {unlabelled!r}")
    c = per[:, :N_CLASSES].T                # (7, M)
    n_pts = total[occ]
    if rule == "random":
        r = rng.random(occ.size) * n_pts
        label[occ] = (np.cumsum(c, axis=0) <= r[None, :]).sum(axis=0).astype(np.uint8)
    elif rule == "vote":
        label[occ] = np.argmax(c, axis=0).astype(np.uint8)
    else:
        raise ValueError(f"resolve must be 'random' or 'vote', got {rule!r}")
    count = np.zeros(n_cells, np.uint16)
    count[occ] = np.minimum(n_pts, np.iinfo(np.uint16).max)
    return label, count
