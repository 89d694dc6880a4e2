"""Realistic weak-label noise for the oracle segmenter (synthetic drives only).

A real Cityscapes network errs in four ways, each reproduced here on the simulator's true
trainId image, seeded: thin objects bleed into their surroundings (boundary bloat), labels
along object edges are unreliable (edge noise), whole objects get a confusable class (class
swaps, oracle_swaps.py), and small or thin objects are lost into the class behind them
(erasure, oracle_erase.py). All operations are numpy/OpenCV passes over the image, or
over the bounding box of the pixels that can change (same result, less work), with numba
kernels where those are faster (RSS_NUMBA; the same pixels and random draws).
"""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.classes import TRAIN_ID

from pipeline.numba_kernels import jit, use_kernels

from ._words import load8
from .oracle_erase import erase_objects
from .oracle_swaps import padded_box, swap_objects

# Thin structures that a network's coarse output stride tends to fatten.
THIN_CLASSES: tuple[int, ...] = tuple(TRAIN_ID[n] for n in (
    "pole", "traffic light", "traffic sign", "person", "rider", "bicycle", "motorcycle"))

_THIN_CODE = np.zeros(256, np.uint8)
_THIN_CODE[list(THIN_CLASSES)] = np.arange(1, len(THIN_CLASSES) + 1)
_THIN_FROM_CODE = np.zeros(len(THIN_CLASSES) + 1, np.uint8)
_THIN_FROM_CODE[1:] = THIN_CLASSES
_THIN_FROM_CODE_LUT = np.zeros(256, np.uint8)    # cv2.LUT wants 256 entries
_THIN_FROM_CODE_LUT[:len(_THIN_FROM_CODE)] = _THIN_FROM_CODE


def bloat_thin(label: np.ndarray, px: int, *, inplace: bool = False,
               kernel: bool | None = None) -> np.ndarray:
    """Grow each thin class by ``px`` pixels into the surrounding (non-thin) pixels (one
    grey-level dilation of the thin classes' codes: where two thin classes compete, the one
    listed later in THIN_CLASSES wins).

    Only the bounding box of the thin pixels, grown by ``px``, can change: the dilation runs
    there (outside it every code is 0, so cropping changes no maximum). ``inplace`` writes
    into ``label`` (the codes are read before any write) instead of a copy. ``kernel``
    (default RSS_NUMBA) finds the box by one vectorised numba pass and codes only the box
    (instead of cv2.LUT and boundingRect over the whole image)."""
    if px <= 0:
        return label
    if use_kernels(kernel) and label.ndim == 2 and label.flags.c_contiguous and label.size:
        x, y, w, h = _thin_rect(label)
        if w == 0 or h == 0:
            return label
        rows, cols = padded_box(x, y, w, h, px, *label.shape)
        sub = cv2.LUT(label[rows, cols], _THIN_CODE)
    else:
        code = cv2.LUT(label, _THIN_CODE)         # 0 = not thin, i + 1 = THIN_CLASSES[i]
        x, y, w, h = cv2.boundingRect(code)       # box of the non-zero codes
        if w == 0 or h == 0:
            return label
        rows, cols = padded_box(x, y, w, h, px, *label.shape)
        sub = code[rows, cols]
    kernel_ = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    grown = cv2.dilate(sub, kernel_)
    out = label if inplace else label.copy()
    if use_kernels(kernel):
        _take_grown(out[rows, cols], sub, grown, _THIN_FROM_CODE_LUT)
        return out
    take = (sub == 0) & (grown != 0)              # non-thin pixels a thin class reaches
    np.copyto(out[rows, cols], cv2.LUT(grown, _THIN_FROM_CODE_LUT), where=take)
    return out


@jit
def _take_grown(box, sub, grown, from_code) -> None:
    """box = from_code[grown] where sub == 0 and grown != 0 (the non-thin pixels a thin class
    reaches), in one pass."""
    H, W = sub.shape
    for i in range(H):
        for j in range(W):
            g = grown[i, j]
            if g != 0 and sub[i, j] == 0:
                box[i, j] = from_code[g]


_THIN_RANGES = tuple(sorted(THIN_CLASSES))
assert _THIN_RANGES == (5, 6, 7, 11, 12, 17, 18), "update _is_thin for the new THIN_CLASSES"


@jit
def _is_thin(v) -> int:
    """1 if v (0..255) is in THIN_CLASSES (5-7, 11-12, 17-18), else 0: wrapped differences
    and comparisons only, so the compiler vectorises the row scans."""
    return (((v - 5) & 0xFF) <= 2) | (((v - 11) & 0xFF) <= 1) | (((v - 17) & 0xFF) <= 1)


_ONES = np.uint64(0x0101010101010101)
_LOW7 = np.uint64(0x7F7F7F7F7F7F7F7F)
_HIGH = np.uint64(0x8080808080808080)


@jit
def _has_between(x, m, n):
    """Non-zero if a byte of the word x is in (m, n) (0 <= m <= 127, n <= 128; exact, from
    the bit-twiddling "hasbetween")."""
    low = x & _LOW7
    return ((_ONES * np.uint64(127 + n) - low) & ~x & (low + _ONES * np.uint64(127 - m))) & _HIGH


@jit
def _maybe_thin(x):
    return _has_between(x, 4, 8) | _has_between(x, 10, 13) | _has_between(x, 16, 19)


@jit
def _thin_rect(label):
    """cv2.boundingRect of the thin pixels: (x, y, w, h), zeros when there are none. Rows go
    8 bytes at a time (a word with no byte in 5-7, 11-12, 17-18 is skipped), bytes of the
    other words one by one."""
    H, W = label.shape
    flat = label.ravel()
    x0, y0, x1, y1 = W, H, -1, -1
    for i in range(H):
        r = i * W
        first, last = -1, -1
        j = 0
        while j < W:
            if j + 8 <= W and _maybe_thin(load8(flat, r + j)) == 0:
                j += 8
                continue
            stop = min(j + 8, W)
            while j < stop:
                if _is_thin(np.int32(flat[r + j])):
                    if first < 0:
                        first = j
                    last = j
                j += 1
        if first >= 0:
            y0 = min(y0, i)
            y1 = i
            x0 = min(x0, first)
            x1 = max(x1, last)
    if y1 < 0:
        return 0, 0, 0, 0
    return x0, y0, x1 - x0 + 1, y1 - y0 + 1


_NEIGHBOURS = np.array([(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)])
_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


def boundary_points(label: np.ndarray, *, kernel: bool | None = None) -> np.ndarray:
    """(N, 2) int32 (row, col) of the pixels with a 4-neighbour of another label, in row-major
    order (that of np.nonzero). A 4-neighbour differs <=> max != min over the cross, i.e. the
    morphological gradient is non-zero; cv2.findNonZero lists those ~8x faster than numpy.
    ``kernel`` (default RSS_NUMBA): one numba pass instead, 8 pixels per step where a row and
    its neighbours are uniform (same points)."""
    if use_kernels(kernel) and label.ndim == 2 and label.shape[1] >= 10:
        lab = np.ascontiguousarray(label, dtype=np.uint8)
        out = np.empty((lab.size if lab.size < 1 << 16 else max(1 << 16, lab.size // 8), 2), np.int32)
        n = _boundary_kernel(lab.ravel(), lab.shape[0], lab.shape[1], out)
        while n < 0:                                  # more points than room: grow and redo
            out = np.empty((out.shape[0] * 4 if out.shape[0] * 4 < lab.size else lab.size, 2), np.int32)
            n = _boundary_kernel(lab.ravel(), lab.shape[0], lab.shape[1], out)
        return out[:n]
    grad = cv2.morphologyEx(label, cv2.MORPH_GRADIENT, _CROSS, borderType=cv2.BORDER_REPLICATE)
    pts = cv2.findNonZero(grad)                   # (N, 1, 2) as (x, y), rows in order; None if N = 0
    if pts is None:
        return np.zeros((0, 2), np.int32)
    return pts.reshape(-1, 2)[:, ::-1]


@jit
def _is_boundary(flat, H, W, i, j) -> bool:
    p = i * W + j
    v = flat[p]
    return ((j > 0 and flat[p - 1] != v) or (j < W - 1 and flat[p + 1] != v)
            or (i > 0 and flat[p - W] != v) or (i < H - 1 and flat[p + W] != v))


@jit
def _boundary_kernel(flat, H, W, out) -> int:
    """Row-major (row, col) of the boundary pixels of the H x W map ``flat`` into ``out``;
    their number, or -1 if ``out`` is too short. Columns 1 .. W-9 go 8 at a time: the 8 pixels,
    their left / right shifts and the rows above / below compared as 8-byte words (replicated
    border: a missing row compares with itself)."""
    n = 0
    cap = out.shape[0]
    for i in range(H):
        r = i * W
        up = r - W if i > 0 else r
        dn = r + W if i < H - 1 else r
        j = 0
        while j < W:
            if 1 <= j and j + 9 <= W:
                x = load8(flat, r + j)
                if (x == load8(flat, r + j - 1) and x == load8(flat, r + j + 1)
                        and x == load8(flat, up + j) and x == load8(flat, dn + j)):
                    j += 8
                    continue
                stop = j + 8
            else:
                stop = j + 1
            while j < stop:
                if _is_boundary(flat, H, W, i, j):
                    if n == cap:
                        return -1
                    out[n, 0] = i
                    out[n, 1] = j
                    n += 1
                j += 1
    return n


def edge_noise(label: np.ndarray, fraction: float, rng: np.random.Generator, *,
               inplace: bool = False, kernel: bool | None = None) -> np.ndarray:
    """A ``fraction`` of boundary pixels (a 4-neighbour with another label) take the label of
    a random 8-neighbour (which may differ or not, as blur would). ``inplace`` writes into
    ``label`` (all neighbour labels are gathered before the first write) instead of a copy.
    ``kernel`` (default RSS_NUMBA): boundary pixels, the gather and the writes by numba
    (the same draws: rng.random per boundary pixel, then one neighbour per flipped pixel)."""
    if fraction <= 0:
        return label
    H, W = label.shape
    fast = use_kernels(kernel) and label.flags.c_contiguous
    rc = boundary_points(label, kernel=kernel)
    flip = rng.random(len(rc)) < fraction
    if fast:
        nb = rng.integers(0, len(_NEIGHBOURS), int(np.count_nonzero(flip)))
        out = label if inplace else label.copy()
        _flip_to_neighbours(out, rc, flip, nb, _NEIGHBOURS)
        return out
    r, c = rc[flip, 0], rc[flip, 1]
    d = _NEIGHBOURS[rng.integers(0, len(_NEIGHBOURS), r.size)]
    new = label[np.clip(r + d[:, 0], 0, H - 1), np.clip(c + d[:, 1], 0, W - 1)]
    out = label if inplace else label.copy()
    out[r, c] = new
    return out


@jit
def _flip_to_neighbours(label, rc, flip, nb, offsets) -> None:
    """label[r, c] = label[r + dr, c + dc] (clipped) for the flipped points, in order, with
    every neighbour read before the first write (as the numpy gather-then-scatter does)."""
    H, W = label.shape
    k = 0
    new = np.empty(nb.size, np.uint8)
    for i in range(flip.size):
        if flip[i]:
            r = min(max(rc[i, 0] + offsets[nb[k], 0], 0), H - 1)
            c = min(max(rc[i, 1] + offsets[nb[k], 1], 0), W - 1)
            new[k] = label[r, c]
            k += 1
    k = 0
    for i in range(flip.size):
        if flip[i]:
            label[rc[i, 0], rc[i, 1]] = new[k]
            k += 1


def corrupt(label: np.ndarray, *, bloat_px: int, edge_fraction: float, swap_prob: float,
            rng: np.random.Generator, erase_prob: float = 0.0, erase_area_px: int = 0) -> np.ndarray:
    """Apply swaps, then erasure (oracle_erase.py), then bloat, then edge noise (the order a
    network's errors compound in). Returns a new array (``label`` is never written); erasure,
    bloat and edge noise work in place on the one copy. ``erase_prob`` 0 draws nothing, so the
    other noise is what it was before erasure existed (the same pixels, the same draws)."""
    out = swap_objects(label, swap_prob, rng)
    if out is label:
        out = label.copy()
    out = erase_objects(out, erase_prob, rng, area_px=erase_area_px, inplace=True)
    out = bloat_thin(out, bloat_px, inplace=True)
    return edge_noise(out, edge_fraction, rng, inplace=True)
