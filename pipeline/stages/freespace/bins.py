"""Azimuth bins of free space: a point (x, y) is in bin a when it lies counter-clockwise of
boundary a-1 (or on it) and clockwise of boundary a, the boundaries being the mid-angles
between neighbouring azimuths (for evenly spaced azimuths: the nearest azimuth, as
``geometry.polar.azimuth_index``). The test uses only products and differences of the
boundaries' cos/sin, so the kernel (``az_bin``) and the numpy reference
(``azimuth_bins_reference``) give the same bins bit for bit."""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from pipeline.geometry.polar import RADAR_RESOLUTION_M, azimuth_index
from pipeline.numba_kernels import jit_inline

INV_RES = 1.0 / RADAR_RESOLUTION_M          # range bins per metre


@lru_cache(maxsize=8)
def _boundaries(az_bytes: bytes) -> tuple[np.ndarray, np.ndarray]:
    az = np.frombuffer(az_bytes, np.float64)
    nxt = np.append(az[1:], az[0] + 2.0 * np.pi)
    beta = 0.5 * (az + nxt)                    # boundary a: between azimuth a and a + 1
    return np.cos(beta), np.sin(beta)


def boundaries(azimuths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(cos, sin) (A,) float64 of the bin boundaries: boundary a lies between azimuths a, a+1."""
    return _boundaries(np.ascontiguousarray(azimuths, np.float64).tobytes())



def azimuth_bins_reference(x: np.ndarray, y: np.ndarray, azimuths: np.ndarray) -> np.ndarray:
    """Bin (int64) of points (x, y) float64 by the boundary test (module docstring). The first
    guess is within one bin of the truth (numpy's arctan2: ulps off; the kernel's polynomial:
    0.004 rad against a 0.0157 rad bin), so one round against both neighbours gives the exact
    bin in both implementations."""
    bc, bs = boundaries(azimuths)
    A = azimuths.size
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    a = azimuth_index(x, y, azimuths).astype(np.int64)
    am = (a - 1) % A
    up = bc[a] * y - bs[a] * x >= 0.0
    down = (bc[am] * y - bs[am] * x < 0.0) & ~up
    return (a + up - down) % A



@jit_inline
def _fast_atan2(y: float, x: float) -> float:
    """atan2 within 0.004 rad (a first guess for the bin; the boundary test decides)."""
    ax, ay = abs(x), abs(y)
    t = min(ax, ay) / max(max(ax, ay), 1e-300)
    r = t * (0.25 * math.pi + 0.273 * (1.0 - t))
    r = 0.5 * math.pi - r if ay > ax else r
    r = math.pi - r if x < 0.0 else r
    return -r if y < 0.0 else r


@jit_inline
def wrap(a: int, A: int) -> int:
    """a mod A for a in [-A, 2A) without an integer division (~30 cycles each, per piece)."""
    return a + A * (a < 0) - A * (a >= A)


@jit_inline
def az_bin(x: float, y: float, az0: float, inv_step: float, bc, bs) -> int:
    """Bin of (x, y): first guess for evenly spaced azimuths, then one round of the boundary
    test against both neighbours (independent loads: a short dependency chain)."""
    A = bc.size
    a = wrap(int(math.floor((_fast_atan2(y, x) - az0) * inv_step + 0.5)), A)
    am = wrap(a - 1, A)
    up = bc[a] * y - bs[a] * x >= 0.0
    down = (bc[am] * y - bs[am] * x < 0.0) and not up
    return wrap(a + up - down, A)
