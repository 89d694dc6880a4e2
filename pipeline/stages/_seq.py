"""Per-process caches of what every item of a sequence re-reads (the Sequence index, its pose
chain, camera models), and the nearest-in-time matching the segment and fuse plans share."""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from pipeline.geometry.se3 import se3_inverse
from pipeline.stage_api import PlanContext


def calibration_dir(calibration: Mapping[str, Any], seq_root: str | Path) -> str:
    """The calibration dir of a sequence (its parent unless the context names one)."""
    root = Path(seq_root)
    cal = calibration.get(root.name) if calibration else None
    return str(cal) if cal is not None else str(root.parent)


def _signature(root: str) -> tuple:
    """mtimes of the index files a Sequence reads (timestamps, pose CSVs): a long-lived worker
    must not keep answering from a drive that changed on disk."""
    sig = []
    for d in (root, os.path.join(root, "gps"), os.path.join(root, "vo"), os.path.join(root, "gt")):
        try:
            with os.scandir(d) as it:
                sig += [(e.name, e.stat().st_mtime_ns) for e in it
                        if e.name.endswith((".timestamps", ".csv"))]
        except FileNotFoundError:
            pass
    return tuple(sorted(sig))


def open_sequence(root: str, calibration: str):
    """The Sequence index of ``root`` (cached per process while its index files are unchanged)."""
    return _open_sequence(str(root), str(calibration), _signature(str(root)))


@lru_cache(maxsize=16)
def _open_sequence(root: str, calibration: str, signature: tuple):
    from pipeline.robotcar import Sequence
    return Sequence(Path(root), Path(calibration))


def pose_chain(root: str, calibration: str, source: str):
    """T_world_vehicle chain of a sequence (read once per process while unchanged)."""
    return _pose_chain(str(root), str(calibration), source, _signature(str(root)))


@lru_cache(maxsize=16)
def _pose_chain(root: str, calibration: str, source: str, signature: tuple):
    return _open_sequence(root, calibration, signature).pose_chain(source)


@lru_cache(maxsize=64)
def extrinsics(root: str, calibration: str, sensor: str) -> np.ndarray:
    T = np.asarray(open_sequence(root, calibration).extrinsics(sensor), dtype=np.float64)
    T.setflags(write=False)
    return T


@lru_cache(maxsize=64)
def camera_model(root: str, calibration: str, camera: str, width: int, height: int):
    """The camera's model for an image of (width, height): the ``models/`` beside a drive
    describe its images as stored (the simulator writes models for its reduced-size images),
    so the intrinsics are taken as they are and only the size comes from the image."""
    return open_sequence(root, calibration).camera_model(camera, width=int(width), height=int(height))


def sensor_poses(chain, T_vehicle_sensor: np.ndarray, ts: np.ndarray) -> np.ndarray:
    """T_world_sensor at times ``ts`` (any shape) -> ts.shape + (4, 4)."""
    return chain.at(np.asarray(ts, dtype=np.int64)) @ T_vehicle_sensor


def world_to_sensor(chain, T_vehicle_sensor: np.ndarray, ts: np.ndarray) -> np.ndarray:
    """T_sensor_world at times ``ts``."""
    return se3_inverse(sensor_poses(chain, T_vehicle_sensor, ts))


def nearest_times(candidates: np.ndarray, t: np.ndarray) -> np.ndarray:
    """For each time in ``t`` the nearest of the sorted ``candidates`` (ties: the earlier)."""
    c = np.asarray(candidates, dtype=np.int64)
    t = np.asarray(t, dtype=np.int64)
    if c.size == 0:
        raise ValueError("no candidate timestamps")
    j = np.clip(np.searchsorted(c, t), 1, max(c.size - 1, 1))
    if c.size == 1:
        return np.repeat(c, t.size)
    left = c[j - 1]
    right = c[j]
    return np.where(np.abs(t - left) <= np.abs(right - t), left, right)


def lidar_stride(ctx: PlanContext) -> int:
    """accumulate.lidar_stride (its Params own it; 1 without an accumulate stage): accumulation
    uses every n-th LiDAR scan, so fuse and segment plan only those scans (and the images they
    need) instead of computing and discarding."""
    accumulate = ctx.stage_params.get("accumulate")
    return 1 if accumulate is None else accumulate.lidar_stride


def used_lidar_timestamps(seq, lidar: str, stride: int) -> np.ndarray:
    """The scans of ``lidar`` the pipeline uses: every ``stride``-th of the sequence."""
    return seq.timestamps(lidar)[::stride]


def sequences_of(ctx) -> list[Path]:
    return [Path(s) for s in ctx.sequences]
