"""Realistic weak-label noise for the oracle segmenter (synthetic drives only).

A real Cityscapes network errs in three ways, each reproduced here on the simulator's true
trainId image, seeded: thin objects bleed into their surroundings (boundary bloat), labels
along object edges are unreliable (edge noise), and whole objects get a confusable class
(class swaps). All operations are whole-image numpy/OpenCV passes.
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
_THIN_CODE = np.zeros(256, np.uint8)
_THIN_CODE[list(THIN_CLASSES)] = np.arange(1, len(THIN_CLASSES) + 1)
_THIN_FROM_CODE = np.zeros(len(THIN_CLASSES) + 1, np.uint8)
_THIN_FROM_CODE[1:] = THIN_CLASSES
_SWAP_GRID = 4          # objects are found on a 1/4-resolution grid (16x cheaper; tiny ones never swap)


def bloat_thin(label: np.ndarray, px: int) -> np.ndarray:
    """Grow each thin class by ``px`` pixels into the surrounding (non-thin) pixels (one
    grey-level dilation of the thin classes' codes: where two thin classes compete, the one
    listed later in THIN_CLASSES wins)."""
    if px <= 0:
        return label
    code = cv2.LUT(label, _THIN_CODE)             # 0 = not thin, i + 1 = THIN_CLASSES[i]
    if cv2.countNonZero(code) == 0:
        return label
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    grown = cv2.dilate(code, kernel).ravel()
    idx = np.flatnonzero(grown)                   # thin objects are small: work on these only
    idx = idx[code.ravel()[idx] == 0]
    out = label.copy()
    out.ravel()[idx] = _THIN_FROM_CODE[grown[idx]]
    return out


_NEIGHBOURS = np.array([(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)])


def edge_noise(label: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """A ``fraction`` of boundary pixels (a 4-neighbour with another label) take the label of
    a random 8-neighbour (which may differ or not, as blur would)."""
    if fraction <= 0:
        return label
    H, W = label.shape
    # a 4-neighbour differs  <=>  max != min over the cross (grey dilation vs erosion)
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    boundary = cv2.dilate(label, cross, borderType=cv2.BORDER_REPLICATE) != \
        cv2.erode(label, cross, borderType=cv2.BORDER_REPLICATE)
    r, c = np.nonzero(boundary)
    flip = rng.random(r.size) < fraction
    r, c = r[flip], c[flip]
    d = _NEIGHBOURS[rng.integers(0, len(_NEIGHBOURS), r.size)]
    out = label.copy()
    out[r, c] = label[np.clip(r + d[:, 0], 0, H - 1), np.clip(c + d[:, 1], 0, W - 1)]
    return out


def swap_objects(label: np.ndarray, prob: float, rng: np.random.Generator) -> np.ndarray:
    """Each connected object of a swappable class takes a partner class with chance ``prob``.

    Objects are the 8-connected components of each class on a 1/4-resolution grid; a swapped
    component's full-resolution pixels of that class change (its upsampled footprint, grown by
    the grid step so the object's edges go with it)."""
    if prob <= 0:
        return label
    g = _SWAP_GRID
    small = label[g // 2::g, g // 2::g]
    H, W = label.shape
    out = label.copy()
    present = np.unique(small)
    for c in sorted(_SWAPS):
        if c not in present:
            continue
        n, comp = cv2.connectedComponents((small == c).view(np.uint8), connectivity=8)
        if n <= 1:
            continue
        swap = rng.random(n) < prob
        partner = np.asarray(_SWAPS[c])[rng.integers(0, len(_SWAPS[c]), n)]
        swap[0] = False  # component 0 is the background
        if not swap.any():
            continue
        code_small = np.where(swap[comp], partner[comp] + 1, 0).astype(np.uint8)  # 0 = keep
        code = cv2.resize(code_small, (W, H), interpolation=cv2.INTER_NEAREST)
        code = cv2.dilate(code, np.ones((g + 1, g + 1), np.uint8))   # reach the object's edges
        sel = (code > 0) & (label == c)
        out[sel] = code[sel] - 1
    return out


def corrupt(label: np.ndarray, *, bloat_px: int, edge_fraction: float, swap_prob: float,
            rng: np.random.Generator) -> np.ndarray:
    """Apply swaps, then bloat, then edge noise (the order a network's errors compound in)."""
    out = swap_objects(label, swap_prob, rng)
    out = bloat_thin(out, bloat_px)
    return edge_noise(out, edge_fraction, rng)
