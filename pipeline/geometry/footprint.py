"""Footprint sampling's geometry: where every polar cell centre of a scan lands in the
Cartesian grid (``footprint_labels`` labels the pixels from it).

Nearest sampling gives each Cartesian pixel the one polar cell its centre falls in; a 0.5 m
pixel holds ~12 range bins (4.32 cm) of one or more azimuths, so a thin object labelled in a
few cells is lost in most of its pixels. Footprint sampling gives each pixel the label of ALL
polar cells whose centre falls inside it, each cell centre moved by its own azimuth's pose
T_target_radar(t_a) (planar: the centre lies in the radar plane, z = 0, so x, y of the moved
point use only the pose's top-left 2x2 block and translation; exact, no approximation).

Pixel of a point (x, y) in the target frame: row floor((R - x)/res + 0.5), column
floor((y + R)/res + 0.5) with R = (W - 1)/2 * res, the convention of ``polar.cartesian_grid``.
The geometry (the pixel of every cell centre within the grid's reach) depends only on the
scan's azimuths and poses: ``cell_pixels`` computes it once (float64, blocks of azimuth rows
as one BLAS product each) and ``footprint_labels`` serves every label grid of that scan.

Kernels (unless ``RSS_NUMBA=0`` or ``kernels=False``; the numpy code is the reference, the
same bits, tested): ``cell_pixels`` floors, clips and counts in one pass, its products by FMA
in the kernel where this BLAS rounds them so (``blas_is_fused``, else BLAS as before).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from pipeline.classes import EMPTY, IGNORE
from pipeline.numba_kernels import fma as _fma
from pipeline.numba_kernels import jit, jit_inline, use_kernels

_ROWS_PER_BLOCK = 16          # azimuth rows per BLAS product: the float64 buffers stay in cache


@dataclass(frozen=True)
class CellPixels:
    """Where the cell centres of one scan land: ``pixel`` (A, n_bins) int32 index into the
    padded (W + 2)^2 grid (its one-pixel border = outside the grid), ``count`` (W + 2)^2 int64
    cell centres per padded pixel, ``inside`` True on the W x W grid, ``uncovered`` the flat
    indices into the (W, W) image of the pixels that hold no cell centre, ``base`` (W + 2)^2
    uint8: Empty where a pixel holds a cell, else 255 (a grid with no object or ignore cell)."""

    pixel: np.ndarray
    count: np.ndarray
    inside: np.ndarray
    uncovered: np.ndarray
    base: np.ndarray
    width_px: int

    @property
    def n_bins(self) -> int:
        """Range bins per azimuth row that can reach the grid (the rest never land in it)."""
        return int(self.pixel.shape[1])


def _padded_inside(width_px: int) -> np.ndarray:
    """Flat bool mask of the padded (W + 2)^2 grid: True off the border."""
    m = np.zeros((width_px + 2, width_px + 2), bool)
    m[1:-1, 1:-1] = True
    return m.ravel()


def _ray_coefficients(azimuths: np.ndarray, azimuth_poses: np.ndarray | None,
                      resolution_m: float, width_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Per azimuth, padded (row, column) as affine functions of range: (A, 2) each, so that
    row_f = c[:, 0] + c[:, 1] * range (the floor is the padded row)."""
    res = float(resolution_m)
    half = (width_px - 1) / 2 * res + 1.5 * res       # R plus the half pixel plus the border
    c, s = np.cos(azimuths), np.sin(azimuths)
    if azimuth_poses is None:
        dx, dy, tx, ty = c, s, np.zeros_like(c), np.zeros_like(c)
    else:
        P = np.asarray(azimuth_poses, dtype=np.float64)
        dx = P[:, 0, 0] * c + P[:, 0, 1] * s
        dy = P[:, 1, 0] * c + P[:, 1, 1] * s
        tx, ty = P[:, 0, 3], P[:, 1, 3]
    rows = np.stack([(half - tx) / res, -dx / res], axis=1)
    cols = np.stack([(half + ty) / res, dy / res], axis=1)
    return rows, cols


def _reach_bins(azimuth_poses: np.ndarray | None, resolution_m: float, width_px: int,
                range_resolution_m: float, n_bins: int) -> int:
    """Range bins that can land in the grid: centres within the grid's half diagonal plus the
    largest planar translation of the poses (rotations keep ranges)."""
    half = (width_px / 2) * resolution_m
    shift = 0.0
    if azimuth_poses is not None:
        shift = float(np.hypot(azimuth_poses[:, 0, 3], azimuth_poses[:, 1, 3]).max())
    reach = np.sqrt(2.0) * half + shift
    return int(min(n_bins, np.ceil(reach / range_resolution_m) + 1))


def cell_pixels(azimuths: np.ndarray, resolution_m: float, width_px: int, *,
                azimuth_poses: np.ndarray | None = None, range_resolution_m: float,
                n_bins: int, kernels: bool | None = None) -> CellPixels:
    """The padded pixel of every cell centre (a, b) at range (b + 0.5) * range_resolution_m
    on azimuth a, moved by ``azimuth_poses[a]`` (None: identity). ``kernels``: the products,
    floor, clip and count by a numba kernel (the products with FMA where this BLAS rounds
    them so, ``blas_is_fused``, else by the same BLAS calls; None: RSS_NUMBA)."""
    azimuths = np.asarray(azimuths, dtype=np.float64)
    W = int(width_px)
    A = azimuths.size
    if azimuth_poses is not None:
        azimuth_poses = np.asarray(azimuth_poses, dtype=np.float64)
        if azimuth_poses.shape != (A, 4, 4):
            raise ValueError(f"azimuth_poses must be ({A}, 4, 4), got {azimuth_poses.shape}")
    nb = _reach_bins(azimuth_poses, float(resolution_m), W, float(range_resolution_m), int(n_bins))
    rows, cols = _ray_coefficients(azimuths, azimuth_poses, resolution_m, W)
    basis = np.stack([np.ones(nb), (np.arange(nb) + 0.5) * float(range_resolution_m)])
    safe = _safe_bins(azimuth_poses, float(resolution_m), W, float(range_resolution_m), nb)
    pixel = np.empty((A, nb), np.int32)
    k = _ROWS_PER_BLOCK
    coef, f, ints = np.empty((2 * k, 2)), np.empty((2 * k, nb)), np.empty((2 * k, nb), np.int32)
    fast = use_kernels(kernels)
    count = np.zeros((W + 2) ** 2, np.int64) if fast else None
    if fast and blas_is_fused():             # the products in the kernel, as BLAS rounds them
        _ray_pixels_kernel(rows, cols, basis[1], safe, W, pixel, count)
    else:
        for a0 in range(0, A, k):
            n = min(k, A - a0)
            if fast:
                coef[:n], coef[n:2 * n] = rows[a0:a0 + n], cols[a0:a0 + n]
                np.matmul(coef[:2 * n], basis, out=f[:2 * n])
                _block_pixels_kernel(f[:2 * n], safe, W, pixel[a0:a0 + n], count)
            else:
                _block_pixels(rows[a0:a0 + n], cols[a0:a0 + n], basis, W, safe, coef[:2 * n],
                              f[:2 * n], ints[:2 * n], pixel[a0:a0 + n])
    if not fast:
        count = _run_counts(pixel.ravel(), (W + 2) ** 2)
    fp = CellPixels(pixel=pixel, count=count, inside=_padded_inside(W),
                    uncovered=np.flatnonzero(unpadded(count, W) == 0),
                    base=np.where(count > 0, np.uint8(EMPTY), np.uint8(IGNORE)), width_px=W)
    for a in (fp.pixel, fp.count, fp.inside, fp.uncovered, fp.base):
        a.setflags(write=False)
    return fp


def _safe_bins(azimuth_poses: np.ndarray | None, resolution_m: float, width_px: int,
               range_resolution_m: float, nb: int) -> int:
    """Leading range bins whose moved centres surely lie in the padded grid (range plus the
    largest translation inside its half width, one bin to spare): they need no clipping."""
    shift = 0.0
    if azimuth_poses is not None:
        shift = float(np.hypot(azimuth_poses[:, 0, 3], azimuth_poses[:, 1, 3]).max())
    inner = (width_px / 2 + 1) * resolution_m - shift
    return int(np.clip(np.floor(inner / range_resolution_m - 0.5) - 1, 0, nb))


def _block_pixels(rows: np.ndarray, cols: np.ndarray, basis: np.ndarray, W: int, safe: int,
                  coef: np.ndarray, f: np.ndarray, ints: np.ndarray, out: np.ndarray) -> None:
    """Padded pixel index of a block of n azimuth rows into ``out`` (n, nb): one product gives
    the fractional rows and columns, the bins from ``safe`` on clipped to the border (0 and
    W + 1), floored by the cast (all values are >= 0 then)."""
    n = rows.shape[0]
    coef[:n], coef[n:] = rows, cols
    np.matmul(coef, basis, out=f)
    far = f[:, safe:]
    np.clip(far, 0.0, W + 1.0, out=far)
    np.copyto(ints, f, casting="unsafe")
    np.multiply(ints[:n], W + 2, out=out)
    out += ints[n:]


@jit
def _fused_products(coef, r, out):
    """out[i, b] = fma(coef[i, 1], r[b], coef[i, 0]): ``coef @ [1; r]`` as a BLAS with FMA
    computes it (the first term, times 1, is exact)."""
    for i in range(coef.shape[0]):
        for b in range(r.size):
            out[i, b] = _fma(coef[i, 1], r[b], coef[i, 0])


@jit_inline
def _padded_pixel(x, y, clip, hi, W):
    """Padded pixel index of the fractional (row, column) (x, y), clipped to the border (0 and
    ``hi`` = W + 1) when ``clip``, floored by the cast: ``_block_pixels`` for one cell."""
    if clip:
        x = min(max(x, 0.0), hi)
        y = min(max(y, 0.0), hi)
    return np.int32(x) * np.int32(W + 2) + np.int32(y)


@jit
def _ray_pixels_kernel(rows, cols, r, safe, W, out, count):
    """``_block_pixels_kernel`` of all azimuth rows with the products computed in place
    (``_fused_products``), no (2n, nb) buffer: where ``blas_is_fused``. Only the products
    differ from ``_block_pixels_kernel`` (FMA here, BLAS's there); the pixel step is the shared
    ``_padded_pixel``. The run count is written out in both kernels on purpose: as an inline
    helper returning (pixel, run) it made both 7x slower (cell_pixels 21 ms instead of 3)."""
    hi = W + 1.0
    for a in range(out.shape[0]):
        r0, r1, c0, c1 = rows[a, 0], rows[a, 1], cols[a, 0], cols[a, 1]
        last, run = -1, 0
        for b in range(out.shape[1]):
            p = _padded_pixel(_fma(r1, r[b], r0), _fma(c1, r[b], c0), b >= safe, hi, W)
            out[a, b] = p
            if p != last:                    # a ray stays ~10 bins in a pixel: count runs
                if run:
                    count[last] += run
                last, run = p, 0
            run += 1
        if run:
            count[last] += run


@lru_cache(maxsize=1)
def blas_is_fused() -> bool:
    """Whether this process's BLAS gives ``coef @ [1; r]`` as one FMA per entry (OpenBLAS and
    MKL on x86-64 with FMA), checked once on probes shaped as ``cell_pixels``' products,
    half of whose entries round differently without FMA. If not, ``cell_pixels`` keeps BLAS."""
    rng = np.random.default_rng(0)
    for n_rows, nb in ((2 * _ROWS_PER_BLOCK, 2690), (2 * _ROWS_PER_BLOCK, 3768), (8, 1001)):
        coef = np.stack([rng.uniform(-800, 800, n_rows), rng.uniform(-3, 3, n_rows)], axis=1)
        basis = np.stack([np.ones(nb), (np.arange(nb) + 0.5) * rng.uniform(0.01, 0.1)])
        fused = np.empty((n_rows, nb))
        _fused_products(coef, basis[1], fused)
        if not np.array_equal(coef @ basis, fused):
            return False
    return True


@jit
def _block_pixels_kernel(f, safe, W, out, count):
    """``_block_pixels`` from its product ``f`` (2n, nb), and each pixel's cell count added."""
    n = out.shape[0]
    hi = W + 1.0
    for r in range(n):
        last, run = -1, 0
        for b in range(f.shape[1]):
            p = _padded_pixel(f[r, b], f[n + r, b], b >= safe, hi, W)
            out[r, b] = p
            if p != last:                    # a ray stays ~10 bins in a pixel: count runs
                if run:
                    count[last] += run
                last, run = p, 0
            run += 1
        if run:
            count[last] += run


def _run_counts(pixel: np.ndarray, n: int) -> np.ndarray:
    """Cells per pixel (int64, n) of a flat pixel array that changes value only every ~10
    entries (a ray crosses a pixel in a run of bins): a bincount over the runs."""
    starts = np.flatnonzero(pixel[1:] != pixel[:-1]) + 1
    starts = np.concatenate([[0], starts])
    lengths = np.diff(np.append(starts, pixel.size))
    return np.bincount(pixel[starts], weights=lengths, minlength=n).astype(np.int64)


def unpadded(flat: np.ndarray, W: int) -> np.ndarray:
    """The (W, W) grid of a flat padded (W + 2)^2 array (a view)."""
    return flat.reshape(W + 2, W + 2)[1:-1, 1:-1]

