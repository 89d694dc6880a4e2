"""Polar grids -> Cartesian images, with the dataset SDK's conventions.

Sampling (as the SDK's ``radar_polar_to_cartesian``): u = (range - rres/2) / rres,
v = (angle - az[0]) / (az[1] - az[0]); bilinear with cv2.remap, the last and first azimuth rows
copied around the grid so the seam interpolates. ``interpolation="nearest"`` (label grids)
takes the polar cell the pixel centre falls in: bin floor(range / rres), the nearest azimuth,
no blending across azimuths. The grids' conventions are ``grid``'s.

Motion compensation (``azimuth_poses``): each pixel samples the cell whose point, moved by its
azimuth's own pose, lands on it (``search``). ``PolarResampler`` keeps one scan's searches for
several of its grids.

Label grids can also be sampled by footprint (``PolarResampler.footprint``;
``geometry.footprint`` and ``geometry.footprint_labels``): every cell whose moved centre lies
in a pixel counts, not only the cell under its centre; the footprint's nearest fallback is
searched only at the pixels that hold no cell centre.
"""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.numba_kernels import use_kernels

from ..footprint import CellPixels, cell_pixels
from ..scratch import scratch
from ..footprint_labels import Resolve, footprint_labels
from .grid import RADAR_RESOLUTION_M, TWO_PI, static_grid
from .search import compensated_polar, compensated_polar_at, compensated_rows
from .search_kernels import source_cells_kernel, source_maps_kernel


def _azimuth_step(azimuths: np.ndarray) -> float:
    """The step between azimuths (checked: 1-D, at least two, increasing)."""
    if azimuths.ndim != 1 or azimuths.size < 2:
        raise ValueError(f"azimuths must be 1-D with at least 2 entries, got shape {azimuths.shape}")
    step = float(azimuths[1] - azimuths[0])
    if step <= 0:
        raise ValueError("azimuths must increase")
    return step


def _sample_nearest(polar: np.ndarray, a: np.ndarray, b: np.ndarray, fill) -> np.ndarray:
    """polar[a, b] per pixel, ``fill`` where b is beyond the last bin (a, b: int arrays)."""
    B = polar.shape[1]
    flat = a * B
    flat += np.minimum(b, B - 1)
    vals = np.ascontiguousarray(polar).ravel().take(flat)
    return np.where(b < B, vals, np.array(fill, dtype=polar.dtype))


def _check_polar(polar: np.ndarray, n_azimuths: int) -> np.ndarray:
    polar = np.asarray(polar)
    if polar.ndim != 2 or polar.shape[0] != n_azimuths:
        raise ValueError(f"polar_to_cartesian: polar {polar.shape} does not match "
                         f"{n_azimuths} azimuths")
    return polar


def _seam_padded(polar: np.ndarray) -> np.ndarray:
    """The polar grid with its last row copied in front and its first row behind (the seam),
    on this thread's scratch (``geometry.scratch``: a fresh 1.5 MB copy per grid faulted its
    pages in each time); valid until the next call, as cv2.remap is done with it."""
    A = polar.shape[0]
    out = scratch("seam_padded", (A + 2,) + polar.shape[1:], polar.dtype)
    out[0], out[1:A + 1], out[A + 1] = polar[-1], polar, polar[0]
    return out


class PolarResampler:
    """Where each pixel of the (W, W) Cartesian grid samples one scan's polar grids, as
    ``polar_to_cartesian`` does: the motion-compensated searches (``search``) run once per
    scan, on first use, and serve every grid of that scan sampled the same way.

    ``linear`` is ``polar_to_cartesian(..., interpolation="linear")``, ``nearest`` the same with
    ``"nearest"`` (its search follows each azimuth's own pose: a cell belongs to one azimuth),
    ``linear_uint8`` is ``clip(rint(linear))`` as uint8 for a uint8 grid, done by OpenCV's
    8-bit bilinear without the float32 copy of the grid (the same values: tested).
    ``footprint`` samples a label grid from every cell centre inside each pixel, moved by its
    azimuth's pose (``geometry.footprint``), falling back to ``nearest`` where a pixel holds none.
    """

    def __init__(self, azimuths: np.ndarray, resolution_m: float, width_px: int, *,
                 azimuth_poses: np.ndarray | None = None,
                 range_resolution_m: float = RADAR_RESOLUTION_M,
                 kernels: bool | None = None):
        self.azimuths = np.asarray(azimuths, dtype=np.float64)
        self.kernels = kernels                  # numba kernels (None: RSS_NUMBA) or the reference
        self._step = _azimuth_step(self.azimuths)
        A = self.azimuths.size
        self.range_resolution_m = float(range_resolution_m)
        self.resolution_m, self.width_px = float(resolution_m), int(width_px)
        self._grid = static_grid(float(resolution_m), int(width_px), float(self.azimuths[0]),
                                  self._step, self.range_resolution_m, A)
        if azimuth_poses is not None:
            azimuth_poses = np.asarray(azimuth_poses, dtype=np.float64)
            if azimuth_poses.shape != (A, 4, 4):
                raise ValueError(f"azimuth_poses must be ({A}, 4, 4), got {azimuth_poses.shape}")
        self._poses = azimuth_poses
        self._maps: tuple[np.ndarray, np.ndarray] | None = None
        self._cells: tuple[np.ndarray, np.ndarray] | None = None
        self._footprints: dict[int, CellPixels] = {}
        self._fallback_cells: dict[int, tuple[np.ndarray, np.ndarray]] = {}   # per n_bins

    def _changes(self, nearest: bool) -> tuple[np.ndarray, np.ndarray]:
        """(range change m, angle change rad) float32 (W, W) of the compensated sources."""
        return compensated_polar(self._grid, self.azimuths, self._step, self._poses, nearest,
                                  self.kernels)

    def _search(self, nearest: bool) -> tuple[np.ndarray, np.ndarray]:
        """(source range m, fractional azimuth row), both float64 (W, W)."""
        g = self._grid
        d_range, d_angle = self._changes(nearest)
        return g.range + d_range, compensated_rows(g, d_angle, float(self.azimuths[0]), self._step)

    def _wrap_constants(self) -> tuple[float, float, float]:
        """(1 / step, first row, rows per turn) of ``compensated_rows``."""
        return 1.0 / self._step, -float(self.azimuths[0]) / self._step, TWO_PI / self._step

    def _from_changes(self, kernel, nearest: bool, dtype, *args) -> tuple[np.ndarray, np.ndarray]:
        """Two (W, W) ``dtype`` grids by ``kernel`` (``source_maps_kernel`` /
        ``source_cells_kernel``) from the static grid and the search's changes."""
        g, (d_range, d_angle) = self._grid, self._changes(nearest)
        out = np.empty(g.X.shape, dtype), np.empty(g.X.shape, dtype)
        kernel(g.range.ravel(), g.v.ravel(), d_range.ravel(), d_angle.ravel(), *self._wrap_constants(),
               self.range_resolution_m, *args, out[0].ravel(), out[1].ravel())
        return out

    def remap_grids(self) -> tuple[np.ndarray, np.ndarray]:
        """cv2.remap maps (u, v) float32 (W, W) into the seam-padded grid (bilinear)."""
        if self._maps is None:
            if self._poses is None:
                self._maps = (self._grid.u32, self._grid.v32)
            elif use_kernels(self.kernels):
                self._maps = self._from_changes(source_maps_kernel, False, np.float32)
            else:
                rng, rows = self._search(nearest=False)
                rng -= self.range_resolution_m / 2
                rng /= self.range_resolution_m
                u = np.maximum(rng, 0.0, out=rng).astype(np.float32)   # clamped as the SDK
                rows += 1.0
                self._maps = (u, rows.astype(np.float32))
        return self._maps

    def cells(self) -> tuple[np.ndarray, np.ndarray]:
        """(azimuth index, range bin) intp (W, W) of each pixel's nearest cell."""
        if self._cells is None:
            if self._poses is None:
                self._cells = (self._grid.azimuth_index, self._grid.range_bin)
            elif use_kernels(self.kernels):
                self._cells = self._from_changes(source_cells_kernel, True, np.intp,
                                                 self.azimuths.size)
            else:
                rng, rows = self._search(nearest=True)
                a = np.mod(np.rint(rows).astype(np.intp), self.azimuths.size)
                self._cells = (a, np.floor(rng / self.range_resolution_m).astype(np.intp))
        return self._cells

    def _cells_at(self, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``cells()`` of the pixels ``flat`` (flat indices) only: the kernels search just
        those (each pixel's search is its own: the same cells)."""
        if self._cells is not None or self._poses is None or not use_kernels(self.kernels):
            return tuple(c.ravel()[flat] for c in self.cells())
        g = self._grid
        d_range, d_angle = compensated_polar_at(g, flat, self._step, self._poses,
                                                 float(self.azimuths[0]))
        a, b = np.empty(flat.size, np.intp), np.empty(flat.size, np.intp)
        source_cells_kernel(g.range.ravel()[flat], g.v.ravel()[flat], d_range, d_angle,
                            *self._wrap_constants(), self.range_resolution_m, self.azimuths.size, a, b)
        return a, b

    def linear(self, polar: np.ndarray, fill: float = 0) -> np.ndarray:
        """Bilinear, float32 (W, W) in the input's units; ``fill`` beyond the last bin."""
        src = _check_polar(polar, self.azimuths.size).astype(np.float32, copy=False)
        u, v = self.remap_grids()
        # cv2.remap needs columns < 32767 px: true for every radar (3768 bins).
        return cv2.remap(_seam_padded(src), u, v, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=float(fill))

    def linear_uint8(self, polar: np.ndarray, fill: int = 0) -> np.ndarray:
        """``clip(rint(linear(polar, fill)), 0, 255)`` as uint8, for a uint8 grid."""
        polar = _check_polar(polar, self.azimuths.size)
        if polar.dtype != np.uint8:
            raise ValueError(f"linear_uint8 wants a uint8 polar grid, got {polar.dtype}")
        u, v = self.remap_grids()
        return cv2.remap(_seam_padded(polar), u, v, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=int(fill))

    def nearest(self, polar: np.ndarray, fill: float = 0) -> np.ndarray:
        """The one polar cell each pixel centre falls in (input dtype, no blending)."""
        polar = _check_polar(polar, self.azimuths.size)
        return _sample_nearest(polar, *self.cells(), fill)

    def footprint(self, polar: np.ndarray, *, resolve: Resolve = "vote",
                  rng: np.random.Generator | None = None, fill: int = 255) -> np.ndarray:
        """A uint8 label grid by its cells' footprints (``geometry.footprint``): each pixel
        from every cell centre inside it, moved by its azimuth's pose; pixels with none take
        ``nearest(polar, fill)``. The cell geometry is kept for the scan's other label grids."""
        polar = _check_polar(polar, self.azimuths.size)
        B = polar.shape[1]
        if B not in self._footprints:
            self._footprints[B] = cell_pixels(
                self.azimuths, self.resolution_m, self.width_px, azimuth_poses=self._poses,
                range_resolution_m=self.range_resolution_m, n_bins=B, kernels=self.kernels)
            self._fallback_cells[B] = self._cells_at(self._footprints[B].uncovered)
        cells = self._footprints[B]
        a, b = self._fallback_cells[B]
        return footprint_labels(polar, cells, _sample_nearest(polar, a, b, fill),
                                resolve=resolve, rng=rng, kernels=self.kernels)


def polar_to_cartesian(polar: np.ndarray, azimuths: np.ndarray, resolution_m: float,
                       width_px: int, *, azimuth_poses: np.ndarray | None = None,
                       interpolation: str = "linear",
                       range_resolution_m: float = RADAR_RESOLUTION_M,
                       fill: float = 0) -> np.ndarray:
    """Resample a polar grid (A, B) onto the (W, W) Cartesian grid.

    linear: bilinear, float32 output in the input's units. nearest: the input dtype, each pixel
    takes exactly one polar cell's value. Pixels beyond the last range bin get ``fill``.
    """
    azimuths = np.asarray(azimuths, dtype=np.float64)
    polar = _check_polar(polar, azimuths.size)
    if interpolation not in ("linear", "nearest"):
        raise ValueError(f"interpolation must be 'linear' or 'nearest', got {interpolation!r}")
    sampler = PolarResampler(azimuths, resolution_m, width_px, azimuth_poses=azimuth_poses,
                             range_resolution_m=range_resolution_m)
    if interpolation == "linear":
        return sampler.linear(polar, fill)
    return sampler.nearest(polar, fill)

