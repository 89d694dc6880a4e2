"""Fuse's array algorithms: pixel lookup, z-buffer occlusion test, multi-view label choice.

Pixel convention (the SDK's Python plots, and the simulator's renderer): pixel column j is
centred at u = j, so a point falls in column ``floor(u + 0.5)`` (row likewise), clipped into
the image (``project`` accepts u up to W).
"""

from __future__ import annotations

import numpy as np

NO_LABEL = 255


def pixel_indices(uv: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) int64 of each projected point ``uv`` (N, 2) in an image of ``shape`` (H, W)."""
    H, W = shape
    col = np.clip(np.floor(uv[:, 0] + 0.5).astype(np.int64), 0, W - 1)
    row = np.clip(np.floor(uv[:, 1] + 0.5).astype(np.int64), 0, H - 1)
    return row, col


def zbuffer_visible(row: np.ndarray, col: np.ndarray, depth: np.ndarray, shape: tuple[int, int],
                    splat_px: int, tolerance_m: float) -> np.ndarray:
    """Which points are the nearest surface of their pixel neighbourhood.

    Each point's depth is splatted over a (2*splat_px + 1)^2 square; a point more than
    ``tolerance_m`` behind the nearest depth in that square around its own pixel is occluded.
    Vectorised and sparse: one np.minimum.at into the per-pixel nearest depth, then the
    neighbourhood minimum gathered at the points' own pixels only ((2s+1)^2 gathers of N),
    never a filter over the whole image.
    """
    H, W = shape
    zbuf = _depth_buffer(H * W)
    flat = row * W + col
    try:
        np.minimum.at(zbuf, flat, depth.astype(np.float32))
        nearest = zbuf[flat]
        s = int(splat_px)
        if s > 0:
            rows = [np.clip(row + d, 0, H - 1) * W for d in range(-s, s + 1)]
            cols = [np.clip(col + d, 0, W - 1) for d in range(-s, s + 1)]
            for r in rows:
                for c in cols:
                    np.minimum(nearest, zbuf[r + c], out=nearest)
    finally:
        zbuf[flat] = np.inf          # back to empty: only the touched pixels, never a full fill
    return depth <= nearest + tolerance_m


_DEPTH_BUFFERS: dict[int, np.ndarray] = {}


def _depth_buffer(n: int) -> np.ndarray:
    """A per-process all-inf float32 buffer of n pixels, reused (filling 1.2M pixels per camera
    per scan cost more than the z-buffer itself)."""
    buf = _DEPTH_BUFFERS.get(n)
    if buf is None:
        buf = _DEPTH_BUFFERS[n] = np.full(n, np.inf, dtype=np.float32)
    return buf


def choose_labels(candidates: np.ndarray, rule: str, rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray]:
    """One label per point from its cameras' labels.

    ``candidates`` (N, C) uint8: the label camera c gives point n (255 = none). ``random``
    picks one of the labelling cameras with equal probability (the paper); ``vote`` takes the
    label most cameras agree on (ties: the lowest camera index). Returns (label uint8 (N,),
    camera int8 (N,), -1 where no camera labels the point).
    """
    N, C = candidates.shape
    has = candidates != NO_LABEL
    n_has = has.sum(axis=1)
    if rule == "random":
        # the k-th labelling camera, k uniform in [0, n_has)
        k = np.floor(rng.random(N) * n_has).astype(np.int64)
        rank = np.cumsum(has, axis=1) - 1
        pick = has & (rank == k[:, None])
        cam = np.where(n_has > 0, np.argmax(pick, axis=1), -1)
    elif rule == "vote":
        agree = (candidates[:, :, None] == candidates[:, None, :]) & has[:, :, None] & has[:, None, :]
        score = np.where(has, agree.sum(axis=2), -1)
        cam = np.where(n_has > 0, np.argmax(score, axis=1), -1)
    else:
        raise ValueError(f"multi_view must be 'random' or 'vote', got {rule!r}")
    label = np.full(N, NO_LABEL, dtype=np.uint8)
    ok = cam >= 0
    label[ok] = candidates[np.nonzero(ok)[0], cam[ok]]
    return label, cam.astype(np.int8)
