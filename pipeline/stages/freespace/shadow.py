"""The final free-space grid (``compose``): labelled cells as they are, observed free cells
EMPTY unless blocked or in an object's shadow, the rest IGNORE (numpy reference and kernel)."""

from __future__ import annotations

import numpy as np

from pipeline.classes import EMPTY, IGNORE
from pipeline.numba_kernels import jit, use_kernels


def shadow_sources(label: np.ndarray, count: np.ndarray, blocked: np.ndarray) -> np.ndarray:
    """Cells that cast a shadow (``compose``): an object-labelled cell, or a blocked one."""
    obj = (count > 0) & (label != EMPTY) & (label != IGNORE)
    return obj | (blocked > 0)


def shadow_reference(src: np.ndarray, shadow_bins: int, shadow_azimuths: int) -> np.ndarray:
    """(A, B) bool: cells up to ``shadow_bins`` range bins beyond a source cell of ``src`` on
    the same azimuth or one up to ``shadow_azimuths`` away (azimuth wraps around)."""
    if shadow_bins <= 0:
        return np.zeros(src.shape, bool)
    near = src.copy()
    for d in range(1, shadow_azimuths + 1):
        near |= np.roll(src, d, axis=0) | np.roll(src, -d, axis=0)
    b = np.arange(src.shape[1])
    last = np.maximum.accumulate(np.where(near, b, -(1 << 30)), axis=1)
    return (b - last) <= shadow_bins


def compose_reference(label: np.ndarray, count: np.ndarray, diff: np.ndarray,
                      blocked: np.ndarray, shadow_bins: int = 0, shadow_azimuths: int = 0) -> np.ndarray:
    """The final grid: cells with labelled points keep their label; of the rest, a cell crossed
    by a ray, not blocked and not in an object's shadow is EMPTY, any other IGNORE."""
    free = (np.cumsum(diff[:-1], axis=0) > 0).T
    free &= ~shadow_reference(shadow_sources(label, count, blocked), shadow_bins, shadow_azimuths)
    out = np.where(count > 0, label, np.where(free & (blocked == 0), EMPTY, IGNORE))
    return out.astype(np.uint8)



@jit
def compose_kernel(label, count, diff, blocked, shadow_bins, shadow_azimuths, out) -> None:
    """Kernel twin of ``compose_reference``: per azimuth a running sum along range (the grids'
    rows read in order, diff's column strided: 2.5x faster than range-major here) and the
    range bin of the last shadow source on this or a neighbouring azimuth."""
    A, B = label.shape
    for a in range(A):
        run = 0
        last = -(1 << 30)
        for b in range(B):
            run += diff[b, a]
            if shadow_bins > 0:
                if shadow_azimuths == 0:
                    if blocked[a, b] > 0 or (count[a, b] > 0 and label[a, b] != EMPTY
                                             and label[a, b] != IGNORE):
                        last = b
                else:
                    for d in range(-shadow_azimuths, shadow_azimuths + 1):
                        r = (a + d) % A
                        if blocked[r, b] > 0 or (count[r, b] > 0 and label[r, b] != EMPTY
                                                 and label[r, b] != IGNORE):
                            last = b
                            break
            if count[a, b] > 0:
                out[a, b] = label[a, b]
            elif run > 0 and blocked[a, b] == 0 and b - last > shadow_bins:
                out[a, b] = EMPTY
            else:
                out[a, b] = IGNORE


def compose(label: np.ndarray, count: np.ndarray, diff: np.ndarray, blocked: np.ndarray,
            shadow_bins: int = 0, shadow_azimuths: int = 0, kernel: bool | None = None) -> np.ndarray:
    """Labelled cells as they are; the others EMPTY where observed free, else IGNORE.

    Shadow: a free cell up to ``shadow_bins`` beyond an object-labelled or blocked cell on its
    azimuth (or ``shadow_azimuths`` either side) stays IGNORE. The radar's echo of an object
    spans its depth behind the surface LiDAR hit, and rays from other positions, past the
    object's edge, carve cells there that the radar sees as object."""
    shadow_bins, shadow_azimuths = int(shadow_bins), int(shadow_azimuths)
    if not use_kernels(kernel):
        return compose_reference(label, count, diff, blocked, shadow_bins, shadow_azimuths)
    out = np.empty(label.shape, np.uint8)
    compose_kernel(np.ascontiguousarray(label), np.ascontiguousarray(count), diff, blocked,
                    shadow_bins, shadow_azimuths, out)
    return out
