"""Stage 3, accumulate: one radar scan -> polar label grid (400 x 3768) from many LiDAR scans.

Labelled points of the fused LiDAR scans in [t - window_before_s, t + window_after_s] (or
within ``window_m`` of path distance), every ``lidar_stride``-th scan, are moved into the
radar frame **at the time of the azimuth they fall in**: a first pass with the scan's
mid-time pose finds each point's azimuth, a second applies that azimuth's own pose (one 4x4
per azimuth, indexed per point) and recomputes azimuth and range. Points within the height
band around the radar plane are binned; a cell's label is drawn from its points (random:
equal probability per point, the paper; or vote), trainIds mapped to the 7 radar classes by
``class_map``. Moving classes can be limited to scans within ``moving_window_s``.

Per LiDAR scan work (loading the fuse output, moving it into its own radar frame) is done
once per process and kept in an LRU shared by consecutive radar scans.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline.classes import MOVING_CLASSES, TRAIN_ID, trainid_lut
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
class _ScanCache:
    """LRU of fused scans reduced to what accumulation needs: labelled points (float32) in the
    radar frame at the scan's own time, and their trainIds. Bounded by bytes."""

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
        size = sum(a.nbytes for a in val)
        self.data[key] = val
        self.bytes += size
        while self.bytes > self.max_bytes and len(self.data) > 1:
            _, old = self.data.popitem(last=False)
            self.bytes -= sum(a.nbytes for a in old)
        return val


_CACHE = _ScanCache(int(os.environ.get("RSS_ACCUMULATE_CACHE_MB", "768")) * 2 ** 20)


# Points are pre-filtered per LiDAR scan with the height band widened by this margin, in the
# radar frame at the scan's own time (the radar plane tilts little between nearby scans); the
# exact band is applied per radar scan.
CACHE_BAND_MARGIN_M = 0.75


def _load_scan(path: Path, T_radar_world: np.ndarray, band: tuple[float, float]
               ) -> tuple[np.ndarray, np.ndarray]:
    z = read_npz(path, ("points_world", "label"))
    keep = z["label"] != 255
    pw = z["points_world"][keep]
    p = (pw @ T_radar_world[:3, :3].T + T_radar_world[:3, 3]).astype(np.float32)
    h = -p[:, 2]
    rmax = N_BINS * RADAR_RESOLUTION_M + 5.0
    ok = ((h >= band[0] - CACHE_BAND_MARGIN_M) & (h <= band[1] + CACHE_BAND_MARGIN_M)
          & (np.abs(p[:, 0]) < rmax) & (np.abs(p[:, 1]) < rmax))
    return np.ascontiguousarray(p[ok]), z["label"][keep][ok].astype(np.uint8)


def _radar_poses(chain, T_vr: np.ndarray, ts: np.ndarray, where: Path) -> np.ndarray:
    try:
        return chain.at(ts) @ T_vr
    except PoseCoverageError as err:
        raise PoseCoverageError(f"{where}: no pose coverage for this scan ({err})") from None


def accumulate_points(parts: list[tuple[np.ndarray, np.ndarray]], azimuths: np.ndarray,
                      az_correction: np.ndarray | None, height_band: tuple[float, float],
                      rng: np.random.Generator, resolve: str, unlabelled: str
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Bin points (in the radar frame at the scan's mid time) into the polar grid.

    parts: (points (N,3) float32 mid-time radar frame, radar class (N,) uint8) per LiDAR scan.
    az_correction: (A, 4, 4) T_radar(t_a)_radar(t_mid) or None (one pose for the whole scan).
    """
    A = azimuths.size
    if parts:
        p = np.concatenate([q for q, _ in parts]) if len(parts) > 1 else parts[0][0]
        cls = np.concatenate([c for _, c in parts]) if len(parts) > 1 else parts[0][1]
    else:
        p, cls = np.zeros((0, 3), np.float32), np.zeros(0, np.uint8)
    lo, hi = float(height_band[0]), float(height_band[1])
    margin = 1.0 if az_correction is not None else 0.0
    h = -p[:, 2]                                  # z is down: height above the radar plane
    rmax = N_BINS * RADAR_RESOLUTION_M + margin
    keep = (h >= lo - margin) & (h <= hi + margin) & (np.abs(p[:, 0]) < rmax) & (np.abs(p[:, 1]) < rmax)
    p, cls = p[keep], cls[keep]
    x, y, z = (np.ascontiguousarray(p[:, i]) for i in range(3))
    if az_correction is not None and p.shape[0]:
        a = azimuth_index(x, y, azimuths)
        C = az_correction.astype(np.float32)
        col = {(i, j): np.ascontiguousarray(C[:, i, j]) for i in range(3) for j in range(4)}

        def row(i):
            out = np.take(col[i, 0], a) * x
            out += np.take(col[i, 1], a) * y
            out += np.take(col[i, 2], a) * z
            out += np.take(col[i, 3], a)
            return out
        x, y, z = row(0), row(1), row(2)
    a = azimuth_index(x, y, azimuths)
    r = range_bin(x, y, RADAR_RESOLUTION_M)
    ok = (z <= -lo) & (z >= -hi) & (r < N_BINS)       # height = -z within the band
    cell = a[ok] * np.int32(N_BINS) + r[ok]
    label, count = resolve_cells(cell, cls[ok], A * N_BINS, resolve, rng, unlabelled)
    return label.reshape(A, N_BINS), count.reshape(A, N_BINS)


def run(item: Item, params: Params, ctx: RunContext) -> dict:
    from pipeline.robotcar import load_radar

    m = item.meta
    src = Path(item.inputs[0])
    scan = load_radar(src)
    chain = _seq.pose_chain(m["sequence"], m["calibration"], m["pose_source"])
    T_vr = _seq.extrinsics(m["sequence"], m["calibration"], "radar")
    az_ts = scan.timestamps.astype(np.int64)
    t_mid = int(az_ts[0] + (az_ts[-1] - az_ts[0]) // 2)
    T_w_rmid = _radar_poses(chain, T_vr, np.array([t_mid]), src)[0]
    T_rmid_w = se3_inverse(T_w_rmid)
    correction = None
    if params.motion_compensation:
        T_w_ra = _radar_poses(chain, T_vr, az_ts, src)
        correction = se3_inverse(T_w_ra) @ T_w_rmid          # T_radar(t_a)_radar(t_mid)

    lut = trainid_lut(params.class_map)
    moving = np.zeros(256, bool)
    moving[list(MOVING_CLASSES)] = True
    t_radar = int(m["timestamp"])
    mw = None if params.moving_window_s is None else int(round(float(params.moving_window_s) * 1e6))
    scan_ts = np.asarray(m["scan_timestamps"], np.int64)
    T_w_rscans = _radar_poses(chain, T_vr, scan_ts, src) if scan_ts.size else np.zeros((0, 4, 4))
    parts = []
    for (stage, key), ts, T_w_rs in zip(item.deps, scan_ts, T_w_rscans):
        path = ctx.upstream_output(stage, key)
        T_rs_w = se3_inverse(T_w_rs)
        band = tuple(float(b) for b in params.height_band_m)
        p_s, tid = _CACHE.get((str(path), os.path.getmtime(path), band),
                              lambda: _load_scan(path, T_rs_w, band))
        cls = lut[tid]
        keep = cls != 255
        if mw is not None and abs(int(ts) - t_radar) > mw:
            keep &= ~moving[cls]
        T_mid_s = (T_rmid_w @ T_w_rs).astype(np.float32)     # small: scan frame -> mid frame
        p = p_s[keep] @ T_mid_s[:3, :3].T + T_mid_s[:3, 3]
        parts.append((p, cls[keep]))
    label, count = accumulate_points(parts, scan.azimuths, correction, tuple(params.height_band_m),
                                     rng_for(ctx.seed, NAME, item.key), params.resolve,
                                     params.unlabelled)
    write_npz(ctx.output_path, label=label, count=count)
    return {"scans": len(parts), "labelled_cells": int((count > 0).sum()), "peak_rss_mb": peak_rss_mb()}
