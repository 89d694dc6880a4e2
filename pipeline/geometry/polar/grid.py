"""The radar's polar grid and the Cartesian image grid: constants, pixel coordinates, and
each grid's static inputs of the resampling (cached per grid: the hot path).

Polar grid: row = azimuth (0 = forward, clockwise seen from above, i.e. towards +y), column =
range bin k centred at (k + 0.5) * range_resolution_m.
Cartesian image: ``coords = linspace(-R, R, W)`` with R = (W/2 - 0.5)*res for even W and
(W//2)*res for odd W; ``Y, X = meshgrid(coords, -coords)``: row 0 is +x (ahead), columns grow
with +y (right), the sensor sits at the centre pixel.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

RADAR_RESOLUTION_M = 0.0432   # metres per range bin (the SDK's value)
N_AZIMUTHS = 400
N_BINS = 3768
ENCODER_SIZE = 5600           # encoder ticks per revolution
TWO_PI = 2.0 * np.pi
SEARCH_BLOCK = 16384          # pixels per search block: its float32 buffers stay in cache


def cartesian_grid(resolution_m: float, width_px: int) -> tuple[np.ndarray, np.ndarray]:
    """(X, Y) metres in the sensor frame of each Cartesian pixel centre, both (W, W) float64."""
    width_px = int(width_px)
    if width_px < 1 or resolution_m <= 0:
        raise ValueError(f"cartesian_grid: need width_px >= 1 and resolution_m > 0, "
                         f"got {width_px}, {resolution_m}")
    if width_px % 2 == 0:
        R = (width_px / 2 - 0.5) * resolution_m
    else:
        R = (width_px // 2) * resolution_m
    coords = np.linspace(-R, R, width_px)
    Y, X = np.meshgrid(coords, -coords)
    return X, Y


def azimuth_angle(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Angle of (x, y) in [0, 2π): arctan2 with 2π added in place where it is negative."""
    a = np.arctan2(y, x)
    np.add(a, TWO_PI, out=a, where=a < 0)
    return a


class StaticGrid:
    """Everything about a Cartesian grid that does not depend on the scan's data or motion:
    pixel coordinates, the remap grids, the nearest cells and the float32 inputs of the
    motion-compensated search (cached: the hot path)."""

    def __init__(self, resolution_m: float, width_px: int, az0: float, step: float,
                 range_resolution_m: float, n_azimuths: int):
        self.X, self.Y = cartesian_grid(resolution_m, width_px)
        self.range = np.sqrt(self.X * self.X + self.Y * self.Y)
        self.v = (azimuth_angle(self.X, self.Y) - az0) / step          # fractional azimuth row
        # remap grids: u clamped at 0 as the SDK does (the centre pixel's half bin); v + 1
        # because the polar grid gets its last row copied in front (the seam)
        self.u32 = np.maximum((self.range - range_resolution_m / 2) / range_resolution_m,
                              0.0).astype(np.float32)
        self.v32 = (self.v + 1.0).astype(np.float32)
        self.azimuth_index = np.mod(np.rint(self.v).astype(np.intp), n_azimuths)
        self.range_bin = np.floor(self.range / range_resolution_m).astype(np.intp)
        for a in vars(self).values():
            a.setflags(write=False)
        # the motion-compensated search's inputs, in blocks of pixels that stay in cache
        self.n_azimuths = n_azimuths
        self._blocks: dict[int, list[Pixels]] = {}
        self.blocks = self.blocks_of(SEARCH_BLOCK)

    def blocks_of(self, size: int) -> list["Pixels"]:
        """The search's inputs in blocks of ``size`` pixels (kept: a grid serves many scans)."""
        if size not in self._blocks:
            n = self.X.size
            self._blocks[size] = [Pixels(self, slice(i, min(i + size, n)), self.n_azimuths)
                                  for i in range(0, n, size)]
        return self._blocks[size]


class Pixels:
    """One block of a grid's pixels as the search wants them: flat float32 coordinates, range
    and squared range, the first step's gather indices (the pixel's own row), the pixels at the
    sensor (local indices)."""

    def __init__(self, grid: "StaticGrid", block: slice, n_azimuths: int):
        self.block = block
        self.x = grid.X.ravel()[block].astype(np.float32)
        self.y = grid.Y.ravel()[block].astype(np.float32)
        rng = grid.range.ravel()[block]
        self.range = rng.astype(np.float32)
        self.range2 = (rng * rng).astype(np.float32)
        self.at_sensor = np.flatnonzero(rng == 0)
        self.angle_at_sensor = azimuth_angle(grid.X.ravel()[block][self.at_sensor],
                                      grid.Y.ravel()[block][self.at_sensor])
        v_start = grid.v.ravel()[block].astype(np.float32)
        held = np.clip(v_start, 0.0, n_azimuths - 1.0)
        self.start_index = np.floor(held).astype(np.intp)
        self.start_frac = held - np.floor(held)
        self.start_nearest = np.rint(v_start).astype(np.intp)
        self.size = self.x.size
        for a in vars(self).values():
            if isinstance(a, np.ndarray):
                a.setflags(write=False)


@lru_cache(maxsize=16)
def static_grid(resolution_m: float, width_px: int, az0: float, step: float,
                 range_resolution_m: float, n_azimuths: int) -> StaticGrid:
    return StaticGrid(resolution_m, width_px, az0, step, range_resolution_m, n_azimuths)


