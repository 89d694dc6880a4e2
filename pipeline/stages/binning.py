"""Accumulate's array algorithms: one label per polar cell, and the per-point passes.

Resolving a cell by "one of its points with equal probability" (the paper) is the same
distribution as drawing a class with probability proportional to how many of the cell's
points carry it; we draw from the per-cell class counts (one bincount), which never sorts
or loops over points. Which cell a point falls in is geometry's
(``pipeline.geometry.polar.cells``).

The numpy functions are the reference; numba kernels (``*_kernel``, used by accumulate unless
``RSS_NUMBA=0``) do the per-point passes between numpy's vectorised functions. The kernels use
only float32 / float64 adds, multiplies and comparisons in the reference's order, so they give
the same grids bit for bit (tests compare them on random inputs).
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.classes import EMPTY, IGNORE, RADAR_CLASSES
from pipeline.geometry.scratch import scratch
from pipeline.numba_kernels import jit

N_CLASSES = len(RADAR_CLASSES)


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


def resolve_cells_fast(cell: np.ndarray, cls: np.ndarray, n_cells: int, rule: str,
                       rng: np.random.Generator, unlabelled: str) -> tuple[np.ndarray, np.ndarray]:
    """``resolve_cells`` by two kernel passes (count, then classes and the draw); the same
    random numbers in the same cell order, so the same grid."""
    if rule not in ("random", "vote"):
        raise ValueError(f"resolve must be 'random' or 'vote', got {rule!r}")
    if unlabelled not in ("empty", "ignore"):
        raise ValueError(f"unlabelled must be 'empty' or 'ignore', got {unlabelled!r}")
    cell = np.ascontiguousarray(cell)
    cls = np.ascontiguousarray(cls, np.uint8)
    words, index, occ = _count_buffers(n_cells)
    n_occ = _rank_kernel(cell, words, words.view(np.uint8), index, occ)
    u = rng.random(n_occ) if rule == "random" else np.zeros(0)
    label = np.full(n_cells, EMPTY if unlabelled == "empty" else IGNORE, np.uint8)
    count = np.zeros(n_cells, np.uint16)
    per = scratch("resolve.per", (n_occ, 8), np.int32)     # zeroed by the kernel; never leaves
    _resolve_kernel(cell, cls, index, occ[:n_occ], u, rule == "random", label, count, per)
    return label, count


_COUNT_BUFFERS: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _count_buffers(n_cells: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-process scratch for ``_rank_kernel``: occupancy flags as uint64 words (all zero
    between calls), the rank of each cell and the occupied cells (int32; only entries the
    kernel writes are read). Allocating and zeroing 6 MB per radar scan cost more than the
    ranking."""
    buf = _COUNT_BUFFERS.get(n_cells)
    if buf is None:
        buf = _COUNT_BUFFERS[n_cells] = (np.zeros(-(-n_cells // 8), np.uint64),
                                         np.empty(n_cells, np.int32), np.empty(n_cells, np.int32))
    return buf


@jit
def _rank_kernel(cell, words, flags, index, occ) -> int:
    """Marks the occupied cells (byte flags) and lists them in ascending order (the reference's
    order) in ``occ``, index[c] = rank + 1 at each; returns their number. The flags are read a
    word (8 cells) at a time, most of the grid being empty, and cleared again."""
    for c in cell:
        flags[c] = 1
    n = 0
    n_cells = index.size
    for w in range(words.size):
        if words[w] == 0:
            continue
        for c in range(8 * w, min(8 * w + 8, n_cells)):
            if flags[c]:
                flags[c] = 0
                occ[n] = c
                n += 1
                index[c] = n
    return n


@jit
def _resolve_kernel(cell, cls, index, occ, u, random, label, count, per) -> None:
    """Per occupied cell its class counts (column 7: any class >= 7, counted in the total as
    the reference's bincount does), then the label: random = how many cumulative class
    counts are <= u * n (the reference's comparison), vote = the first most frequent class.
    per: (occ.size, 8) int32 scratch for the counts, zeroed here."""
    per[:] = 0
    for i in range(cell.size):
        per[index[cell[i]] - 1, min(cls[i], 7)] += 1
    for j in range(occ.size):
        tot = 0
        for k in range(8):
            tot += per[j, k]
        if random:
            r = u[j] * tot
            cum, lab = 0, 0
            for k in range(7):
                cum += per[j, k]
                lab += cum <= r
        else:
            lab = 0
            for k in range(1, 7):
                if per[j, k] > per[j, lab]:
                    lab = k
        label[occ[j]] = lab
        count[occ[j]] = min(tot, 65535)


@jit
def band_keep_kernel(q, t, cls, zmax, zmin, beam, t2, out, out_cls, k) -> int:
    """Points q + t (q (3, n) float32 from the BLAS transform, t (3,) float32) with
    zmin <= z <= zmax (float32) and, if ``beam``, z^2 <= (x^2 + y^2) t2 in float64 (``in_beam``'s
    test on the same float32 values), appended to ``out`` (3, N) / ``out_cls`` from column k;
    returns the next free column (``point_gates.points_in_band``'s add, test and compress, then
    ``in_beam``'s, in one pass: half the band's points leave by the beam test, never written).
    Branch-free: every point is written at column k, which only a kept point advances (a third
    of the points are kept, in no predictable order: the branch's mispredictions made it 1.5x
    slower). ``out`` must hold a column past the last kept point, which it does: it has one
    per point given."""
    for i in range(q.shape[1]):
        z = q[2, i] + t[2]
        x = q[0, i] + t[0]
        y = q[1, i] + t[1]
        keep = (z <= zmax) & (z >= zmin)
        if beam:
            xd, yd, zd = np.float64(x), np.float64(y), np.float64(z)
            keep = keep & (zd * zd <= (xd * xd + yd * yd) * t2)
        out[0, k] = x
        out[1, k] = y
        out[2, k] = z
        out_cls[k] = cls[i]
        k += keep
    return k


@jit
def azimuth_move_kernel(x, y, z, a, K, zmax_sure, zmin_sure, zmax, zmin, x_out, y_out, in_band) -> None:
    """Each mid-frame point moved by its azimuth's K[a] (float32, applied as ``_apply_rows``:
    ((k0 x + k1 y) + k2 z) + k3); in_band: inside the sure band, or else its azimuth-frame
    height inside [zmin, zmax]."""
    for i in range(x.size):
        j = a[i]
        xi, yi, zi = x[i], y[i], z[i]
        ok = zi <= zmax_sure and zi >= zmin_sure
        if not ok:
            za = K[j, 2, 0] * xi + K[j, 2, 1] * yi + K[j, 2, 2] * zi + K[j, 2, 3]
            ok = za <= zmax and za >= zmin
        in_band[i] = ok
        x_out[i] = K[j, 0, 0] * xi + K[j, 0, 1] * yi + K[j, 0, 2] * zi + K[j, 0, 3]
        y_out[i] = K[j, 1, 0] * xi + K[j, 1, 1] * yi + K[j, 1, 2] * zi + K[j, 1, 3]


@jit
def range_bin_kernel(x, y, inv_res, n_bins, keep, r_out) -> None:
    """Range bins floor(hypot(x, y) * inv_res) (float32 product, as ``range_bin``) into r_out,
    and keep &= the bin lies in [0, n_bins). The float32 hypot is float32(sqrt(x^2 + y^2)) in
    float64, what numpy's (the C library's hypotf) gives: both squares and their sum are exact
    in float64. Branch-free, so it vectorises (0.6 ms for what numpy's scalar hypotf took 4)."""
    for i in range(x.size):
        xd, yd = np.float64(x[i]), np.float64(y[i])
        r = math.floor(np.float32(math.sqrt(xd * xd + yd * yd)) * inv_res)
        r_out[i] = r
        keep[i] = keep[i] & (r >= 0) & (r < n_bins)


@jit
def keep_kernel(keep, x, y, cls, r) -> int:
    """The points with ``keep`` compacted in place (x, y, cls, r); returns their count.
    Branch-free as ``band_keep_kernel``: point i is copied to k <= i whether kept or not (k's
    old point was already read), and only a kept one advances k; past the count the arrays
    hold leftovers."""
    k = 0
    for i in range(keep.size):
        x[k], y[k], cls[k], r[k] = x[i], y[i], cls[i], r[i]
        k += keep[i]
    return k


@jit
def height_group_kernel(world, cls_all, moving, want_moving, normal, offset, bucket_m):
    """One PointGroup's arrays (``point_groups.PointGroup.of_points``) straight from a fused
    scan's points: those with a radar class (cls_all != 255) that are moving (``moving[cls]``)
    or not as ``want_moving``, ordered by height bucket floor((p . normal + offset) / bucket_m),
    firing order within a bucket (a stable counting sort). world (N, 3) float32. Returns
    (xyz (3, n) float32, cls (n,) uint8, bucket (n,) int32). The height is a float64 dot
    product in a fixed order, so it may differ from numpy's BLAS product in the last bit: a
    point exactly at a bucket boundary may land one bucket off, which only moves where its
    band's slice starts looking (``band_slices`` has margin to spare), never which points bin."""
    n_all = cls_all.size
    b = np.empty(n_all, np.int64)
    sel = np.empty(n_all, np.int64)
    n = 0
    lo, hi = np.int64(0), np.int64(0)
    for i in range(n_all):
        c = cls_all[i]
        if c == 255 or moving[c] != want_moving:
            continue
        h = (np.float64(world[i, 0]) * normal[0] + np.float64(world[i, 1]) * normal[1]
             + np.float64(world[i, 2]) * normal[2]) + offset
        bi = np.int64(math.floor(h / bucket_m))
        if n == 0:
            lo, hi = bi, bi
        lo, hi = min(lo, bi), max(hi, bi)
        b[n], sel[n] = bi, i
        n += 1
    xyz = np.empty((3, n), np.float32)
    cls = np.empty(n, np.uint8)
    bucket = np.empty(n, np.int32)
    if n == 0:
        return xyz, cls, bucket
    if hi - lo > 4 * n + 4096:                      # far-flung heights: a comparison sort
        order = np.argsort(b[:n], kind="mergesort")
    else:
        start = np.zeros(hi - lo + 2, np.int64)
        for j in range(n):
            start[b[j] - lo + 1] += 1
        for k in range(1, start.size):
            start[k] += start[k - 1]
        order = np.empty(n, np.int64)
        for j in range(n):
            k = b[j] - lo
            order[start[k]] = j
            start[k] += 1
    for k in range(n):
        j = order[k]
        i = sel[j]
        xyz[0, k], xyz[1, k], xyz[2, k] = world[i, 0], world[i, 1], world[i, 2]
        cls[k] = cls_all[i]
        bucket[k] = b[j]
    return xyz, cls, bucket
