"""Navtech radar scans: ``radar/<ts>.png`` read and write, and Cartesian conversion.

File layout (8-bit greyscale PNG, 400 rows x 3779 columns, one row per azimuth):
bytes 0..7 int64 LE timestamp (µs), 8..9 uint16 LE encoder angle (value / 5600 * 2π rad),
10 valid flag (255 = original reading), 11..3778 the 3768 range bins (uint8 power).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import FormatError
from pipeline.geometry.polar import (ENCODER_SIZE, N_AZIMUTHS, N_BINS, RADAR_RESOLUTION_M,
                                     polar_to_cartesian)

from ._io import read_png, write_png

HEADER_BYTES = 11
RADAR_PNG_SHAPE = (N_AZIMUTHS, HEADER_BYTES + N_BINS)


@dataclass
class RadarScan:
    """One radar scan. ``valid_byte`` keeps the file's raw flag bytes (only 0/255 are
    meaningful) so that load -> save reproduces the file's pixels exactly; when None, save
    writes 255 for valid and 0 for interpolated azimuths."""

    timestamps: np.ndarray          # int64 (400,), µs, one per azimuth
    encoder: np.ndarray             # uint16 (400,)
    valid: np.ndarray               # bool (400,)
    power: np.ndarray               # uint8 (400, 3768)
    valid_byte: np.ndarray | None = field(default=None, repr=False)

    @property
    def azimuths(self) -> np.ndarray:
        """Azimuth angles in radians (float64), 0 = forward, clockwise from above."""
        return self.encoder.astype(np.float64) / ENCODER_SIZE * (2 * np.pi)

    @property
    def timestamp(self) -> int:
        """The scan's timestamp: that of azimuth row 0 (also the file name)."""
        return int(self.timestamps[0])


def decode_radar(img: np.ndarray, path: str | os.PathLike = "<radar>") -> RadarScan:
    """Split the raw (400, 3779) uint8 image into its fields."""
    if img.dtype != np.uint8 or img.ndim != 2:
        raise FormatError(path, f"radar PNG must be 8-bit single-channel, got {img.dtype} "
                                f"with shape {img.shape}")
    if img.shape != RADAR_PNG_SHAPE:
        raise FormatError(path, f"radar PNG must be {RADAR_PNG_SHAPE[0]} x {RADAR_PNG_SHAPE[1]} "
                                f"(azimuths x 11 header bytes + {N_BINS} bins), got "
                                f"{img.shape[0]} x {img.shape[1]}")
    header = np.ascontiguousarray(img[:, :HEADER_BYTES])
    timestamps = header[:, 0:8].view("<i8")[:, 0].astype(np.int64)
    encoder = header[:, 8:10].view("<u2")[:, 0].astype(np.uint16)
    valid_byte = header[:, 10].copy()
    return RadarScan(timestamps=timestamps, encoder=encoder, valid=valid_byte == 255,
                     power=np.ascontiguousarray(img[:, HEADER_BYTES:]), valid_byte=valid_byte)


def encode_radar(scan: RadarScan) -> np.ndarray:
    """The raw (400, 3779) uint8 image of a scan (inverse of decode_radar)."""
    ts = np.asarray(scan.timestamps)
    enc = np.asarray(scan.encoder)
    valid = np.asarray(scan.valid, dtype=bool)
    power = np.asarray(scan.power)
    A = N_AZIMUTHS
    if ts.shape != (A,) or enc.shape != (A,) or valid.shape != (A,) or power.shape != (A, N_BINS):
        raise ValueError(f"RadarScan fields must be ({A},) and ({A}, {N_BINS}), got timestamps "
                         f"{ts.shape}, encoder {enc.shape}, valid {valid.shape}, power {power.shape}")
    if power.dtype != np.uint8:
        if power.min() < 0 or power.max() > 255:
            raise ValueError("radar power must fit in uint8 (0..255)")
        power = power.astype(np.uint8)
    img = np.empty(RADAR_PNG_SHAPE, dtype=np.uint8)
    img[:, 0:8] = ts.astype("<i8").reshape(A, 1).view(np.uint8)
    img[:, 8:10] = enc.astype("<u2").reshape(A, 1).view(np.uint8)
    flag = np.where(valid, 255, 0).astype(np.uint8)
    if scan.valid_byte is not None:
        vb = np.asarray(scan.valid_byte, dtype=np.uint8)
        if vb.shape == (A,) and np.array_equal(vb == 255, valid):
            flag = vb  # the file's own bytes, for an exact round trip
    img[:, 10] = flag
    img[:, HEADER_BYTES:] = power
    return img


def load_radar(path: str | os.PathLike) -> RadarScan:
    """Read ``radar/<ts>.png``; any malformed file raises FormatError naming it."""
    return decode_radar(read_png(path, "radar"), path)


def save_radar(path: str | os.PathLike, scan: RadarScan, compression: int = 3) -> Path:
    """Write a scan as the dataset's PNG (atomically)."""
    return write_png(path, encode_radar(scan), compression)


def radar_to_cartesian(scan_or_power: RadarScan | np.ndarray, azimuths: np.ndarray | None,
                       resolution_m: float, width_px: int, *,
                       azimuth_poses: np.ndarray | None = None,
                       interpolation: str = "linear",
                       range_resolution_m: float = RADAR_RESOLUTION_M,
                       fill: float = 0) -> np.ndarray:
    """(W, W) Cartesian image of a scan (or of any (400, B) polar grid, e.g. labels).

    ``azimuths`` may be None when a RadarScan is given (its own azimuths are used). See
    ``pipeline.geometry.polar.polar_to_cartesian`` for the conventions and motion compensation.
    """
    if isinstance(scan_or_power, RadarScan):
        polar = scan_or_power.power
        if azimuths is None:
            azimuths = scan_or_power.azimuths
    else:
        polar = np.asarray(scan_or_power)
        if azimuths is None:
            raise ValueError("radar_to_cartesian: azimuths are needed with a bare polar array")
    return polar_to_cartesian(polar, azimuths, resolution_m, width_px, azimuth_poses=azimuth_poses,
                              interpolation=interpolation, range_resolution_m=range_resolution_m,
                              fill=fill)
