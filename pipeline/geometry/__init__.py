"""Geometry: SE(3) transforms, unit quaternions (w, x, y, z), pose chains and the radar's
polar/Cartesian grids.

- ``se3_from_xyzrpy`` / ``se3_to_xyzrpy``: (..., 6) <-> (..., 4, 4), R = Rz(yaw) Ry(pitch) Rx(roll).
- ``se3_inverse``, ``transform_points`` (one pose, or one pose per point).
- ``rot_to_quat``, ``quat_to_rot``, ``quat_multiply``, ``quat_slerp`` (shortest arc, batched).
- ``PoseChain``: T_world_frame over time; SLERP + constant-velocity interpolation, vectorised;
  queries outside the chain raise ``PoseCoverageError``.
- ``pipeline.geometry.polar``: the radar constants, ``cartesian_grid``, ``polar_to_cartesian`` /
  ``PolarResampler`` (optionally motion compensated per azimuth), ``points_to_polar`` and the
  fast point binning (``azimuth_index``, ``range_bin``, ``fast_cells``).
- ``pipeline.geometry.footprint`` / ``footprint_labels``: label grids sampled by every cell
  centre inside a pixel (``PolarResampler.footprint``).

``T_a_b`` maps points in frame b to frame a, 4x4 float64.
"""

from .posechain import PoseChain
from .quaternion import quat_multiply, quat_slerp, quat_to_rot, rot_to_quat
from .se3 import se3_from_xyzrpy, se3_inverse, se3_to_xyzrpy, transform_points

__all__ = [
    "se3_from_xyzrpy", "se3_to_xyzrpy", "se3_inverse", "transform_points",
    "rot_to_quat", "quat_to_rot", "quat_multiply", "quat_slerp", "PoseChain",
]
