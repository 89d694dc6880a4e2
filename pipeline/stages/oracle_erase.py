"""Object erasure, the oracle segmenter's fourth kind of weak-label noise (oracle.py): a real
network at a coarse output stride loses small and thin objects into the class behind them
(a pole in front of a building comes out as building). Each connected object of an erasable
class is erased with a chance that falls with its area, seeded; its pixels then take the
label of the nearest pixel that is not erased (a pole against building and sky becomes
building below and sky above, as a network's prediction does).

Objects are the 8-connected components of each erasable class at full resolution (thin things
vanish on a coarser grid), found by one numba pass over row runs; one draw per object in the
raster order of its first pixel. The fill is a breadth-first search from the erased pixels'
4-neighbours inwards (city-block nearest; ties go to the neighbour found first). Numba only,
whatever RSS_NUMBA says (there is no numpy twin to switch to; the tests check the objects
against cv2's components and the fill against a shortest-path property).
"""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.classes import TRAIN_ID

from pipeline.numba_kernels import jit

from ._words import load8
from .oracle_swaps import _find, join_touching_runs

# What a network loses into its surroundings: thin structures and small objects. The
# surroundings themselves (road, sidewalk, building, vegetation, terrain, sky) and the large
# vehicles (which a network confuses with each other rather than loses: swaps) are never
# erased. Sidewalk and terrain erased alike with the thin classes fit the network worse
# (model/oracle_fit.py: 0.338 against 0.315 without them, at the nearest setting of each).
ERASE_CLASSES: tuple[int, ...] = tuple(TRAIN_ID[n] for n in (
    "wall", "fence", "pole", "traffic light", "traffic sign", "person", "rider", "bus", "train",
    "motorcycle", "bicycle"))


def erasable_table(classes: tuple[int, ...] = ERASE_CLASSES) -> np.ndarray:
    """uint8[256] for cv2.LUT: class + 1 for the classes whose objects can be erased, 0 for
    the others (so rows of kept classes are zero words, skipped 8 pixels at a time)."""
    table = np.zeros(256, np.uint8)
    idx = np.asarray(classes, np.int64)
    if idx.size and (idx.min() < 0 or idx.max() > 254):
        raise ValueError(f"erasable classes must be 0..254, got {sorted(classes)}")
    table[idx] = idx + 1
    return table


_ERASABLE = erasable_table()


@jit
def _scan_runs(code, row, start, end, cls, first) -> int:
    """The row runs (maximal same-code stretches) of non-zero ``code`` (erasable class + 1):
    row, start, end (exclusive), class, and each row's first run, written while they fit; the
    number of runs (more than ``row.size``: call again with room for them). Zero words are
    skipped 8 pixels at a time."""
    H, W = code.shape
    flat = code.ravel()
    cap = row.size
    n = 0
    for i in range(H):
        first[i] = n
        base = i * W
        j = 0
        while j < W:
            if j + 8 <= W and load8(flat, base + j) == 0:
                j += 8
                continue
            v = flat[base + j]
            k = j + 1
            while k < W and flat[base + k] == v:
                k += 1
            if v != 0:
                if n < cap:
                    row[n], start[n], end[n], cls[n] = i, j, k, v - 1
                n += 1
            j = k
    first[H] = n
    return n


def _runs(code: np.ndarray):
    """(row, start, end, class, first run of each row) of the erasable runs of ``code``."""
    H, W = code.shape
    cap = 1 << 14
    while True:
        row, start, end = (np.empty(cap, np.int32) for _ in range(3))
        cls, first = np.empty(cap, np.uint8), np.empty(H + 1, np.int64)
        n = _scan_runs(code, row, start, end, cls, first)
        if n <= cap:
            return row[:n], start[:n], end[:n], cls[:n], first
        cap = n


@jit
def _components(row, start, end, cls, first):
    """Component of each run (0, 1, ... in the raster order of the components' first pixels),
    and each component's area and class. Runs of one class that touch in consecutive rows
    (diagonals included: 8-connectivity) join by union-find; a root is its component's first run."""
    n = row.size
    parent = np.arange(n).astype(np.int64)
    join_touching_runs(first, start, end, cls, parent)
    comp = np.empty(n, np.int64)
    n_comp = 0
    for r in range(n):                                   # roots come before their runs
        root = _find(parent, r)
        if root == r:
            comp[r] = n_comp
            n_comp += 1
        else:
            comp[r] = comp[root]
    area = np.zeros(n_comp, np.int64)
    ccls = np.zeros(n_comp, np.uint8)
    for r in range(n):
        area[comp[r]] += end[r] - start[r]
        ccls[comp[r]] = cls[r]
    return comp, area, ccls


def objects(label: np.ndarray, erasable: np.ndarray = _ERASABLE):
    """The erasable objects of ``label`` (``erasable``: erasable_table's codes): (runs,
    component of each run, area and class of each component), runs as (row, start, end,
    class, first run of each row)."""
    code = cv2.LUT(np.ascontiguousarray(label, dtype=np.uint8), erasable)
    runs = _runs(code)
    comp, area, ccls = _components(*runs)
    return runs, comp, area, ccls


def erase_chance(area: np.ndarray, prob: float, area_px: int) -> np.ndarray:
    """Each object's chance of erasure: ``prob`` up to ``area_px`` pixels, prob * area_px / area
    above (at most prob * area_px pixels of an object erased on average: large objects stay).
    ``area_px`` 0: ``prob`` for every size."""
    a = np.asarray(area, np.float64)
    if area_px <= 0:
        return np.full(a.shape, float(prob))
    return prob * np.minimum(1.0, area_px / np.maximum(a, 1.0))


_DI, _DJ = (-1, 0, 0, 1), (0, -1, 1, 0)      # 4-neighbours: up, left, right, down


@jit
def _fill_erased(out, row, start, end, comp, erased) -> int:
    """Erased runs' pixels take the label of the nearest pixel that is not erased (4-neighbour
    breadth-first search from the erased region's border inwards); the number changed. Pixels
    no kept pixel reaches keep their label."""
    H, W = out.shape
    state = np.zeros((H, W), np.uint8)                   # 1 = erased, waiting; 2 = filled
    total = 0
    for r in range(row.size):
        if erased[comp[r]]:
            for j in range(start[r], end[r]):
                state[row[r], j] = 1
            total += end[r] - start[r]
    qi = np.empty(total, np.int32)
    qj = np.empty(total, np.int32)
    head, tail = 0, 0
    for r in range(row.size):                            # the border: a kept 4-neighbour
        if not erased[comp[r]]:
            continue
        i = row[r]
        for j in range(start[r], end[r]):
            for d in range(4):
                ni, nj = i + _DI[d], j + _DJ[d]
                if 0 <= ni < H and 0 <= nj < W and state[ni, nj] == 0:
                    out[i, j] = out[ni, nj]
                    state[i, j] = 2
                    qi[tail], qj[tail] = i, j
                    tail += 1
                    break
    while head < tail:
        i, j = qi[head], qj[head]
        head += 1
        for d in range(4):
            ni, nj = i + _DI[d], j + _DJ[d]
            if 0 <= ni < H and 0 <= nj < W and state[ni, nj] == 1:
                out[ni, nj] = out[i, j]
                state[ni, nj] = 2
                qi[tail], qj[tail] = ni, nj
                tail += 1
    return tail


def erase_objects(label: np.ndarray, prob: float, rng: np.random.Generator, *, area_px: int = 0,
                  erasable: np.ndarray = _ERASABLE, inplace: bool = False) -> np.ndarray:
    """Each object of an erasable class is erased with chance ``erase_chance(area, prob,
    area_px)`` and filled from its surroundings. ``prob`` 0 returns ``label`` itself and draws
    nothing (the oracle's other noise sees the same random stream as without erasure); else
    one rng.random per object. ``inplace`` writes into ``label`` instead of a copy."""
    if prob <= 0:
        return label
    runs, comp, area, _ = objects(label, erasable)
    if not area.size:
        return label
    erased = rng.random(area.size) < erase_chance(area, prob, area_px)
    if not erased.any():
        return label
    out = label if inplace else label.copy()
    row, start, end = runs[:3]
    _fill_erased(out, row, start, end, comp, erased)
    return out
