"""The radar's pose in the world at given times (each azimuth's, a scan's mid time): the pose
chain composed with the vehicle -> radar extrinsic. Accumulate and stack both move points and
scans with it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.errors import PoseCoverageError


def radar_poses_at(chain, T_vehicle_radar: np.ndarray, times: np.ndarray, where: str | Path) -> np.ndarray:
    """T_world_radar (N, 4, 4) at ``times`` (N,) int64 µs; PoseCoverageError naming ``where``
    (the scan's file) when the pose chain does not cover them."""
    try:
        return chain.at(times) @ T_vehicle_radar
    except PoseCoverageError as err:
        raise PoseCoverageError(f"{where}: no pose coverage for this scan ({err})") from None


def scan_mid_time(azimuth_times: np.ndarray) -> int:
    """The middle of a radar scan's sweep (µs), halfway between its first and last azimuth:
    the one time whose pose stands for the whole scan without motion compensation."""
    az_ts = np.asarray(azimuth_times, np.int64)
    return int(az_ts[0] + (az_ts[-1] - az_ts[0]) // 2)
