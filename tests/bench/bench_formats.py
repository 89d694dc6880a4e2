"""Formats + geometry hot paths, each beside the bare operation it builds on:
radar PNG load (+ Cartesian conversion) vs cv2.imread, velodyne .bin load vs np.fromfile,
PoseChain.at for 1e6 timestamps vs np.searchsorted of the same timestamps.
Uses the real sample files when present (../shared/robotcar-sample), else synthetic ones."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

from common import Row, median_time

REPO = Path(__file__).resolve().parents[2]
SAMPLE = Path(os.environ.get("RSS_SAMPLE_DIR", REPO.parent / "shared" / "robotcar-sample")) / \
    "2019-01-10-14-36-48-radar-oxford-10k-partial"


def _files(tmp: Path) -> tuple[Path, Path, str]:
    from pipeline.robotcar import RadarScan, save_radar, save_velodyne_bin

    radar = sorted((SAMPLE / "radar").glob("*.png"))
    lidar = sorted((SAMPLE / "velodyne_left").glob("*.bin"))
    if radar and lidar:
        return radar[0], lidar[0], "real sample"
    rng = np.random.default_rng(0)
    ts = 1_547_131_046_353_776 + np.arange(400, dtype=np.int64) * 630
    power = np.clip(rng.gamma(0.6, 18, (400, 3768)), 0, 136).astype(np.uint8)
    scan = RadarScan(ts, (13 + 14 * np.arange(400)).astype(np.uint16), np.ones(400, bool), power)
    r = save_radar(tmp / f"{ts[0]}.png", scan)
    v = save_velodyne_bin(tmp / "1.bin", rng.normal(size=(21000, 3)).astype(np.float32) * 20,
                          rng.integers(0, 102, 21000).astype(np.float32))
    return r, v, "synthetic"


def run() -> list[Row]:
    from pipeline.geometry import PoseChain, se3_from_xyzrpy
    from pipeline.geometry.polar import polar_to_cartesian
    from pipeline.robotcar import load_radar, load_velodyne_bin, radar_to_cartesian

    cv2.setNumThreads(1)
    rows: list[Row] = []
    with tempfile.TemporaryDirectory() as d:
        radar_png, lidar_bin, src = _files(Path(d))
        imread = median_time(lambda: cv2.imread(str(radar_png), cv2.IMREAD_UNCHANGED), repeat=9)
        t_load = median_time(lambda: load_radar(radar_png), repeat=9)
        rows.append(Row("formats", f"load_radar ({src})", t_load * 1e3, "ms/scan",
                        "cv2.imread", imread * 1e3))
        scan = load_radar(radar_png)
        for res, width in ((0.5, 320), (0.1728, 1000)):
            radar_to_cartesian(scan, None, res, width)   # build the cached grid once
            t = median_time(lambda: radar_to_cartesian(load_radar(radar_png), None, res, width), repeat=9)
            rows.append(Row("formats", f"load_radar + cartesian {width}px", t * 1e3, "ms/scan",
                            "cv2.imread", imread * 1e3))
        # motion-compensated conversion (per-azimuth poses) beside the cached static one
        yaw = np.linspace(-0.1, 0, 400)
        poses = se3_from_xyzrpy(np.stack([np.linspace(-2.5, 0, 400), 0 * yaw, 0 * yaw, 0 * yaw,
                                          0 * yaw, yaw], 1))
        static = median_time(lambda: polar_to_cartesian(scan.power, scan.azimuths, 0.5, 320), repeat=9)
        comp = median_time(lambda: polar_to_cartesian(scan.power, scan.azimuths, 0.5, 320,
                                                      azimuth_poses=poses), repeat=5)
        rows.append(Row("formats", "cartesian 320px motion-compensated", comp * 1e3, "ms/scan",
                        "cartesian 320px static (cached grid)", static * 1e3))

        fromfile = median_time(lambda: np.fromfile(lidar_bin, "<f4"), repeat=15)
        t_bin = median_time(lambda: load_velodyne_bin(lidar_bin), repeat=15)
        rows.append(Row("formats", f"load_velodyne_bin ({src})", t_bin * 1e3, "ms/scan",
                        "np.fromfile", fromfile * 1e3))

    rng = np.random.default_rng(1)
    m = 50 * 3600                                             # one hour of 50 Hz INS poses
    ts = np.int64(1_547_131_046_000_000) + np.arange(m, dtype=np.int64) * 20_000
    v = np.cumsum(rng.normal(scale=0.01, size=(m, 6)), axis=0)
    chain = PoseChain(ts, se3_from_xyzrpy(v))
    q = rng.integers(ts[0], ts[-1] + 1, 1_000_000)
    t_at = median_time(lambda: chain.at(q), repeat=3)
    t_ss = median_time(lambda: np.searchsorted(ts, q), repeat=3)
    rows.append(Row("formats", "PoseChain.at 1e6 random times (180k poses)", 1e6 / t_at, "queries/s",
                    "np.searchsorted", 1e6 / t_ss))
    qs = np.sort(q)                                           # what the stages ask: sorted times
    t_at = median_time(lambda: chain.at(qs), repeat=3)
    t_ss = median_time(lambda: np.searchsorted(ts, qs), repeat=3)
    rows.append(Row("formats", "PoseChain.at 1e6 sorted times (180k poses)", 1e6 / t_at, "queries/s",
                    "np.searchsorted", 1e6 / t_ss))
    return rows


if __name__ == "__main__":
    import sys
    sys.path.insert(0, str(REPO))
    for r in run():
        print(r)
