"""A LiDAR scan's rays for carving (``RayScan``) and the one ray per firing column that
carves for its column (``select_rays``; the package docstring says why)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.numba_kernels import use_kernels

from .kernels import select_kernel
from .reference import carve_slope, clip_to_band, knots_in_frame, rays_in_frame

COLUMNS = 2048            # firing columns a revolution is cut into for select_rays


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
    o, e = rays_in_frame(end, frac, knots_in_frame(knots, M), M, None, None)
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
    select_kernel(np.ascontiguousarray(end, np.float32), np.ascontiguousarray(frac, np.float32), M,
                   knots_in_frame(knots, M)[None], float(band[0]), float(band[1]), carve_slope(band),
                   float(margin), best,
                   np.zeros(int(columns)))
    return np.sort(best[best >= 0])
