"""Stage 3, accumulate: one radar scan -> polar label grid (400 x 3768) from many LiDAR scans.

Labelled points of the fused LiDAR scans in [t - window_before_s, t + window_after_s] (or
within ``window_m`` of path distance), every ``lidar_stride``-th scan, are moved into the
radar frame **at the time of the azimuth they fall in**: a first pass with the scan's
mid-time pose finds each point's azimuth, a second applies that azimuth's own pose (one 4x4
per azimuth, indexed per point) and recomputes azimuth and range. Points within the height
band around the radar plane are binned; a cell's label is drawn from its points (random:
equal probability per point, the paper; or vote), trainIds mapped to the 7 radar classes by
``class_map``. Moving classes can be limited to scans within ``moving_window_s``.

Cells without labelled points (``unlabelled``): ``free_space`` (default) makes a cell Empty only
where a LiDAR ray of a scan within ``free_window_s`` crossed the height band above it without a
return there (``freespace.py``: observed free space), and ignore where nothing was observed or an
unlabelled return of those scans lies in it; ``empty`` / ``ignore`` (ablations, today's grids
exactly) give every such cell one label. Labelled points always win over free space (a car seen
in the moving window stays a car however many earlier or later rays crossed its place); rays of
every return carve, labelled or not, and moving-class returns outside the moving window carve
without being labels.

Per LiDAR scan work (loading the fuse output, class mapping, bucketing its points by height
above its own radar plane: ``PointGroup``) is done once per process and kept in an LRU shared
by consecutive radar scans; per radar scan, each LiDAR scan contributes one height slice. With
free space the cache also keeps the scan's rays (``freespace.RayScan``). The per-point passes
run as numba kernels that give the numpy path's grids bit for bit (``binning.py``); of the radar
PNG only the azimuth rows' header bytes are decoded (``read_radar_header``).
The output is sparse (``write_polar_labels`` / ``read_polar_labels``).
"""

from __future__ import annotations

import dataclasses
import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np

from pipeline.classes import EMPTY, IGNORE, MOVING_CLASSES, trainid_lut
from pipeline.errors import ConfigError, FormatError, PoseCoverageError
from pipeline.geometry.polar import (ENCODER_SIZE, N_AZIMUTHS, N_BINS, RADAR_RESOLUTION_M, azimuth_index,
                                     fast_azimuth_index, fast_cells, range_bin)
from pipeline.geometry.se3 import se3_inverse
from pipeline.numba_kernels import jit, use_kernels
from pipeline.seeding import rng_for
from pipeline.stage_api import Item, PlanContext, RunContext

from . import _seq, freespace
from ._io import peak_rss_mb, read_npz, write_npz
from .binning import (azimuth_move_kernel, band_keep_kernel, height_group_kernel, range_keep_kernel,
                      resolve_cells, resolve_cells_fast)
from ._inflate import png_rows
from .fuse import firing_fraction, read_fused, sequence_origin

NAME = "accumulate"
OUTPUT_EXT = ".npz"
UPSTREAM: tuple[str, ...] = ("fuse",)
RADAR_HEADER_BYTES = 11                        # per azimuth row: int64 time, uint16 encoder, flag
RADAR_PNG_SHAPE = (N_AZIMUTHS, RADAR_HEADER_BYTES + N_BINS)


@dataclass(frozen=True)
class Params:
    window_before_s: float = 8.0
    window_after_s: float = 8.0
    window_m: float | None = None
    lidar_stride: int = 2
    moving_window_s: float | None = 0.5
    height_band_m: tuple[float, float] = (-1.0, 1.0)
    motion_compensation: bool = True
    resolve: Literal["random", "vote"] = "random"
    unlabelled: Literal["free_space", "empty", "ignore"] = "free_space"
    free_window_s: float = 0.5     # free space from the LiDAR scans this close in time
    free_margin_m: float = 0.2     # a ray stops carving this far (in the plane) short of its return
    free_min_range_m: float = 2.0  # rays carve from this range on (nearer: ego vehicle, radar clutter)
    free_rays: Literal["column", "all"] = "column"   # column: per firing column the ray reaching furthest
    free_band_m: tuple[float, float] | None = None   # heights where a ray's crossing carves (None: height_band_m)
    free_below_beam_deg: float = 0.0   # a ray carves only this far below the beam centre (0: the whole band)
    beam_elevation_deg: float | None = None   # points further above/below the beam centre take no label
    free_shadow_m: float = 0.0     # free cells this far (range) behind an object/blocked cell stay ignore
    free_shadow_azimuths: int = 0  # ... and behind one on an azimuth this many either side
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
    if params.unlabelled not in ("free_space", "empty", "ignore"):
        raise ConfigError(f"stages.accumulate.unlabelled: {params.unlabelled!r} is not "
                          f"free_space | empty | ignore")
    if not float(params.free_window_s) >= 0:
        raise ConfigError("stages.accumulate.free_window_s: must be >= 0")
    if not float(params.free_margin_m) >= 0:
        raise ConfigError("stages.accumulate.free_margin_m: must be >= 0")
    if params.free_rays not in ("column", "all"):
        raise ConfigError(f"stages.accumulate.free_rays: {params.free_rays!r} is not column | all")
    if not float(params.free_min_range_m) >= 0:
        raise ConfigError("stages.accumulate.free_min_range_m: must be >= 0")
    if params.free_band_m is not None and not float(params.free_band_m[0]) < float(params.free_band_m[1]):
        raise ConfigError("stages.accumulate.free_band_m: must be [low, high] with low < high")
    if not 0.0 <= float(params.free_below_beam_deg) < 90.0:
        raise ConfigError("stages.accumulate.free_below_beam_deg: must be in [0, 90)")
    if params.beam_elevation_deg is not None and not 0.0 < float(params.beam_elevation_deg) < 90.0:
        raise ConfigError("stages.accumulate.beam_elevation_deg: must be in (0, 90) degrees or null")
    if not float(params.free_shadow_m) >= 0:
        raise ConfigError("stages.accumulate.free_shadow_m: must be >= 0 (metres)")
    if not 0 <= int(params.free_shadow_azimuths) <= 16:
        raise ConfigError("stages.accumulate.free_shadow_azimuths: must be in 0..16")
    if int(params.lidar_stride) < 1:
        raise ConfigError(f"stages.accumulate.lidar_stride: must be >= 1, got {params.lidar_stride}")
    for name in ("window_before_s", "window_after_s"):
        v = float(getattr(params, name))
        if not v >= 0:
            raise ConfigError(f"stages.accumulate.{name}: must be >= 0 (seconds of LiDAR before/after "
                              f"each radar scan), got {v:g}")
    if not float(params.window_before_s) + float(params.window_after_s) > 0:
        raise ConfigError("stages.accumulate.window_before_s: the window is empty (window_before_s + "
                          "window_after_s must be > 0): every cell would be unlabelled")
    if params.window_m is not None and not float(params.window_m) > 0:
        raise ConfigError(f"stages.accumulate.window_m: must be > 0 or null, got {params.window_m:g}")
    if params.moving_window_s is not None and not float(params.moving_window_s) >= 0:
        raise ConfigError(f"stages.accumulate.moving_window_s: must be >= 0 or null, got {params.moving_window_s:g}")
    if not float(params.height_band_m[0]) < float(params.height_band_m[1]):
        raise ConfigError("stages.accumulate.height_band_m: must be [low, high] with low < high")
    try:
        trainid_lut(params.class_map)
    except ValueError as err:
        raise ConfigError(f"stages.accumulate.class_map: {err}") from None


def validate(params: Params) -> None:
    """Impossible values, caught when stages.yaml is loaded (the config loader names the file
    and line of the key each message starts with)."""
    _validate(params)


def plan(ctx: PlanContext, params: Params) -> list[Item]:
    _validate(params)
    by_seq: dict[str, dict[str, list[tuple[int, str]]]] = {}
    periods: dict[str, dict[str, int]] = {}      # per sequence and LiDAR: one revolution (µs)
    firing = str(_seq.stage_cfg(ctx.config, "fuse").get("point_times", "firing")) == "firing"
    for it in ctx.upstream.get("fuse", []):
        by_seq.setdefault(it.sequence, {}).setdefault(it.meta["lidar"], []).append(
            (int(it.meta["timestamp"]), it.key))
        periods.setdefault(it.sequence, {})[it.meta["lidar"]] = (
            int(it.meta.get("period_us", 0)) if firing else 0)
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
                      "lidar_periods_us": dict(sorted(periods.get(root.name, {}).items())),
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


@dataclass(frozen=True)
class CachedScan:
    """One fused LiDAR scan reduced to what accumulation needs, computed once per process:
    its static-class and moving-class points as two PointGroups (the moving-class window
    takes or leaves the second whole), and with free space all its returns as rays."""

    static: PointGroup
    moving: PointGroup
    rays: freespace.RayScan | None = None

    @property
    def nbytes(self) -> int:
        return self.static.nbytes + self.moving.nbytes + (self.rays.nbytes if self.rays else 0)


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


@dataclass(frozen=True)
class RaySetup:
    """What caching a scan's rays needs: its origin knots (``_origin_knots``) and the
    selection's settings (band, margin, one ray per column or all)."""

    knots: np.ndarray | None
    band: tuple[float, float]
    margin: float
    columns: bool


def _load_scan(path: Path, lut: np.ndarray, origin: np.ndarray, T_radar_world: np.ndarray,
               rays: RaySetup | None = None) -> CachedScan:
    """Read a fuse output; keep its points that carry a radar class, split static / moving,
    each sorted by height above the scan's own radar plane (``T_radar_world``, relative to
    ``origin``); with ``rays``, also its returns as rays (``freespace.ray_scan``).

    No height filter here: the band is a slab around the *target* radar's plane, which is
    pitched (0.05 rad on the RobotCar rig), so over a window of scans 80 m apart its height at
    a given place differs by metres; a margin in the scan's own frame dropped 8 % of the
    points that belong in the band. The exact band is applied per radar scan instead."""
    f = read_fused(path, origin)
    if not np.isfinite(f.world).all():                    # the kernels index by computed cells
        raise FormatError(path, "non-finite point coordinates in world")
    cls_all = lut[f.label]
    groups = [PointGroup.of_scan(f.world, cls_all, moving, T_radar_world) for moving in (False, True)]
    if rays is None:
        return CachedScan(*groups)
    return CachedScan(*groups, freespace.ray_scan(
        f.world.T, firing_fraction(f.points), cls_all == 255, rays.knots, T_radar_world, rays.band, rays.margin,
        freespace.COLUMNS if rays.columns else None))


def _origin_knots(chain, T_vl: np.ndarray, t_scan: int, period_us: int, origin: np.ndarray) -> np.ndarray:
    """(3, 3) the LiDAR's origin at its revolution's start, middle and end (rows, world minus
    ``origin``): fuse's firing-time model (file time = middle firing; period <= 0: the scan
    time for every point), so ray origins blend like the points do."""
    knots = int(t_scan) + np.rint(np.array([-0.5, 0.0, 0.5]) * max(int(period_us), 0)).astype(np.int64)
    return (chain.at(knots) @ T_vl)[:, :3, 3] - origin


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


def _near_band(parts, T: np.ndarray, lo: float, hi: float, fast: bool = False
               ) -> tuple[np.ndarray, np.ndarray]:
    """Frame-T coordinates (3, n) float32 and classes of the points whose height in T
    (4x4: F -> frame) lies in [lo, hi], part by part (a matmul per part into cache-sized
    pieces is 3x faster than one over their concatenation, and only the survivors are ever
    concatenated). A PointGroup part is first cut to its height slice. ``fast``: the add, test
    and compress after each matmul in one kernel pass (``binning.band_keep_kernel``)."""
    M = np.asarray(T, np.float32)
    R, t = M[:3, :3], M[:3, 3:4]
    groups = [p for p in parts if isinstance(p, PointGroup)]
    cuts = dict(zip(map(id, groups), band_slices(groups, T, lo, hi)))
    pieces = [(part.xyz[:, cuts[id(part)]], part.cls[cuts[id(part)]]) if isinstance(part, PointGroup)
              else part for part in parts]
    if fast:
        return _near_band_fast(pieces, R, t, lo, hi)
    qs, cs = [], []
    for xyz, cls in pieces:
        q = R @ np.asarray(xyz, np.float32)
        q += t
        keep = np.flatnonzero((q[2] <= -lo) & (q[2] >= -hi))      # height = -z
        qs.append(q[:, keep])
        cs.append(cls[keep])
    if not qs:
        return np.zeros((3, 0), np.float32), np.zeros(0, np.uint8)
    return np.concatenate(qs, axis=1), np.concatenate(cs)


def _near_band_fast(pieces, R: np.ndarray, t: np.ndarray, lo: float, hi: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """``_near_band``'s loop with the kernel: the same float32 add and comparisons (a Python
    float compared with float32 is rounded to float32 first)."""
    n = sum(int(np.shape(cls)[0]) for _, cls in pieces)
    out, out_cls = np.empty((3, n), np.float32), np.empty(n, np.uint8)
    tt = np.ascontiguousarray(t.ravel())
    zmax, zmin = np.float32(-lo), np.float32(-hi)
    k = 0
    for xyz, cls in pieces:
        q = R @ np.asarray(xyz, np.float32)
        k = band_keep_kernel(q, tt, np.ascontiguousarray(cls, np.uint8), zmax, zmin, out, out_cls, k)
    return out[:, :k], out_cls[:k]


def accumulate_points(parts, azimuths: np.ndarray, T_mid: np.ndarray,
                      az_poses: np.ndarray | None, height_band: tuple[float, float],
                      rng: np.random.Generator, resolve: str, unlabelled: str,
                      kernel: bool | None = None, beam_elevation_deg: float | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Bin points into the polar grid of one radar scan.

    parts: PointGroups or (xyz (3, n) float32 in any frame F, cls (n,) uint8 radar class)
    pairs. T_mid (4, 4): F -> radar
    at the scan's mid time. az_poses (A, 4, 4): F -> radar at each azimuth's own time, or
    None (one pose for the whole scan). With az_poses, a point's azimuth under T_mid picks
    the pose that moves it; its cell is then recomputed in that azimuth's frame.
    kernel: numba kernels for the per-point passes (same grids; None = RSS_NUMBA, default on).
    """
    A = azimuths.size
    lo, hi = float(height_band[0]), float(height_band[1])
    # height first, so everything after runs on the points near the band only; with az_poses
    # the test is widened by the most any azimuth's pose can move a point's height
    # (``band_slack``), then made exact in the point's own azimuth frame
    K = None if az_poses is None else mid_to_azimuth(T_mid, az_poses)
    slack = 0.0 if K is None else band_slack(K, height_band)
    fast = use_kernels(kernel)
    q, cls = _near_band(parts, np.asarray(T_mid, np.float64), lo - slack, hi + slack, fast)
    if beam_elevation_deg is not None:
        q, cls = in_beam(q, cls, float(beam_elevation_deg), fast)
    if fast:
        return _bin_fast(q, cls, azimuths, K, lo, hi, slack, rng, resolve, unlabelled)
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


def in_beam(q: np.ndarray, cls: np.ndarray, max_deg: float, kernel: bool | None = None
            ) -> tuple[np.ndarray, np.ndarray]:
    """The points (3, n) float32 of a radar frame within ``max_deg`` of its beam centre (the
    x-y plane), with their classes: z^2 <= (x^2 + y^2) tan^2, in float64 (kernel and reference
    alike)."""
    t2 = float(np.tan(np.radians(float(max_deg)))) ** 2
    if use_kernels(kernel):
        out, out_cls = np.empty_like(q), np.empty_like(cls)
        k = _in_beam_kernel(q, cls, t2, out, out_cls)
        return out[:, :k], out_cls[:k]
    x, y, z = (np.asarray(c, np.float64) for c in q)
    keep = z * z <= (x * x + y * y) * t2
    return np.ascontiguousarray(q[:, keep]), cls[keep]


@jit
def _in_beam_kernel(q, cls, t2, out, out_cls) -> int:
    """``in_beam``'s test and compress in one pass; returns the number kept."""
    k = 0
    for i in range(q.shape[1]):
        x, y, z = np.float64(q[0, i]), np.float64(q[1, i]), np.float64(q[2, i])
        if z * z <= (x * x + y * y) * t2:
            out[0, k], out[1, k], out[2, k] = q[0, i], q[1, i], q[2, i]
            out_cls[k] = cls[i]
            k += 1
    return k


def _bin_fast(q: np.ndarray, cls: np.ndarray, azimuths: np.ndarray, K: np.ndarray | None,
              lo: float, hi: float, slack: float, rng: np.random.Generator, resolve: str,
              unlabelled: str) -> tuple[np.ndarray, np.ndarray]:
    """The rest of ``accumulate_points`` with kernels for the per-point passes (azimuth pose,
    exact band, range bin and compress, resolve); arctan2 and hypot stay numpy's."""
    A = azimuths.size
    x, y, z = q
    n = x.size
    cls = np.array(cls, np.uint8)                 # compressed in place below
    if K is not None and n:
        a = fast_azimuth_index(x, y, azimuths)
        x2, y2, in_band = np.empty_like(x), np.empty_like(y), np.empty(n, bool)
        # the same float32 thresholds as the reference's comparisons with Python floats
        azimuth_move_kernel(x, y, z, a, K.astype(np.float32), np.float32(-lo - slack),
                            np.float32(-hi + slack), np.float32(-lo), np.float32(-hi), x2, y2, in_band)
    else:
        x2, y2, in_band = np.array(x), np.array(y), np.ones(n, bool)
    r = np.empty(n, np.int32)
    k = range_keep_kernel(np.hypot(x2, y2), np.float32(1.0 / RADAR_RESOLUTION_M), in_band, N_BINS,
                          x2, y2, cls, r)
    cell = fast_cells(x2[:k], y2[:k], r[:k], azimuths, N_BINS)
    label, count = resolve_cells_fast(cell, cls[:k], A * N_BINS, resolve, rng, unlabelled)
    return label.reshape(A, N_BINS), count.reshape(A, N_BINS)


def write_polar_labels(path: str | os.PathLike, label: np.ndarray, count: np.ndarray) -> None:
    """The polar grid as the stage's output, sparse: the cells that points reached (a few % of
    the 1.5M) with their label and count, and the labels of all other cells as runs along the
    flattened grid (start, label): free space makes long runs of Empty and of ignore, a cell
    with points does not break a run. Exact for any grid. The dense grids were 4.5 MB per
    scan, and writing and hashing them cost more than 10 % of the stage."""
    flat_l, flat_c = np.ascontiguousarray(label, np.uint8).ravel(), np.ascontiguousarray(count, np.uint16).ravel()
    cells, run_start, run_label = sparse_layout(flat_l, flat_c)
    write_npz(path, shape=np.array(label.shape, np.int64), run_start=run_start, run_label=run_label,
              cells=cells, cell_label=flat_l[cells], cell_count=flat_c[cells])


def sparse_layout(flat_label: np.ndarray, flat_count: np.ndarray, kernel: bool | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cells int32: the cells with points; run_start int32, run_label uint8: the runs of the
    labels of all other cells, a cell with points continuing the run before it, leading ones
    the first run). The kernel does it in one pass (numpy's nonzero on uint16 alone took 5 ms)."""
    if use_kernels(kernel):
        n = flat_label.size
        cells, start, lab = np.empty(n, np.int32), np.empty(n, np.int32), np.empty(n, np.uint8)
        n_cells, n_runs = _sparse_kernel(np.ascontiguousarray(flat_label), np.ascontiguousarray(flat_count),
                                         cells, start, lab)
        if n_runs == 0:
            return cells[:n_cells].copy(), np.zeros(1, np.int32), np.full(1, IGNORE, np.uint8)
        return cells[:n_cells].copy(), start[:n_runs].copy(), lab[:n_runs].copy()
    cells = np.flatnonzero(flat_count).astype(np.int32)
    bg = flat_count == 0
    if not bg.any():
        return cells, np.zeros(1, np.int32), np.full(1, IGNORE, np.uint8)
    last = np.where(bg, np.arange(bg.size), 0)
    np.maximum.accumulate(last, out=last)                       # the last cell without points
    filled = flat_label[last]
    if not bg[0]:
        filled[:np.argmax(bg)] = flat_label[np.argmax(bg)]
    start = np.flatnonzero(filled[1:] != filled[:-1]) + 1
    start = np.concatenate([[0], start]).astype(np.int32)
    return cells, start, filled[start]


@jit
def _sparse_kernel(flat_label, flat_count, cells, start, lab) -> tuple[int, int]:
    """Kernel twin of ``sparse_layout``: one pass."""
    n_cells, n_runs = 0, 0
    for i in range(flat_label.size):
        if flat_count[i] != 0:
            cells[n_cells] = i
            n_cells += 1
        else:
            v = flat_label[i]
            if n_runs == 0:
                start[0], lab[0], n_runs = 0, v, 1
            elif v != lab[n_runs - 1]:
                start[n_runs], lab[n_runs] = i, v
                n_runs += 1
    return n_cells, n_runs


def read_polar_labels(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(label (400, 3768) uint8, count (400, 3768) uint16) of an accumulate output;
    FormatError naming the file when it is not one. Also reads the earlier layout (one
    ``fill`` label for all cells without points)."""
    z = read_npz(path, ("shape", "cells", "cell_label", "cell_count") + _background_keys(path))
    shape = tuple(int(v) for v in np.asarray(z["shape"]).ravel())
    cells, lab, cnt = z["cells"], z["cell_label"], z["cell_count"]
    if shape != (N_AZIMUTHS, N_BINS):
        raise FormatError(path, f"polar label grid is {shape}, expected {(N_AZIMUTHS, N_BINS)}")
    if not (cells.ndim == lab.ndim == cnt.ndim == 1 and cells.size == lab.size == cnt.size):
        raise FormatError(path, f"cells / cell_label / cell_count differ in shape: "
                                f"{cells.shape}, {lab.shape}, {cnt.shape}")
    n = N_AZIMUTHS * N_BINS
    if cells.size and (cells.min() < 0 or cells.max() >= n):
        raise FormatError(path, "cell index outside the polar grid")
    if "fill" in z:
        label = np.full(n, np.asarray(z["fill"], np.uint8), np.uint8)
    else:
        start, rl = np.asarray(z["run_start"]).astype(np.int64), np.asarray(z["run_label"], np.uint8)
        if not (start.ndim == rl.ndim == 1 and start.size == rl.size and start.size >= 1
                and start[0] == 0 and (np.diff(start) > 0).all() and start[-1] < n):
            raise FormatError(path, "run_start must rise from 0 inside the polar grid, one run_label each")
        label = np.repeat(rl, np.diff(np.append(start, n)))
    count = np.zeros(n, np.uint16)
    label[cells] = lab
    count[cells] = cnt
    return label.reshape(shape), count.reshape(shape)


def _background_keys(path: str | os.PathLike) -> tuple[str, ...]:
    """The arrays holding the cells without points: runs, or (earlier layout) one fill."""
    try:
        with np.load(path, allow_pickle=False) as z:
            names = set(z.files)
    except (OSError, ValueError, EOFError):
        return ("run_start", "run_label")            # read_npz then names the file and the error
    return ("fill",) if "fill" in names and "run_start" not in names else ("run_start", "run_label")


class RadarHeader(NamedTuple):
    """A radar scan's per-azimuth timestamps (int64 µs) and angles (float64 rad), as
    ``RadarScan.timestamps`` / ``.azimuths``."""

    timestamps: np.ndarray
    azimuths: np.ndarray


def read_radar_header(path: str | os.PathLike) -> RadarHeader:
    """The azimuth rows' 11 header bytes of a radar PNG without decoding the 3768 power bins:
    inflate the image data and undo the row filters on those bytes only (a PNG filter looks at
    the bytes to the left and above, never to the right). 13 ms instead of cv2's 23 with zlib's
    inflate, 4 with libdeflate's (``_inflate.inflate``, where the system has it). Anything but an 8-bit greyscale, non-interlaced PNG of the radar's size is read by
    ``load_radar`` (whose errors name the file)."""
    from pipeline.robotcar import load_radar

    head = _png_row_heads(path, RADAR_PNG_SHAPE, RADAR_HEADER_BYTES)
    if head is None:
        scan = load_radar(path)
        return RadarHeader(scan.timestamps.astype(np.int64), scan.azimuths)
    ts = np.ascontiguousarray(head[:, 0:8]).view("<i8")[:, 0].astype(np.int64)
    enc = np.ascontiguousarray(head[:, 8:10]).view("<u2")[:, 0]
    return RadarHeader(ts, enc.astype(np.float64) / ENCODER_SIZE * (2 * np.pi))


def _png_row_heads(path: str | os.PathLike, shape: tuple[int, int], n: int) -> np.ndarray | None:
    """The first ``n`` bytes of every row (H, n) uint8 of a plain 8-bit greyscale PNG of
    ``shape`` (H, W), or None when the file is anything else (or unreadable)."""
    rows = png_rows(path, shape)
    if rows is None:
        return None
    out = np.empty((shape[0], n), np.uint8)
    return out if _unfilter_heads(np.ascontiguousarray(rows[:, :n + 1]), out) else None


@jit
def _unfilter_heads(rows, out) -> bool:
    """PNG row filters (1 byte per pixel) undone on the first bytes of each row: rows (H, n + 1)
    filter type then n filtered bytes, out (H, n). False on an unknown filter type."""
    H, n = out.shape
    for r in range(H):
        f = rows[r, 0]
        for i in range(n):
            a = np.int64(out[r, i - 1]) if i > 0 else 0
            b = np.int64(out[r - 1, i]) if r > 0 else 0
            c = np.int64(out[r - 1, i - 1]) if r > 0 and i > 0 else 0
            if f == 0:
                pred = 0
            elif f == 1:
                pred = a
            elif f == 2:
                pred = b
            elif f == 3:
                pred = (a + b) // 2
            elif f == 4:
                p = a + b - c
                pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
            else:
                return False
            out[r, i] = (np.int64(rows[r, i + 1]) + pred) & 255
    return True


def _origin(chain) -> np.ndarray:
    """The per-sequence world origin of float32 world points (fuse stores its points so)."""
    return sequence_origin(chain)


def _shift(T: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """T (..., 4, 4) acting on world points -> the same map acting on points minus ``origin``."""
    out = np.array(T, dtype=np.float64, copy=True)
    out[..., :3, 3] += out[..., :3, :3] @ origin
    return out


def run(item: Item, params: Params, ctx: RunContext) -> dict:
    m = item.meta
    src = Path(item.inputs[0])
    scan = read_radar_header(src)
    chain = _seq.pose_chain(m["sequence"], m["calibration"], m["pose_source"])
    T_vr = _seq.extrinsics(m["sequence"], m["calibration"], "radar")
    origin = _origin(chain)
    az_ts = scan.timestamps.astype(np.int64)
    t_mid = int(az_ts[0] + (az_ts[-1] - az_ts[0]) // 2)
    T_mid = _shift(se3_inverse(_radar_poses(chain, T_vr, np.array([t_mid]), src)[0]), origin)
    az_poses = None
    if params.motion_compensation:
        az_poses = _shift(se3_inverse(_radar_poses(chain, T_vr, az_ts, src)), origin)   # T_radar(t_a)_world
    free = params.unlabelled == "free_space"
    band = tuple(float(b) for b in params.height_band_m)
    parts, rays = _gather(item, params, ctx, chain, T_vr, origin, src)
    label, count = accumulate_points(parts, scan.azimuths, T_mid, az_poses,
                                     band, rng_for(ctx.seed, NAME, item.key), params.resolve,
                                     "ignore" if free else params.unlabelled,
                                     beam_elevation_deg=params.beam_elevation_deg)
    if free:
        label = free_space_labels(label, count, rays, scan.azimuths, T_mid, az_poses, band,
                                  _free_band(params), float(params.free_margin_m),
                                  float(params.free_min_range_m), _shadow(params))
    write_polar_labels(ctx.output_path, label, count)
    info = {"scans": len(item.deps), "labelled_cells": int((count > 0).sum()), "peak_rss_mb": peak_rss_mb()}
    if free:
        info.update(ray_scans=len(rays), empty_cells=int((label == EMPTY).sum()))
    return info


def _free_band(params: Params) -> tuple[float, float, float]:
    """Where rays carve: (lo, hi, slope), heights h with h >= lo and h + slope * range <= hi
    (``freespace.clip_to_band``); lo, hi from ``free_band_m`` or the height band itself, slope
    = tan(free_below_beam_deg): a ray passing within that angle below the beam centre, or
    above it, may pass over an object the radar sees, so it proves nothing there."""
    lo, hi = (float(b) for b in (params.height_band_m if params.free_band_m is None else params.free_band_m))
    return lo, hi, float(np.tan(np.radians(float(params.free_below_beam_deg))))


def _shadow(params: Params) -> tuple[int, int]:
    """(range bins, azimuths) of an object cell's shadow (``freespace.compose``)."""
    return int(round(float(params.free_shadow_m) / RADAR_RESOLUTION_M)), int(params.free_shadow_azimuths)


def _gather(item: Item, params: Params, ctx: RunContext, chain, T_vr: np.ndarray,
            origin: np.ndarray, src: Path) -> tuple[list, list]:
    """The radar scan's sources from the cache (loading what is missing): every LiDAR scan's
    static points, the moving-class points of the scans within ``moving_window_s``, and with
    free space the rays of the scans within ``free_window_s``."""
    m = item.meta
    lut = trainid_lut(params.class_map)
    free = params.unlabelled == "free_space"
    scan_ts = np.asarray(m["scan_timestamps"], np.int64)
    take_moving, take_rays = window_masks(scan_ts, int(m["timestamp"]), params.moving_window_s,
                                          params.free_window_s if free else None)
    setup = RaySetup(None, _free_band(params), float(params.free_margin_m), params.free_rays == "column")
    ray_key = (setup.band, setup.margin, setup.columns) if free else None
    T_w_rscans = _radar_poses(chain, T_vr, scan_ts, src) if scan_ts.size else np.zeros((0, 4, 4))
    parts, rays = [], []
    lut_key, origin_key = lut.tobytes(), tuple(origin)
    for i, ((stage, key), ts, lidar, T_w_rs) in enumerate(zip(item.deps, scan_ts, m["scan_lidars"], T_w_rscans)):
        path = ctx.upstream_output(stage, key)

        def load(path=path, ts=int(ts), lidar=lidar, T_w_rs=T_w_rs) -> CachedScan:
            with_rays = None
            if free:
                T_vl = _seq.extrinsics(m["sequence"], m["calibration"], lidar)
                knots = _origin_knots(chain, T_vl, ts, int(m["lidar_periods_us"].get(lidar, 0)), origin)
                with_rays = dataclasses.replace(setup, knots=knots)
            return _load_scan(path, lut, origin, _shift(se3_inverse(T_w_rs), origin), with_rays)

        c = _CACHE.get((str(path), os.path.getmtime(path), lut_key, origin_key, ray_key), load)
        parts.append(c.static)
        if take_moving[i]:
            parts.append(c.moving)
        if take_rays[i]:
            rays.append(c.rays)
    return parts, rays


def window_masks(scan_ts: np.ndarray, t_radar: int, moving_window_s: float | None,
                 free_window_s: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Which LiDAR scans (times in µs) give moving-class labels (within ``moving_window_s`` of
    the radar scan; None: all) and which carve free space (within ``free_window_s``; None:
    none)."""
    dt = np.abs(np.asarray(scan_ts, np.int64) - int(t_radar))
    within = lambda s: dt <= int(round(float(s) * 1e6))      # noqa: E731
    take_moving = np.ones(dt.size, bool) if moving_window_s is None else within(moving_window_s)
    take_rays = np.zeros(dt.size, bool) if free_window_s is None else within(free_window_s)
    return take_moving, take_rays


def free_space_labels(label: np.ndarray, count: np.ndarray, rays: list, azimuths: np.ndarray,
                      T_mid: np.ndarray, az_poses: np.ndarray | None, band: tuple[float, float],
                      free_band: tuple[float, float], margin: float, min_range: float,
                      shadow: tuple[int, int] = (0, 0)) -> np.ndarray:
    """The grid with observed free space: cells with labelled points as they are (``label``,
    ``count`` from ``accumulate_points`` with unlabelled="ignore"); the others Empty where a
    ray of ``rays`` (freespace.RayScan) crossed the band, ignore elsewhere. T_mid, az_poses:
    as for ``accumulate_points`` (frame F = world minus the sequence origin); shadow: (range
    bins, azimuths) behind object cells that stay ignore (``freespace.compose``)."""
    K = None if az_poses is None else mid_to_azimuth(T_mid, az_poses)
    diff, blocked = freespace.carve(rays, T_mid, K, azimuths, band, free_band, margin, min_range,
                                    label.shape[1])
    return freespace.compose(label, count, diff, blocked, *shadow)
