"""Split by location: the map is cut into squares, each square drawn into a split (seeded by
the square's index), so drives of the same route never put one place in two splits; samples
near a square of another split are dropped ("none") so neighbouring splits do not overlap."""

from __future__ import annotations

import math

import numpy as np

from pipeline.seeding import rng_for

SPLITS = ("train", "val", "test")


def square_split(seed: int, ix: int, iy: int, fractions: dict[str, float]) -> str:
    """The split of square (ix, iy): one seeded draw with the given fractions."""
    names = [k for k in fractions if fractions[k] > 0]
    p = np.array([float(fractions[k]) for k in names])
    if p.size == 0 or p.sum() <= 0:
        raise ValueError(f"split_fractions must have a positive entry, got {fractions}")
    u = rng_for(seed, "split", str(ix), str(iy)).random()
    k = int(np.searchsorted(np.cumsum(p / p.sum()), u, side="right"))
    return names[min(k, len(names) - 1)]


def assign_split(seed: int, x: float, y: float, region_m: float, fractions: dict[str, float],
                 padding_m: float, offset_m: float = 0.0) -> str:
    """Split of a sample at world (x, y): its square's split, or "none" when a square of
    another split lies within ``padding_m`` (distance to that square's nearest point).
    Squares are [offset + i*region, offset + (i+1)*region) on both axes."""
    x, y = x - offset_m, y - offset_m
    ix, iy = math.floor(x / region_m), math.floor(y / region_m)
    own = square_split(seed, ix, iy, fractions)
    if padding_m <= 0:
        return own
    reach = int(math.ceil(padding_m / region_m))
    for dx in range(-reach, reach + 1):
        for dy in range(-reach, reach + 1):
            if dx == 0 and dy == 0:
                continue
            jx, jy = ix + dx, iy + dy
            # distance from (x, y) to square (jx, jy) = [jx*r, (jx+1)*r) x [jy*r, (jy+1)*r)
            ddx = max(jx * region_m - x, 0.0, x - (jx + 1) * region_m)
            ddy = max(jy * region_m - y, 0.0, y - (jy + 1) * region_m)
            if math.hypot(ddx, ddy) < padding_m and square_split(seed, jx, jy, fractions) != own:
                return "none"
    return own
