"""Extrinsic calibration ``extrinsics/<sensor>.txt``: one line ``x y z roll pitch yaw``.

The files do not all point the same way. For radar, velodyne_*, ins, lms_* and ldmrs the file
is T_vehicle_sensor; for the cameras (mono_*, stereo) the SDK treats it as T_camera_vehicle.
This module is the one place that knows: ``load_extrinsics`` always returns T_vehicle_sensor
and ``save_extrinsics`` always takes it.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pipeline.errors import FormatError
from pipeline.geometry import se3_from_xyzrpy, se3_inverse, se3_to_xyzrpy

from ._io import atomic_write_text, read_bytes

# camera directories / model names -> extrinsics file stem
_SENSOR_ALIASES = {
    "stereo/centre": "stereo", "stereo/left": "stereo", "stereo/right": "stereo",
    "stereo_narrow_left": "stereo",
}


def extrinsics_stem(sensor: str) -> str:
    """The file stem for a sensor name or camera directory (``stereo/centre`` -> ``stereo``)."""
    return _SENSOR_ALIASES.get(sensor, sensor)


def is_camera_file(stem: str) -> bool:
    """Whether the file stores T_camera_vehicle (cameras) rather than T_vehicle_sensor."""
    return stem.startswith("mono") or stem.startswith("stereo")


def _parse(path: Path) -> np.ndarray:
    text = read_bytes(path, "extrinsics").decode("utf-8", errors="replace")
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if len(lines) != 1:
        raise FormatError(path, f"extrinsics must be one line 'x y z roll pitch yaw', "
                                f"found {len(lines)} non-empty lines")
    parts = lines[0].split()
    if len(parts) != 6:
        raise FormatError(path, f"extrinsics must have 6 values 'x y z roll pitch yaw', "
                                f"got {len(parts)}: {lines[0].strip()!r}")
    try:
        v = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError:
        raise FormatError(path, f"extrinsics has a non-numeric value: {lines[0].strip()!r}") from None
    if not np.all(np.isfinite(v)):
        raise FormatError(path, "extrinsics has a NaN or infinite value")
    return v


def load_extrinsics(extrinsics_dir: str | os.PathLike, sensor: str) -> np.ndarray:
    """T_vehicle_sensor (4, 4) for any sensor (camera files are inverted here)."""
    stem = extrinsics_stem(sensor)
    T = se3_from_xyzrpy(_parse(Path(extrinsics_dir) / f"{stem}.txt"))
    return se3_inverse(T) if is_camera_file(stem) else T


def save_extrinsics(extrinsics_dir: str | os.PathLike, sensor: str,
                    T_vehicle_sensor: np.ndarray) -> Path:
    """Write the file for ``sensor`` from T_vehicle_sensor (inverted for cameras), full precision."""
    stem = extrinsics_stem(sensor)
    T = np.asarray(T_vehicle_sensor, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_vehicle_sensor must be (4, 4), got {T.shape}")
    v = se3_to_xyzrpy(se3_inverse(T) if is_camera_file(stem) else T)
    v = np.where(v == 0, 0.0, v)  # no "-0.0" in files
    return atomic_write_text(Path(extrinsics_dir) / f"{stem}.txt",
                             " ".join(repr(float(x)) for x in v) + "\n")
