"""Pose files: ``gps/ins.csv`` (absolute INS poses), ``vo/vo.csv`` (visual odometry) and
``gt/radar_odometry.csv`` (radar odometry), read and written with full float precision.

Readers return one numpy array per column (``dict[str, np.ndarray]``): timestamp columns
int64, text columns (``ins_status``, ``utm_zone``) str, everything else float64. Writers take
the same dict and write floats with ``repr`` (the shortest text that reads back to the same
double), so write -> read round trips are exact.

Relative rows (vo, radar odometry) are T_destination_source: the pose of the source frame
(the later timestamp) expressed in the destination frame, so T_world_src = T_world_dst @ row.
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path

import numpy as np

from pipeline.errors import FormatError

from ._io import atomic_write_text, read_bytes

INS_COLUMNS = ("timestamp", "ins_status", "latitude", "longitude", "altitude", "northing",
               "easting", "down", "utm_zone", "velocity_north", "velocity_east", "velocity_down",
               "roll", "pitch", "yaw")
VO_COLUMNS = ("source_timestamp", "destination_timestamp", "x", "y", "z", "roll", "pitch", "yaw")
RADAR_ODOMETRY_COLUMNS = VO_COLUMNS + ("source_radar_timestamp", "destination_radar_timestamp")

_TEXT_COLUMNS = {"ins_status", "utm_zone"}


def _is_int_column(name: str) -> bool:
    return name == "timestamp" or name.endswith("_timestamp")


def _read_csv(path: str | os.PathLike, required: tuple[str, ...], what: str) -> dict[str, np.ndarray]:
    text = read_bytes(path, what).decode("utf-8", errors="replace")
    rows = list(csv.reader(io.StringIO(text)))
    while rows and not any(c.strip() for c in rows[-1]):
        rows.pop()
    if not rows:
        raise FormatError(path, f"{what} is empty (no header line)")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in required if c not in header]
    if missing:
        raise FormatError(path, f"{what} header lacks column(s) {', '.join(missing)} "
                                f"(header: {','.join(header)})")
    if len(set(header)) != len(header):
        raise FormatError(path, f"{what} header repeats a column name: {','.join(header)}")
    body = rows[1:]
    for n, row in enumerate(body, start=2):
        if len(row) != len(header):
            raise FormatError(path, f"line {n}: {len(row)} fields, the header has {len(header)}")
    cols: dict[str, np.ndarray] = {}
    for j, name in enumerate(header):
        values = [row[j].strip() for row in body]
        if name in _TEXT_COLUMNS:
            cols[name] = np.array(values, dtype=str) if values else np.zeros(0, dtype=str)
            continue
        kind = np.int64 if _is_int_column(name) else np.float64
        conv = int if kind is np.int64 else float
        try:
            cols[name] = np.array([conv(v) for v in values], dtype=kind)
        except (ValueError, OverflowError):
            for n, v in enumerate(values, start=2):
                try:
                    np.array(conv(v), dtype=kind)
                except (ValueError, OverflowError):
                    kind_name = "an integer" if kind is np.int64 else "a number"
                    raise FormatError(path, f"line {n}, column {name!r}: {v!r} is not {kind_name}") from None
            raise
    return cols


def _format_column(name: str, values: np.ndarray) -> list[str]:
    if name in _TEXT_COLUMNS or values.dtype.kind in "USO":
        return [str(v) for v in values.tolist()]
    if _is_int_column(name) or values.dtype.kind in "iu":
        return [str(int(v)) for v in values.tolist()]
    return [repr(float(v)) for v in values.tolist()]


def _write_csv(path: str | os.PathLike, columns: dict, required: tuple[str, ...]) -> Path:
    missing = [c for c in required if c not in columns]
    if missing:
        raise ValueError(f"{path}: columns missing: {', '.join(missing)}")
    order = list(required) + [c for c in columns if c not in required]
    arrays = {c: np.asarray(columns[c]).ravel() for c in order}
    lengths = {len(a) for a in arrays.values()}
    if len(lengths) > 1:
        raise ValueError(f"{path}: columns have different lengths "
                         f"{ {c: len(a) for c, a in arrays.items()} }")
    formatted = [_format_column(c, arrays[c]) for c in order]
    lines = [",".join(order)]
    lines += [",".join(fields) for fields in zip(*formatted)]
    return atomic_write_text(path, "\n".join(lines) + "\n")


def read_ins(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """``gps/ins.csv`` -> columns (INS_COLUMNS and any extra ones)."""
    return _read_csv(path, INS_COLUMNS, "INS csv")


def write_ins(path: str | os.PathLike, columns: dict) -> Path:
    return _write_csv(path, columns, INS_COLUMNS)


def read_vo(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """``vo/vo.csv`` -> columns (VO_COLUMNS)."""
    return _read_csv(path, VO_COLUMNS, "VO csv")


def write_vo(path: str | os.PathLike, columns: dict) -> Path:
    return _write_csv(path, columns, VO_COLUMNS)


def read_radar_odometry(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """``gt/radar_odometry.csv`` -> columns (RADAR_ODOMETRY_COLUMNS)."""
    return _read_csv(path, RADAR_ODOMETRY_COLUMNS, "radar odometry csv")


def write_radar_odometry(path: str | os.PathLike, columns: dict) -> Path:
    return _write_csv(path, columns, RADAR_ODOMETRY_COLUMNS)


# ---------------------------------------------------------------------------- pose chains
def ins_pose_chain(columns: dict[str, np.ndarray], T_vehicle_ins: np.ndarray, *,
                   tolerance_us: int = 0, name: str = "gps/ins.csv"):
    """PoseChain of T_world_vehicle (world = NED: x north, y east, z down) from INS columns:
    T_world_vehicle = T_world_ins @ inv(T_vehicle_ins), T_world_ins from (northing, easting,
    down, roll, pitch, yaw). Rows with a repeated timestamp keep the first."""
    from pipeline.geometry import PoseChain, se3_from_xyzrpy, se3_inverse

    ts = np.asarray(columns["timestamp"], dtype=np.int64)
    _check_finite(name, columns, ("northing", "easting", "down", "roll", "pitch", "yaw"))
    v = np.stack([np.asarray(columns[c], dtype=np.float64)
                  for c in ("northing", "easting", "down", "roll", "pitch", "yaw")], axis=1)
    order = np.argsort(ts, kind="stable")
    ts, v = ts[order], v[order]
    keep = np.concatenate([[True], np.diff(ts) > 0]) if ts.size else np.zeros(0, bool)
    if ts.size == 0:
        raise FormatError(name, "INS csv has no rows")
    T_world_ins = se3_from_xyzrpy(v[keep])
    return PoseChain(ts[keep], T_world_ins @ se3_inverse(np.asarray(T_vehicle_ins)),
                     tolerance_us=tolerance_us, name=name)


def level_frame(T_vehicle_frame: np.ndarray) -> np.ndarray:
    """``T_vehicle_frame`` without its roll and pitch (same position and yaw): the frame in
    which planar odometry (radar odometry: x, y, yaw; z = roll = pitch = 0) is expressed."""
    from pipeline.geometry import se3_from_xyzrpy, se3_to_xyzrpy

    v = se3_to_xyzrpy(np.asarray(T_vehicle_frame, dtype=np.float64)).copy()
    v[3:5] = 0.0
    return se3_from_xyzrpy(v)


def is_planar(columns: dict[str, np.ndarray]) -> bool:
    """True when every row's z, roll and pitch are 0 (the real ``gt/radar_odometry.csv``)."""
    return all(np.all(np.asarray(columns[c], dtype=np.float64) == 0.0) for c in ("z", "roll", "pitch"))


def _check_finite(name: str, columns: dict[str, np.ndarray], cols: tuple[str, ...]) -> None:
    """A NaN or infinite pose value is an error naming its line (header = line 1)."""
    for c in cols:
        v = np.asarray(columns[c], dtype=np.float64)
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            k = int(bad[0])
            raise FormatError(name, f"line {k + 2}, column {c!r}: {float(v[k])!r} is not a finite number "
                                    f"({bad.size} such row(s))")


def relative_pose_chain(columns: dict[str, np.ndarray], *, T_vehicle_frame: np.ndarray | None = None,
                        tolerance_us: int = 0, name: str = "relative poses"):
    """PoseChain of T_world_vehicle from relative rows (vo.csv / radar_odometry.csv).

    Each row is T_destination_source (source = the later frame); rows are chained in time order
    from identity, so the world frame is the *vehicle* frame at the first row's destination
    time. ``T_vehicle_frame`` is the odometry frame's extrinsic (radar for radar odometry;
    None = the vehicle frame itself, as for VO whose stereo frame is the vehicle frame):
    T_world_vehicle(t) = T_vehicle_frame @ T_frame0_frame(t) @ inv(T_vehicle_frame).
    A row whose destination is not the previous row's source breaks the chain: FormatError.
    """
    from pipeline.geometry import PoseChain, se3_from_xyzrpy, se3_inverse

    src = np.asarray(columns["source_timestamp"], dtype=np.int64)
    dst = np.asarray(columns["destination_timestamp"], dtype=np.int64)
    if src.size == 0:
        raise FormatError(name, "no relative pose rows")
    _check_finite(name, columns, ("x", "y", "z", "roll", "pitch", "yaw"))
    order = np.argsort(src, kind="stable")
    src, dst = src[order], dst[order]
    v = np.stack([np.asarray(columns[c], dtype=np.float64)[order]
                  for c in ("x", "y", "z", "roll", "pitch", "yaw")], axis=1)
    gaps = np.flatnonzero(dst[1:] != src[:-1])
    if gaps.size:
        k = int(gaps[0]) + 1
        raise FormatError(name, f"line {int(order[k]) + 2}: destination {int(dst[k])} is not the "
                                f"previous row's source {int(src[k - 1])}: the chain is broken")
    if np.any(src <= dst):
        k = int(np.argmax(src <= dst))
        raise FormatError(name, f"line {int(order[k]) + 2}: source {int(src[k])} is not later than "
                                f"destination {int(dst[k])}")
    rel = se3_from_xyzrpy(v)
    if T_vehicle_frame is not None:
        Tvf = np.asarray(T_vehicle_frame, dtype=np.float64)
        rel = Tvf @ rel @ se3_inverse(Tvf)   # the same motion seen in the vehicle frame
    ts = np.concatenate([[dst[0]], src])
    return PoseChain.from_relative(ts, rel, tolerance_us=tolerance_us, name=name)
