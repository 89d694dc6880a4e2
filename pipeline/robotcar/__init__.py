"""The Oxford Radar RobotCar dataset's on-disk formats, read AND write.

- radar: ``RadarScan``, ``load_radar`` / ``save_radar`` (byte-exact round trips),
  ``radar_to_cartesian`` (the SDK's grid; optional per-azimuth motion compensation).
- velodyne: ``load_velodyne_bin`` / ``save_velodyne_bin`` (planar float32 (4, N)),
  ``VelodyneRaw``, ``load_velodyne_raw`` / ``save_velodyne_raw`` (106-row PNG),
  ``velodyne_raw_to_points``, ``HDL32E_ELEVATIONS``; ``load_velodyne`` reads either form.
- cameras: ``CAMERAS`` (directory -> model, Bayer pattern, extrinsics stem), ``CameraModel``,
  ``load_camera_model``, ``load_image`` (demosaic), ``save_bayer_image`` (mosaic),
  ``save_camera_model`` / ``save_distortion_lut`` (the SDK's (2, H*W) float64 table),
  ``identity_lut`` (a pinhole camera's table).
- calibration: ``load_extrinsics`` / ``save_extrinsics`` always speak T_vehicle_sensor (the
  cameras' inverted files are resolved inside).
- timestamps and poses: ``read_timestamps`` / ``write_timestamps``, ``read_ins`` / ``write_ins``,
  ``read_vo`` / ``write_vo``, ``read_radar_odometry`` / ``write_radar_odometry``.
- ``Sequence``: index of one drive directory, with ``pose_chain("ins"|"vo"|"radar_odometry")``
  giving T_world_vehicle.

Every malformed file raises ``pipeline.errors.FormatError`` naming the file and the problem.
Writers write to a temporary name and rename, so nothing is half-written on a crash.
"""

from .camera import (CAMERAS, CameraModel, demosaic, identity_lut, load_camera_model, load_image,
                     mosaic, save_bayer_image, save_camera_model, save_distortion_lut)
from .extrinsics import load_extrinsics, save_extrinsics
from .poses import (INS_COLUMNS, RADAR_ODOMETRY_COLUMNS, VO_COLUMNS, ins_pose_chain,
                    read_ins, read_radar_odometry, read_vo, relative_pose_chain, write_ins,
                    write_radar_odometry, write_vo)
from .radar import RadarScan, load_radar, radar_to_cartesian, save_radar
from .sequence import Sequence
from .timestamps import read_timestamps, write_timestamps
from .velodyne import (HDL32E_ELEVATIONS, VelodyneRaw, load_velodyne, load_velodyne_bin, load_velodyne_raw,
                       save_velodyne_bin, save_velodyne_raw, velodyne_raw_to_points)

__all__ = [
    "RadarScan", "load_radar", "save_radar", "radar_to_cartesian",
    "load_velodyne", "load_velodyne_bin", "save_velodyne_bin", "VelodyneRaw", "load_velodyne_raw",
    "save_velodyne_raw", "velodyne_raw_to_points", "HDL32E_ELEVATIONS",
    "CameraModel", "load_camera_model", "save_camera_model", "load_image", "save_bayer_image",
    "mosaic", "demosaic", "CAMERAS", "identity_lut", "save_distortion_lut",
    "load_extrinsics", "save_extrinsics",
    "read_timestamps", "write_timestamps",
    "read_ins", "write_ins", "read_vo", "write_vo", "read_radar_odometry", "write_radar_odometry",
    "INS_COLUMNS", "VO_COLUMNS", "RADAR_ODOMETRY_COLUMNS", "ins_pose_chain", "relative_pose_chain",
    "Sequence",
]
