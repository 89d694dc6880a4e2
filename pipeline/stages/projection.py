"""Fuse's array algorithms: pixel lookup, z-buffer occlusion test, doubt (class-boundary mask,
borrowed-label test), multi-view label choice.

Pixel convention (the SDK's Python plots, and the simulator's renderer): pixel column j is
centred at u = j, so a point falls in column ``floor(u + 0.5)`` (row likewise), clipped into
the image (``project`` accepts u up to W).
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.numba_kernels import jit, jit_inline, use_kernels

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


def choose_labels(candidates: np.ndarray, rule: str, rng: np.random.Generator,
                  kernel: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One label per point from its cameras' labels.

    ``candidates`` (N, C) uint8: the label camera c gives point n (255 = none). ``random``
    picks one of the labelling cameras with equal probability (the paper); ``vote`` takes the
    label most cameras agree on (ties: the lowest camera index). Returns (label uint8 (N,),
    camera int8 (N,), -1 where no camera labels the point). ``kernel``: ``random`` in one numba
    pass over the same draws (None = RSS_NUMBA, default on).
    """
    N, C = candidates.shape
    if rule == "random" and use_kernels(kernel):
        label, cam = np.empty(N, np.uint8), np.empty(N, np.int8)
        _choose_random_kernel(np.ascontiguousarray(candidates, np.uint8), rng.random(N), label, cam)
        return label, cam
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


@jit
def _choose_random_kernel(candidates, u, label, cam) -> None:
    """``_choose_random`` per point in one pass, from the same draws u (N,): the k-th labelling
    camera, k = floor(u * how many label it)."""
    N, C = candidates.shape
    for i in range(N):
        n = 0
        for c in range(C):
            n += candidates[i, c] != NO_LABEL
        k = np.int64(math.floor(u[i] * np.float64(n)))
        label[i], cam[i] = NO_LABEL, -1
        seen = 0
        for c in range(C):
            if candidates[i, c] != NO_LABEL:
                if seen == k:
                    label[i], cam[i] = candidates[i, c], c
                seen += 1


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


# ------------------------------------------------------------------ kernel
def signed_permutation(Ginv: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(axes int64 (3,), signs float64 (3,)) when the image-from-camera map ``Ginv`` (4x4) only
    permutes and negates axes (every camera model in use: G_camera_image swaps axes), so that
    row k of ``Ginv @ p`` is exactly signs[k] * p[axes[k]] (products with 0 and ±1 and sums with
    0 are exact in any order); else None (``label_points`` then projects with the model)."""
    G = np.asarray(Ginv, np.float64)
    R = G[:3, :3]
    if G.shape != (4, 4) or G[:3, 3].any() or not np.array_equal(G[3], [0.0, 0.0, 0.0, 1.0]):
        return None
    if not (np.isin(R, (-1.0, 0.0, 1.0)).all() and (np.abs(R).sum(axis=0) == 1).all()
            and (np.abs(R).sum(axis=1) == 1).all()):
        return None
    axes = np.abs(R).argmax(axis=1)
    return axes.astype(np.int64), R[np.arange(3), axes].astype(np.float64)


@jit
def camera_labels_kernel(p, axes, signs, intr, size, image, zbuffer, splat, tol, doubt_px, rel, boundary,
                         label_map, zbuf, block_buf, out) -> int:
    """``label_points`` after the world -> camera transform, for a signed-permutation model:
    project (``CameraModel.project``'s arithmetic: (f * x) / z + c), pixel (``pixel_indices``),
    z-buffer (``zbuffer_visible``), doubt (``borrowed_label``, ``near_other_class``) and the
    labels into ``out`` (N,) uint8, prefilled with NO_LABEL. intr: (fx, fy, cx, cy); size: the
    model's (W, H); image: the label map's (H, W); tol, rel float32. zbuf (H*W) and block_buf:
    all-inf float32 scratch, left all-inf. Returns 0; -1 (nothing written) on a non-finite point
    (the numpy path then decides what NaN does); or, nothing written, the size block_buf must
    have (call again with one that large)."""
    n = p.shape[0]
    for i in range(n):
        if not (np.isfinite(p[i, 0]) and np.isfinite(p[i, 1]) and np.isfinite(p[i, 2])):
            return -1
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    Wm, Hm = size[0], size[1]
    H, W = image[0], image[1]
    idx = np.empty(n, np.int64)
    row = np.empty(n, np.int64)
    col = np.empty(n, np.int64)
    depth = np.empty(n, np.float64)
    m = 0
    for i in range(n):
        x = signs[0] * p[i, axes[0]]
        y = signs[1] * p[i, axes[1]]
        z = signs[2] * p[i, axes[2]]
        if not z > 0:
            continue
        u = fx * x / z + cx
        v = fy * y / z + cy
        if u >= 0.5 and u <= Wm and v >= 0.5 and v <= Hm:
            idx[m] = i
            col[m] = min(max(np.int64(math.floor(u + 0.5)), 0), W - 1)
            row[m] = min(max(np.int64(math.floor(v + 0.5)), 0), H - 1)
            depth[m] = z
            m += 1
    keep = np.ones(m, np.bool_)
    if zbuffer:
        _zbuffer_pass(row[:m], col[:m], depth[:m], H, W, splat, tol, zbuf, keep)
    k = 0
    for j in range(m):
        if keep[j]:
            idx[k], row[k], col[k], depth[k] = idx[j], row[j], col[j], depth[j]
            k += 1
    labels = np.empty(k, np.uint8)
    for j in range(k):
        labels[j] = label_map[row[j], col[j]]
    ok = np.ones(k, np.bool_)
    if doubt_px > 0 and k > 0:
        need = _borrowed_pass(row[:k], col[:k], depth[:k], labels, H, W, doubt_px, tol, rel, block_buf, ok)
        if need > 0:
            return need
    if boundary > 0:
        _boundary_pass(label_map, row[:k], col[:k], H, W, boundary, ok)
    for j in range(k):
        if ok[j]:
            out[idx[j]] = labels[j]
    return 0


@jit_inline
def _zbuffer_pass(row, col, depth, H, W, splat, tol, zbuf, keep) -> None:
    """``zbuffer_visible``: float32 nearest depth per pixel, its (2s+1)^2 minimum at each point,
    visible = depth <= nearest + tol (float32 sum, float64 comparison)."""
    m = row.size
    for j in range(m):
        f = row[j] * W + col[j]
        d = np.float32(depth[j])
        if d < zbuf[f]:
            zbuf[f] = d
    for j in range(m):
        nearest = zbuf[row[j] * W + col[j]]
        for dr in range(-splat, splat + 1):
            r = min(max(row[j] + dr, 0), H - 1) * W
            for dc in range(-splat, splat + 1):
                c = min(max(col[j] + dc, 0), W - 1)
                if zbuf[r + c] < nearest:
                    nearest = zbuf[r + c]
        keep[j] = depth[j] <= np.float64(nearest + tol)
    for j in range(m):
        zbuf[row[j] * W + col[j]] = np.inf


@jit_inline
def _borrowed_pass(row, col, depth, labels, H, W, B, tol, rel, near, ok) -> int:
    """``borrowed_label`` (the same per-(label, block) nearest depth and float32 test); clears
    ``ok`` where the point borrowed its label. Returns 0, or (nothing done) the size ``near``
    must have."""
    B = max(B, 1)
    hb, wb = -(-H // B) + 2, -(-W // B) + 2
    plane = np.full(256, -1, np.int64)
    n_planes = 0
    for j in range(labels.size):
        plane[labels[j]] = 0
    for lab in range(256):
        if plane[lab] == 0:
            plane[lab] = n_planes
            n_planes += 1
    if n_planes * hb * wb > near.size:
        return n_planes * hb * wb
    key = np.empty(labels.size, np.int64)
    for j in range(labels.size):
        key[j] = (plane[labels[j]] * hb + row[j] // B + 1) * wb + col[j] // B + 1
        d = np.float32(depth[j])
        if d < near[key[j]]:
            near[key[j]] = d
    for j in range(labels.size):
        kj = key[j]
        nearest = near[kj]
        for off in (-wb - 1, -wb, -wb + 1, -1, 1, wb - 1, wb, wb + 1):
            if near[kj + off] < nearest:
                nearest = near[kj + off]
        d = np.float32(depth[j])
        if d > nearest + max(tol, rel * d):
            ok[j] = False
    for j in range(labels.size):
        near[key[j]] = np.inf
    return 0


@jit_inline
def _boundary_pass(label_map, row, col, H, W, r, ok) -> None:
    """``near_other_class``: clears ``ok`` where a pixel of another label lies within r."""
    for j in range(row.size):
        if not ok[j]:
            continue
        own = label_map[row[j], col[j]]
        for dr in range(-r, r + 1):
            rr = min(max(row[j] + dr, 0), H - 1)
            for dc in range(-r, r + 1):
                if label_map[rr, min(max(col[j] + dc, 0), W - 1)] != own:
                    ok[j] = False
                    break
            if not ok[j]:
                break


def camera_labels(p_cam: np.ndarray, label_map: np.ndarray, intrinsics: tuple[float, float, float, float],
                  model_size: tuple[int, int], axes: np.ndarray, signs: np.ndarray, zbuffer: bool,
                  splat_px: int, tolerance_m: float, doubt_px: int, doubt_rel: float,
                  boundary_px: int) -> np.ndarray | None:
    """The label (uint8, 255 = none) one camera gives each point p_cam (N, 3) float64 in its
    camera frame, by ``camera_labels_kernel``; None where a point is not finite."""
    H, W = label_map.shape
    out = np.full(p_cam.shape[0], NO_LABEL, np.uint8)
    need = 0
    while True:
        status = camera_labels_kernel(
            np.ascontiguousarray(p_cam, np.float64), axes, signs, np.array(intrinsics, np.float64),
            np.array(model_size, np.int64), np.array((H, W), np.int64), bool(zbuffer), int(splat_px),
            np.float32(tolerance_m), int(doubt_px), np.float32(doubt_rel), int(boundary_px),
            label_map, _depth_buffer(H * W), _whole_block_buffer(need), out)
        if status <= 0:
            return out if status == 0 else None
        need = int(status)


def _whole_block_buffer(n: int) -> np.ndarray:
    """The whole per-process block buffer, at least n entries (the kernel finds its size)."""
    _block_buffer(n)
    return _BLOCK_BUFFER[0]
