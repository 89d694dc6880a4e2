"""Observed free space: which polar cells a LiDAR ray crossed inside the radar's height band.

A cell is *observed free* when some ray, from the LiDAR's origin at the return's firing time to
the return, passed through the band [lo, hi] (heights -z in the radar frame) above it without a
return there; a cell no ray crossed was never observed and stays unknown (ignore). Each ray is
moved into the target radar frame like a labelled point: the scan's mid-time pose first, then
the pose of the azimuth its return falls in (``mid_to_azimuth``), the origin with the same pose.
Its in-band part is clipped from the band crossing to ``margin`` short of the return (in the
plane: the return's own cell is not carved), split into one piece per azimuth it sweeps (a ray
from an origin near the radar is radial, one piece; a ray seen from far off sweeps several) and
each piece's range interval is painted into a per-azimuth difference array (+1 at the first
bin, -1 after the last; the cumulative sum along range is how many rays crossed a cell):
O(rays + pieces + cells), no per-cell loops.

Below the beam. The band may also carry a slope k (``carve_slope``): a ray then carves only
where h + k r <= hi, i.e. (with hi = 0) at least atan(k) below the radar's beam centre. Objects
stand on the ground, so a ray passing below the lowest elevation at which the radar still
sees an object would have hit any object the radar sees there; a ray passing higher may fly
over a car the radar sees in its beam's lower flank, and proves nothing about it.

Returns without a radar class that lie in the band mark their cell *blocked* (something was
there, we do not know what): carving never makes such a cell Empty.

Work. A ray costs one piece per azimuth it crosses, and seen from the radar a ray sweeps
azimuths fastest near its own origin: from a scan 2.5 m off the radar, 80 pieces a ray on the
default drive, so carving every return of the 20 scans within 1 s cost ~0.9 s a radar scan.
The rays of one firing column start at one origin along nearly one line (the lasers differ in
elevation), so the one reaching furthest inside the band covers the others' carves:
``select_rays`` keeps it per column (1/2048 of a revolution) when the scan is cached (0.01 %
fewer free cells, 1/20 of the rays; dropping a ray only ever leaves a cell unobserved). Rays
start carving where they leave the disc of ``r0`` around the radar (the ego vehicle and the
radar's near-field clutter; from the LiDAR, 0.5 m off the radar, a ray sweeps 92 azimuths in
its first 2 m). The diff array is range-major (a ray's pieces are neighbours in azimuth at
nearly one range). Cost then grows with how far the scans' origins are from the radar, i.e.
with the free window times the speed (accumulate's ``free_window_s``).

Azimuth bins: a point (x, y) is in bin a when it lies counter-clockwise of boundary a-1 (or on
it) and clockwise of boundary a, the boundaries being the mid-angles between neighbouring
azimuths (for evenly spaced azimuths: nearest azimuth, as ``geometry.polar.azimuth_index``). The test
uses only products and differences of the boundaries' cos/sin, so the numba kernels and the
numpy reference (``*_reference``, kept for tests and as a fallback: ``RSS_NUMBA=0``) give the
same grids bit for bit; a first guess (numpy's arctan2, or a cheap polynomial in the kernel,
error < 0.004 rad against a 0.0157 rad bin) is corrected by at most one bin. A piece ends where
the segment crosses a boundary, r = cross(P0, D) / cross(u_k, D) (``paint_segments_reference``).

The package: ``rays`` (a scan's rays, ``select_rays``), ``bins`` (the azimuth bins' boundary
test), ``reference`` (the numpy carve), ``kernels`` (its numba twins), ``carving`` (``carve``:
rays -> the diff and blocked grids) and ``shadow`` (``compose``: the final grid).
"""

from .carving import carve, new_grids
from .rays import COLUMNS, RayScan, ray_scan, select_rays
from .reference import carve_slope, clip_to_band
from .shadow import compose

__all__ = ["COLUMNS", "RayScan", "ray_scan", "select_rays", "new_grids", "carve", "compose",
           "clip_to_band", "carve_slope"]
