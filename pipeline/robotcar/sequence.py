"""Sequence: an index over one drive directory in the dataset's layout (timestamps, file paths,
nearest/window look-ups, calibration, pose chains). Cheap to build: nothing is read until
asked, and timestamps files are read once."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from pipeline.errors import FormatError

from .camera import CAMERAS, CameraModel, load_camera_model
from ._io import png_size
from .extrinsics import load_extrinsics
from .poses import (ins_pose_chain, is_planar, level_frame, read_ins, read_radar_odometry, read_vo,
                    relative_pose_chain)
from .timestamps import read_timestamps

# sensor directory -> timestamps file stem
KNOWN_SENSORS: dict[str, str] = {
    "radar": "radar",
    "velodyne_left": "velodyne_left", "velodyne_right": "velodyne_right",
    "stereo/centre": "stereo", "stereo/left": "stereo", "stereo/right": "stereo",
    "mono_left": "mono_left", "mono_right": "mono_right", "mono_rear": "mono_rear",
    "lms_front": "lms_front", "lms_rear": "lms_rear", "ldmrs": "ldmrs",
}
POSE_SOURCES = ("ins", "vo", "radar_odometry")
_WARNED_UNLISTED: set[tuple[str, str]] = set()   # (sequence, sensor) already warned about


class Sequence:
    """One drive: ``root`` is the sequence directory; ``calibration`` holds ``extrinsics/``
    and ``models/`` (default: ``root.parent``)."""

    def __init__(self, root: str | os.PathLike, calibration: str | os.PathLike | None = None):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FormatError(self.root, "sequence directory does not exist")
        self.calibration = Path(calibration) if calibration is not None else self.root.parent
        self._timestamps: dict[tuple[str, bool], np.ndarray] = {}
        self._chains: dict[tuple[str, int], object] = {}

    def __repr__(self) -> str:
        return f"Sequence({str(self.root)!r})"

    @property
    def name(self) -> str:
        return self.root.name

    @property
    def sensors(self) -> list[str]:
        """Sensor directories present (radar, velodyne_left, stereo/centre, mono_left...)."""
        return [s for s in KNOWN_SENSORS if (self.root / s).is_dir()]

    def _check_sensor(self, sensor: str) -> None:
        if sensor not in KNOWN_SENSORS:
            raise FormatError(self.root / sensor, f"unknown sensor {sensor!r} "
                                                  f"(one of {', '.join(KNOWN_SENSORS)})")

    def timestamps_path(self, sensor: str) -> Path:
        self._check_sensor(sensor)
        return self.root / f"{KNOWN_SENSORS[sensor]}.timestamps"

    def timestamps(self, sensor: str, existing: bool = False) -> np.ndarray:
        """Sorted unique int64 timestamps of ``sensor`` from its ``.timestamps`` file (or, when
        there is none, from the file names in its directory). ``existing=True`` keeps only
        those whose file is on disk (the real sample lists frames it does not ship)."""
        key = (sensor, bool(existing))
        if key not in self._timestamps:
            self._check_sensor(sensor)
            tpath = self.timestamps_path(sensor)
            if tpath.exists():
                ts = np.unique(read_timestamps(tpath))
                on_disk = self._files_on_disk(sensor)
                if existing:
                    ts = np.intersect1d(ts, on_disk, assume_unique=True)
                self._warn_unlisted(sensor, tpath, np.setdiff1d(on_disk, ts, assume_unique=True))
            else:
                ts = self._files_on_disk(sensor)
                if ts.size == 0 and not (self.root / sensor).is_dir():
                    raise FormatError(tpath, f"no timestamps file and no {sensor}/ directory")
            ts.setflags(write=False)
            self._timestamps[key] = ts
        return self._timestamps[key]

    def _warn_unlisted(self, sensor: str, tpath: Path, unlisted: np.ndarray) -> None:
        """Files in the sensor directory that its ``.timestamps`` does not list are not used:
        say so once per sensor directory (per process), with the count."""
        if unlisted.size == 0:
            return
        key = (str(self.root.resolve()), sensor)
        if key in _WARNED_UNLISTED:
            return
        _WARNED_UNLISTED.add(key)
        d = self.root / sensor
        print(f"warning: {d}: {unlisted.size} file(s) not listed in {tpath.name} are ignored "
              f"(e.g. {int(unlisted[0])})", file=sys.stderr, flush=True)

    def _files_on_disk(self, sensor: str) -> np.ndarray:
        d = self.root / sensor
        if not d.is_dir():
            return np.zeros(0, dtype=np.int64)
        stems = {e.name.split(".", 1)[0] for e in os.scandir(d)
                 if e.is_file() and e.name.endswith((".png", ".bin"))}
        return np.array(sorted(int(s) for s in stems if s.isdigit()), dtype=np.int64)

    def path(self, sensor: str, ts: int) -> Path:
        """File of one frame. Velodyne: the ``.bin`` when it exists, else the raw ``.png``."""
        self._check_sensor(sensor)
        ts = int(ts)
        if sensor.startswith("velodyne"):
            b = self.root / sensor / f"{ts}.bin"
            if b.exists():
                return b
            p = self.root / sensor / f"{ts}.png"
            return p if p.exists() else b
        return self.root / sensor / f"{ts}.png"

    def nearest(self, sensor: str, t, existing: bool = False):
        """Timestamp(s) of ``sensor`` nearest to ``t`` (scalar -> int, array -> int64 array;
        ties go to the earlier frame)."""
        ts = self.timestamps(sensor, existing)
        if ts.size == 0:
            raise FormatError(self.timestamps_path(sensor), f"no {sensor} timestamps")
        q = np.asarray(t, dtype=np.int64)
        j = np.clip(np.searchsorted(ts, q), 1, max(ts.size - 1, 1))
        if ts.size == 1:
            out = np.broadcast_to(ts[0], q.shape).copy()
        else:
            left = ts[j - 1]
            right = ts[j]
            out = np.where((q - left) <= (right - q), left, right)
        return int(out) if out.ndim == 0 else out

    def window(self, sensor: str, t0: int, t1: int, existing: bool = False) -> np.ndarray:
        """Timestamps of ``sensor`` with t0 <= ts <= t1 (int64, sorted)."""
        ts = self.timestamps(sensor, existing)
        return ts[np.searchsorted(ts, int(t0), "left"):np.searchsorted(ts, int(t1), "right")]

    # ------------------------------------------------------------------ calibration
    def extrinsics(self, sensor: str) -> np.ndarray:
        """T_vehicle_sensor (camera directories such as ``stereo/centre`` accepted)."""
        stem = CAMERAS[sensor][2] if sensor in CAMERAS else sensor
        return load_extrinsics(self.calibration / "extrinsics", stem)

    def camera_model(self, camera_dir: str, width: int | None = None,
                     height: int | None = None) -> CameraModel:
        """The camera model of ``camera_dir`` (a CAMERAS key), for images of width x height.

        By default the size is read from the header of the camera's first image (the models
        beside a drive describe its images as stored, e.g. the simulator's reduced ones), or
        the camera's native size when there is no image."""
        if camera_dir not in CAMERAS:
            raise FormatError(self.root / camera_dir, f"unknown camera {camera_dir!r} "
                                                      f"(one of {', '.join(CAMERAS)})")
        if width is None and height is None:
            size = self._image_size(camera_dir)
            if size is not None:
                width, height = size
        return load_camera_model(self.calibration / "models", CAMERAS[camera_dir][0], width, height)

    def _image_size(self, camera_dir: str) -> tuple[int, int] | None:
        d = self.root / camera_dir
        if not d.is_dir():
            return None
        for ts in self.timestamps(camera_dir, existing=True)[:1]:
            return png_size(self.path(camera_dir, ts))
        return None

    # ------------------------------------------------------------------ poses
    def pose_chain(self, source: str = "ins", tolerance_us: int = 0):
        """PoseChain of T_world_vehicle.

        ins: world = NED (northing, easting, down) from ``gps/ins.csv``.
        vo: ``vo/vo.csv`` chained from identity; world = the vehicle frame at the first row.
        radar_odometry: ``gt/radar_odometry.csv`` (radar frame) chained from identity and moved
        into the vehicle frame with the radar extrinsic (without its roll and pitch when the file
        is planar, as the real one is); world = the vehicle frame at the first row.
        """
        key = (source, int(tolerance_us))
        if key in self._chains:
            return self._chains[key]
        if source == "ins":
            p = self.root / "gps" / "ins.csv"
            chain = ins_pose_chain(read_ins(p), self.extrinsics("ins"),
                                   tolerance_us=tolerance_us, name=str(p))
        elif source == "vo":
            p = self.root / "vo" / "vo.csv"
            chain = relative_pose_chain(read_vo(p), tolerance_us=tolerance_us, name=str(p))
        elif source == "radar_odometry":
            p = self.root / "gt" / "radar_odometry.csv"
            cols = read_radar_odometry(p)
            T_vr = self.extrinsics("radar")
            # the real file is planar (z = roll = pitch = 0): motion in the radar's scan plane,
            # i.e. of a level frame at the radar; a 6-DoF file is the pitched radar frame's
            chain = relative_pose_chain(cols, T_vehicle_frame=level_frame(T_vr) if is_planar(cols) else T_vr,
                                        tolerance_us=tolerance_us, name=str(p))
        else:
            raise ValueError(f"unknown pose source {source!r} (one of {', '.join(POSE_SOURCES)})")
        self._chains[key] = chain
        return chain
