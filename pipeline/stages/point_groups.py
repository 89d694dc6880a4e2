"""Labelled LiDAR points bucketed by height above their own scan's radar plane, so that the
height band of any other radar frame is a searchsorted slice plus an exact test (accumulate)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.classes import MOVING_CLASSES

from pipeline.numba_kernels import use_kernels

from .binning import height_group_kernel


HEIGHT_BUCKET_M = 0.25


def _moving_table() -> np.ndarray:
    moving = np.zeros(256, bool)
    moving[list(MOVING_CLASSES)] = True
    return moving


_MOVING = _moving_table()


@dataclass(frozen=True)
class PointGroup:
    """Labelled points ordered by height bucket above one radar plane (their own scan's), so
    that a height band in any other radar frame is a searchsorted slice plus an exact test.

    xyz (3, N) float32 world coordinates relative to the sequence origin (float32 keeps a
    millimetre within 10 km); cls (N,) uint8 radar class; bucket (N,) int32 ascending:
    floor(h / HEIGHT_BUCKET_M) with h = normal . p + offset. Within a bucket the points keep
    the LiDAR's firing order: binning points in a spatially coherent order is 2x faster than
    in sorted-by-height order (cache misses in the cell histograms). centre and reach: the
    plane's radar position and the points' largest distance from it (what bounds how
    differently another plane sees their height).
    """

    xyz: np.ndarray
    cls: np.ndarray
    bucket: np.ndarray
    normal: np.ndarray
    offset: float
    centre: np.ndarray
    reach: float

    @property
    def nbytes(self) -> int:
        return self.xyz.nbytes + self.cls.nbytes + self.bucket.nbytes

    @classmethod
    def of_points(cls_, p: np.ndarray, cls: np.ndarray, T_radar_world: np.ndarray) -> "PointGroup":
        """Points p (N, 3) (float32 world minus origin, as fuse stores them) with classes,
        bucketed by height (computed in float64) in the radar frame
        ``T_radar_world``."""
        normal, offset = -np.asarray(T_radar_world[2, :3], np.float64), -float(T_radar_world[2, 3])
        centre = -T_radar_world[:3, :3].T @ T_radar_world[:3, 3]
        reach = float(np.sqrt(((p - centre) ** 2).sum(axis=1).max())) if len(p) else 0.0
        bucket = np.floor((p @ normal + offset) / HEIGHT_BUCKET_M).astype(np.int32)
        order = np.argsort(bucket, kind="stable")
        return cls_(np.ascontiguousarray(p[order].T, dtype=np.float32), cls[order], bucket[order],
                    normal, offset, centre, reach)

    @classmethod
    def of_scan(cls_, world: np.ndarray, cls_all: np.ndarray, moving: bool, T_radar_world: np.ndarray,
                kernel: bool | None = None) -> "PointGroup":
        """``of_points`` of a fused scan's points (N, 3) float32 with a radar class (cls_all (N,)
        uint8, 255 = none) that are of a moving class or not (``moving``); ``kernel``: one
        numba pass (``binning.height_group_kernel``; None = RSS_NUMBA, default on)."""
        if not use_kernels(kernel):
            keep = np.flatnonzero((cls_all != 255) & (_MOVING[cls_all] == bool(moving)))
            return cls_.of_points(world[keep], cls_all[keep], T_radar_world)
        normal, offset = -np.asarray(T_radar_world[2, :3], np.float64), -float(T_radar_world[2, 3])
        centre = -T_radar_world[:3, :3].T @ T_radar_world[:3, 3]
        xyz, cls, bucket = height_group_kernel(np.ascontiguousarray(world, np.float32),
                                               np.ascontiguousarray(cls_all, np.uint8), _MOVING,
                                               bool(moving), normal, offset, HEIGHT_BUCKET_M)
        d = xyz.T - centre
        reach = float(np.sqrt((d * d).sum(axis=1).max())) if xyz.shape[1] else 0.0
        return cls_(xyz, cls, bucket, normal, offset, centre, reach)

    def near_band(self, T: np.ndarray, lo: float, hi: float) -> slice:
        """The slice of points whose height -(T p)_z in the frame T (4x4, float64) can lie in
        [lo, hi]; ``band_slices`` for many groups at once."""
        return band_slices([self], T, lo, hi)[0]


def band_slices(groups: list[PointGroup], T: np.ndarray, lo: float, hi: float) -> list[slice]:
    """Per group, the slice of points whose height in the frame T (4x4, float64) can lie in
    [lo, hi]: h_T(p) - h(p) = (n_T - n) . (p - centre) + shift, so |h_T - h - shift| <=
    |n_T - n| reach. Vectorised over the groups (a Python loop of small numpy calls cost more
    than the points it saved)."""
    if not groups:
        return []
    normal = np.array([g.normal for g in groups])
    centre = np.array([g.centre for g in groups])
    offset = np.array([g.offset for g in groups])
    reach = np.array([g.reach for g in groups])
    n_T, d_T = -np.asarray(T[2, :3], np.float64), -float(T[2, 3])
    dn = n_T - normal
    shift = np.einsum("ij,ij->i", dn, centre) + d_T - offset
    spread = np.sqrt(np.einsum("ij,ij->i", dn, dn)) * reach + 1e-2          # + float32 rounding
    b0 = np.floor((lo - shift - spread) / HEIGHT_BUCKET_M)
    b1 = np.floor((hi - shift + spread) / HEIGHT_BUCKET_M)
    out = []
    # whole bucket numbers as int32 (clipped: a bound past every bucket finds the same end),
    # so searchsorted compares in the buckets' own dtype instead of converting them to float64
    lim = np.iinfo(np.int32)
    b0 = np.clip(b0, lim.min, lim.max).astype(np.int32)
    b1 = np.clip(b1, lim.min, lim.max).astype(np.int32)
    for g, x0, x1 in zip(groups, b0, b1):
        i0 = int(g.bucket.searchsorted(x0, "left"))
        out.append(slice(i0, max(i0, int(g.bucket.searchsorted(x1, "right")))))
    return out
