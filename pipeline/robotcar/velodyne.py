"""Velodyne HDL-32E scans: ``velodyne_*/<ts>.bin`` (points) and ``<ts>.png`` (raw firings).

``.bin``: float32 LE, planar (4, N): all x, all y, all z, all intensity (vehicle-independent
sensor frame, not motion compensated). ``.png``: 8-bit, 106 rows x N columns, one column per
firing: rows 0-31 intensity per laser; rows 32-95 range as uint16 LE (laser k: row 32+2k low
byte, 33+2k high byte; metres = value * 0.002, 0 = invalid); rows 96-97 azimuth uint16 LE in
1/100 degree; rows 98-105 int64 LE timestamp (µs) of the column.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import FormatError

from ._io import atomic_write_bytes, read_bytes, read_png, write_png

# Laser elevation angles (rad) in row order; positive = downwards (the frame's z is down).
HDL32E_ELEVATIONS = np.array([
    -0.1862, -0.1628, -0.1396, -0.1164, -0.0930, -0.0698, -0.0466, -0.0232, 0.0, 0.0232,
    0.0466, 0.0698, 0.0930, 0.1164, 0.1396, 0.1628, 0.1862, 0.2094, 0.2327, 0.2560, 0.2793,
    0.3025, 0.3259, 0.3491, 0.3723, 0.3957, 0.4189, 0.4421, 0.4655, 0.4887, 0.5119, 0.5353,
], dtype=np.float64)
HDL32E_LASERS = 32
HDL32E_RANGE_RESOLUTION_M = 0.002
HDL32E_MINIMUM_RANGE_M = 1.0
HDL32E_BASE_TO_FIRE_HEIGHT_M = 0.090805
RAW_ROWS = 106


# ---------------------------------------------------------------------------- .bin
def load_velodyne_bin(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a planar ``.bin``: returns (points (N, 3) float32, intensity (N,) float32)."""
    data = read_bytes(path, "velodyne .bin")
    if len(data) % 16:
        raise FormatError(path, f"velodyne .bin size {len(data)} bytes is not a multiple of 16 "
                                f"(4 float32 per point): truncated or not a point file")
    planar = np.frombuffer(data, dtype="<f4").reshape(4, -1)
    _check_planar_layout(path, planar)
    points = np.ascontiguousarray(planar[:3].T, dtype=np.float32)
    intensity = planar[3].astype(np.float32)  # copy: frombuffer memory is read-only
    return points, intensity


def _check_planar_layout(path, planar: np.ndarray) -> None:
    """The header-free planar layout's own constraints: the file has no point count, so a
    ``.bin`` cut to a multiple of 16 bytes still reshapes to (4, M) - but then every row holds
    the wrong coordinates, and the last row (intensity) holds x/y/z values instead of the
    HDL-32E's whole-number intensities 0..255 (FORMATS.md: integers 0..101 in the real data).
    So: every value finite and every intensity a whole number in [0, 255]."""
    if planar.shape[1] == 0:
        return
    if not np.isfinite(planar).all():
        raise FormatError(path, "velodyne .bin holds NaN or infinite values: corrupt or not a point file")
    inten = planar[3]
    bad = (inten < 0) | (inten > 255) | (inten != np.rint(inten))
    if bad.any():
        raise FormatError(path, f"velodyne .bin: {int(bad.sum())} of {inten.size} intensities are not whole "
                                f"numbers in 0..255 (e.g. {float(inten[bad][0]):g}): the planar (4, N) layout "
                                f"does not hold - truncated (a multiple of 16 bytes but fewer points than "
                                f"written) or not an x,y,z,intensity point file")


def encode_velodyne_bin(points: np.ndarray, intensity: np.ndarray) -> bytes:
    points = np.asarray(points)
    intensity = np.asarray(intensity)
    if points.ndim != 2 or points.shape[1] != 3 or intensity.shape != (points.shape[0],):
        raise ValueError(f"velodyne points must be (N, 3) with intensity (N,), got "
                         f"{points.shape} and {intensity.shape}")
    planar = np.empty((4, points.shape[0]), dtype="<f4")
    planar[:3] = points.T
    planar[3] = intensity
    return planar.tobytes()


def save_velodyne_bin(path: str | os.PathLike, points: np.ndarray, intensity: np.ndarray) -> Path:
    """Write points (N, 3) and intensity (N,) as the planar float32 ``.bin`` (atomically)."""
    return atomic_write_bytes(path, encode_velodyne_bin(points, intensity))


# ---------------------------------------------------------------------------- raw .png
@dataclass
class VelodyneRaw:
    """One raw scan: per laser and firing column."""

    intensity: np.ndarray    # uint8 (32, N)
    ranges: np.ndarray       # uint16 (32, N), units of 2 mm, 0 = no return
    azimuth: np.ndarray      # uint16 (N,), 1/100 degree
    timestamps: np.ndarray   # int64 (N,), µs

    @property
    def n_columns(self) -> int:
        return int(self.azimuth.shape[0])


def decode_velodyne_raw(img: np.ndarray, path: str | os.PathLike = "<velodyne>") -> VelodyneRaw:
    if img.dtype != np.uint8 or img.ndim != 2 or img.shape[0] != RAW_ROWS:
        raise FormatError(path, f"raw velodyne PNG must be 8-bit single-channel with {RAW_ROWS} "
                                f"rows, got {img.dtype} with shape {img.shape}")
    n = img.shape[1]
    intensity = np.ascontiguousarray(img[0:32])
    rb = img[32:96].astype(np.uint16).reshape(32, 2, n)
    ranges = (rb[:, 0] | (rb[:, 1] << 8)).astype(np.uint16)
    azimuth = (img[96].astype(np.uint16) | (img[97].astype(np.uint16) << 8)).astype(np.uint16)
    timestamps = np.ascontiguousarray(img[98:106].T).view("<i8")[:, 0].astype(np.int64)
    return VelodyneRaw(intensity=intensity, ranges=ranges, azimuth=azimuth, timestamps=timestamps)


def encode_velodyne_raw(raw: VelodyneRaw) -> np.ndarray:
    n = raw.n_columns
    shapes = (raw.intensity.shape, raw.ranges.shape, raw.timestamps.shape)
    if shapes != ((32, n), (32, n), (n,)):
        raise ValueError(f"VelodyneRaw fields must be (32, N), (32, N), (N,), (N,); got "
                         f"intensity {shapes[0]}, ranges {shapes[1]}, azimuth {raw.azimuth.shape}, "
                         f"timestamps {shapes[2]}")
    img = np.empty((RAW_ROWS, n), dtype=np.uint8)
    img[0:32] = raw.intensity
    r = np.asarray(raw.ranges).astype(np.uint16)
    img[32:96:2] = (r & 0xFF).astype(np.uint8)
    img[33:96:2] = (r >> 8).astype(np.uint8)
    az = np.asarray(raw.azimuth).astype(np.uint16)
    img[96] = (az & 0xFF).astype(np.uint8)
    img[97] = (az >> 8).astype(np.uint8)
    img[98:106] = np.asarray(raw.timestamps).astype("<i8").reshape(n, 1).view(np.uint8).T
    return img


def load_velodyne_raw(path: str | os.PathLike) -> VelodyneRaw:
    """Read a raw ``velodyne_*/<ts>.png``."""
    return decode_velodyne_raw(read_png(path, "raw velodyne"), path)


def save_velodyne_raw(path: str | os.PathLike, raw: VelodyneRaw, compression: int = 3) -> Path:
    """Write a raw scan as the dataset's 106-row PNG (atomically)."""
    return write_png(path, encode_velodyne_raw(raw), compression)


def velodyne_raw_to_points(raw: VelodyneRaw) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points of a raw scan, as the SDK computes them (laser-major order, returns > 1 m only).

    Returns (points (M, 3) float32 in the sensor frame, intensity (M,) float32,
    timestamps (M,) int64 = the firing column's time).
    """
    r = raw.ranges.astype(np.float64) * HDL32E_RANGE_RESOLUTION_M          # (32, N)
    az = np.deg2rad(raw.azimuth.astype(np.float64) / 100.0)                # (N,)
    elev = HDL32E_ELEVATIONS[:, None]
    valid = r > HDL32E_MINIMUM_RANGE_M
    xy = np.cos(elev) * r
    x = np.sin(az)[None, :] * xy
    y = -np.cos(az)[None, :] * xy
    z = np.sin(elev) * r - HDL32E_BASE_TO_FIRE_HEIGHT_M
    points = np.stack([x[valid], y[valid], z[valid]], axis=1).astype(np.float32)
    intensity = raw.intensity[valid].astype(np.float32)
    col = np.broadcast_to(np.arange(raw.n_columns), r.shape)[valid]
    return points, intensity, raw.timestamps[col].astype(np.int64)


def load_velodyne(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) float32 and intensity (N,) float32 of a scan in either file form: the
    ``.bin`` as stored, or a raw ``.png`` converted as the SDK does (returns > 1 m)."""
    if Path(path).suffix.lower() == ".png":
        points, intensity, _ = velodyne_raw_to_points(load_velodyne_raw(path))
        return points, intensity
    return load_velodyne_bin(path)
