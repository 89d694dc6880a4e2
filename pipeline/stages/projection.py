"""Fuse's array algorithms: pixel lookup, z-buffer occlusion test, doubt (class-boundary mask,
borrowed-label test), multi-view label choice.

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


def near_other_class(label_map: np.ndarray, row: np.ndarray, col: np.ndarray,
                     radius: int) -> np.ndarray:
    """bool (N,): whether a pixel of another label lies within ``radius`` (Chebyshev) of pixel
    (row, col), inside the image. Where a segmentation errs (bloat, blur, a moving object's
    offset) is near such a boundary. Sparse: one (2r+1)^2-fold gather at the points' pixels,
    never a pass over the image (a LiDAR scan lights a few thousand of a camera's million
    pixels; a full dilate/erode per image cost more); clipping an offset into the image gives
    a pixel inside the same square, so the test is exact at the borders."""
    H, W = label_map.shape
    r = int(radius)
    if r <= 0:
        return np.zeros(row.size, dtype=bool)
    flat_map = label_map.reshape(-1)
    offs = np.arange(-r, r + 1)[:, None]
    rows = np.clip(row + offs, 0, H - 1) * W                  # (2r+1, N)
    cols = np.clip(col + offs, 0, W - 1)
    square = flat_map[rows[:, None, :] + cols[None, :, :]]     # (2r+1, 2r+1, N)
    return (square != flat_map[row * W + col]).any(axis=(0, 1))


def borrowed_label(row: np.ndarray, col: np.ndarray, depth: np.ndarray, labels: np.ndarray,
                   shape: tuple[int, int], block_px: int, tolerance_m: float,
                   tolerance_rel: float) -> np.ndarray:
    """Which points lie behind a nearer point whose pixel has the same label, close by in the
    image: their label belongs to that nearer surface (a wall behind a bloated pole, a facade
    the LiDAR sees over a car that the camera does not), not to them.

    "Close by" is the point's own block of ``block_px`` x ``block_px`` pixels and the 8 around
    it (a reach of block_px to 2*block_px - 1 pixels; wide enough to span the gap between
    LiDAR rings, where the z-buffer's few-pixel splat finds no occluder), and "behind" is by
    more than max(tolerance_m, tolerance_rel * depth) (a surface seen at a grazing angle
    recedes across the block). A point that borrowed its label sits where its pixel's class
    meets a nearer surface of the same class, i.e. at a depth boundary inside a class region.
    Sparse: one np.minimum.at into a per-(label, block) nearest depth, 9 gathers per point.
    """
    H, W = shape
    B = max(int(block_px), 1)
    if row.size == 0:
        return np.zeros(0, dtype=bool)
    hb, wb = -(-H // B) + 2, -(-W // B) + 2           # one empty block of padding all round
    present = np.bincount(labels, minlength=256) > 0
    plane = (np.cumsum(present) - 1).astype(np.int64)[labels]
    key = (plane * hb + row // B + 1) * wb + col // B + 1
    near = _block_buffer(int(present.sum()) * hb * wb)
    d = depth.astype(np.float32)
    try:
        np.minimum.at(near, key, d)
        nearest = near[key]
        for off in (-wb - 1, -wb, -wb + 1, -1, 1, wb - 1, wb, wb + 1):
            np.minimum(nearest, near[key + off], out=nearest)
    finally:
        near[key] = np.inf           # back to empty: only the touched blocks
    return d > nearest + np.maximum(np.float32(tolerance_m), np.float32(tolerance_rel) * d)


_BLOCK_BUFFER: list[np.ndarray] = [np.zeros(0, np.float32)]


def _block_buffer(n: int) -> np.ndarray:
    """The first n entries of a per-process all-inf float32 buffer, grown on demand and reused
    (a fresh fill per camera would cost more than the test; callers reset what they touch)."""
    if _BLOCK_BUFFER[0].size < n:
        _BLOCK_BUFFER[0] = np.full(max(n, 2 * _BLOCK_BUFFER[0].size), np.inf, dtype=np.float32)
    return _BLOCK_BUFFER[0][:n]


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
    if rule == "random":
        return _choose_random(candidates, has, rng)
    if rule != "vote":
        raise ValueError(f"multi_view must be 'random' or 'vote', got {rule!r}")
    n_has = has.sum(axis=1)
    agree = (candidates[:, :, None] == candidates[:, None, :]) & has[:, :, None] & has[:, None, :]
    score = np.where(has, agree.sum(axis=2), -1)
    cam = np.where(n_has > 0, np.argmax(score, axis=1), -1)
    label = np.full(N, NO_LABEL, dtype=np.uint8)
    ok = cam >= 0
    label[ok] = candidates[np.nonzero(ok)[0], cam[ok]]
    return label, cam.astype(np.int8)


def _choose_random(candidates: np.ndarray, has: np.ndarray, rng: np.random.Generator
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The k-th labelling camera of each point, k uniform in [0, n_has). One pass per camera
    column (C is 4) instead of cumsum/argmax along the short axis: 4x faster, same draws."""
    N, C = candidates.shape
    n_has = np.zeros(N, np.int64)
    for c in range(C):
        n_has += has[:, c]
    k = np.floor(rng.random(N) * n_has).astype(np.int64)
    label = np.full(N, NO_LABEL, dtype=np.uint8)
    cam = np.full(N, -1, dtype=np.int8)
    seen = np.zeros(N, np.int64)          # labelling cameras before c
    for c in range(C):
        h = has[:, c]
        sel = np.flatnonzero(h & (seen == k))
        cam[sel] = c
        label[sel] = candidates[sel, c]
        seen += h
    return label, cam
