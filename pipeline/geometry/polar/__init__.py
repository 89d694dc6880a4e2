"""The radar's polar grid and its Cartesian images, with the dataset SDK's conventions.

- ``grid``: the radar constants, ``cartesian_grid`` (pixel centres) and each grid's cached
  static inputs;
- ``cells``: which polar cell a point falls in (``points_to_polar``; ``azimuth_index``,
  ``range_bin`` and their kernels for evenly spaced azimuths);
- ``resampler``: ``PolarResampler`` / ``polar_to_cartesian``, polar grids onto the Cartesian
  grid (bilinear, nearest or by footprint), optionally motion compensated per azimuth;
- ``search`` / ``search_kernels``: the motion-compensated search behind the resampler.

Kernels: unless ``RSS_NUMBA=0`` (or ``kernels=False``), numba kernels do the per-pixel and
per-point passes in the numpy reference's order: the same bits (tested).
"""

from .cells import azimuth_index, fast_azimuth_index, fast_cells, points_to_polar, range_bin, uniform_azimuths
from .grid import ENCODER_SIZE, N_AZIMUTHS, N_BINS, RADAR_RESOLUTION_M, cartesian_grid
from .resampler import PolarResampler, polar_to_cartesian

__all__ = [
    "RADAR_RESOLUTION_M", "N_AZIMUTHS", "N_BINS", "ENCODER_SIZE", "cartesian_grid",
    "points_to_polar", "uniform_azimuths", "azimuth_index", "range_bin", "fast_azimuth_index",
    "fast_cells", "PolarResampler", "polar_to_cartesian",
]
