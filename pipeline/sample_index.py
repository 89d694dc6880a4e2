"""The index of a dataset's samples: ``index.parquet`` beside manifest.json, one row per sample.

Finding "test samples with a pedestrian within 40 m" or "the time span of each drive" should not
mean opening every shard. The shard writer already visits every label, so it counts each
sample's class pixels within ``NEAR_RADIUS_M`` of the sensor and beyond as it goes (no second
pass) and ``write_index`` stores the rows, in manifest order, as Parquet.

Columns (``SCHEMA``, none nullable): ``split``, ``shard`` (file name), ``row`` (index within the
shard), ``sequence``, ``timestamp`` (int64 µs), ``x``, ``y`` (world position of the radar) and
``yaw`` (its heading, atan2(R[1,0], R[0,0])) from the sample's 4x4 pose, ``px40_<class>`` and
``pxfar_<class>`` (int64 label pixels of each class within 40 m of the centre pixel and beyond;
255 is not counted) and ``has_truth`` (the shard holds the sample's visible truth).

The file is deterministic: the same samples give byte-identical bytes however many writers made
the shards (fixed row group size, compression and page settings; no schema metadata or
timestamps; Parquet records only the writing library's version, ``created_by``). Everything read
back is untrusted: ``load_index`` checks the columns and dtypes, ``row_problems`` compares rows
with the facts the shards give.
"""

from __future__ import annotations

import math
import os
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pipeline.classes import IGNORE, RADAR_CLASSES
from pipeline.errors import FormatError

INDEX_FILE = "index.parquet"
NEAR_RADIUS_M = 40.0
N_CLASSES = len(RADAR_CLASSES)
NEAR_COLUMNS: tuple[str, ...] = tuple(f"px40_{c}" for c in RADAR_CLASSES)
FAR_COLUMNS: tuple[str, ...] = tuple(f"pxfar_{c}" for c in RADAR_CLASSES)
SCHEMA = pa.schema(
    [pa.field(name, kind, nullable=False) for name, kind in (
        ("split", pa.string()), ("shard", pa.string()), ("row", pa.int64()), ("sequence", pa.string()),
        ("timestamp", pa.int64()), ("x", pa.float64()), ("y", pa.float64()), ("yaw", pa.float64()))]
    + [pa.field(name, pa.int64(), nullable=False) for name in NEAR_COLUMNS + FAR_COLUMNS]
    + [pa.field("has_truth", pa.bool_(), nullable=False)])
COLUMNS: tuple[str, ...] = tuple(SCHEMA.names)
# Fixed writer settings: part of the deterministic bytes (do not make them depend on the data).
PARQUET_OPTIONS: dict = dict(row_group_size=65536, compression="zstd", compression_level=3, use_dictionary=True,
                             write_statistics=True, version="2.6", data_page_version="1.0",
                             write_page_index=False, store_schema=False, use_byte_stream_split=False)
YAW_TOLERANCE = 1e-9     # radians: atan2 of the same pose may differ in the last bit between libms
_SHOWN = 3               # mismatching rows named per column


# --------------------------------------------------------------------------------------------
# Facts of samples (used by the writer and by verify alike)

def near_mask(shape: tuple[int, int], resolution_m: float, radius_m: float = NEAR_RADIUS_M) -> np.ndarray:
    """(H, W) bool: pixel centres within ``radius_m`` of the sensor at the grid's centre (the
    SDK's grid, as model.evaluate.radius_mask: pixel i lies at (i - (n - 1) / 2) * resolution)."""
    rows = (np.arange(shape[0]) - (shape[0] - 1) / 2.0) * resolution_m
    cols = (np.arange(shape[1]) - (shape[1] - 1) / 2.0) * resolution_m
    return np.hypot(rows[:, None], cols[None, :]) <= radius_m


def _histograms(images: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """int64 (n, 256): per image, the pixels of each value where ``mask`` is True."""
    n = images.shape[0]
    picked = images.reshape(n, -1)[:, mask.ravel()].astype(np.int64)
    picked += 256 * np.arange(n, dtype=np.int64)[:, None]
    return np.bincount(picked.ravel(), minlength=256 * n).reshape(n, 256)


def label_counts(labels: np.ndarray, mask: np.ndarray, path: Path | str,
                 what: str = "label") -> tuple[np.ndarray, np.ndarray]:
    """Class pixels of each image of ``labels`` (n, H, W) within ``mask`` and beyond: two int64
    (n, 7); any value other than 0..6 or 255 is a FormatError naming ``path`` and ``what``."""
    near, far = _histograms(labels, mask), _histograms(labels, ~mask)
    bad = np.flatnonzero((near + far)[:, N_CLASSES:IGNORE].sum(axis=0))
    if bad.size:
        raise FormatError(path, f"{what} holds values {(bad + N_CLASSES).tolist()[:8]} "
                                f"(allowed: 0..{N_CLASSES - 1}, {IGNORE})")
    return near[:, :N_CLASSES], far[:, :N_CLASSES]


def pose_columns(poses: np.ndarray) -> dict[str, np.ndarray]:
    """``x``, ``y``, ``yaw`` of (n, 4, 4) poses; yaw by math.atan2 (the platform's libm, one value
    at a time) rather than a vectorised kernel whose last bit may depend on the CPU."""
    yaw = [math.atan2(float(p[1, 0]), float(p[0, 0])) for p in poses]
    return {"x": poses[:, 0, 3].astype(np.float64), "y": poses[:, 1, 3].astype(np.float64),
            "yaw": np.array(yaw, dtype=np.float64)}


def shard_rows(*, split: str, shard: str, sequences: Sequence[str], timestamps: np.ndarray, poses: np.ndarray,
               near: np.ndarray, far: np.ndarray, has_truth: bool) -> dict[str, np.ndarray]:
    """The index rows of one shard as columns (plain numpy: picklable, for parallel writers)."""
    k = len(sequences)
    rows: dict[str, np.ndarray] = {
        "split": np.array([split] * k, dtype=object), "shard": np.array([shard] * k, dtype=object),
        "row": np.arange(k, dtype=np.int64), "sequence": np.array(list(sequences), dtype=object),
        "timestamp": np.asarray(timestamps, dtype=np.int64), **pose_columns(np.asarray(poses))}
    near, far = np.asarray(near, np.int64).reshape(k, N_CLASSES), np.asarray(far, np.int64).reshape(k, N_CLASSES)
    rows.update({name: near[:, c] for c, name in enumerate(NEAR_COLUMNS)})
    rows.update({name: far[:, c] for c, name in enumerate(FAR_COLUMNS)})
    rows["has_truth"] = np.full(k, bool(has_truth))
    return rows


# --------------------------------------------------------------------------------------------
# Writing and reading

def build_table(parts: Sequence[Mapping[str, np.ndarray]]) -> pa.Table:
    """One table of the shards' rows, in the order given (the manifest's)."""
    columns = []
    for field in SCHEMA:
        chunks = [np.asarray(p[field.name]) for p in parts]
        values = np.concatenate(chunks) if chunks else np.array([], dtype=object)
        columns.append(pa.array(values.tolist() if field.type == pa.string() else values, type=field.type))
    return pa.Table.from_arrays(columns, schema=SCHEMA)


def write_index(path: str | os.PathLike, parts: Sequence[Mapping[str, np.ndarray]]) -> int:
    """Write the rows of ``parts`` as ``path`` (Parquet, fixed settings, fsynced); returns the rows."""
    table = build_table(parts)
    pq.write_table(table, path, **PARQUET_OPTIONS)
    with open(path, "rb+") as fh:
        os.fsync(fh.fileno())
    return table.num_rows


def schema_problems(schema: pa.Schema) -> list[str]:
    """How a read schema differs from ``SCHEMA``: missing, extra or retyped columns."""
    if schema.equals(SCHEMA, check_metadata=False):
        return []
    got = {f.name: f for f in schema}
    problems = [f"lacks column {n!r}" for n in COLUMNS if n not in got]
    problems += [f"has unexpected column {n!r}" for n in got if n not in COLUMNS]
    for want in SCHEMA:
        have = got.get(want.name)
        if have is not None and (have.type != want.type or have.nullable != want.nullable):
            problems.append(f"column {want.name!r} is {have.type}{'' if have.nullable is False else ' (nullable)'}, "
                            f"expected {want.type} not null")
    if not problems:
        problems.append(f"columns are in the order {schema.names}, expected {list(COLUMNS)}")
    return problems


def load_index(path: str | os.PathLike, data: bytes | None = None) -> pa.Table:
    """Read an index file (or ``data``, its bytes already read and checked, named ``path``) and
    check its columns and dtypes (FormatError naming the file)."""
    try:
        table = pq.read_table(pa.BufferReader(data) if data is not None else path)
    except FileNotFoundError:
        raise FormatError(path, "index does not exist") from None
    except (OSError, pa.ArrowException) as err:
        raise FormatError(path, f"not a readable Parquet index: {err}") from None
    problems = schema_problems(table.schema)
    if problems:
        raise FormatError(path, "index " + "; ".join(problems))
    return table


# --------------------------------------------------------------------------------------------
# Checking rows against the shards

def _first_mismatches(got: np.ndarray, want: np.ndarray, column: str) -> np.ndarray:
    """Indices where ``got`` and ``want`` differ (yaw within YAW_TOLERANCE)."""
    if column == "yaw":
        return np.flatnonzero(~(np.abs(got - want) <= YAW_TOLERANCE))
    return np.flatnonzero(got != want)


def _plain(value: object) -> object:
    """A numpy scalar as the Python value (for messages)."""
    return value.item() if isinstance(value, np.generic) else value


def row_problems(path: Path | str, rows: pa.Table, want: Mapping[str, np.ndarray], first: int) -> list[str]:
    """Where the index rows of one shard (``rows``, starting at index row ``first``) differ from
    what the shard itself gives (``want``, from ``shard_rows``)."""
    problems = []
    for column in COLUMNS:
        got = np.asarray(rows.column(column).to_numpy(zero_copy_only=False))
        expect = np.asarray(want[column])
        bad = _first_mismatches(got, expect, column)
        for i in bad[:_SHOWN]:
            problems.append(f"{path}: row {first + i} ({want['shard'][i]} sample {i}): {column} is {_plain(got[i])!r}, "
                            f"the shard gives {_plain(expect[i])!r}")
        if bad.size > _SHOWN:
            problems.append(f"{path}: {column} differs in {bad.size - _SHOWN} more rows of {want['shard'][0]}")
    return problems


def pixel_sums(rows: pa.Table) -> np.ndarray:
    """int64 (7,): the label pixels of each class over ``rows``, within 40 m and beyond."""
    return np.array([int(np.sum(rows.column(n).to_numpy()) + np.sum(rows.column(f).to_numpy()))
                     for n, f in zip(NEAR_COLUMNS, FAR_COLUMNS)], dtype=np.int64)


# --------------------------------------------------------------------------------------------
# A summary for people (python -m pipeline datasets --samples NAME)

def _split_names(table: pa.Table) -> list[str]:
    order = ("train", "val", "test")
    found = set(table.column("split").to_pylist())
    return [s for s in order if s in found] + sorted(found - set(order))


def _of_split(table: pa.Table, split: str) -> pa.Table:
    return table.filter(pc.equal(table["split"], split))


def _shares(rows: pa.Table, columns: Sequence[str]) -> list[str]:
    """Each class's percentage of the labelled pixels summed over ``columns``; '-' for none."""
    sums = [int(pc.sum(rows[c]).as_py() or 0) for c in columns]
    total = sum(sums)
    return [f"{100 * s / total:.1f}" if total else "-" for s in sums]


def _table_text(head: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    """Lines of a left-aligned, two-space separated table."""
    cells = [list(head)] + [list(r) for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(head))]
    return ["  " + "  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in cells]


def _utc(us: int) -> str:
    return (datetime(1970, 1, 1, tzinfo=timezone.utc) + timedelta(microseconds=int(us))).strftime("%Y-%m-%d %H:%M:%S")


def _time_spans(table: pa.Table) -> list[list[str]]:
    """Per sequence: samples, splits, first and last timestamp (UTC) and the span in seconds."""
    out = []
    for seq in sorted(set(table.column("sequence").to_pylist())):
        rows = table.filter(pc.equal(table["sequence"], seq))
        ts = rows.column("timestamp").to_numpy()
        splits = ",".join(s for s in _split_names(rows))
        out.append([seq, str(rows.num_rows), splits, _utc(ts.min()), _utc(ts.max()),
                    f"{(int(ts.max()) - int(ts.min())) / 1e6:.3f}"])
    return out


def summary_lines(table: pa.Table) -> list[str]:
    """Samples per split, class pixel shares within 40 m and beyond, samples holding each class
    within 40 m, and the time span of each sequence."""
    splits = _split_names(table)
    parts = {s: _of_split(table, s) for s in splits}
    lines = ["samples per split:"] + _table_text(("split", "samples"), [[s, str(parts[s].num_rows)] for s in splits])
    lines += ["", f"class share of labelled pixels (%), within {NEAR_RADIUS_M:g} m and beyond:"]
    shares = [[s, where, *_shares(parts[s], cols)] for s in splits
              for where, cols in ((f"<={NEAR_RADIUS_M:g} m", NEAR_COLUMNS), (f">{NEAR_RADIUS_M:g} m", FAR_COLUMNS))]
    lines += _table_text(("split", "where", *RADAR_CLASSES), shares)
    lines += ["", f"samples holding each class within {NEAR_RADIUS_M:g} m:"]
    holding = [[s, str(parts[s].num_rows)] + [str(int(np.count_nonzero(parts[s].column(c).to_numpy())))
                                              for c in NEAR_COLUMNS] for s in splits]
    lines += _table_text(("split", "samples", *RADAR_CLASSES), holding)
    lines += ["", "time span per sequence:"]
    lines += _table_text(("sequence", "samples", "splits", "first (UTC)", "last (UTC)", "span s"), _time_spans(table))
    return lines
