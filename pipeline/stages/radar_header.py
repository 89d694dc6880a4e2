"""A radar PNG's per-azimuth header rows (timestamps and encoder angles) read without decoding
its power bins: all accumulate needs of the scan it labels."""

from __future__ import annotations

import os
from typing import NamedTuple

import numpy as np

from pipeline.geometry.polar import ENCODER_SIZE, N_AZIMUTHS, N_BINS

from ._inflate import png_rows
from pipeline.numba_kernels import jit


RADAR_HEADER_BYTES = 11                        # per azimuth row: int64 time, uint16 encoder, flag
RADAR_PNG_SHAPE = (N_AZIMUTHS, RADAR_HEADER_BYTES + N_BINS)


class RadarHeader(NamedTuple):
    """A radar scan's per-azimuth timestamps (int64 µs) and angles (float64 rad), as
    ``RadarScan.timestamps`` / ``.azimuths``."""

    timestamps: np.ndarray
    azimuths: np.ndarray


def read_radar_header(path: str | os.PathLike) -> RadarHeader:
    """The azimuth rows' 11 header bytes of a radar PNG without decoding the 3768 power bins:
    inflate the image data and undo the row filters on those bytes only (a PNG filter looks at
    the bytes to the left and above, never to the right). 13 ms instead of cv2's 23 with zlib's
    inflate, 4 with libdeflate's (``_inflate.inflate``, where the system has it). Anything but
    an 8-bit greyscale, non-interlaced PNG of the radar's size is read by ``load_radar`` (whose
    errors name the file)."""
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
    rows = png_rows(path, shape, scratch_name="png_rows")     # the heads are copied out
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
