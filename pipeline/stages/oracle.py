"""Realistic weak-label noise for the oracle segmenter (synthetic drives only).

A real Cityscapes network errs in three ways, each reproduced here on the simulator's true
trainId image, seeded: thin objects bleed into their surroundings (boundary bloat), labels
along object edges are unreliable (edge noise), and whole objects get a confusable class
(class swaps). All operations are numpy/OpenCV passes over the image, or over the bounding
box of the pixels that can change (same result, less work).
"""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.classes import TRAIN_ID

# Thin structures that a network's coarse output stride tends to fatten.
THIN_CLASSES: tuple[int, ...] = tuple(TRAIN_ID[n] for n in (
    "pole", "traffic light", "traffic sign", "person", "rider", "bicycle", "motorcycle"))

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
_THIN_CODE = np.zeros(256, np.uint8)
_THIN_CODE[list(THIN_CLASSES)] = np.arange(1, len(THIN_CLASSES) + 1)
_THIN_FROM_CODE = np.zeros(len(THIN_CLASSES) + 1, np.uint8)
_THIN_FROM_CODE[1:] = THIN_CLASSES
_SWAP_GRID = 4          # objects are found on a 1/4-resolution grid (16x cheaper; tiny ones never swap)


_THIN_FROM_CODE_LUT = np.zeros(256, np.uint8)    # cv2.LUT wants 256 entries
_THIN_FROM_CODE_LUT[:len(_THIN_FROM_CODE)] = _THIN_FROM_CODE


def _padded_box(x: int, y: int, w: int, h: int, pad: int, H: int, W: int) -> tuple[slice, slice]:
    """Rows and columns of the box (x, y, w, h) grown by ``pad`` and clipped to an H x W image."""
    return slice(max(y - pad, 0), min(y + h + pad, H)), slice(max(x - pad, 0), min(x + w + pad, W))


def bloat_thin(label: np.ndarray, px: int, *, inplace: bool = False) -> np.ndarray:
    """Grow each thin class by ``px`` pixels into the surrounding (non-thin) pixels (one
    grey-level dilation of the thin classes' codes: where two thin classes compete, the one
    listed later in THIN_CLASSES wins).

    Only the bounding box of the thin pixels, grown by ``px``, can change: the dilation runs
    there (outside it every code is 0, so cropping changes no maximum). ``inplace`` writes
    into ``label`` (the codes are read before any write) instead of a copy."""
    if px <= 0:
        return label
    code = cv2.LUT(label, _THIN_CODE)             # 0 = not thin, i + 1 = THIN_CLASSES[i]
    x, y, w, h = cv2.boundingRect(code)           # box of the non-zero codes
    if w == 0 or h == 0:
        return label
    rows, cols = _padded_box(x, y, w, h, px, *label.shape)
    sub = code[rows, cols]
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    grown = cv2.dilate(sub, kernel)
    take = (sub == 0) & (grown != 0)              # non-thin pixels a thin class reaches
    out = label if inplace else label.copy()
    box = out[rows, cols]
    box[take] = cv2.LUT(grown, _THIN_FROM_CODE_LUT)[take]
    return out


_NEIGHBOURS = np.array([(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)])
_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


def boundary_points(label: np.ndarray) -> np.ndarray:
    """(N, 2) int32 (row, col) of the pixels with a 4-neighbour of another label, in row-major
    order (that of np.nonzero). A 4-neighbour differs <=> max != min over the cross, i.e. the
    morphological gradient is non-zero; cv2.findNonZero lists those ~8x faster than numpy."""
    grad = cv2.morphologyEx(label, cv2.MORPH_GRADIENT, _CROSS, borderType=cv2.BORDER_REPLICATE)
    pts = cv2.findNonZero(grad)                   # (N, 1, 2) as (x, y), rows in order; None if N = 0
    if pts is None:
        return np.zeros((0, 2), np.int32)
    return pts.reshape(-1, 2)[:, ::-1]


def edge_noise(label: np.ndarray, fraction: float, rng: np.random.Generator, *,
               inplace: bool = False) -> np.ndarray:
    """A ``fraction`` of boundary pixels (a 4-neighbour with another label) take the label of
    a random 8-neighbour (which may differ or not, as blur would). ``inplace`` writes into
    ``label`` (all neighbour labels are gathered before the first write) instead of a copy."""
    if fraction <= 0:
        return label
    H, W = label.shape
    rc = boundary_points(label)
    flip = rng.random(len(rc)) < fraction
    r, c = rc[flip, 0], rc[flip, 1]
    d = _NEIGHBOURS[rng.integers(0, len(_NEIGHBOURS), r.size)]
    new = label[np.clip(r + d[:, 0], 0, H - 1), np.clip(c + d[:, 1], 0, W - 1)]
    out = label if inplace else label.copy()
    out[r, c] = new
    return out


def _nearest_maps(small_shape: tuple[int, int], shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Source row of each output row and source column of each output column of
    cv2.resize(small, (W, H), INTER_NEAREST) (asked of cv2.resize itself, so exact)."""
    (h, w), (H, W) = small_shape, shape
    rows = cv2.resize(np.arange(h, dtype=np.int32)[:, None], (1, H), interpolation=cv2.INTER_NEAREST)
    cols = cv2.resize(np.arange(w, dtype=np.int32)[None, :], (W, 1), interpolation=cv2.INTER_NEAREST)
    return rows.reshape(H), cols.reshape(W)


def _swap_box(code_small: np.ndarray, rmap: np.ndarray, cmap: np.ndarray, pad: int,
              shape: tuple[int, int]) -> tuple[slice, slice]:
    """Full-resolution rows/cols holding every upsampled non-zero cell of ``code_small``,
    grown by ``pad`` (more than the dilation's reach) and clipped."""
    x, y, w, h = cv2.boundingRect(code_small)
    r0, r1 = np.searchsorted(rmap, [y, y + h])    # maps are non-decreasing
    c0, c1 = np.searchsorted(cmap, [x, x + w])
    return _padded_box(int(c0), int(r0), int(c1 - c0), int(r1 - r0), pad, *shape)


def swap_objects(label: np.ndarray, prob: float, rng: np.random.Generator) -> np.ndarray:
    """Each connected object of a swappable class takes a partner class with chance ``prob``.

    Objects are the 8-connected components of each class on a 1/4-resolution grid; a swapped
    component's full-resolution pixels of that class change (its upsampled footprint, grown by
    the grid step so the object's edges go with it). The upsampling and growth run only in the
    swapped components' box (plus a margin beyond the growth's reach): the same pixels change
    as with a full-image pass."""
    if prob <= 0:
        return label
    g = _SWAP_GRID
    small = np.ascontiguousarray(label[g // 2::g, g // 2::g])
    out = label.copy()
    present = np.bincount(small.ravel(), minlength=256) > 0
    maps = None
    for c, partners in _SWAP_ORDER:
        if not present[c]:
            continue
        n, comp = cv2.connectedComponents(cv2.compare(small, c, cv2.CMP_EQ), connectivity=8)
        if n <= 1:
            continue
        swap = rng.random(n) < prob
        partner = partners[rng.integers(0, len(partners), n)]
        swap[0] = False  # component 0 is the background
        if not swap.any():
            continue
        code_small = np.where(swap, partner + 1, 0).astype(np.uint8)[comp]   # 0 = keep
        if maps is None:
            maps = _nearest_maps(small.shape, label.shape)
        rows, cols = _swap_box(code_small, *maps, 2 * g, label.shape)
        code = code_small[np.ix_(maps[0][rows], maps[1][cols])]      # = the full resize, cropped
        code = cv2.dilate(code, np.ones((g + 1, g + 1), np.uint8))   # reach the object's edges
        sel = (code > 0) & (label[rows, cols] == c)
        out[rows, cols][sel] = code[sel] - 1
    return out


def corrupt(label: np.ndarray, *, bloat_px: int, edge_fraction: float, swap_prob: float,
            rng: np.random.Generator) -> np.ndarray:
    """Apply swaps, then bloat, then edge noise (the order a network's errors compound in).
    Returns a new array (``label`` is never written); bloat and edge noise work in place on
    the one copy."""
    out = swap_objects(label, swap_prob, rng)
    if out is label:
        out = label.copy()
    out = bloat_thin(out, bloat_px, inplace=True)
    return edge_noise(out, edge_fraction, rng, inplace=True)
