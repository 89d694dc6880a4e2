"""Footprint labels: each Cartesian pixel from ALL the polar cells whose centre lies in it
(the cells' geometry: ``footprint.cell_pixels``).

Rule per pixel: any object cell (classes 1..6) -> an object class (several: ``vote`` takes
the one with most cells, ties to the lower class id; ``random`` draws one with probability
proportional to its cell count); else any Empty cell (0) -> Empty; else (only ignore cells,
255 or any value > 6) -> 255. Pixels that hold no cell centre (far out, where the azimuth
spacing exceeds the pixel) keep the caller's ``fallback`` (the nearest cell's value).

Kernels (unless ``RSS_NUMBA=0`` or ``kernels=False``; the numpy code is the reference, the
same bits, tested): ``footprint_labels`` marks Empty / ignore and collects the object cells in
one pass, then counts them per pixel in pixel order, so ``random`` draws the same numbers.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from pipeline.classes import EMPTY, IGNORE
from pipeline.numba_kernels import jit, use_kernels

from .footprint import CellPixels, unpadded

N_OBJECT = 6                  # object classes 1..6

Resolve = Literal["random", "vote"]


def footprint_labels(polar: np.ndarray, cells: CellPixels, fallback: np.ndarray, *,
                     resolve: Resolve = "vote",
                     rng: np.random.Generator | None = None,
                     kernels: bool | None = None) -> np.ndarray:
    """(W, W) uint8 labels of ``polar`` (A, B) uint8 by the footprint rule (module docstring).
    ``fallback``: the values of the pixels without a cell centre, in the order of
    ``cells.uncovered`` (e.g. their nearest cells' values). ``random`` needs ``rng``.
    ``kernels``: the passes over the cells by numba kernels (None: RSS_NUMBA); the same
    counts in the same pixel order, so the same draws and labels."""
    if resolve not in ("random", "vote"):
        raise ValueError(f"resolve must be 'random' or 'vote', got {resolve!r}")
    if resolve == "random" and rng is None:
        raise ValueError("resolve='random' needs a numpy Generator (rng)")
    polar = np.asarray(polar)
    if polar.dtype != np.uint8 or polar.ndim != 2 or polar.shape[0] != cells.pixel.shape[0]:
        raise ValueError(f"footprint_labels wants a uint8 polar grid with {cells.pixel.shape[0]} "
                         f"rows, got {polar.shape} {polar.dtype}")
    if polar.shape[1] < cells.n_bins:
        raise ValueError(f"polar grid has {polar.shape[1]} bins, the cells {cells.n_bins}")
    W = cells.width_px
    fallback = np.asarray(fallback)
    if fallback.shape != cells.uncovered.shape:
        raise ValueError(f"fallback must hold {cells.uncovered.size} values (the uncovered "
                         f"pixels), got shape {fallback.shape}")
    lab = polar[:, :cells.n_bins]
    if use_kernels(kernels):
        out = np.full(cells.count.size, IGNORE, np.uint8)
        slot = np.full(cells.count.size, -1, np.int32)
        obj = np.empty(lab.size, np.int32)
        n_obj, n_cells = _mark_cells_kernel(lab, cells.pixel, cells.inside, out, slot, obj)
        at = np.empty(n_obj, np.intp)
        counts = np.zeros((n_obj, N_OBJECT), np.int64)
        _count_objects_kernel(lab, cells.pixel, obj[:n_cells], slot, at, counts)
        if n_obj:
            out[at] = resolve_counts(counts, resolve, rng)
    else:
        pix = cells.pixel.ravel()
        out = _empty_or_ignore(lab, pix, cells)
        at, cls = _object_pixels(lab, pix, cells.inside, resolve, rng)
        out[at] = cls
    img = unpadded(out, W).copy()
    img.ravel()[cells.uncovered] = fallback
    return img


@jit
def _mark_cells_kernel(lab, pixel, inside, out, slot, obj):
    """Empty (in ``out``, else left 255) where a pixel holds a cell that is not ignore; slot 0
    where a grid pixel holds an object cell, whose flat cell index goes to ``obj``. Returns
    (how many such pixels, how many such cells)."""
    n_obj, n_cells = 0, 0
    nb = lab.shape[1]
    for a in range(lab.shape[0]):
        for b in range(nb):
            v = lab[a, b]
            if v <= N_OBJECT:
                p = pixel[a, b]
                out[p] = EMPTY
                if v >= 1 and inside[p]:
                    obj[n_cells] = a * nb + b
                    n_cells += 1
                    if slot[p] < 0:
                        slot[p] = 0
                        n_obj += 1
    return n_obj, n_cells


@jit
def _count_objects_kernel(lab, pixel, obj, slot, at, counts):
    """Rank the object pixels in pixel order (``at``: the padded pixel of each rank), then
    count the object cells ``obj`` per pixel and class into ``counts`` (n, 6), as
    ``_object_pixels``."""
    k = 0
    for p in range(slot.size):
        if slot[p] == 0:
            slot[p] = k
            at[k] = p
            k += 1
    nb = lab.shape[1]
    for c in obj:
        a, b = c // nb, c % nb
        counts[slot[pixel[a, b]], lab[a, b] - 1] += 1


def _empty_or_ignore(lab: np.ndarray, pix: np.ndarray, cells: CellPixels) -> np.ndarray:
    """Flat padded uint8: Empty where a pixel holds a cell that is not ignore (> 6), else 255.
    Right for every pixel without an object cell (objects overwrite the rest). Counts the
    rarer side: the ignore cells of a label grid, the kept cells of a mostly hidden truth."""
    ignored = lab > N_OBJECT
    n = np.count_nonzero(ignored)
    if n == 0:
        return cells.base.copy()
    if 2 * n <= ignored.size:
        n_ignored = np.bincount(pix[np.flatnonzero(ignored)], minlength=cells.count.size)
        out = cells.base.copy()
        out[cells.count == n_ignored] = IGNORE       # only ignore cells (or none: already 255)
        return out
    n_kept = np.bincount(pix[np.flatnonzero(lab <= N_OBJECT)], minlength=cells.count.size)
    return np.where(n_kept > 0, np.uint8(EMPTY), np.uint8(IGNORE))


def _object_pixels(lab: np.ndarray, pix: np.ndarray, inside: np.ndarray, resolve: Resolve,
                   rng: np.random.Generator | None) -> tuple[np.ndarray, np.ndarray]:
    """(padded pixel, class uint8) of every grid pixel holding object cells, resolved."""
    obj = np.flatnonzero((lab - np.uint8(1)) < N_OBJECT)      # 1..6; 0 wraps to 255
    at = pix[obj]
    keep = inside[at]
    at, cls = at[keep], lab.ravel()[obj[keep]]
    if at.size == 0:
        return at, cls
    pixels, which = _compact(at, inside.size)
    counts = np.bincount(which * N_OBJECT + (cls.astype(np.intp) - 1),
                         minlength=pixels.size * N_OBJECT).reshape(pixels.size, N_OBJECT)
    return pixels, resolve_counts(counts, resolve, rng)


def _compact(at: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(the distinct values of ``at`` sorted, the position of each entry among them), for
    values in [0, n): a mark and a rank table instead of a sort."""
    mark = np.zeros(n, bool)
    mark[at] = True
    pixels = np.flatnonzero(mark)
    rank = np.empty(n, np.intp)
    rank[pixels] = np.arange(pixels.size)
    return pixels, rank[at]


def resolve_counts(counts: np.ndarray, resolve: Resolve,
                   rng: np.random.Generator | None = None) -> np.ndarray:
    """One object class (1..6, uint8) per row of cell counts (n, 6), each row with at least one
    cell: ``vote`` the largest count (ties: lower class), ``random`` drawn in proportion to the
    counts (only rows with several classes draw, in row order)."""
    chosen = np.argmax(counts, axis=1)
    if resolve == "random":
        several = np.flatnonzero(np.count_nonzero(counts, axis=1) > 1)
        if several.size:
            cum = np.cumsum(counts[several], axis=1)
            u = rng.integers(0, cum[:, -1])
            chosen[several] = np.count_nonzero(cum <= u[:, None], axis=1)
    return (chosen + 1).astype(np.uint8)

