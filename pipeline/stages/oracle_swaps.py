"""Class swaps, the oracle segmenter's third kind of weak-label noise (oracle.py): a real
network gives whole objects a confusable class, so each connected object of a class in
SWAP_PAIRS takes its partner's class with some chance, seeded. Objects are found on a coarse
grid; the upsampling runs only where swapped objects lie (the same pixels as a full pass)."""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.classes import TRAIN_ID

from pipeline.numba_kernels import jit, use_kernels

# Confusable pairs; a swapped object takes its partner's class.
SWAP_PAIRS: tuple[tuple[str, str], ...] = (
    ("person", "rider"), ("car", "truck"), ("bus", "truck"), ("pole", "traffic sign"),
    ("building", "wall"), ("wall", "fence"), ("vegetation", "terrain"), ("road", "sidewalk"),
    ("bicycle", "motorcycle"),
)


def _swap_table() -> dict[int, list[int]]:
    table: dict[int, list[int]] = {}
    for a, b in SWAP_PAIRS:
        table.setdefault(TRAIN_ID[a], []).append(TRAIN_ID[b])
        table.setdefault(TRAIN_ID[b], []).append(TRAIN_ID[a])
    return table


_SWAPS = _swap_table()
_SWAP_ORDER = tuple((c, np.asarray(_SWAPS[c])) for c in sorted(_SWAPS))   # classes in draw order
_SWAP_GRID = 4          # objects are found on a 1/4-resolution grid (16x cheaper; tiny ones never swap)


def padded_box(x: int, y: int, w: int, h: int, pad: int, H: int, W: int) -> tuple[slice, slice]:
    """Rows and columns of the box (x, y, w, h) grown by ``pad`` and clipped to an H x W image."""
    return slice(max(y - pad, 0), min(y + h + pad, H)), slice(max(x - pad, 0), min(x + w + pad, W))


def _nearest_maps(small_shape: tuple[int, int], shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Source row of each output row and source column of each output column of
    cv2.resize(small, (W, H), INTER_NEAREST) (asked of cv2.resize itself, so exact)."""
    (h, w), (H, W) = small_shape, shape
    rows = cv2.resize(np.arange(h, dtype=np.int32)[:, None], (1, H), interpolation=cv2.INTER_NEAREST)
    cols = cv2.resize(np.arange(w, dtype=np.int32)[None, :], (W, 1), interpolation=cv2.INTER_NEAREST)
    return rows.reshape(H), cols.reshape(W)


def _swap_box(rect: tuple[int, int, int, int], rmap: np.ndarray, cmap: np.ndarray, pad: int,
              shape: tuple[int, int]) -> tuple[slice, slice]:
    """Full-resolution rows/cols holding every upsampled cell of the grid box ``rect``
    (x, y, w, h), grown by ``pad`` (more than the dilation's reach) and clipped."""
    x, y, w, h = rect
    r0, r1 = np.searchsorted(rmap, [y, y + h])    # maps are non-decreasing
    c0, c1 = np.searchsorted(cmap, [x, x + w])
    return padded_box(int(c0), int(r0), int(c1 - c0), int(r1 - r0), pad, *shape)


@jit
def _swapped_rect(comp, swap):
    """(x, y, w, h) of the grid cells whose component swaps (cv2.boundingRect of them)."""
    H, W = comp.shape
    x0, y0, x1, y1 = W, H, -1, -1
    for i in range(H):
        for j in range(W):
            if swap[comp[i, j]]:
                x0, x1 = min(x0, j), max(x1, j)
                y0, y1 = min(y0, i), max(y1, i)
    return x0, y0, x1 - x0 + 1, y1 - y0 + 1


def _swap_code(small: np.ndarray, c: int, swap: np.ndarray, partner: np.ndarray, maps,
               pad: int, shape: tuple[int, int]) -> tuple[slice, slice, np.ndarray]:
    """The box and the upsampled code (partner + 1 where a swapped component of class c lies,
    else 0) of the swapped components: cv2 labels the class, a kernel finds the swapped cells'
    box, and only the grid cells that reach the full-resolution box are looked up."""
    n, comp = _labels_of(small, c)
    if n != swap.size:
        raise AssertionError(f"component count {swap.size - 1} != cv2's {n - 1} (class {c})")
    rows, cols = _swap_box(_swapped_rect(comp, swap), *maps, pad, shape)
    rsrc, csrc = maps[0][rows], maps[1][cols]
    sr, sc = int(rsrc[0]), int(csrc[0])
    lut = np.where(swap, partner + 1, 0).astype(np.uint8)          # 0 = keep
    sub = lut[comp[sr:int(rsrc[-1]) + 1, sc:int(csrc[-1]) + 1]]
    return rows, cols, sub[np.ix_(rsrc - sr, csrc - sc)]             # = the full resize, cropped


@jit
def _find(parent, p):
    while parent[p] != p:
        parent[p] = parent[parent[p]]          # path halving
        p = parent[p]
    return p


@jit
def join_touching_runs(first, start, end, cls, parent) -> None:
    """Union-find over row runs (run r spans columns start[r]..end[r]-1 of its row, the runs of
    row i are first[i]..first[i+1]-1): each run joins the same-class runs of the row above that
    touch it, diagonals included (8-connectivity); a root is the smallest index of its set."""
    H = first.size - 1
    for i in range(1, H):
        a = first[i - 1]
        for r in range(first[i], first[i + 1]):
            while a < first[i] and end[a] < start[r]:    # ends left of column start - 1
                a += 1
            b = a
            while b < first[i] and start[b] <= end[r]:   # starts by column end (the diagonal)
                if cls[b] == cls[r]:
                    x, y = _find(parent, b), _find(parent, r)
                    if x != y:
                        parent[max(x, y)] = min(x, y)
                b += 1


@jit
def _component_counts(small, counts) -> None:
    """counts[c] += the number of 8-connected components of the pixels of class c. Rows are
    cut into runs of one class; a run joins (union-find) the same-class runs of the row above
    that touch it, diagonals included."""
    H, W = small.shape
    start = np.empty(H * W, np.int32)
    end = np.empty(H * W, np.int32)
    cls = np.empty(H * W, np.uint8)
    parent = np.empty(H * W, np.int32)
    first = np.empty(H + 1, np.int64)
    n = 0
    for i in range(H):
        first[i] = n
        j = 0
        while j < W:
            v = small[i, j]
            k = j + 1
            while k < W and small[i, k] == v:
                k += 1
            start[n], end[n], cls[n], parent[n] = j, k, v, n
            n += 1
            j = k
    first[H] = n
    join_touching_runs(first, start, end, cls, parent)
    for r in range(n):
        if parent[r] == r:
            counts[cls[r]] += 1


def _labels_of(small: np.ndarray, c: int) -> tuple[int, np.ndarray]:
    """cv2's 8-connected components of class c on the grid (the numbering the draws follow)."""
    return cv2.connectedComponents(cv2.compare(small, c, cv2.CMP_EQ), connectivity=8)


def swap_objects(label: np.ndarray, prob: float, rng: np.random.Generator, *,
                 kernel: bool | None = None) -> np.ndarray:
    """Each connected object of a swappable class takes a partner class with chance ``prob``.

    Objects are the 8-connected components of each class on a 1/4-resolution grid; a swapped
    component's full-resolution pixels of that class change (its upsampled footprint, grown by
    the grid step so the object's edges go with it). The upsampling and growth run only in the
    swapped components' box (plus a margin beyond the growth's reach): the same pixels change
    as with a full-image pass.

    The draws need only each class's number of components; ``kernel`` (default RSS_NUMBA)
    counts them for all classes in one numba pass, and cv2 labels a class's components only
    when one of them swaps (the same draws, the same labels)."""
    if prob <= 0:
        return label
    g = _SWAP_GRID
    small = np.ascontiguousarray(label[g // 2::g, g // 2::g])
    out = label.copy()
    counts = None
    if use_kernels(kernel):
        counts = np.zeros(256, np.int64)
        _component_counts(small, counts)
        present = counts > 0
    else:
        present = np.bincount(small.ravel(), minlength=256) > 0
    maps = None
    for c, partners in _SWAP_ORDER:
        if not present[c]:
            continue
        if counts is None:
            n, comp = _labels_of(small, c)
        else:
            n, comp = int(counts[c]) + 1, None         # + the background label 0
        if n <= 1:
            continue
        swap = rng.random(n) < prob
        partner = partners[rng.integers(0, len(partners), n)]
        swap[0] = False  # component 0 is the background
        if not swap.any():
            continue
        if maps is None:
            maps = _nearest_maps(small.shape, label.shape)
        if comp is None:
            rows, cols, code = _swap_code(small, c, swap, partner, maps, 2 * g, label.shape)
        else:
            code_small = np.where(swap, partner + 1, 0).astype(np.uint8)[comp]   # 0 = keep
            rows, cols = _swap_box(cv2.boundingRect(code_small), *maps, 2 * g, label.shape)
            code = code_small[np.ix_(maps[0][rows], maps[1][cols])]  # = the full resize, cropped
        code = cv2.dilate(code, np.ones((g + 1, g + 1), np.uint8))   # reach the object's edges
        sel = (code > 0) & (label[rows, cols] == c)
        np.copyto(out[rows, cols], code - 1, where=sel)
    return out
