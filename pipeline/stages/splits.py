"""Split by location. The map is cut into squares; every square holding samples of the dataset
goes to one split, so drives of the same route never put one place in two splits, and samples
within ``padding_m`` of a square of another split are dropped ("none") so that neighbouring
splits do not overlap (the paper's ~10 m padding).

Squares are assigned jointly over the whole dataset rather than by an independent draw each:
in a seeded random order, each square goes to the split furthest below its target share of
samples. An independent draw on a short drive (a handful of squares) often leaves a split empty;
this assignment fills every split whenever there are at least as many squares as splits, and
meets the fractions to within one square's samples. Adding a drive to a dataset may reassign
squares, which changes that dataset's fingerprint.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.seeding import rng_for

SPLITS = ("train", "val", "test")


def square_of(x: float, y: float, region_m: float, offset_m: float = 0.0) -> tuple[int, int]:
    """Index of the square [offset + i*region, offset + (i+1)*region) holding world (x, y)."""
    return math.floor((x - offset_m) / region_m), math.floor((y - offset_m) / region_m)


def balanced_square_splits(counts: dict[tuple[int, int], int], seed: int,
                           fractions: dict[str, float]) -> dict[tuple[int, int], str]:
    """Assign each square (with its sample count) to a split: squares in a seeded random order,
    each to the split with the largest deficit against ``fraction * total samples``."""
    names = [k for k in SPLITS if fractions.get(k, 0) > 0]
    if not names:
        raise ValueError(f"split_fractions must have a positive entry, got {fractions}")
    p = np.array([float(fractions[k]) for k in names])
    p = p / p.sum()
    total = float(sum(counts.values()))
    order = sorted(counts, key=lambda sq: (rng_for(seed, "split", str(sq[0]), str(sq[1])).random(), sq))
    have = np.zeros(len(names))
    out: dict[tuple[int, int], str] = {}
    for sq in order:
        k = int(np.argmax(p * total - have))            # ties: the earlier split in SPLITS
        out[sq] = names[k]
        have[k] += counts[sq]
    return out


def assign_splits(xy: np.ndarray, seed: int, region_m: float, fractions: dict[str, float],
                  padding_m: float, offset_m: float = 0.0) -> list[str]:
    """The split of every sample at world positions ``xy`` (N, 2): its square's split, or
    "none" when an assigned square of another split lies within ``padding_m``."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    squares = [square_of(x, y, region_m, offset_m) for x, y in xy]
    counts: dict[tuple[int, int], int] = {}
    for sq in squares:
        counts[sq] = counts.get(sq, 0) + 1
    split_of = balanced_square_splits(counts, seed, fractions)
    reach = int(math.ceil(padding_m / region_m)) if padding_m > 0 else 0
    out = []
    for (x, y), (ix, iy) in zip(xy, squares):
        own = split_of[(ix, iy)]
        lx, ly = x - offset_m, y - offset_m
        for dx in range(-reach, reach + 1):
            for dy in range(-reach, reach + 1):
                other = split_of.get((ix + dx, iy + dy))
                if other is None or other == own:
                    continue
                jx, jy = ix + dx, iy + dy
                ddx = max(jx * region_m - lx, 0.0, lx - (jx + 1) * region_m)
                ddy = max(jy * region_m - ly, 0.0, ly - (jy + 1) * region_m)
                if math.hypot(ddx, ddy) < padding_m:
                    own = "none"
                    break
            if own == "none":
                break
        out.append(own)
    return out
