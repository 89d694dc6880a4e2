"""The real rig's calibration, copied as numbers (FORMATS.md, robotcar-sample/extrinsics and
models): extrinsics, camera intrinsics (scaled for reduced images), distortion look-up tables
(the identity: pinhole images), HDL-32E elevations. drive.py writes them beside a simulated drive
through pipeline.robotcar's writers."""

from __future__ import annotations


import numpy as np

from pipeline.geometry import se3_from_xyzrpy, se3_inverse
from pipeline.robotcar.camera import identity_lut

# extrinsics/<sensor>.txt exactly as the SDK ships them (x y z roll pitch yaw). For the
# cameras the file is T_camera_vehicle, for every other sensor T_vehicle_sensor.
EXTRINSICS_FILE: dict[str, tuple[float, ...]] = {
    "radar": (-0.71813, 0.12, -0.54479, 0.0, 0.05, 0.0),
    "velodyne_left": (-0.60072, -0.34077, -0.26837, -0.0053948, -0.041998, -3.1337),
    "velodyne_right": (-0.61153, 0.55676, -0.27023, 0.0027052, -0.041999, -3.1357),
    "ins": (-1.7132, 0.1181, 1.1948, -0.0125, 0.0400, 0.0050),
    "stereo": (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    "mono_left": (-0.0905, 1.6375, 0.2803, 0.2079, -0.2339, 1.2321),
    "mono_right": (-0.2587, -1.6810, 0.3226, -0.1961, -0.2469, -1.2675),
    "mono_rear": (-2.0582, 0.0894, 0.3675, -0.0119, -0.2498, 3.1283),
}
CAMERA_SENSORS = ("stereo", "mono_left", "mono_right", "mono_rear")

# camera directory -> (model name, Bayer pattern, extrinsics stem, width, height, rate Hz)
CAMERA_RIG: dict[str, tuple[str, str, str, int, int, float]] = {
    "stereo/centre": ("stereo_narrow_left", "gbrg", "stereo", 1280, 960, 16.0),
    "mono_left": ("mono_left", "rggb", "mono_left", 1024, 1024, 11.1),
    "mono_right": ("mono_right", "rggb", "mono_right", 1024, 1024, 11.1),
    "mono_rear": ("mono_rear", "rggb", "mono_rear", 1024, 1024, 11.1),
}
# models/<name>.txt line 1: fx fy cx cy (the SDK's models/).
INTRINSICS: dict[str, tuple[float, float, float, float]] = {
    "stereo_narrow_left": (964.828979, 964.828979, 643.788025, 484.407990),
    "mono_left": (400.0, 400.0, 500.107605, 511.461426),
    "mono_right": (400.0, 400.0, 502.503754, 490.259033),
    "mono_rear": (400.0, 400.0, 508.222931, 498.187378),
}
# G_camera_image: image frame (x right, y down, z optical axis) -> camera frame (x fwd, y right, z down).
G_CAMERA_IMAGE = np.array([[0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)

# HDL-32E laser elevations (rad, row order, positive = down), FORMATS.md.
HDL32E_ELEVATIONS = np.array([
    -0.1862, -0.1628, -0.1396, -0.1164, -0.0930, -0.0698, -0.0466, -0.0232, 0.0, 0.0232, 0.0466,
    0.0698, 0.0930, 0.1164, 0.1396, 0.1628, 0.1862, 0.2094, 0.2327, 0.2560, 0.2793, 0.3025,
    0.3259, 0.3491, 0.3723, 0.3957, 0.4189, 0.4421, 0.4655, 0.4887, 0.5119, 0.5353])
VELODYNE_Z_OFFSET = 0.090805     # laser origin above the sensor origin (raw conversion)


def T_vehicle_sensor(sensor: str) -> np.ndarray:
    """T_vehicle_sensor (4x4) with load_extrinsics semantics (camera files inverted)."""
    T = se3_from_xyzrpy(np.asarray(EXTRINSICS_FILE[sensor], dtype=np.float64))
    return se3_inverse(T) if sensor in CAMERA_SENSORS else T


def camera_intrinsics(model: str, scale: float) -> tuple[float, float, float, float]:
    """fx, fy, cx, cy for images resized by ``scale``, with OpenCV's resize alignment
    (pixel centres at integer coordinates: c' = (c + 0.5) * scale - 0.5), as CameraModel.scaled."""
    fx, fy, cx, cy = INTRINSICS[model]
    if scale == 1.0:
        return fx, fy, cx, cy
    return fx * scale, fy * scale, (cx + 0.5) * scale - 0.5, (cy + 0.5) * scale - 0.5


def distortion_lut(model: str, width: int, height: int) -> np.ndarray:
    """models/<model>_distortion_lut.bin's table for the simulated images of width x height,
    (H*W, 2) float64 (undistorted pixel -> distorted x, y). The simulator renders pinhole images,
    so it is the identity: the SDK's CameraModel / load_image / project_laser_into_camera (which
    refuse a drive without the file) accept the drive, and undistorting changes no pixel. A
    wide-angle mono model would return its real mapping here (and render through its inverse)."""
    if model not in INTRINSICS:
        raise KeyError(f"no camera model {model!r} (one of {', '.join(INTRINSICS)})")
    return identity_lut(width, height)
