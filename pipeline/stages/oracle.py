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


def bloat_thin(label: np.ndarray, px: int) -> np.ndarray:
    """Grow each thin class by ``px`` pixels into the surrounding (non-thin) pixels."""
    if px <= 0:
        return label
    out = label.copy()
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    thin_mask = np.isin(label, THIN_CLASSES)
    for c in THIN_CLASSES:
        m = label == c
        if not m.any():
            continue
        grown = cv2.dilate(m.view(np.uint8), kernel).astype(bool)
        out[grown & ~thin_mask] = c
    return out


_NEIGHBOURS = np.array([(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)])


def edge_noise(label: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """A ``fraction`` of boundary pixels (a 4-neighbour with another label) take the label of
    a random 8-neighbour (which may differ or not, as blur would)."""
    if fraction <= 0:
        return label
    H, W = label.shape
    pad = np.pad(label, 1, mode="edge")
    centre = pad[1:-1, 1:-1]
    boundary = ((pad[:-2, 1:-1] != centre) | (pad[2:, 1:-1] != centre)
                | (pad[1:-1, :-2] != centre) | (pad[1:-1, 2:] != centre))
    r, c = np.nonzero(boundary)
    flip = rng.random(r.size) < fraction
    r, c = r[flip], c[flip]
    d = _NEIGHBOURS[rng.integers(0, len(_NEIGHBOURS), r.size)]
    out = label.copy()
    out[r, c] = pad[r + 1 + d[:, 0], c + 1 + d[:, 1]]
    return out


def swap_objects(label: np.ndarray, prob: float, rng: np.random.Generator) -> np.ndarray:
    """Each connected object of a swappable class takes a partner class with chance ``prob``."""
    if prob <= 0:
        return label
    out = label.copy()
    for c in sorted(_SWAPS):
        m = label == c
        if not m.any():
            continue
        n, comp = cv2.connectedComponents(m.view(np.uint8), connectivity=8)
        if n <= 1:
            continue
        swap = rng.random(n) < prob
        partner = np.asarray(_SWAPS[c])[rng.integers(0, len(_SWAPS[c]), n)]
        swap[0] = False  # component 0 is the background
        if swap.any():
            sel = swap[comp] & m
            out[sel] = partner[comp[sel]].astype(np.uint8)
    return out


def corrupt(label: np.ndarray, *, bloat_px: int, edge_fraction: float, swap_prob: float,
            rng: np.random.Generator) -> np.ndarray:
    """Apply swaps, then bloat, then edge noise (the order a network's errors compound in)."""
    out = swap_objects(label, swap_prob, rng)
    out = bloat_thin(out, bloat_px)
    return edge_noise(out, edge_fraction, rng)
