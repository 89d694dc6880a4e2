"""Verifying a dataset: ``verify_dataset`` lists every problem of a dataset folder (empty = good),
``python -m pipeline verify`` prints them.

It checks what the manifest promises against the files: sizes and sha256, each shard's schema
version, attributes, shapes, dtypes, sample counts, order and class pixel counts (of label, and of
truth when the dataset has it), unlisted .h5 files, and index.parquet row by row against the
shards; ``deep`` also decompresses every chunk.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

import h5py
import numpy as np

from pipeline import sample_index
from pipeline.errors import FormatError
from pipeline.sample_index import INDEX_FILE
from pipeline.shards.format import (
    N_CLASSES, SHARD_DATASETS, SPLITS, DatasetManifest, IndexEntry, ShardEntry, class_counts, open_dataset, sha256_of,
)
from pipeline.shards.reader import attrs_dict

if TYPE_CHECKING:
    import pyarrow as pa


def _truth_layout_problems(f: h5py.File, attrs: dict[str, Any], manifest: DatasetManifest,
                           label_shape: tuple[int, ...]) -> list[str]:
    """Reasons the shard's truth does not match the manifest's ``has_truth``: the attribute, and
    a uint8 ``truth`` shaped like ``label`` exactly when the dataset has truth."""
    reasons = []
    if manifest.schema_version == 1:
        if "has_truth" in attrs:
            reasons.append("attribute has_truth in a schema-1 shard (truth came with schema 2)")
    elif not isinstance(attrs.get("has_truth"), bool) or attrs["has_truth"] != manifest.has_truth:
        reasons.append(f"attribute has_truth = {attrs.get('has_truth')!r}, manifest says {manifest.has_truth!r}")
    if not manifest.has_truth:
        if "truth" in f:
            reasons.append("holds a truth dataset but the manifest says has_truth is false")
        return reasons
    truth = f.get("truth")
    if not isinstance(truth, h5py.Dataset):
        reasons.append("missing dataset truth (the manifest says has_truth is true)")
    elif truth.dtype != np.uint8 or truth.shape != label_shape:
        reasons.append(f"truth is {truth.dtype} {truth.shape}, expected uint8 {label_shape} (like label)")
    return reasons


def _recount(images: h5py.Dataset, path: Path, what: str) -> np.ndarray:
    """Class pixel counts of a label or truth dataset, read 8 samples at a time."""
    counts = np.zeros(N_CLASSES, dtype=np.int64)
    for start in range(0, images.shape[0], 8):
        counts += class_counts(images[start:start + 8], path, what)
    return counts


def _recount_near_far(labels: h5py.Dataset, resolution_m: float, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Per sample, the label's class pixels within 40 m and beyond (two int64 (K, 7)), read 8
    samples at a time."""
    mask = sample_index.near_mask(labels.shape[1:], resolution_m)
    parts = [sample_index.label_counts(labels[start:start + 8], mask, path)
             for start in range(0, labels.shape[0], 8)]
    if not parts:
        return np.zeros((0, N_CLASSES), np.int64), np.zeros((0, N_CLASSES), np.int64)
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def _check_shard_contents(entry: ShardEntry, manifest: DatasetManifest
                          ) -> tuple[list[str], dict[str, np.ndarray] | None]:
    """Problems inside one shard (attrs, shapes, dtypes, counts, class pixels of label and
    truth) and, when its data could be read, its index rows as the shard gives them."""
    path = entry.path
    problems: list[str] = []

    def bad(reason: str) -> None:
        problems.append(f"{path}: {reason}")

    try:
        f = h5py.File(path, "r")
    except OSError as err:
        return [f"{path}: not a readable HDF5 file ({err})"], None
    rows: dict[str, np.ndarray] | None = None
    with f:
        try:
            attrs = attrs_dict(f)
            if attrs.get("schema_version") != manifest.schema_version:
                bad(f"schema_version attribute {attrs.get('schema_version')!r}, expected {manifest.schema_version} (the manifest's)")
            for key, want in (("fingerprint", manifest.fingerprint), ("split", entry.split),
                              ("class_names", list(manifest.class_names)), ("width_px", manifest.width_px)):
                if attrs.get(key) != want:
                    bad(f"attribute {key} = {attrs.get(key)!r}, manifest says {want!r}")
            res = attrs.get("resolution_m")
            if not isinstance(res, float) or res != manifest.resolution_m:
                bad(f"attribute resolution_m = {res!r}, manifest says {manifest.resolution_m!r}")
            missing = [k for k in SHARD_DATASETS if k not in f or not isinstance(f[k], h5py.Dataset)]
            if missing:
                bad(f"missing datasets {missing}")
                return problems, None
            k = entry.samples
            radar, label = f["radar"], f["label"]
            if radar.dtype != np.uint8 or radar.ndim != 4 or radar.shape[0] != k or radar.shape[1] != 3 \
                    or radar.shape[3] != manifest.width_px:
                bad(f"radar is {radar.dtype} {radar.shape}, expected uint8 ({k}, 3, H, {manifest.width_px})")
            if label.dtype != np.uint8 or label.shape != (k,) + tuple(radar.shape[2:]):
                bad(f"label is {label.dtype} {label.shape}, expected uint8 ({k}, {radar.shape[2]}, {radar.shape[3]})")
            for name, dtype, shape in (("timestamp", np.int64, (k,)), ("pose", np.float64, (k, 4, 4))):
                if f[name].dtype != dtype or f[name].shape != shape:
                    bad(f"{name} is {f[name].dtype} {f[name].shape}, expected {np.dtype(dtype)} {shape}")
            seq = f["sequence"]
            if h5py.check_string_dtype(seq.dtype) is None or seq.shape != (k,):
                bad(f"sequence is {seq.dtype} {seq.shape}, expected str ({k},)")
            for reason in _truth_layout_problems(f, attrs, manifest, (k,) + tuple(radar.shape[2:])):
                bad(reason)
            if problems:
                return problems, None
            near, far = _recount_near_far(label, manifest.resolution_m, path)
            counts = near.sum(axis=0) + far.sum(axis=0)
            if counts.tolist() != list(entry.class_pixels):
                bad(f"class_pixels recount {counts.tolist()} differs from the manifest's {list(entry.class_pixels)}")
            if manifest.has_truth:
                counts = _recount(f["truth"], path, "truth")
                if counts.tolist() != list(entry.truth_class_pixels or ()):
                    bad(f"truth_class_pixels recount {counts.tolist()} differs from the manifest's "
                        f"{list(entry.truth_class_pixels or ())}")
            rows = sample_index.shard_rows(split=entry.split, shard=entry.file, sequences=seq.asstr()[()].tolist(),
                                           timestamps=f["timestamp"][()], poses=f["pose"][()], near=near, far=far,
                                           has_truth=manifest.has_truth)
            keys = list(zip(rows["sequence"].tolist(), rows["timestamp"].tolist()))
            if keys != sorted(keys):
                bad("samples are not ordered by (sequence, timestamp)")
        except FormatError as err:
            problems.append(str(err))
        except (OSError, KeyError, TypeError, ValueError) as err:
            bad(f"unreadable data ({err})")
    return problems, rows


def _file_problems(entry: ShardEntry | IndexEntry) -> list[str]:
    """A listed file that is missing, or whose size or sha256 differ from the manifest's."""
    p = entry.path
    if not p.is_file():
        return [f"{p}: missing (or not a regular file)"]
    problems = []
    size = p.stat().st_size
    if size != entry.bytes:
        problems.append(f"{p}: {size} bytes, manifest says {entry.bytes} (truncated or replaced)")
    digest = sha256_of(p)
    if digest != entry.sha256:
        problems.append(f"{p}: sha256 {digest[:12]}... differs from the manifest's {entry.sha256[:12]}... (edited or corrupt)")
    return problems


def _index_problems(manifest: DatasetManifest, rows_of: Mapping[str, dict[str, np.ndarray] | None]) -> list[str]:
    """Problems of index.parquet: its size, sha256, columns, dtypes and row count, then its rows
    against the shards (``rows_of``: each readable shard's rows as the shard gives them). A
    schema-1 dataset may lack it, but an index.parquet the manifest does not list is refused."""
    index = manifest.index
    if index is None:
        stray = manifest.root / INDEX_FILE
        return [f"{stray}: {INDEX_FILE} not listed in manifest.json"] if os.path.lexists(stray) else []
    problems = _file_problems(index)
    if problems:
        return problems
    try:
        table = sample_index.load_index(index.path)
    except FormatError as err:
        return [str(err)]
    if table.num_rows != index.rows:
        return [f"{index.path}: {table.num_rows} rows, the manifest says {index.rows} (one per sample)"]
    return _index_row_problems(manifest, table, rows_of)


def _index_row_problems(manifest: DatasetManifest, table: pa.Table, rows_of: Mapping[str, dict[str, np.ndarray] | None]
                        ) -> list[str]:
    """Per shard (its rows lie in manifest order): the rows' pixel counts sum to the manifest's
    class_pixels, and every row matches what the shard gives."""
    assert manifest.index is not None
    path, start, problems = manifest.index.path, 0, []
    for e in manifest.entries:
        part = table.slice(start, e.samples)
        sums = sample_index.pixel_sums(part)
        if sums.tolist() != list(e.class_pixels):
            problems.append(f"{path}: pixel counts of rows {start}..{start + e.samples - 1} sum to {sums.tolist()}, "
                            f"the manifest's class_pixels of {e.file} are {list(e.class_pixels)}")
        if rows_of.get(e.file) is not None:
            problems += sample_index.row_problems(path, part, rows_of[e.file], start)
        start += e.samples
    return problems


def _datasets_of(f: h5py.File) -> list[h5py.Dataset]:
    """Every dataset in a shard, at any depth, in name order."""
    found: list[h5py.Dataset] = []
    f.visititems(lambda _name, obj: found.append(obj) if isinstance(obj, h5py.Dataset) else None)
    return sorted(found, key=lambda d: d.name)


def _read_every_chunk(ds: h5py.Dataset) -> None:
    """Read (so decompress) every chunk of ``ds``, one at a time (or all of it when contiguous)."""
    if ds.chunks is None or ds.size == 0:
        ds[()]
        return
    for sel in ds.iter_chunks():
        ds[sel]


def deep_problems(path: Path | str) -> list[str]:
    """Problems only decompression can find: every chunk of every dataset of the shard at
    ``path`` is read back; a chunk whose stored bytes do not decode is named with its dataset
    (the sha256 in the manifest only proves the file is the one that was written)."""
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        return [f"{path}: not a readable HDF5 file ({err})"]
    problems = []
    with f:
        try:
            datasets = _datasets_of(f)
        except (OSError, RuntimeError, KeyError) as err:
            return [f"{path}: cannot list its datasets ({err})"]
        for ds in datasets:
            try:
                _read_every_chunk(ds)
            except (OSError, RuntimeError, ValueError) as err:
                problems.append(f"{path}: dataset {ds.name.lstrip('/')} does not decompress ({err})")
    return problems


def verify_dataset(path: str | os.PathLike, *, deep: bool = False) -> list[str]:
    """Every problem of the dataset at ``path`` (empty list = good): manifest validity, each
    shard's size, sha256, schema version, attrs, shapes, dtypes, sample counts and class pixel
    counts (of label, and of truth when the dataset has it; truth must be absent when not),
    sample order, .h5 files the manifest does not list, and index.parquet (checksum, columns,
    one row per sample agreeing with the shards). ``deep`` also reads every chunk of every
    dataset of every shard (radar included, which the counts never touch): slower, and the only
    check that a compressed chunk still decodes."""
    try:
        manifest = open_dataset(path)
    except FormatError as err:
        return [str(err)]
    problems: list[str] = []
    listed = {e.file for e in manifest.entries}
    for p in sorted(manifest.root.iterdir()):
        if p.suffix == ".h5" and p.name not in listed:
            problems.append(f"{p}: .h5 file not listed in manifest.json")
    rows_of: dict[str, dict[str, np.ndarray] | None] = {}
    for split in SPLITS:
        last: tuple[str, int] | None = None
        for entry in manifest.shards(split):
            found = _file_problems(entry)
            problems += found
            if not entry.path.is_file():
                continue
            found, rows_of[entry.file] = _check_shard_contents(entry, manifest)
            problems += found
            if deep:
                problems += deep_problems(entry.path)
            keys = _sample_keys(rows_of[entry.file])
            if keys:
                if last is not None and keys[0] < last:
                    problems.append(f"{entry.path}: samples out of order with the previous {split} shard")
                last = keys[-1]
    return problems + _index_problems(manifest, rows_of)


def _sample_keys(rows: dict[str, np.ndarray] | None) -> list[tuple[str, int]]:
    """(sequence, timestamp) of a shard's rows (none when the shard was unreadable)."""
    return [] if rows is None else list(zip(rows["sequence"].tolist(), rows["timestamp"].tolist()))


def verify_main(argv: list[str]) -> int:
    """``python -m pipeline verify <dataset dir>``: prints OK or the problems (exit 1)."""
    parser = argparse.ArgumentParser(prog="python -m pipeline verify",
                                     description="Re-check a dataset's checksums, schema, shapes and counts.")
    parser.add_argument("dataset", type=Path, help="dataset folder (holding manifest.json)")
    parser.add_argument("--deep", action="store_true",
                        help="also read (decompress) every chunk of every dataset in every shard")
    args = parser.parse_args(argv)
    problems = verify_dataset(args.dataset, deep=args.deep)
    if problems:
        for p in problems:
            print(p)
        print(f"{args.dataset}: {len(problems)} problem(s)", file=sys.stderr)
        return 1
    m = open_dataset(args.dataset)
    counts = ", ".join(f"{s} {m.splits[s]}" for s in SPLITS)
    truth = "with truth" if m.has_truth else "no truth"
    index = f"{INDEX_FILE} {m.index.rows} rows" if m.index is not None else f"no {INDEX_FILE} (schema 1)"
    deep = ", every chunk decompressed" if args.deep else ""
    print(f"OK {args.dataset}: {len(m.entries)} shards, {counts} samples, {truth}, {index}, "
          f"fingerprint {m.fingerprint}{deep}")
    return 0
