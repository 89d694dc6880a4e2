"""``carve``: the LiDAR scans' rays and unlabelled returns into the free-space grids (diff
and blocked), by the kernels or the numpy reference."""

from __future__ import annotations

import numpy as np

from pipeline.geometry.polar import N_BINS, uniform_azimuths
from pipeline.numba_kernels import use_kernels

from .bins import INV_RES, boundaries
from .kernels import block_kernel, carve_kernel
from .rays import RayScan
from .reference import carve_reference, carve_slope, knots_in_frame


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
    block_kernel(block, M, Kk, use_K, az0, inv_step, bc, bs, float(band[0]), float(band[1]),
                  INV_RES, blocked)
    carve_kernel(end, frac, scan, O, M, Kk, use_K, az0, inv_step, bc, bs, float(carve_band[0]),
                  float(carve_band[1]), carve_slope(carve_band), float(margin), float(r0), INV_RES, diff)
    return diff, blocked
