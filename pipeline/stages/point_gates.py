"""Which points can reach a radar scan's label grid: the height band around the radar plane
(widened by ``band_slack`` while the per-azimuth poses are still to come), the beam's
elevation (``in_beam``) and, once binned, the beam-centre support of an object cell
(``centre_hits``, ``centre_supported``)."""

from __future__ import annotations

import numpy as np

from pipeline.classes import IGNORE, RADAR_CLASSES
from pipeline.geometry.polar import N_BINS, RADAR_RESOLUTION_M


from .binning import band_keep_kernel
from .point_groups import PointGroup, band_slices


def band_slack(K: np.ndarray, height_band: tuple[float, float]) -> float:
    """The most the per-azimuth poses can change the height of a point that ends in the grid.

    K_a (``label_grid.mid_to_azimuth``) moves mid-frame points q into azimuth a's frame. For a point
    that lands within the radar's reach R and the band, |q| <= sqrt(R^2 + Z^2) + |t(inv K_a)|,
    so |z_a - q_z| <= |K_a[2, :3] - e_z| |q| + |K_a[2, 3]|. A point whose mid-frame height is
    further than this from the band cannot be binned: the pre-filter drops nothing it should
    keep."""
    K = np.asarray(K, np.float64)
    t_inv = -np.einsum("aji,aj->ai", K[:, :3, :3], K[:, :3, 3])          # translation of inv(K_a)
    reach = np.hypot(N_BINS * RADAR_RESOLUTION_M, max(abs(height_band[0]), abs(height_band[1])))
    q = reach + np.linalg.norm(t_inv, axis=1)
    tilt = np.linalg.norm(K[:, 2, :3] - np.array([0.0, 0.0, 1.0]), axis=1)
    return float(np.max(tilt * q + np.abs(K[:, 2, 3]))) + 1e-3      # + float32 rounding


def points_in_band(parts, T: np.ndarray, lo: float, hi: float, fast: bool = False,
                   beam_deg: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Frame-T coordinates (3, n) float32 and classes of the points whose height in T
    (4x4: F -> frame) lies in [lo, hi], part by part (a matmul per part into cache-sized
    pieces is 3x faster than one over their concatenation, and only the survivors are ever
    concatenated). A PointGroup part is first cut to its height slice. ``fast``: the add, test
    and compress after each matmul in one kernel pass (``binning.band_keep_kernel``).
    ``beam_deg``: only the points also ``in_beam`` of that angle (the kernel tests both in its
    one pass)."""
    M = np.asarray(T, np.float32)
    R, t = M[:3, :3], M[:3, 3:4]
    groups = [p for p in parts if isinstance(p, PointGroup)]
    cuts = dict(zip(map(id, groups), band_slices(groups, T, lo, hi)))
    pieces = [(part.xyz[:, cuts[id(part)]], part.cls[cuts[id(part)]]) if isinstance(part, PointGroup)
              else part for part in parts]
    if fast:
        return _points_in_band_fast(pieces, R, t, lo, hi, beam_deg)
    qs, cs = [], []
    for xyz, cls in pieces:
        q = R @ np.asarray(xyz, np.float32)
        q += t
        keep = np.flatnonzero((q[2] <= -lo) & (q[2] >= -hi))      # height = -z
        qs.append(q[:, keep])
        cs.append(cls[keep])
    if not qs:
        q, cls = np.zeros((3, 0), np.float32), np.zeros(0, np.uint8)
    else:
        q, cls = np.concatenate(qs, axis=1), np.concatenate(cs)
    return (q, cls) if beam_deg is None else in_beam(q, cls, beam_deg)


def _points_in_band_fast(pieces, R: np.ndarray, t: np.ndarray, lo: float, hi: float,
                         beam_deg: float | None) -> tuple[np.ndarray, np.ndarray]:
    """``points_in_band``'s loop with the kernel: the same float32 add and comparisons (a Python
    float compared with float32 is rounded to float32 first), and ``in_beam``'s float64 test."""
    n = sum(int(np.shape(cls)[0]) for _, cls in pieces)
    out, out_cls = np.empty((3, n), np.float32), np.empty(n, np.uint8)
    tt = np.ascontiguousarray(t.ravel())
    zmax, zmin = np.float32(-lo), np.float32(-hi)
    beam, t2 = beam_deg is not None, _tan2(0.0 if beam_deg is None else beam_deg)
    k = 0
    for xyz, cls in pieces:
        q = R @ np.asarray(xyz, np.float32)
        k = band_keep_kernel(q, tt, np.ascontiguousarray(cls, np.uint8), zmax, zmin, beam, t2, out, out_cls, k)
    return out[:, :k], out_cls[:k]


def in_beam(q: np.ndarray, cls: np.ndarray, max_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """The points (3, n) float32 of a radar frame within ``max_deg`` of its beam centre (the
    x-y plane), with their classes: z^2 <= (x^2 + y^2) tan^2, in float64 (the reference;
    ``points_in_band``'s kernel path tests the same in its one pass)."""
    x, y, z = (np.asarray(c, np.float64) for c in q)
    keep = z * z <= (x * x + y * y) * _tan2(max_deg)
    return np.ascontiguousarray(q[:, keep]), cls[keep]


def _tan2(max_deg: float) -> float:
    """tan(max_deg)^2 as a Python float: the beam test's factor (kernel and reference alike)."""
    return float(np.tan(np.radians(float(max_deg)))) ** 2


def centre_hits(x: np.ndarray, y: np.ndarray, cell: np.ndarray, cls: np.ndarray, azimuths: np.ndarray,
                max_rad: float, n_cells: int) -> np.ndarray:
    """(n_cells,) bool: cells holding an object point (class 1..6) within ``max_rad`` of its
    azimuth row's beam-centre ray. x, y: the binned points in their azimuth's frame; cell: their
    flat cells (row * N_BINS + bin); the angle in float64 from numpy's arctan2 of x, y (the
    kernel and reference paths bin the same x, y, so they mark the same cells)."""
    az = np.asarray(azimuths, np.float64)[np.asarray(cell, np.int64) // N_BINS]
    off = np.arctan2(y, x).astype(np.float64) - az
    off = np.abs(np.remainder(off + np.pi, 2 * np.pi) - np.pi)
    obj = (cls >= 1) & (cls < len(RADAR_CLASSES))
    hits = np.zeros(n_cells, bool)
    hits[cell[(off <= float(max_rad)) & obj]] = True
    return hits


def centre_supported(label: np.ndarray, count: np.ndarray, hits: np.ndarray, depth_bins: int) -> np.ndarray:
    """The label grid (A, B) with object cells that no beam-centre hit supports set to 255.

    The radar's beam centre meets a surface where a point lies on its ray (``centre_hits``), and
    it echoes from there to about the object's depth behind it. A surface that crosses an
    azimuth cell obliquely (a wall along the street, seen at grazing incidence) fills that
    cell's whole range extent with points, metres of it in front of where the beam centre
    meets the wall, which the beam-centre visible truth calls Empty (the 1.8 deg beam still
    echoes from there: off by default, see accumulate). An object cell is kept when
    a hit lies in it or at most ``depth_bins`` in front of it on its azimuth; the others keep
    their count (a return was there: free space never carves them) and take ignore (255)."""
    hits = np.asarray(hits, bool).reshape(label.shape)
    c = np.cumsum(hits, axis=1, dtype=np.int32)
    before = np.zeros_like(c)
    d = int(depth_bins) + 1
    before[:, d:] = c[:, :-d]
    supported = (c - before) > 0
    obj = (count > 0) & (label >= 1) & (label < len(RADAR_CLASSES))
    return np.where(obj & ~supported, np.uint8(IGNORE), label).astype(np.uint8)
