"""Stage 3, accumulate: one radar scan -> polar label grid (400 x 3768) from many LiDAR scans.

Labelled points of the fused LiDAR scans in [t - window_before_s, t + window_after_s] (or
within ``window_m`` of path distance), every ``lidar_stride``-th scan, are moved into the
radar frame **at the time of the azimuth they fall in**: a first pass with the scan's
mid-time pose finds each point's azimuth, a second applies that azimuth's own pose (one 4x4
per azimuth, indexed per point) and recomputes azimuth and range. Points within the height
band around the radar plane are binned; a cell's label is drawn from its points (random:
equal probability per point, the paper; or vote), trainIds mapped to the 7 radar classes by
``class_map``. Moving classes can be limited to scans within ``moving_window_s``.

Per LiDAR scan work (loading the fuse output, class mapping, bucketing its points by height
above its own radar plane: ``PointGroup``) is done once per process and kept in an LRU shared
by consecutive radar scans; per radar scan, each LiDAR scan contributes one height slice.
The output is sparse (``write_polar_labels`` / ``read_polar_labels``).
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.classes import IGNORE, MOVING_CLASSES, trainid_lut
from pipeline.errors import ConfigError, FormatError, PoseCoverageError
from pipeline.geometry.polar import N_AZIMUTHS, N_BINS, RADAR_RESOLUTION_M
from pipeline.geometry.se3 import se3_inverse
from pipeline.seeding import rng_for
from pipeline.stage_api import Item, PlanContext, RunContext

from . import _seq
from ._io import peak_rss_mb, read_npz, write_npz
from .binning import azimuth_index, range_bin, resolve_cells

NAME = "accumulate"
OUTPUT_EXT = ".npz"
UPSTREAM: tuple[str, ...] = ("fuse",)


@dataclass(frozen=True)
class Params:
    window_before_s: float = 8.0
    window_after_s: float = 8.0
    window_m: float | None = None
    lidar_stride: int = 2
    moving_window_s: float | None = 0.5
    height_band_m: tuple[float, float] = (-1.0, 2.5)
    motion_compensation: bool = True
    resolve: Literal["random", "vote"] = "random"
    unlabelled: Literal["empty", "ignore"] = "empty"
    class_map: dict[str, str] | None = None   # None = the paper grouping (classes.DEFAULT_GROUPING)
    single_scan: bool = False      # ablation: only the LiDAR scan nearest in time (per LiDAR)


def item_key(seq_name: str, ts: int) -> str:
    return f"{seq_name}/radar/{int(ts)}"


def _path_distance(chain, t: np.ndarray) -> np.ndarray:
    """Distance travelled along the pose chain up to each time (metres)."""
    pos = chain.poses[:, :3, 3]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))])
    return np.interp(np.asarray(t, np.float64), chain.timestamps.astype(np.float64), s)


def _validate(params: Params) -> None:
    if params.resolve not in ("random", "vote"):
        raise ConfigError(f"stages.accumulate.resolve: {params.resolve!r} is not random | vote")
    if params.unlabelled not in ("empty", "ignore"):
        raise ConfigError(f"stages.accumulate.unlabelled: {params.unlabelled!r} is not empty | ignore")
    if int(params.lidar_stride) < 1:
        raise ConfigError("stages.accumulate.lidar_stride: must be >= 1")
    try:
        trainid_lut(params.class_map)
    except ValueError as err:
        raise ConfigError(f"stages.accumulate.class_map: {err}") from None


def plan(ctx: PlanContext, params: Params) -> list[Item]:
    _validate(params)
    by_seq: dict[str, dict[str, list[tuple[int, str]]]] = {}
    for it in ctx.upstream.get("fuse", []):
        by_seq.setdefault(it.sequence, {}).setdefault(it.meta["lidar"], []).append(
            (int(it.meta["timestamp"]), it.key))
    items: list[Item] = []
    for root in _seq.sequences_of(ctx):
        cal = _seq.calibration_dir(ctx.calibration, root)
        seq = _seq.open_sequence(str(root), cal)
        radar_ts = seq.timestamps("radar")
        scans: list[tuple[np.ndarray, np.ndarray]] = []   # per LiDAR: (times, keys), strided
        for lidar, lst in sorted(by_seq.get(root.name, {}).items()):
            lst.sort()
            t = np.array([x[0] for x in lst], np.int64)
            k = np.array([x[1] for x in lst], dtype=object)
            scans.append((t, k))      # fuse already planned every lidar_stride-th scan only
        if params.window_m is not None and not params.single_scan:
            chain = _seq.pose_chain(str(root), cal, _seq.pose_source(ctx.config))
            s_radar = _path_distance(chain, radar_ts)
            s_scans = [_path_distance(chain, t) for t, _ in scans]
        for i, tr in enumerate(radar_ts):
            deps: list[tuple[int, str]] = []
            for j, (t, k) in enumerate(scans):
                if t.size == 0:
                    continue
                if params.single_scan:
                    n = int(np.argmin(np.abs(t - tr)))
                    sel = np.array([n])
                elif params.window_m is not None:
                    sel = np.nonzero(np.abs(s_scans[j] - s_radar[i]) <= float(params.window_m))[0]
                else:
                    lo = tr - int(round(float(params.window_before_s) * 1e6))
                    hi = tr + int(round(float(params.window_after_s) * 1e6))
                    sel = np.arange(np.searchsorted(t, lo, "left"), np.searchsorted(t, hi, "right"))
                deps += [(int(t[n]), str(k[n])) for n in sel]
            deps.sort()
            items.append(Item(
                key=item_key(root.name, int(tr)),
                inputs=(str(seq.path("radar", int(tr))),),
                deps=tuple(("fuse", key) for _, key in deps),
                meta={"sequence": str(root), "calibration": cal, "timestamp": int(tr),
                      "scan_timestamps": [t for t, _ in deps],
                      "scan_lidars": [key.split("/")[-2] for _, key in deps],
                      "pose_source": _seq.pose_source(ctx.config)}))
    return items


# ------------------------------------------------------------------ per-scan LRU
HEIGHT_BUCKET_M = 0.25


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
        """Points p (N, 3) float64 with classes, bucketed by height in the radar frame
        ``T_radar_world``."""
        normal, offset = -np.asarray(T_radar_world[2, :3], np.float64), -float(T_radar_world[2, 3])
        centre = -T_radar_world[:3, :3].T @ T_radar_world[:3, 3]
        reach = float(np.sqrt(((p - centre) ** 2).sum(axis=1).max())) if len(p) else 0.0
        bucket = np.floor((p @ normal + offset) / HEIGHT_BUCKET_M).astype(np.int32)
        order = np.argsort(bucket, kind="stable")
        return cls_(np.ascontiguousarray(p[order].T, dtype=np.float32), cls[order], bucket[order],
                    normal, offset, centre, reach)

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
    for g, x0, x1 in zip(groups, b0, b1):
        i0 = int(g.bucket.searchsorted(x0, "left"))
        out.append(slice(i0, max(i0, int(g.bucket.searchsorted(x1, "right")))))
    return out


@dataclass(frozen=True)
class CachedScan:
    """One fused LiDAR scan reduced to what accumulation needs, computed once per process:
    its static-class and moving-class points as two PointGroups (the moving-class window
    takes or leaves the second whole)."""

    static: PointGroup
    moving: PointGroup

    @property
    def nbytes(self) -> int:
        return self.static.nbytes + self.moving.nbytes


class _ScanCache:
    """LRU of CachedScans, bounded by bytes."""

    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self.bytes = 0
        self.data: OrderedDict = OrderedDict()
        self.hits = self.misses = 0

    def get(self, key, load):
        if key in self.data:
            self.data.move_to_end(key)
            self.hits += 1
            return self.data[key]
        self.misses += 1
        val = load()
        self.data[key] = val
        self.bytes += val.nbytes
        while self.bytes > self.max_bytes and len(self.data) > 1:
            _, old = self.data.popitem(last=False)
            self.bytes -= old.nbytes
        return val


_CACHE = _ScanCache(int(os.environ.get("RSS_ACCUMULATE_CACHE_MB", "768")) * 2 ** 20)


def _moving_table() -> np.ndarray:
    moving = np.zeros(256, bool)
    moving[list(MOVING_CLASSES)] = True
    return moving


_MOVING = _moving_table()


def _load_scan(path: Path, lut: np.ndarray, origin: np.ndarray, T_radar_world: np.ndarray) -> CachedScan:
    """Read a fuse output; keep its points that carry a radar class, split static / moving,
    each sorted by height above the scan's own radar plane (``T_radar_world``, relative to
    ``origin``).

    No height filter here: the band is a slab around the *target* radar's plane, which is
    pitched (0.05 rad on the RobotCar rig), so over a window of scans 80 m apart its height at
    a given place differs by metres; a margin in the scan's own frame dropped 8 % of the
    points that belong in the band. The exact band is applied per radar scan instead."""
    z = read_npz(path, ("points_world", "label"))
    cls = lut[z["label"]]
    keep = np.flatnonzero(cls != 255)
    p = z["points_world"][keep] - origin
    cls = cls[keep]
    moving = _MOVING[cls]
    return CachedScan(*(PointGroup.of_points(p[sel], cls[sel], T_radar_world) for sel in (~moving, moving)))


def _radar_poses(chain, T_vr: np.ndarray, ts: np.ndarray, where: Path) -> np.ndarray:
    try:
        return chain.at(ts) @ T_vr
    except PoseCoverageError as err:
        raise PoseCoverageError(f"{where}: no pose coverage for this scan ({err})") from None


def _apply_rows(M, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> list[np.ndarray]:
    """Each row of an affine map given per point (row[j] is the (N,) column of entry j)."""
    out = []
    for row in M:
        r = row[0] * x
        r += row[1] * y
        r += row[2] * z
        r += row[3]
        out.append(r)
    return out


def mid_to_azimuth(T_mid: np.ndarray, az_poses: np.ndarray) -> np.ndarray:
    """K (A, 4, 4) = az_poses[a] @ inv(T_mid): the radar frame at the scan's mid time -> at
    azimuth a's own time."""
    return np.asarray(az_poses, np.float64) @ se3_inverse(np.asarray(T_mid, np.float64))


def band_slack(K: np.ndarray, height_band: tuple[float, float]) -> float:
    """The most the per-azimuth poses can change the height of a point that ends in the grid.

    K_a (``mid_to_azimuth``) moves mid-frame points q into azimuth a's frame. For a point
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


def _near_band(parts, T: np.ndarray, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
    """Frame-T coordinates (3, n) float32 and classes of the points whose height in T
    (4x4: F -> frame) lies in [lo, hi], part by part (a matmul per part into cache-sized
    pieces is 3x faster than one over their concatenation, and only the survivors are ever
    concatenated). A PointGroup part is first cut to its height slice."""
    M = np.asarray(T, np.float32)
    R, t = M[:3, :3], M[:3, 3:4]
    groups = [p for p in parts if isinstance(p, PointGroup)]
    cuts = dict(zip(map(id, groups), band_slices(groups, T, lo, hi)))
    qs, cs = [], []
    for part in parts:
        if isinstance(part, PointGroup):
            cut = cuts[id(part)]
            xyz, cls = part.xyz[:, cut], part.cls[cut]
        else:
            xyz, cls = part
        q = R @ np.asarray(xyz, np.float32)
        q += t
        keep = np.flatnonzero((q[2] <= -lo) & (q[2] >= -hi))      # height = -z
        qs.append(q[:, keep])
        cs.append(cls[keep])
    if not qs:
        return np.zeros((3, 0), np.float32), np.zeros(0, np.uint8)
    return np.concatenate(qs, axis=1), np.concatenate(cs)


def accumulate_points(parts, azimuths: np.ndarray, T_mid: np.ndarray,
                      az_poses: np.ndarray | None, height_band: tuple[float, float],
                      rng: np.random.Generator, resolve: str, unlabelled: str
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Bin points into the polar grid of one radar scan.

    parts: PointGroups or (xyz (3, n) float32 in any frame F, cls (n,) uint8 radar class)
    pairs. T_mid (4, 4): F -> radar
    at the scan's mid time. az_poses (A, 4, 4): F -> radar at each azimuth's own time, or
    None (one pose for the whole scan). With az_poses, a point's azimuth under T_mid picks
    the pose that moves it; its cell is then recomputed in that azimuth's frame.
    """
    A = azimuths.size
    lo, hi = float(height_band[0]), float(height_band[1])
    # height first, so everything after runs on the points near the band only; with az_poses
    # the test is widened by the most any azimuth's pose can move a point's height
    # (``band_slack``), then made exact in the point's own azimuth frame
    K = None if az_poses is None else mid_to_azimuth(T_mid, az_poses)
    slack = 0.0 if K is None else band_slack(K, height_band)
    q, cls = _near_band(parts, np.asarray(T_mid, np.float64), lo - slack, hi + slack)
    x, y, z = q
    in_band = None                      # all of them, unless the azimuth poses say otherwise
    if K is not None and x.size:
        a = azimuth_index(x, y, azimuths).astype(np.intp)     # intp: take would convert per call
        K = K.astype(np.float32)
        # a point whose mid-frame height is inside the band by more than the slack stays
        # inside in its azimuth's frame; only the thin shell near the band's edges (a few
        # per mille of the points) needs its exact azimuth-frame height
        in_band = (z <= -lo - slack) & (z >= -hi + slack)
        shell = np.flatnonzero(~in_band)
        col = [[np.take(np.ascontiguousarray(K[:, 2, j]), a[shell]) for j in range(4)]]
        (za,) = _apply_rows(col, x[shell], y[shell], z[shell])          # mid -> azimuth frame
        in_band[shell] = (za <= -lo) & (za >= -hi)
        col = [[np.take(np.ascontiguousarray(K[:, i, j]), a) for j in range(4)] for i in (0, 1)]
        x, y = _apply_rows(col, x, y, z)
    r = range_bin(x, y, RADAR_RESOLUTION_M)
    ok = r < N_BINS
    if in_band is not None:
        ok &= in_band
    ok = np.flatnonzero(ok)                                   # one compress for both tests
    a = azimuth_index(x[ok], y[ok], azimuths).astype(np.intp)
    cell = a * N_BINS + r[ok]
    label, count = resolve_cells(cell, cls[ok], A * N_BINS, resolve, rng, unlabelled)
    return label.reshape(A, N_BINS), count.reshape(A, N_BINS)


def write_polar_labels(path: str | os.PathLike, label: np.ndarray, count: np.ndarray) -> None:
    """The polar grid as the stage's output: the cells that points reached (about 3 % of the
    1.5M; any other cell whose label differs too) plus the one label of all others. The dense
    grids were 4.5 MB per scan, and writing and hashing them cost more than 10 % of the stage."""
    flat_l, flat_c = np.ascontiguousarray(label, np.uint8).ravel(), np.ascontiguousarray(count, np.uint16).ravel()
    empty = np.flatnonzero(flat_c == 0)
    fill = np.uint8(flat_l[empty[0]] if empty.size else IGNORE)
    cells = np.flatnonzero((flat_c > 0) | (flat_l != fill)).astype(np.int32)    # exact for any grid
    write_npz(path, shape=np.array(label.shape, np.int64), fill=fill, cells=cells,
              cell_label=flat_l[cells], cell_count=flat_c[cells])


def read_polar_labels(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(label (400, 3768) uint8, count (400, 3768) uint16) of an accumulate output;
    FormatError naming the file when it is not one."""
    z = read_npz(path, ("shape", "fill", "cells", "cell_label", "cell_count"))
    shape = tuple(int(v) for v in np.asarray(z["shape"]).ravel())
    cells, lab, cnt = z["cells"], z["cell_label"], z["cell_count"]
    if shape != (N_AZIMUTHS, N_BINS):
        raise FormatError(path, f"polar label grid is {shape}, expected {(N_AZIMUTHS, N_BINS)}")
    if not (cells.ndim == lab.ndim == cnt.ndim == 1 and cells.size == lab.size == cnt.size):
        raise FormatError(path, f"cells / cell_label / cell_count differ in shape: "
                                f"{cells.shape}, {lab.shape}, {cnt.shape}")
    if cells.size and (cells.min() < 0 or cells.max() >= N_AZIMUTHS * N_BINS):
        raise FormatError(path, "cell index outside the polar grid")
    label = np.full(N_AZIMUTHS * N_BINS, np.asarray(z["fill"], np.uint8), np.uint8)
    count = np.zeros(N_AZIMUTHS * N_BINS, np.uint16)
    label[cells] = lab
    count[cells] = cnt
    return label.reshape(shape), count.reshape(shape)


def _origin(chain) -> np.ndarray:
    """A per-sequence world origin (the first pose, whole metres) for float32 world points."""
    return np.round(np.asarray(chain.poses[0][:3, 3], np.float64))


def _shift(T: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """T (..., 4, 4) acting on world points -> the same map acting on points minus ``origin``."""
    out = np.array(T, dtype=np.float64, copy=True)
    out[..., :3, 3] += out[..., :3, :3] @ origin
    return out


def run(item: Item, params: Params, ctx: RunContext) -> dict:
    from pipeline.robotcar import load_radar

    m = item.meta
    src = Path(item.inputs[0])
    scan = load_radar(src)
    chain = _seq.pose_chain(m["sequence"], m["calibration"], m["pose_source"])
    T_vr = _seq.extrinsics(m["sequence"], m["calibration"], "radar")
    origin = _origin(chain)
    az_ts = scan.timestamps.astype(np.int64)
    t_mid = int(az_ts[0] + (az_ts[-1] - az_ts[0]) // 2)
    T_rmid_w = se3_inverse(_radar_poses(chain, T_vr, np.array([t_mid]), src)[0])
    az_poses = None
    if params.motion_compensation:
        az_poses = _shift(se3_inverse(_radar_poses(chain, T_vr, az_ts, src)), origin)   # T_radar(t_a)_world

    lut = trainid_lut(params.class_map)
    t_radar = int(m["timestamp"])
    mw = None if params.moving_window_s is None else int(round(float(params.moving_window_s) * 1e6))
    scan_ts = np.asarray(m["scan_timestamps"], np.int64)
    band = tuple(float(b) for b in params.height_band_m)
    lut_key = lut.tobytes()
    T_w_rscans = _radar_poses(chain, T_vr, scan_ts, src) if scan_ts.size else np.zeros((0, 4, 4))
    parts = []
    for (stage, key), ts, T_w_rs in zip(item.deps, scan_ts, T_w_rscans):
        path = ctx.upstream_output(stage, key)
        c = _CACHE.get((str(path), os.path.getmtime(path), lut_key, tuple(origin)),
                       lambda: _load_scan(path, lut, origin, _shift(se3_inverse(T_w_rs), origin)))
        parts.append(c.static)
        if mw is None or abs(int(ts) - t_radar) <= mw:
            parts.append(c.moving)
    label, count = accumulate_points(parts, scan.azimuths, _shift(T_rmid_w, origin), az_poses,
                                     band, rng_for(ctx.seed, NAME, item.key), params.resolve,
                                     params.unlabelled)
    write_polar_labels(ctx.output_path, label, count)
    return {"scans": len(item.deps), "labelled_cells": int((count > 0).sum()), "peak_rss_mb": peak_rss_mb()}
