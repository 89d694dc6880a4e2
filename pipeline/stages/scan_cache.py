"""One fused LiDAR scan reduced to what accumulation needs (its points as PointGroups, with
free space its rays), loaded once per process and kept in an LRU shared by consecutive radar
scans."""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import FormatError

from . import freespace
from .fuse import firing_fraction, read_fused
from .point_groups import PointGroup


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


class ScanCache:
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


SCAN_CACHE = ScanCache(int(os.environ.get("RSS_ACCUMULATE_CACHE_MB", "768")) * 2 ** 20)


@dataclass(frozen=True)
class RaySetup:
    """What caching a scan's rays needs: its origin knots (``origin_knots``) and the
    selection's settings (band, margin, one ray per column or all)."""

    knots: np.ndarray | None
    band: tuple[float, float]
    margin: float
    columns: bool


def load_scan(path: Path, lut: np.ndarray, origin: np.ndarray, T_radar_world: np.ndarray,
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


def origin_knots(chain, T_vl: np.ndarray, t_scan: int, period_us: int, origin: np.ndarray) -> np.ndarray:
    """(3, 3) the LiDAR's origin at its revolution's start, middle and end (rows, world minus
    ``origin``): fuse's firing-time model (file time = middle firing; period <= 0: the scan
    time for every point), so ray origins blend like the points do."""
    knots = int(t_scan) + np.rint(np.array([-0.5, 0.0, 0.5]) * max(int(period_us), 0)).astype(np.int64)
    return (chain.at(knots) @ T_vl)[:, :3, 3] - origin
