"""Calibration and pose files in item fingerprints.

An item's output depends on more than its own sensor file: the extrinsics and camera models
of the sensors it uses, and the pose file its pose chain comes from. Stages do not list those
files (they read them through ``stages._seq`` caches), so the engine derives them from what
every item already says about itself:

- the sensors of an item: the sensor in its key (``<seq>/<sensor>/<ts>``, e.g. ``radar``,
  ``velodyne_left``, ``stereo/centre``) and the sensor names in its meta under ``camera``,
  ``cameras``, ``lidar`` and ``scan_lidars``;
- per sensor: ``<calibration>/extrinsics/<stem>.txt``, and for a camera
  ``<calibration>/models/<model>.txt`` and ``<model>_distortion_lut.bin``;
- when its meta has ``pose_source``: that source's pose file under the sequence
  (``gps/ins.csv``, ``vo/vo.csv``, ``gt/radar_odometry.csv``) and the extrinsics the chain
  itself applies (``ins`` for INS, ``radar`` for radar odometry).

A missing file enters as "absent" (so creating one later changes the fingerprint). Each file
is hashed once per plan (and, through ``FileHashCache``, only when its size or mtime changed);
the per-item cost is a set of sensor names and a dictionary look-up. This module is the one
place in the engine that knows the RobotCar calibration layout; the names come from
``pipeline.robotcar`` so they cannot drift.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterable, Mapping

from pipeline.engine.fingerprint import FileHashCache, canonical_json, short_hash

SENSOR_META_KEYS = ("camera", "cameras", "lidar", "scan_lidars")
POSE_FILES: dict[str, tuple[str, tuple[str, ...]]] = {
    # source: (file under the sequence, extrinsics the chain applies)
    "ins": ("gps/ins.csv", ("ins",)),
    "vo": ("vo/vo.csv", ()),
    "radar_odometry": ("gt/radar_odometry.csv", ("radar",)),
}
ABSENT = "absent"


def item_sensors(key: str, meta: Mapping[str, Any]) -> tuple[str, ...]:
    """Sorted sensor names an item uses: the one in its key and those its meta names."""
    names: set[str] = set()
    _seq, _, rest = key.partition("/")
    sensor = rest.rpartition("/")[0]
    if sensor:
        names.add(sensor)
    for k in SENSOR_META_KEYS:
        v = meta.get(k)
        if isinstance(v, str):
            names.add(v)
        elif isinstance(v, (list, tuple)):
            names.update(v)     # accumulate's scan_lidars: hundreds of names, few distinct
    return tuple(sorted(n for n in names if isinstance(n, str)))


def sensor_files(sensor: str) -> tuple[str, ...]:
    """Calibration files of one sensor, relative to its calibration dir."""
    from pipeline.robotcar import CAMERAS
    from pipeline.robotcar.extrinsics import extrinsics_stem

    if sensor in CAMERAS:
        model, _, stem = CAMERAS[sensor]
        return (f"extrinsics/{stem}.txt", f"models/{model}.txt", f"models/{model}_distortion_lut.bin")
    return (f"extrinsics/{extrinsics_stem(sensor)}.txt",)


class CalibrationDigests:
    """Per plan: the ``calibration`` and ``poses`` fingerprint parts of items, each file
    hashed once and each (sequence, sensors) / (sequence, pose source) combination once."""

    def __init__(self, sequences: Iterable[Path], calibration: Mapping[str, Path], cache: FileHashCache):
        self.roots = {Path(s).name: Path(s) for s in sequences}
        self.calibration = {k: Path(v) for k, v in calibration.items()}
        self.cache = cache
        self._files: dict[str, str] = {}
        self._calib: dict[tuple[str, tuple[str, ...]], str] = {}
        self._poses: dict[tuple[str, str], str] = {}

    def _digest(self, path: Path) -> str:
        """Content hash of one file, or ABSENT."""
        p = str(path)
        if p not in self._files:
            self._files[p] = self.cache.digests([p])[p] if os.path.isfile(p) else ABSENT
        return self._files[p]

    def _hash_files(self, base: Path, rels: Iterable[str]) -> str:
        """Hash of (relative name, content hash) pairs: paths on disk never enter."""
        return short_hash(canonical_json(sorted((r, self._digest(base / r)) for r in set(rels))))

    def calibration_part(self, seq: str, sensors: tuple[str, ...]) -> str:
        """Hash of the extrinsics and camera models of ``sensors`` in sequence ``seq``."""
        key = (seq, sensors)
        if key not in self._calib:
            cal = self.calibration.get(seq)
            self._calib[key] = "" if cal is None else self._hash_files(
                cal, (f for s in sensors for f in sensor_files(s)))
        return self._calib[key]

    def poses_part(self, seq: str, source: Any) -> str:
        """Hash of the pose file of ``source`` and the extrinsics its chain applies ('' = none)."""
        if source is None:
            return ""
        key = (seq, str(source))
        if key not in self._poses:
            root, cal = self.roots.get(seq), self.calibration.get(seq)
            if root is None or cal is None or str(source) not in POSE_FILES:
                self._poses[key] = short_hash(f"unknown pose source {source!r}")
            else:
                rel, sensors = POSE_FILES[str(source)]
                self._poses[key] = short_hash(canonical_json([
                    rel, self._digest(root / rel), self.calibration_part(seq, sensors)]))
        return self._poses[key]

    def parts(self, key: str, meta: Mapping[str, Any]) -> tuple[str, str]:
        """(calibration part, poses part) of one item."""
        seq = key.partition("/")[0]
        return self.calibration_part(seq, item_sensors(key, meta)), self.poses_part(seq, meta.get("pose_source"))


def param_files(value: Any) -> list[str]:
    """Absolute paths of existing regular files among the (plain) param values, e.g. a
    segmentation checkpoint: their content must enter the fingerprint, not just their name."""
    found: list[str] = []

    def walk(v: Any) -> None:
        if isinstance(v, str):
            if os.path.isabs(v) and os.path.isfile(v):
                found.append(v)
        elif isinstance(v, Mapping):
            for x in v.values():
                walk(x)
        elif isinstance(v, (list, tuple)):
            for x in v:
                walk(x)

    walk(value)
    return sorted(set(found))
