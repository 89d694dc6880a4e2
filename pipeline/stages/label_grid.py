"""Points -> one radar scan's polar label grid: each point moved by its azimuth's own pose,
binned, a cell's label resolved from its points; then, with free space, the cells LiDAR rays
crossed made Empty."""

from __future__ import annotations

import numpy as np

from pipeline.geometry.polar import N_BINS, RADAR_RESOLUTION_M
from pipeline.geometry.scratch import scratch
from pipeline.geometry.se3 import se3_inverse

from . import freespace
from pipeline.geometry.polar import azimuth_index, fast_azimuth_index, fast_cells, range_bin
from pipeline.numba_kernels import use_kernels

from .binning import azimuth_move_kernel, keep_kernel, range_bin_kernel, resolve_cells, resolve_cells_fast
from .point_gates import band_slack, centre_hits, centre_supported, points_in_band


def _apply_rows(M, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> list[np.ndarray]:
    """Each row of an affine map given per point (row[j] is the (N,) column of entry j)."""
    out = []
    for row in M:
        r = row[0] * x
        r += row[1] * y
        r += row[2] * z
        r += row[3]
        out.append(r)
    return out


def mid_to_azimuth(T_mid: np.ndarray, az_poses: np.ndarray) -> np.ndarray:
    """K (A, 4, 4) = az_poses[a] @ inv(T_mid): the radar frame at the scan's mid time -> at
    azimuth a's own time."""
    return np.asarray(az_poses, np.float64) @ se3_inverse(np.asarray(T_mid, np.float64))


def accumulate_points(parts, azimuths: np.ndarray, T_mid: np.ndarray,
                      az_poses: np.ndarray | None, height_band: tuple[float, float],
                      rng: np.random.Generator, resolve: str, unlabelled: str,
                      kernel: bool | None = None, beam_elevation_deg: float | None = None,
                      centre_support: tuple[float, int] | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Bin points into the polar grid of one radar scan.

    parts: PointGroups or (xyz (3, n) float32 in any frame F, cls (n,) uint8 radar class)
    pairs. T_mid (4, 4): F -> radar
    at the scan's mid time. az_poses (A, 4, 4): F -> radar at each azimuth's own time, or
    None (one pose for the whole scan). With az_poses, a point's azimuth under T_mid picks
    the pose that moves it; its cell is then recomputed in that azimuth's frame.
    kernel: numba kernels for the per-point passes (same grids; None = RSS_NUMBA, default on).
    centre_support: (angle rad, depth bins): object cells without a point within that angle of
    their azimuth's beam centre in them or at most that many bins in front take ignore
    (``point_gates.centre_supported``); None = off.
    """
    A = azimuths.size
    lo, hi = float(height_band[0]), float(height_band[1])
    # height first, so everything after runs on the points near the band only; with az_poses
    # the test is widened by the most any azimuth's pose can move a point's height
    # (``band_slack``), then made exact in the point's own azimuth frame
    K = None if az_poses is None else mid_to_azimuth(T_mid, az_poses)
    slack = 0.0 if K is None else band_slack(K, height_band)
    fast = use_kernels(kernel)
    q, cls = points_in_band(parts, np.asarray(T_mid, np.float64), lo - slack, hi + slack, fast,
                            beam_deg=None if beam_elevation_deg is None else float(beam_elevation_deg))
    if fast:
        return _bin_fast(q, cls, azimuths, K, lo, hi, slack, rng, resolve, unlabelled, centre_support)
    x, y, z = q
    in_band = None                      # all of them, unless the azimuth poses say otherwise
    if K is not None and x.size:
        a = azimuth_index(x, y, azimuths).astype(np.intp)     # intp: take would convert per call
        K = K.astype(np.float32)
        # a point whose mid-frame height is inside the band by more than the slack stays
        # inside in its azimuth's frame; only the thin shell near the band's edges (a few
        # per mille of the points) needs its exact azimuth-frame height
        in_band = (z <= -lo - slack) & (z >= -hi + slack)
        shell = np.flatnonzero(~in_band)
        col = [[np.take(np.ascontiguousarray(K[:, 2, j]), a[shell]) for j in range(4)]]
        (za,) = _apply_rows(col, x[shell], y[shell], z[shell])          # mid -> azimuth frame
        in_band[shell] = (za <= -lo) & (za >= -hi)
        col = [[np.take(np.ascontiguousarray(K[:, i, j]), a) for j in range(4)] for i in (0, 1)]
        x, y = _apply_rows(col, x, y, z)
    r = range_bin(x, y, RADAR_RESOLUTION_M)
    ok = r < N_BINS
    if in_band is not None:
        ok &= in_band
    ok = np.flatnonzero(ok)                                   # one compress for both tests
    a = azimuth_index(x[ok], y[ok], azimuths).astype(np.intp)
    cell = a * N_BINS + r[ok]
    label, count = resolve_cells(cell, cls[ok], A * N_BINS, resolve, rng, unlabelled)
    return _supported(label.reshape(A, N_BINS), count.reshape(A, N_BINS), x[ok], y[ok], cell, cls[ok],
                      azimuths, centre_support)


def _supported(label, count, x, y, cell, cls, azimuths, centre_support):
    """``label``, ``count`` with ``centre_support`` applied (None: as they are)."""
    if centre_support is None:
        return label, count
    hits = centre_hits(x, y, cell, cls, azimuths, float(centre_support[0]), label.size)
    return centre_supported(label, count, hits, int(centre_support[1])), count


def _bin_fast(q: np.ndarray, cls: np.ndarray, azimuths: np.ndarray, K: np.ndarray | None,
              lo: float, hi: float, slack: float, rng: np.random.Generator, resolve: str,
              unlabelled: str, centre_support: tuple[float, int] | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """The rest of ``accumulate_points`` with kernels for the per-point passes (azimuth pose,
    exact band; range bin; compress; resolve), each branch-free where it can be so that it
    vectorises; arctan2 stays numpy's (its SIMD float32 arctan2 is the reference's bits)."""
    A = azimuths.size
    x, y, z = q
    n = x.size
    # the per-point temporaries on this thread's scratch (``geometry.scratch``): fresh ones
    # faulted their pages in again every radar scan; none of them leaves this function
    cls = _copy_to(scratch("bin.cls", n, np.uint8), cls)        # compressed in place below
    x2, y2, keep = scratch("bin.x", n, np.float32), scratch("bin.y", n, np.float32), scratch("bin.keep", n, bool)
    if K is not None and n:
        a = fast_azimuth_index(x, y, azimuths, out=scratch("bin.a", n, np.int32))
        # the same float32 thresholds as the reference's comparisons with Python floats
        azimuth_move_kernel(x, y, z, a, K.astype(np.float32), np.float32(-lo - slack),
                            np.float32(-hi + slack), np.float32(-lo), np.float32(-hi), x2, y2, keep)
    else:
        _copy_to(x2, x)
        _copy_to(y2, y)
        keep.fill(True)
    r = scratch("bin.r", n, np.int32)
    range_bin_kernel(x2, y2, np.float32(1.0 / RADAR_RESOLUTION_M), N_BINS, keep, r)
    k = keep_kernel(keep, x2, y2, cls, r)
    cell = fast_cells(x2[:k], y2[:k], r[:k], azimuths, N_BINS, out=scratch("bin.cell", k, np.int64))
    label, count = resolve_cells_fast(cell, cls[:k], A * N_BINS, resolve, rng, unlabelled)
    return _supported(label.reshape(A, N_BINS), count.reshape(A, N_BINS), x2[:k], y2[:k], cell, cls[:k],
                      azimuths, centre_support)


def _copy_to(out: np.ndarray, a: np.ndarray) -> np.ndarray:
    """``out`` holding a copy of ``a`` (cast to out's dtype as np.array(a, dtype) does)."""
    np.copyto(out, a, casting="unsafe")
    return out


def free_space_labels(label: np.ndarray, count: np.ndarray, rays: list, azimuths: np.ndarray,
                      T_mid: np.ndarray, az_poses: np.ndarray | None, band: tuple[float, float],
                      free_band: tuple[float, float], margin: float, min_range: float,
                      shadow: tuple[int, int] = (0, 0)) -> np.ndarray:
    """The grid with observed free space: cells with labelled points as they are (``label``,
    ``count`` from ``accumulate_points`` with unlabelled="ignore"); the others Empty where a
    ray of ``rays`` (freespace.RayScan) crossed the band, ignore elsewhere. T_mid, az_poses:
    as for ``accumulate_points`` (frame F = world minus the sequence origin); shadow: (range
    bins, azimuths) behind object cells that stay ignore (``freespace.compose``)."""
    K = None if az_poses is None else mid_to_azimuth(T_mid, az_poses)
    diff, blocked = freespace.carve(rays, T_mid, K, azimuths, band, free_band, margin, min_range,
                                    label.shape[1])
    return freespace.compose(label, count, diff, blocked, *shadow)
