"""The shard format: file names, schema versions, the dataset manifest and the HDF5 layout.

A dataset is a folder of ``<split>-<i:05d>-of-<n:05d>.h5`` shards, ``index.parquet`` and
``manifest.json`` (format: pipeline/README.md, "Shards"). This module is the one reader of that
format's names and manifest, for the writer, ``verify``, sharing and the trainer's loader alike.
Everything read back is untrusted: names are checked against the shard pattern, schema versions
and fields are checked, and problems are ``FormatError``s naming the file.

Schema 2 adds the simulator's *visible* radar truth (``has_truth``, a ``truth`` dataset in every
shard) and requires ``index.parquet``; schema-1 datasets (written before both) are still read, as
datasets without truth or index.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import h5py
import numpy as np

from pipeline import sample_index
from pipeline.classes import IGNORE, RADAR_CLASSES
from pipeline.errors import FormatError
from pipeline.sample_index import INDEX_FILE

if TYPE_CHECKING:
    import pyarrow as pa

SCHEMA_VERSION = 2                       # what write_dataset writes
READABLE_SCHEMAS: tuple[int, ...] = (1, 2)  # 1 = before truth: read as a dataset without truth
SPLITS: tuple[str, ...] = ("train", "val", "test")
LEFT_OUT_SPLIT = "none"
MANIFEST = "manifest.json"
N_CLASSES = len(RADAR_CLASSES)
SHARD_RE = re.compile(r"^(train|val|test)-(\d{5})-of-(\d{5})\.h5$")
# A dataset name or fingerprint becomes a folder name (locally and on the shared location).
SAFE_COMPONENT_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9._+-]{0,199}$")
SHA256_RE = re.compile(r"^[0-9a-f]{64}$")
# The datasets every shard holds (``truth`` besides them exactly when the dataset has truth).
SHARD_DATASETS = ("radar", "label", "timestamp", "pose", "sequence")
_HASH_BLOCK = 1 << 20


def shard_name(split: str, index: int, count: int) -> str:
    """File name of shard ``index`` (from 0) of ``count`` in ``split``."""
    return f"{split}-{index:05d}-of-{count:05d}.h5"


def is_safe_component(name: object) -> bool:
    """True for a fingerprint-like folder name: letters, digits, ``. _ + -``; not hidden, not ``..``."""
    return isinstance(name, str) and bool(SAFE_COMPONENT_RE.match(name)) and name not in (".", "..")


def is_safe_name(name: object) -> bool:
    """True for a dataset name usable as one local folder: no separators or control characters,
    not hidden (``.``-prefixed names are temporary folders), at most 200 characters."""
    return (isinstance(name, str) and 0 < len(name) <= 200 and not name.startswith(".")
            and not any(c in name for c in "/\\") and name.isprintable())


def sha256_of(path: str | os.PathLike) -> str:
    """Hex sha256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(_HASH_BLOCK), b""):
            h.update(block)
    return h.hexdigest()


def class_counts(label: np.ndarray, path: Path | str, what: str = "label") -> np.ndarray:
    """Pixels of each class 0..6 (int64 (7,)) of a label or truth image; any value other than
    0..6 or 255 is an error (``what`` names the array in it)."""
    counts = np.bincount(label.ravel(), minlength=256)
    bad = np.flatnonzero(counts[N_CLASSES:IGNORE])
    if bad.size:
        raise FormatError(path, f"{what} holds values {(bad + N_CLASSES).tolist()[:8]} (allowed: 0..{N_CLASSES - 1}, {IGNORE})")
    return counts[:N_CLASSES].astype(np.int64)


# --------------------------------------------------------------------------------------------
# The manifest, read back (untrusted input)

@dataclass(frozen=True)
class ShardEntry:
    """One shard as the manifest lists it; ``path`` is absolute (inside the dataset folder)."""

    file: str
    split: str
    samples: int
    sha256: str
    bytes: int
    class_pixels: tuple[int, ...]
    path: Path
    truth_class_pixels: tuple[int, ...] | None = None    # None: the dataset has no truth

    def to_dict(self) -> dict:
        out = {"file": self.file, "split": self.split, "samples": self.samples, "sha256": self.sha256,
               "bytes": self.bytes, "class_pixels": list(self.class_pixels)}
        if self.truth_class_pixels is not None:
            out["truth_class_pixels"] = list(self.truth_class_pixels)
        return out


@dataclass(frozen=True)
class IndexEntry:
    """The manifest's ``index``: index.parquet, one row per sample; ``path`` is absolute."""

    file: str
    sha256: str
    bytes: int
    rows: int
    path: Path

    def to_dict(self) -> dict:
        return {"file": self.file, "sha256": self.sha256, "bytes": self.bytes, "rows": self.rows}


@dataclass(frozen=True)
class DatasetManifest:
    """A validated manifest.json. ``root`` is the dataset folder the shard paths lie in."""

    root: Path
    schema_version: int
    name: str
    fingerprint: str
    created: str
    config: dict
    class_names: tuple[str, ...]
    resolution_m: float
    width_px: int
    splits: dict[str, int]
    entries: tuple[ShardEntry, ...] = field(repr=False)
    has_truth: bool = False          # shards hold the simulator's visible truth (schema >= 2)
    index: IndexEntry | None = None  # index.parquet; required from schema 2, optional in schema 1

    def shards(self, split: str | None = None) -> list[ShardEntry]:
        """The shards of ``split`` (all when None), in manifest order."""
        if split is not None and split not in SPLITS:
            raise ValueError(f"split {split!r} is not one of {SPLITS}")
        return [e for e in self.entries if split is None or e.split == split]

    def class_pixels(self, split: str = "train") -> np.ndarray:
        """Pixels of each of the 7 classes over the split's labels (int64 (7,)); 255 not counted."""
        total = np.zeros(N_CLASSES, dtype=np.int64)
        for e in self.shards(split):
            total += np.asarray(e.class_pixels, dtype=np.int64)
        return total

    def truth_class_pixels(self, split: str = "train") -> np.ndarray:
        """Like ``class_pixels`` for the truth; ValueError for a dataset without truth."""
        if not self.has_truth:
            raise ValueError(f"{self.root}: the dataset has no truth (has_truth is false)")
        total = np.zeros(N_CLASSES, dtype=np.int64)
        for e in self.shards(split):
            total += np.asarray(e.truth_class_pixels, dtype=np.int64)
        return total

    @property
    def n_samples(self) -> int:
        return sum(self.splits.values())

    @property
    def total_bytes(self) -> int:
        """Bytes of the shards."""
        return sum(e.bytes for e in self.entries)

    @property
    def files(self) -> tuple[ShardEntry | IndexEntry, ...]:
        """Every file the manifest lists (shards, then the index): what a copy must carry."""
        return self.entries + ((self.index,) if self.index is not None else ())

    @property
    def files_bytes(self) -> int:
        """Bytes of every listed file (shards and index)."""
        return sum(f.bytes for f in self.files)


def _need(cond: bool, source: str, reason: str) -> None:
    if not cond:
        raise FormatError(source, reason)


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def manifest_from_dict(data: object, root: str | os.PathLike, *, source: str | os.PathLike) -> DatasetManifest:
    """Validate a parsed manifest.json (from anywhere: it is untrusted) and type it.

    ``source`` names the file in error messages; ``root`` is where the shards are (or will be).
    """
    src = str(source)
    _need(isinstance(data, dict), src, "manifest is not a JSON object")
    assert isinstance(data, dict)
    version = data.get("schema_version")
    _need(_is_int(version) and version in READABLE_SCHEMAS, src, unsupported_schema(version))
    has_truth = _manifest_has_truth(data, version, src)
    missing = [k for k in ("name", "fingerprint", "created", "config", "class_names", "resolution_m",
                           "width_px", "splits", "shards") if k not in data]
    _need(not missing, src, f"manifest lacks {missing}")
    _need(is_safe_name(data["name"]), src, f"name {data['name']!r} is not a plain folder name")
    _need(is_safe_component(data["fingerprint"]), src, f"fingerprint {data['fingerprint']!r} is not a plain folder name")
    _need(isinstance(data["created"], str), src, "created is not a string")
    _need(isinstance(data["config"], dict), src, "config is not an object")
    _need(data["class_names"] == list(RADAR_CLASSES), src,
          f"class_names {data['class_names']!r} differ from this code's {list(RADAR_CLASSES)}")
    res = data["resolution_m"]
    _need(isinstance(res, (int, float)) and not isinstance(res, bool) and math.isfinite(res) and res > 0,
          src, f"resolution_m {res!r} is not a positive number")
    _need(_is_int(data["width_px"]) and data["width_px"] > 0, src, f"width_px {data['width_px']!r} is not a positive integer")
    splits = data["splits"]
    _need(isinstance(splits, dict) and set(splits) <= set(SPLITS)
          and all(_is_int(v) and v >= 0 for v in splits.values()), src,
          f"splits {splits!r} must map {SPLITS} to sample counts")
    _need(isinstance(data["shards"], list), src, "shards is not a list")

    root = Path(root)
    entries: list[ShardEntry] = []
    names: set[str] = set()
    per_split: dict[str, list[tuple[int, int]]] = {s: [] for s in SPLITS}
    samples: dict[str, int] = {s: 0 for s in SPLITS}
    for i, e in enumerate(data["shards"]):
        where = f"shards[{i}]"
        _need(isinstance(e, dict), src, f"{where} is not an object")
        file = e.get("file")
        # The pattern admits no separators, no "..", no absolute paths: only plain shard names.
        match = SHARD_RE.match(file) if isinstance(file, str) else None
        _need(match is not None, src, f"{where}.file {file!r} is not a plain shard name (<split>-00000-of-00001.h5)")
        _need(file not in names, src, f"{where}.file {file!r} is listed twice")
        names.add(file)
        split = e.get("split")
        _need(split == match.group(1), src, f"{where}.split {split!r} does not match the file name {file!r}")
        n_samples, sha, size, pixels = e.get("samples"), e.get("sha256"), e.get("bytes"), e.get("class_pixels")
        _need(_is_int(n_samples) and n_samples >= 1, src, f"{where}.samples {n_samples!r} is not a positive integer")
        _need(isinstance(sha, str) and bool(SHA256_RE.match(sha)), src, f"{where}.sha256 {sha!r} is not a sha256 hex digest")
        _need(_is_int(size) and size >= 0, src, f"{where}.bytes {size!r} is not a byte count")
        _need(isinstance(pixels, list) and len(pixels) == N_CLASSES and all(_is_int(p) and p >= 0 for p in pixels),
              src, f"{where}.class_pixels must be {N_CLASSES} non-negative integers")
        truth_pixels = e.get("truth_class_pixels")
        if has_truth:
            _need(isinstance(truth_pixels, list) and len(truth_pixels) == N_CLASSES
                  and all(_is_int(p) and p >= 0 for p in truth_pixels), src,
                  f"{where}.truth_class_pixels must be {N_CLASSES} non-negative integers (has_truth is true)")
        else:
            _need("truth_class_pixels" not in e, src, f"{where} has truth_class_pixels but has_truth is false")
        per_split[split].append((int(match.group(2)), int(match.group(3))))
        samples[split] += n_samples
        entries.append(ShardEntry(file, split, n_samples, sha, size, tuple(pixels), root / file,
                                  tuple(truth_pixels) if has_truth else None))
    for split in SPLITS:
        numbers = per_split[split]
        if numbers:
            n = len(numbers)
            _need(sorted(numbers) == [(j, n) for j in range(n)], src,
                  f"{split} shards are not numbered 0..{n - 1} of {n}")
        _need(samples[split] == splits.get(split, 0), src,
              f"splits.{split} = {splits.get(split, 0)} but its shards hold {samples[split]} samples")
    index = _manifest_index(data, version, sum(samples.values()), root, src)
    return DatasetManifest(root=root, schema_version=version, name=data["name"], fingerprint=data["fingerprint"],
                           created=data["created"], config=data["config"], class_names=tuple(data["class_names"]),
                           resolution_m=float(res), width_px=data["width_px"],
                           splits={s: int(splits.get(s, 0)) for s in SPLITS}, entries=tuple(entries),
                           has_truth=has_truth, index=index)


def _manifest_index(data: dict, version: int, n_samples: int, root: Path, src: str) -> IndexEntry | None:
    """The manifest's ``index`` ({file, sha256, bytes, rows}): required from schema 2 on, optional
    in schema 1 (written before the index existed); ``rows`` must be the dataset's samples."""
    if "index" not in data:
        _need(version == 1, src, f"manifest lacks index ({INDEX_FILE}; required from schema 2; "
                                 "rebuild the dataset with `make labels`)")
        return None
    e = data["index"]
    _need(isinstance(e, dict), src, "index is not an object")
    file, sha, size, rows = e.get("file"), e.get("sha256"), e.get("bytes"), e.get("rows")
    _need(file == INDEX_FILE, src, f"index.file {file!r} is not {INDEX_FILE!r}")
    _need(isinstance(sha, str) and bool(SHA256_RE.match(sha)), src, f"index.sha256 {sha!r} is not a sha256 hex digest")
    _need(_is_int(size) and size >= 0, src, f"index.bytes {size!r} is not a byte count")
    _need(_is_int(rows) and rows == n_samples, src, f"index.rows {rows!r} differs from the {n_samples} samples of the shards")
    return IndexEntry(file, sha, size, rows, root / file)


def unsupported_schema(version: object) -> str:
    """The reason for a schema version this code cannot read, with the way out."""
    known = ", ".join(str(v) for v in READABLE_SCHEMAS)
    return (f"schema_version {version!r} is not supported (this code reads {known}; "
            f"update the code, or rebuild the dataset with `make labels`)")


def _manifest_has_truth(data: dict, version: int, src: str) -> bool:
    """The manifest's ``has_truth``: a required bool from schema 2 on; schema 1 had no truth."""
    value = data.get("has_truth")
    if version == 1:
        _need("has_truth" not in data, src, "schema_version 1 manifest has has_truth (truth came with schema 2)")
        return False
    _need(isinstance(value, bool), src, f"has_truth {value!r} is not true or false")
    return bool(value)


def parse_manifest_bytes(raw: bytes, root: str | os.PathLike, *, source: str | os.PathLike) -> DatasetManifest:
    """Parse and validate manifest.json bytes."""
    try:
        data = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise FormatError(source, f"manifest is not valid JSON: {err}") from None
    return manifest_from_dict(data, root, source=source)


def open_dataset(path: str | os.PathLike) -> DatasetManifest:
    """Read and validate ``<path>/manifest.json``; shard paths are absolute and must stay
    inside the folder (a link resolving elsewhere is refused)."""
    root = Path(path).absolute()
    mpath = root / MANIFEST
    try:
        raw = mpath.read_bytes()
    except FileNotFoundError:
        raise FormatError(mpath, "no manifest.json: not a dataset (or not completely written)") from None
    except OSError as err:
        raise FormatError(mpath, f"cannot read manifest: {err}") from None
    manifest = parse_manifest_bytes(raw, root, source=mpath)
    real_root = root.resolve()
    for e in manifest.files:
        if os.path.lexists(e.path):
            real = e.path.resolve()
            if not real.is_relative_to(real_root):
                raise FormatError(e.path, f"is a link resolving outside the dataset folder (to {real})")
    return manifest


def read_index(dataset_dir: str | os.PathLike) -> pa.Table:
    """The dataset's index.parquet as a ``pyarrow.Table`` (one row per sample, columns
    ``sample_index.SCHEMA``), read once and checked against the manifest's size and sha256
    before it is parsed; FormatError naming the file otherwise (also for a schema-1 dataset,
    which has no index)."""
    manifest = open_dataset(dataset_dir)
    index = manifest.index
    if index is None:
        raise FormatError(manifest.root / MANIFEST, f"lists no {INDEX_FILE} (a schema-1 dataset; "
                                                    "rebuild it with `make labels` to get one)")
    try:
        data = index.path.read_bytes()
    except FileNotFoundError:
        raise FormatError(index.path, "missing (the manifest lists it)") from None
    except OSError as err:
        raise FormatError(index.path, f"cannot read index: {err}") from None
    if len(data) != index.bytes:
        raise FormatError(index.path, f"{len(data)} bytes, manifest says {index.bytes} (truncated or replaced)")
    digest = hashlib.sha256(data).hexdigest()
    if digest != index.sha256:
        raise FormatError(index.path, f"sha256 {digest[:12]}... differs from the manifest's {index.sha256[:12]}... "
                                      "(edited or corrupt)")
    table = sample_index.load_index(index.path, data)
    if table.num_rows != index.rows:
        raise FormatError(index.path, f"{table.num_rows} rows, the manifest says {index.rows} (one per sample)")
    return table


# --------------------------------------------------------------------------------------------
# The HDF5 layout

def check_layout(f: h5py.File, path: Path | str) -> bool:
    """Check a shard's schema version and datasets before reading; True when it holds truth
    (schema 2 with has_truth; a schema-1 shard never does)."""
    version = f.attrs.get("schema_version")
    version = version.item() if isinstance(version, np.generic) else version
    if not _is_int(version) or version not in READABLE_SCHEMAS:
        raise FormatError(path, "shard " + unsupported_schema(version))
    missing = [k for k in SHARD_DATASETS if k not in f]
    if missing:
        raise FormatError(path, f"shard lacks datasets {missing}")
    if version == 1:
        return False
    has_truth = f.attrs.get("has_truth")
    if not isinstance(has_truth, (bool, np.bool_)):
        raise FormatError(path, f"shard attribute has_truth is {has_truth!r}, not true or false")
    if bool(has_truth) != ("truth" in f):
        raise FormatError(path, "shard has_truth is true but it has no truth dataset" if has_truth
                          else "shard has a truth dataset but has_truth is false")
    return bool(has_truth)

