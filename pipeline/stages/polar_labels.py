"""The polar label grid file: accumulate writes it, stack and evaluate-labels read it.

One radar scan's label (400, 3768) uint8 radar class (255 ignore) and count (400, 3768) uint16
(points per cell, saturating), stored sparse: the cells points reached with their label and
count, and the labels of all other cells as runs along the flattened grid.
"""

from __future__ import annotations

import os

import numpy as np

from pipeline.classes import IGNORE
from pipeline.errors import FormatError
from pipeline.geometry.polar import N_AZIMUTHS, N_BINS

from ._io import read_npz, write_npz
from pipeline.numba_kernels import jit, use_kernels


def write_polar_labels(path: str | os.PathLike, label: np.ndarray, count: np.ndarray) -> None:
    """The polar grid as the stage's output, sparse: the cells that points reached (a few % of
    the 1.5M) with their label and count, and the labels of all other cells as runs along the
    flattened grid (start, label): free space makes long runs of Empty and of ignore, a cell
    with points does not break a run. Exact for any grid. The dense grids were 4.5 MB per
    scan, and writing and hashing them cost more than 10 % of the stage."""
    flat_l, flat_c = np.ascontiguousarray(label, np.uint8).ravel(), np.ascontiguousarray(count, np.uint16).ravel()
    cells, run_start, run_label = sparse_layout(flat_l, flat_c)
    write_npz(path, shape=np.array(label.shape, np.int64), run_start=run_start, run_label=run_label,
              cells=cells, cell_label=flat_l[cells], cell_count=flat_c[cells])


def sparse_layout(flat_label: np.ndarray, flat_count: np.ndarray, kernel: bool | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cells int32: the cells with points; run_start int32, run_label uint8: the runs of the
    labels of all other cells, a cell with points continuing the run before it, leading ones
    the first run). The kernel does it in one pass (numpy's nonzero on uint16 alone took 5 ms)."""
    if use_kernels(kernel):
        n = flat_label.size
        cells, start, lab = np.empty(n, np.int32), np.empty(n, np.int32), np.empty(n, np.uint8)
        n_cells, n_runs = _sparse_kernel(np.ascontiguousarray(flat_label), np.ascontiguousarray(flat_count),
                                         cells, start, lab)
        if n_runs == 0:
            return cells[:n_cells].copy(), np.zeros(1, np.int32), np.full(1, IGNORE, np.uint8)
        return cells[:n_cells].copy(), start[:n_runs].copy(), lab[:n_runs].copy()
    cells = np.flatnonzero(flat_count).astype(np.int32)
    bg = flat_count == 0
    if not bg.any():
        return cells, np.zeros(1, np.int32), np.full(1, IGNORE, np.uint8)
    last = np.where(bg, np.arange(bg.size), 0)
    np.maximum.accumulate(last, out=last)                       # the last cell without points
    filled = flat_label[last]
    if not bg[0]:
        filled[:np.argmax(bg)] = flat_label[np.argmax(bg)]
    start = np.flatnonzero(filled[1:] != filled[:-1]) + 1
    start = np.concatenate([[0], start]).astype(np.int32)
    return cells, start, filled[start]


@jit
def _sparse_kernel(flat_label, flat_count, cells, start, lab) -> tuple[int, int]:
    """Kernel twin of ``sparse_layout``: one pass."""
    n_cells, n_runs = 0, 0
    for i in range(flat_label.size):
        if flat_count[i] != 0:
            cells[n_cells] = i
            n_cells += 1
        else:
            v = flat_label[i]
            if n_runs == 0:
                start[0], lab[0], n_runs = 0, v, 1
            elif v != lab[n_runs - 1]:
                start[n_runs], lab[n_runs] = i, v
                n_runs += 1
    return n_cells, n_runs


def read_polar_labels(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(label (400, 3768) uint8, count (400, 3768) uint16) of an accumulate output;
    FormatError naming the file when it is not one. Also reads the earlier layout (one
    ``fill`` label for all cells without points)."""
    z = read_npz(path, ("shape", "cells", "cell_label", "cell_count") + _background_keys(path))
    shape = tuple(int(v) for v in np.asarray(z["shape"]).ravel())
    cells, lab, cnt = z["cells"], z["cell_label"], z["cell_count"]
    if shape != (N_AZIMUTHS, N_BINS):
        raise FormatError(path, f"polar label grid is {shape}, expected {(N_AZIMUTHS, N_BINS)}")
    if not (cells.ndim == lab.ndim == cnt.ndim == 1 and cells.size == lab.size == cnt.size):
        raise FormatError(path, f"cells / cell_label / cell_count differ in shape: "
                                f"{cells.shape}, {lab.shape}, {cnt.shape}")
    n = N_AZIMUTHS * N_BINS
    if cells.size and (cells.min() < 0 or cells.max() >= n):
        raise FormatError(path, "cell index outside the polar grid")
    if "fill" in z:
        label = np.full(n, np.asarray(z["fill"], np.uint8), np.uint8)
    else:
        start, rl = np.asarray(z["run_start"]).astype(np.int64), np.asarray(z["run_label"], np.uint8)
        if not (start.ndim == rl.ndim == 1 and start.size == rl.size and start.size >= 1
                and start[0] == 0 and (np.diff(start) > 0).all() and start[-1] < n):
            raise FormatError(path, "run_start must rise from 0 inside the polar grid, one run_label each")
        label = np.repeat(rl, np.diff(np.append(start, n)))
    count = np.zeros(n, np.uint16)
    label[cells] = lab
    count[cells] = cnt
    return label.reshape(shape), count.reshape(shape)


def _background_keys(path: str | os.PathLike) -> tuple[str, ...]:
    """The arrays holding the cells without points: runs, or (earlier layout) one fill."""
    try:
        with np.load(path, allow_pickle=False) as z:
            names = set(z.files)
    except (OSError, ValueError, EOFError):
        return ("run_start", "run_label")            # read_npz then names the file and the error
    return ("fill",) if "fill" in names and "run_start" not in names else ("run_start", "run_label")
