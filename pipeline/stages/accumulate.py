"""Stage 3, accumulate: one radar scan -> polar label grid (400 x 3768) from many LiDAR scans.

Labelled points of the fused LiDAR scans in [t - window_before_s, t + window_after_s] (or
within ``window_m`` of path distance), every ``lidar_stride``-th scan, are moved into the
radar frame **at the time of the azimuth they fall in**: a first pass with the scan's
mid-time pose finds each point's azimuth, a second applies that azimuth's own pose (one 4x4
per azimuth, indexed per point) and recomputes azimuth and range. Points within the height
band around the radar plane are binned; a cell's label is its points' most frequent class
(vote, the default: closer to the visible truth) or drawn from them (random: equal probability
per point, the paper), trainIds mapped to the 7 radar classes by
``class_map``. Moving classes can be limited to scans within ``moving_window_s``. Beam-centre
support (``centre_support_deg``): an object cell is kept only where a labelled point lies within
that angle of its azimuth's beam centre, in the cell or at most ``centre_depth_m`` in front of it
(a wall seen at grazing incidence crosses an azimuth cell over metres of range, most of them in
front of where the beam centre meets it); the others take ignore, keeping their count.

Cells without labelled points (``unlabelled``): ``free_space`` (default) makes a cell Empty only
where a LiDAR ray of a scan within ``free_window_s`` crossed the height band above it without a
return there (``freespace``: observed free space), and ignore where nothing was observed or an
unlabelled return of those scans lies in it; ``empty`` / ``ignore`` (ablations, today's grids
exactly) give every such cell one label. Labelled points always win over free space (a car seen
in the moving window stays a car however many earlier or later rays crossed its place); rays of
every return carve, labelled or not, and moving-class returns outside the moving window carve
without being labels.

Per LiDAR scan work (loading the fuse output, class mapping, bucketing its points by height
above its own radar plane: ``point_groups.PointGroup``) is done once per process and kept in an
LRU shared by consecutive radar scans (``scan_cache``); per radar scan, each LiDAR scan
contributes one height slice (``point_gates``), binned into the grid (``label_grid``). With
free space the cache also keeps the scan's rays (``freespace.RayScan``). The per-point passes
run as numba kernels that give the numpy path's grids bit for bit (``binning.py``); of the radar
PNG only the azimuth rows' header bytes are decoded (``radar_header``); the radar's poses come
from ``radar_poses``. The output is sparse (``polar_labels``).
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.classes import EMPTY, trainid_lut
from pipeline.errors import ConfigError
from pipeline.geometry.polar import RADAR_RESOLUTION_M
from pipeline.geometry.se3 import se3_inverse
from pipeline.seeding import rng_for
from pipeline.stage_api import Item, PlanContext, RunContext

from . import _seq
from ._io import peak_rss_mb
from .fuse import sequence_origin
from .label_grid import accumulate_points, free_space_labels
from .polar_labels import write_polar_labels
from .radar_header import read_radar_header
from .radar_poses import radar_poses_at, scan_mid_time
from .scan_cache import SCAN_CACHE, CachedScan, RaySetup, load_scan, origin_knots

NAME = "accumulate"
OUTPUT_EXT = ".npz"
UPSTREAM: tuple[str, ...] = ("fuse",)
# plan([one sequence]) is that sequence's items of plan(all) given its fuse items (engine/plan.py);
# stack is not: it assigns splits jointly over every sequence
PLAN_PER_SEQUENCE = True


@dataclass(frozen=True)
class Params:
    window_before_s: float = 8.0
    window_after_s: float = 8.0
    window_m: float | None = None
    lidar_stride: int = 4
    moving_window_s: float | None = 0.5
    height_band_m: tuple[float, float] = (-2.0, 2.0)
    motion_compensation: bool = True
    resolve: Literal["random", "vote"] = "vote"
    unlabelled: Literal["free_space", "empty", "ignore"] = "free_space"
    free_window_s: float = 0.5     # free space from the LiDAR scans this close in time
    free_margin_m: float = 0.2     # a ray stops carving this far (in the plane) short of its return
    free_min_range_m: float = 2.0  # rays carve from this range on (nearer: ego vehicle, radar clutter)
    free_rays: Literal["column", "all"] = "column"   # column: per firing column the ray reaching furthest
    free_band_m: tuple[float, float] | None = (-3.0, 0.0)   # heights where a ray's crossing carves (None: height_band_m)
    free_below_beam_deg: float = 4.6   # a ray carves only this far below the beam centre (0: the whole band)
    beam_elevation_deg: float | None = 4.6   # points further above/below the beam centre take no label
    free_shadow_m: float = 1.0     # free cells this far (range) behind an object/blocked cell stay ignore
    free_shadow_azimuths: int = 0  # ... and behind one on an azimuth this many either side
    # an object cell is kept only where, on its azimuth, a labelled object point lies within this
    # angle of the beam centre, in the cell or at most centre_depth_m in front of it (None: off)
    centre_support_deg: float | None = None
    centre_depth_m: float = 1.0    # ... the radar's echo spans about this depth behind a surface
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
    if params.centre_support_deg is not None and not 0.0 < float(params.centre_support_deg) <= 0.45:
        raise ConfigError("stages.accumulate.centre_support_deg: must be in (0, 0.45] degrees (half an "
                          "azimuth step) or null")
    if not float(params.centre_depth_m) >= 0:
        raise ConfigError("stages.accumulate.centre_depth_m: must be >= 0 (metres)")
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
    firing = ctx.stage_params["fuse"].point_times == "firing"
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
            chain = _seq.pose_chain(str(root), cal, ctx.poses)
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
                      "pose_source": ctx.poses}))
    return items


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
    origin = sequence_origin(chain)        # fuse stores its float32 points relative to it
    az_ts = scan.timestamps.astype(np.int64)
    T_w_mid = radar_poses_at(chain, T_vr, np.array([scan_mid_time(az_ts)]), src)[0]
    T_mid = _shift(se3_inverse(T_w_mid), origin)
    az_poses = None
    if params.motion_compensation:
        az_poses = _shift(se3_inverse(radar_poses_at(chain, T_vr, az_ts, src)), origin)   # T_radar(t_a)_world
    free = params.unlabelled == "free_space"
    band = tuple(float(b) for b in params.height_band_m)
    parts, rays = _gather(item, params, ctx, chain, T_vr, origin, src)
    label, count = accumulate_points(parts, scan.azimuths, T_mid, az_poses,
                                     band, rng_for(ctx.seed, NAME, item.key), params.resolve,
                                     "ignore" if free else params.unlabelled,
                                     beam_elevation_deg=params.beam_elevation_deg,
                                     centre_support=_centre_support(params))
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


def _centre_support(params: Params) -> tuple[float, int] | None:
    """(angle rad, depth bins) of the beam-centre support (``point_gates.centre_supported``), or
    None. A wall seen at grazing incidence crosses an azimuth cell over metres of range, and its
    points fill all of them; on the beam centre, which the radar's echo peaks on, the wall starts
    only where it crosses that ray, where the visible truth (sampled on the beam centre) starts
    it. The simulated radar's 1.8 deg beam still returns echoes from the cells in front (its
    side sub-rays meet the wall there), so this matches the truth's simplification, not the
    echo: off by default until the truth accounts for the beam's width."""
    if params.centre_support_deg is None:
        return None
    return (float(np.radians(float(params.centre_support_deg))),
            int(round(float(params.centre_depth_m) / RADAR_RESOLUTION_M)))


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
    T_w_rscans = radar_poses_at(chain, T_vr, scan_ts, src) if scan_ts.size else np.zeros((0, 4, 4))
    parts, rays = [], []
    lut_key, origin_key = lut.tobytes(), tuple(origin)
    paths = _upstream_paths(item.deps, ctx)
    for i, (path, ts, lidar, T_w_rs) in enumerate(zip(paths, scan_ts, m["scan_lidars"], T_w_rscans)):

        def load(path=path, ts=int(ts), lidar=lidar, T_w_rs=T_w_rs) -> CachedScan:
            with_rays = None
            if free:
                T_vl = _seq.extrinsics(m["sequence"], m["calibration"], lidar)
                knots = origin_knots(chain, T_vl, ts, int(m["lidar_periods_us"].get(lidar, 0)), origin)
                with_rays = dataclasses.replace(setup, knots=knots)
            return load_scan(Path(path), lut, origin, _shift(se3_inverse(T_w_rs), origin), with_rays)

        c = SCAN_CACHE.get((path, os.path.getmtime(path), lut_key, origin_key, ray_key), load)
        parts.append(c.static)
        if take_moving[i]:
            parts.append(c.moving)
        if take_rays[i]:
            rays.append(c.rays)
    return parts, rays


_UPSTREAM_PATHS: dict[tuple[str, str], str] = {}


def _upstream_paths(deps, ctx: RunContext) -> list[str]:
    """``ctx.upstream_output`` of every dep, as strings, remembered per process: consecutive
    radar scans share all but a few of their ~145 LiDAR scans, and each call builds a Path (7 ms
    a radar scan in all). The engine's mapping is fixed for a run (its work dir and the stages'
    extensions); the first dep is asked every time, and a different answer (another run in this
    process) forgets the others, as does a long drive's 100 000th."""
    if not deps:
        return []
    first = str(ctx.upstream_output(*deps[0]))
    if _UPSTREAM_PATHS.get(deps[0]) != first or len(_UPSTREAM_PATHS) > 100_000:
        _UPSTREAM_PATHS.clear()
        _UPSTREAM_PATHS[deps[0]] = first
    out = []
    for dep in deps:
        path = _UPSTREAM_PATHS.get(dep)
        if path is None:
            path = _UPSTREAM_PATHS[dep] = str(ctx.upstream_output(*dep))
        out.append(path)
    return out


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
