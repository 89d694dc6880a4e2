"""HDF5 shards and the dataset manifest: the product teammates share.

A dataset is a folder of ``<split>-<i:05d>-of-<n:05d>.h5`` shards plus ``manifest.json``
(format: pipeline/README.md, "Shards"). ``write_dataset`` streams stack-stage samples into
shards (one sample in memory at a time) inside a temporary sibling folder and renames it into
place, so a reader sees either the old dataset or the whole new one. Shard bytes are
deterministic: the same samples give byte-identical files (no HDF5 timestamps, fixed write
order), so checksums are stable across machines and reruns.

Everything read back (``open_dataset``, ``read_shard``, ``verify_dataset``) treats the files as
untrusted: names are checked against the shard pattern, schema versions and shapes are checked,
and problems are ``FormatError``s naming the file.

Schema 2 adds the simulator's *visible* radar truth: a ``truth`` dataset (like ``label``) in every
shard of a dataset exactly when every written sample carries ``truth`` (synthetic drives); a mix
(e.g. synthetic and real drives in one dataset) is written without truth and with a warning, as
truth is for scoring only and the weak labels are still good training data. Schema-1 datasets
(written before truth existed) are still read and verified, as datasets without truth.

Every schema-2 dataset also has ``index.parquet`` (pipeline/sample_index.py): one row per sample
(shard, row, sequence, timestamp, pose x/y/yaw, class pixels within 40 m and beyond, has_truth),
computed while the shards are written and listed in the manifest's ``index`` with its sha256;
``verify_dataset`` checks its rows against the shards, ``read_index`` reads it checked.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import errno as _errno
import fcntl
import hashlib
import json
import math
import os
import re
import shutil
import sys
import uuid
import zipfile
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Iterator, Mapping, Sequence

import h5py
import numpy as np

from pipeline import sample_index
from pipeline.classes import IGNORE, RADAR_CLASSES
from pipeline.errors import FormatError, PipelineError
from pipeline.sample_index import INDEX_FILE

if TYPE_CHECKING:
    import pyarrow as pa

SCHEMA_VERSION = 2                       # what write_dataset writes
READABLE_SCHEMAS: tuple[int, ...] = (1, 2)  # 1 = before truth: read as a dataset without truth
SPLITS: tuple[str, ...] = ("train", "val", "test")
LEFT_OUT_SPLIT = "none"
MANIFEST = "manifest.json"
N_CLASSES = len(RADAR_CLASSES)
COMPRESSIONS = ("gzip", "lzf")
SHARD_RE = re.compile(r"^(train|val|test)-(\d{5})-of-(\d{5})\.h5$")
# A dataset name or fingerprint becomes a folder name (locally and on the shared location).
SAFE_COMPONENT_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9._+-]{0,199}$")
SHA256_RE = re.compile(r"^[0-9a-f]{64}$")
_HASH_BLOCK = 1 << 20
_STR_DTYPE = h5py.string_dtype("utf-8")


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


# --------------------------------------------------------------------------------------------
# Samples (the stack stage's .npz files)

@dataclass(frozen=True)
class _SampleMeta:
    """What ordering and validation need of a sample, read without loading its images."""

    path: Path
    split: str
    sequence: str
    timestamp: int
    resolution_m: float
    radar_shape: tuple[int, ...]
    has_truth: bool = False


_SAMPLE_SPEC: dict[str, tuple[str, int | None]] = {
    # key: (dtype kind or exact dtype, ndim)
    "radar": ("uint8", 3),
    "label": ("uint8", 2),
    "pose": ("float64", 2),
    "timestamp": ("int64", 0),
    "resolution_m": ("float64", 0),
    "sequence": ("U", 0),
    "split": ("U", 0),
}
# Arrays a sample may hold: the simulator's visible radar truth (synthetic drives only).
_OPTIONAL_SPEC: dict[str, tuple[str, int | None]] = {
    "truth": ("uint8", 2),
}


def _npy_header(zf: zipfile.ZipFile, key: str, path: Path) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype of one member of an .npz without reading its data."""
    try:
        with zf.open(key + ".npy") as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(f)
            else:
                shape, _, dtype = np.lib.format.read_array_header_2_0(f)
    except KeyError:
        raise FormatError(path, f"sample has no {key!r} array") from None
    except (ValueError, OSError, zipfile.BadZipFile) as err:
        raise FormatError(path, f"sample array {key!r} is unreadable: {err}") from None
    return tuple(shape), np.dtype(dtype)


def _check_dtype(path: Path, key: str, shape: tuple[int, ...], dtype: np.dtype) -> None:
    want, ndim = {**_SAMPLE_SPEC, **_OPTIONAL_SPEC}[key]
    ok = dtype.kind == "U" if want == "U" else dtype == np.dtype(want)
    if not ok:
        raise FormatError(path, f"sample array {key!r} has dtype {dtype}, expected {want if want != 'U' else 'str'}")
    if ndim is not None and len(shape) != ndim:
        raise FormatError(path, f"sample array {key!r} has shape {shape}, expected {ndim} dimensions")


def _read_sample_meta(path: Path) -> _SampleMeta:
    """Validate a sample's arrays by their headers and read its small fields."""
    try:
        zf = zipfile.ZipFile(path)
    except FileNotFoundError:
        raise FormatError(path, "sample file does not exist") from None
    except (zipfile.BadZipFile, OSError) as err:
        raise FormatError(path, f"not a readable .npz sample: {err}") from None
    with zf:
        members = set(zf.namelist())
        keys = list(_SAMPLE_SPEC) + [k for k in _OPTIONAL_SPEC if k + ".npy" in members]
        headers = {key: _npy_header(zf, key, path) for key in keys}
    for key, (shape, dtype) in headers.items():
        _check_dtype(path, key, shape, dtype)
    radar_shape = headers["radar"][0]
    if radar_shape[0] != 3 or min(radar_shape) < 1:
        raise FormatError(path, f"sample radar has shape {radar_shape}, expected (3, H, W)")
    for key in ("label", "truth"):
        if key in headers and headers[key][0] != radar_shape[1:]:
            raise FormatError(path, f"sample {key} has shape {headers[key][0]}, expected {radar_shape[1:]} (radar's H, W)")
    if headers["pose"][0] != (4, 4):
        raise FormatError(path, f"sample pose has shape {headers['pose'][0]}, expected (4, 4)")
    with _load_npz(path) as npz:
        split = str(npz["split"])
        sequence = str(npz["sequence"])
        timestamp = int(npz["timestamp"])
        resolution_m = float(npz["resolution_m"])
    if split not in SPLITS and split != LEFT_OUT_SPLIT:
        raise FormatError(path, f"sample split {split!r} is not one of {SPLITS + (LEFT_OUT_SPLIT,)}")
    if not (math.isfinite(resolution_m) and resolution_m > 0):
        raise FormatError(path, f"sample resolution_m {resolution_m!r} is not a positive number")
    return _SampleMeta(path, split, sequence, timestamp, resolution_m, radar_shape, "truth" in headers)


def _load_npz(path: Path):
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, zipfile.BadZipFile) as err:
        raise FormatError(path, f"not a readable .npz sample: {err}") from None


def _load_images(meta: _SampleMeta, with_truth: bool = False
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """radar, label, pose and (when ``with_truth``) truth of one sample, re-checked against what
    the first pass saw."""
    try:
        with _load_npz(meta.path) as npz:
            radar, label, pose = npz["radar"], npz["label"], npz["pose"]
            truth = npz["truth"] if with_truth and "truth" in npz.files else None
    except (ValueError, OSError, zipfile.BadZipFile) as err:
        raise FormatError(meta.path, f"sample arrays are unreadable: {err}") from None
    image = meta.radar_shape[1:]
    if radar.shape != meta.radar_shape or radar.dtype != np.uint8 or label.shape != image \
            or label.dtype != np.uint8 or pose.shape != (4, 4) or pose.dtype != np.float64 \
            or (with_truth and (truth is None or truth.shape != image or truth.dtype != np.uint8)):
        raise FormatError(meta.path, "sample changed while the dataset was being written")
    return radar, label, pose, truth


def _class_counts(label: np.ndarray, path: Path | str, what: str = "label") -> np.ndarray:
    """Pixels of each class 0..6 (int64 (7,)) of a label or truth image; any value other than
    0..6 or 255 is an error (``what`` names the array in it)."""
    counts = np.bincount(label.ravel(), minlength=256)
    bad = np.flatnonzero(counts[N_CLASSES:IGNORE])
    if bad.size:
        raise FormatError(path, f"{what} holds values {(bad + N_CLASSES).tolist()[:8]} (allowed: 0..{N_CLASSES - 1}, {IGNORE})")
    return counts[:N_CLASSES].astype(np.int64)


# --------------------------------------------------------------------------------------------
# Writing

def _jsonable(obj: Any, where: str = "config") -> Any:
    """A plain-JSON copy of a resolved config (Paths -> str, tuples -> lists, numpy -> Python)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = dataclasses.asdict(obj)
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v, f"{where}.{k}") for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ValueError(f"{where} = {obj!r} cannot be stored in manifest.json")
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise ValueError(f"{where} of type {type(obj).__name__} cannot be stored in manifest.json")


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def holding(folder: Path):
    """Hold an exclusive flock on ``folder`` (a temporary folder this process works in) while
    the block runs, so ``remove_leftovers`` in another process knows it is live. The lock goes
    with the process: a killed writer's folder is free to remove."""
    fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise PipelineError(f"{folder}: another process is writing here") from None
        yield folder
    finally:
        os.close(fd)


def remove_leftovers(dataset_dir: str | os.PathLike, *, pulls: str | Iterable[str] = (),
                     keep: Iterable[Path] = ()) -> list[Path]:
    """Remove what killed or refused writers of dataset folder ``dataset_dir`` left beside it:
    ``.<name>.tmp-*`` (write_dataset) always, ``.<name>.pull-<fp>`` for the fingerprints in
    ``pulls`` ("all": every one) - but only folders no live process holds (``holding``), and
    never those in ``keep``. Returns the removed paths."""
    dataset_dir = Path(dataset_dir)
    parent, name = dataset_dir.parent, dataset_dir.name
    keep = {Path(k).absolute() for k in keep}
    removed: list[Path] = []
    if not parent.is_dir():
        return removed
    prefix = f".{name}."
    for entry in os.scandir(parent):
        if not entry.name.startswith(prefix):
            continue
        rest = entry.name[len(prefix):]
        if rest.startswith("tmp-"):
            pass
        elif rest.startswith("pull-"):
            if pulls != "all" and rest[len("pull-"):] not in set(pulls):
                continue
        else:
            continue
        path = Path(entry.path)
        if path.absolute() in keep:
            continue
        if entry.is_symlink() or not entry.is_dir():
            path.unlink(missing_ok=True)
            removed.append(path)
            continue
        try:
            with holding(path):
                shutil.rmtree(path, ignore_errors=True)
        except PipelineError:          # a live writer or puller: leave it alone
            continue
        except FileNotFoundError:
            continue
        removed.append(path)
    return removed


def _write_failure(out_dir: Path, err: OSError) -> PipelineError:
    """An OSError while writing the dataset -> one line naming the dataset and the cause."""
    what = os.strerror(err.errno) if err.errno else str(err)
    if err.errno == _errno.ENOSPC:
        what = "no space left on the device"
    elif "errno = 28" in str(err) or "No space left" in str(err):   # h5py words it so
        what = "no space left on the device"
    where = f" ({err.filename})" if getattr(err, "filename", None) else ""
    return PipelineError(f"{out_dir}: cannot write the dataset: {what}{where}; nothing was installed "
                         f"and the temporary folder was removed ({type(err).__name__}: {err})")


def install_directory(tmp: Path, dest: Path) -> None:
    """Move the finished folder ``tmp`` to ``dest`` by rename; an existing ``dest`` is renamed
    away first and deleted after, so ``dest`` is never a mix of old and new files."""
    tmp, dest = Path(tmp), Path(dest)
    old = None
    if dest.exists() or dest.is_symlink():
        old = dest.with_name(f".{dest.name}.old-{uuid.uuid4().hex[:8]}")
        os.rename(dest, old)
    try:
        os.rename(tmp, dest)
    except BaseException:
        if old is not None:
            os.rename(old, dest)
        raise
    _fsync_dir(dest.parent)
    if old is not None:
        if old.is_dir() and not old.is_symlink():
            shutil.rmtree(old, ignore_errors=True)
        else:
            old.unlink(missing_ok=True)


@dataclass(frozen=True)
class _ShardResult:
    """What writing one shard found (picklable: it comes back from parallel writers): the class
    pixels of label and of truth (None without truth), and the shard's index rows."""

    counts: np.ndarray
    truth_counts: np.ndarray | None
    rows: dict[str, np.ndarray]


def _write_shard(path: Path, metas: Sequence[_SampleMeta], *, split: str, fingerprint: str,
                 resolution_m: float, compression: str, compression_level: int, with_truth: bool,
                 progress_bar) -> _ShardResult:
    """Write one shard, one sample at a time; counts each label's class pixels (in all, and
    within 40 m and beyond for the index) as it passes."""
    k = len(metas)
    c, h, w = metas[0].radar_shape
    comp = {"compression": compression}
    if compression == "gzip":
        comp["compression_opts"] = compression_level
    truth_counts = np.zeros(N_CLASSES, dtype=np.int64) if with_truth else None
    near_mask = sample_index.near_mask((h, w), resolution_m)
    near = np.zeros((k, N_CLASSES), dtype=np.int64)
    far = np.zeros((k, N_CLASSES), dtype=np.int64)
    with h5py.File(path, "w") as f:
        # Attributes first, in a fixed order (part of the deterministic bytes).
        f.attrs["schema_version"] = np.int64(SCHEMA_VERSION)
        f.attrs["fingerprint"] = fingerprint
        f.attrs["class_names"] = list(RADAR_CLASSES)
        f.attrs["resolution_m"] = np.float64(resolution_m)
        f.attrs["width_px"] = np.int64(w)
        f.attrs["split"] = split
        f.attrs["has_truth"] = np.bool_(with_truth)
        radar = f.create_dataset("radar", shape=(k, c, h, w), dtype=np.uint8, chunks=(1, c, h, w),
                                 track_times=False, **comp)
        label = f.create_dataset("label", shape=(k, h, w), dtype=np.uint8, chunks=(1, h, w),
                                 track_times=False, **comp)
        truth = f.create_dataset("truth", shape=(k, h, w), dtype=np.uint8, chunks=(1, h, w),
                                 track_times=False, **comp) if with_truth else None
        timestamps = np.array([m.timestamp for m in metas], dtype=np.int64)
        sequences = [m.sequence for m in metas]
        poses = np.empty((k, 4, 4), dtype=np.float64)
        for i, meta in enumerate(metas):
            r, lab, pose, tru = _load_images(meta, with_truth)
            near[i], far[i] = (a[0] for a in sample_index.label_counts(lab[None], near_mask, meta.path))
            radar[i] = r
            label[i] = lab
            if truth is not None:
                truth_counts += _class_counts(tru, meta.path, "truth")
                truth[i] = tru
            poses[i] = pose
            progress_bar.update(1)
        # Small per-sample fields: whole arrays, contiguous (the loader reads them at once).
        f.create_dataset("timestamp", data=timestamps, track_times=False)
        f.create_dataset("pose", data=poses, track_times=False)
        f.create_dataset("sequence", data=sequences, dtype=_STR_DTYPE, track_times=False)
    with open(path, "rb+") as fh:
        os.fsync(fh.fileno())
    rows = sample_index.shard_rows(split=split, shard=path.name, sequences=sequences, timestamps=timestamps,
                                   poses=poses, near=near, far=far, has_truth=with_truth)
    return _ShardResult(near.sum(axis=0) + far.sum(axis=0), truth_counts, rows)


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass


@dataclass(frozen=True)
class _ShardJob:
    """Writes one shard of a job list (picklable, for ``map_fn``)."""

    tmp: Path
    opts: dict

    def __call__(self, job: tuple) -> _ShardResult:
        file, split, part = job
        return _write_shard(self.tmp / file, part, split=split, progress_bar=_NoBar(), **self.opts)


def _print_warning(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _decide_truth(kept: Sequence[_SampleMeta], warn: Callable[[str], None]) -> bool:
    """True when every written sample carries truth. Some but not all (e.g. synthetic and real
    drives in one dataset) gives False and a warning naming one sample of each kind: truth is
    for scoring only, so the weak labels still make a good dataset, but half a truth would make
    truth scores silently cover a different set of samples than the label scores."""
    having = [m for m in kept if m.has_truth]
    if not having or len(having) == len(kept):
        return bool(having)
    lacking = next(m for m in kept if not m.has_truth)
    warn(f"warning: {len(having)} of {len(kept)} samples carry truth (e.g. {having[0].path}) but "
         f"{len(kept) - len(having)} do not (e.g. {lacking.path}): writing the dataset WITHOUT truth "
         f"(has_truth false); evaluate will score against the weak labels only")
    return False


def write_dataset(sample_paths: Iterable[str | os.PathLike], out_dir: str | os.PathLike, *,
                  name: str, fingerprint: str, config: Mapping[str, Any] | Any,
                  samples_per_shard: int, compression: str = "gzip", compression_level: int = 1,
                  progress: bool = True, map_fn: Callable[[Callable, list], list] | None = None,
                  warn: Callable[[str], None] | None = None) -> dict:
    """Write the samples (stack-stage .npz files) as a dataset of shards at ``out_dir``.

    Samples of split ``none`` are left out; the rest are ordered by (split, sequence,
    timestamp) and cut into ``samples_per_shard``-sized shards. Everything is written into a
    temporary sibling folder and renamed into place at the end. Returns the manifest dict.
    ``map_fn(fn, jobs) -> results`` (e.g. over a Dask cluster) writes the shards in parallel;
    the bytes are the same either way. The shards hold ``truth`` exactly when every written
    sample does; a mix is written without it and reported through ``warn`` (default: a line on
    stderr).
    Raises ``FormatError`` naming the sample for a bad or inconsistent sample.
    """
    from tqdm import tqdm

    out_dir = Path(out_dir)
    if not is_safe_name(name):
        raise ValueError(f"dataset name {name!r} must be a plain folder name (no / or \\, not starting with .)")
    if not is_safe_component(fingerprint):
        raise ValueError(f"fingerprint {fingerprint!r} must be a plain folder name (letters, digits, . _ + -)")
    if isinstance(samples_per_shard, bool) or not isinstance(samples_per_shard, (int, np.integer)) \
            or samples_per_shard < 1:
        raise ValueError(f"samples_per_shard must be a positive integer, not {samples_per_shard!r}")
    if compression not in COMPRESSIONS:
        raise ValueError(f"compression {compression!r} is not one of {COMPRESSIONS}")
    if compression == "gzip" and not (0 <= int(compression_level) <= 9):
        raise ValueError(f"gzip compression_level must be 0..9, not {compression_level!r}")
    config_json = _jsonable(config)

    paths = [Path(p) for p in sample_paths]
    if not paths:
        raise ValueError(f"no samples to write into {out_dir}")
    metas = [_read_sample_meta(p) for p in tqdm(paths, desc="shards: index samples", unit="sample",
                                                 disable=not progress, leave=False)]
    first = metas[0]
    for m in metas[1:]:
        if m.radar_shape != first.radar_shape:
            raise FormatError(m.path, f"sample radar shape {m.radar_shape} differs from {first.radar_shape} of {first.path}")
        if m.resolution_m != first.resolution_m:
            raise FormatError(m.path, f"sample resolution_m {m.resolution_m} differs from {first.resolution_m} of {first.path}")
    kept = sorted((m for m in metas if m.split != LEFT_OUT_SPLIT),
                  key=lambda m: (SPLITS.index(m.split), m.sequence, m.timestamp))
    seen: dict[tuple[str, int], _SampleMeta] = {}
    for m in kept:
        other = seen.setdefault((m.sequence, m.timestamp), m)
        if other is not m:
            raise FormatError(m.path, f"duplicate sample: {other.path} has the same sequence and timestamp (splits {other.split}, {m.split})")
    has_truth = _decide_truth(kept, warn or _print_warning)

    try:
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        # leftovers of killed writers, and a pull of this very dataset that it makes obsolete
        remove_leftovers(out_dir, pulls=(fingerprint,))
        tmp = out_dir.with_name(f".{out_dir.name}.tmp-{uuid.uuid4().hex[:8]}")
        tmp.mkdir()
    except OSError as err:
        raise _write_failure(out_dir, err) from None
    try:
        with holding(tmp):
            manifest = _write_into(tmp, out_dir, kept, first, name=name, fingerprint=fingerprint,
                                   config_json=config_json, samples_per_shard=samples_per_shard,
                                   compression=compression, compression_level=compression_level,
                                   has_truth=has_truth, progress=progress, map_fn=map_fn)
    except OSError as err:
        shutil.rmtree(tmp, ignore_errors=True)
        raise _write_failure(out_dir, err) from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def created_time() -> str:
    """The manifest's ``created`` (UTC, to the second): now, or ``SOURCE_DATE_EPOCH`` where set
    (the reproducible-builds convention), so two runs of the same config can give the same bytes."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    if epoch:
        try:
            when = datetime.fromtimestamp(int(epoch), timezone.utc)
        except (ValueError, OverflowError, OSError):
            raise PipelineError(f"SOURCE_DATE_EPOCH={epoch!r}: not a whole number of seconds since 1970") from None
    else:
        when = datetime.now(timezone.utc)
    return when.strftime("%Y-%m-%dT%H:%M:%SZ")


def _write_into(tmp: Path, out_dir: Path, kept, first, *, name, fingerprint, config_json, samples_per_shard,
                compression, compression_level, has_truth, progress, map_fn) -> dict:
    """write_dataset's body: the shards, index and manifest into ``tmp``, then installed."""
    from tqdm import tqdm

    jobs, splits = _shard_jobs(kept, samples_per_shard)
    opts = dict(fingerprint=fingerprint, resolution_m=first.resolution_m, compression=compression,
                compression_level=int(compression_level), with_truth=has_truth)
    if map_fn is None:
        results = []
        with tqdm(total=len(kept), desc=f"shards: {name}", unit="sample", disable=not progress) as bar:
            for file, split, part in jobs:
                results.append(_write_shard(tmp / file, part, split=split, progress_bar=bar, **opts))
    else:                                      # shards are independent: one task each
        results = map_fn(_ShardJob(tmp, opts), jobs)
    entries = [_manifest_entry(tmp / file, split, len(part), r.counts, r.truth_counts)
               for (file, split, part), r in zip(jobs, results)]
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "name": name,
        "fingerprint": fingerprint,
        "created": created_time(),
        "config": config_json,
        "class_names": list(RADAR_CLASSES),
        "resolution_m": first.resolution_m,
        "width_px": int(first.radar_shape[2]),
        "has_truth": has_truth,
        "splits": splits,
        "index": _write_index(tmp / INDEX_FILE, [r.rows for r in results]),
        "shards": entries,
    }
    with open(tmp / MANIFEST, "w", encoding="utf-8") as fh:
        json.dump(manifest, fh, indent=2, allow_nan=False)
        fh.write("\n")
        fh.flush()
        os.fsync(fh.fileno())
    _fsync_dir(tmp)
    install_directory(tmp, out_dir)
    return manifest


def _shard_jobs(kept: Sequence[_SampleMeta], samples_per_shard: int) -> tuple[list[tuple], dict[str, int]]:
    """(file, split, samples) of every shard in manifest order, and the samples per split."""
    splits = {s: 0 for s in SPLITS}
    jobs = []
    for split in SPLITS:
        group = [m for m in kept if m.split == split]
        splits[split] = len(group)
        n = math.ceil(len(group) / samples_per_shard)
        jobs += [(shard_name(split, i, n), split, group[i * samples_per_shard:(i + 1) * samples_per_shard])
                 for i in range(n)]
    return jobs, splits


def _write_index(path: Path, parts: Sequence[dict[str, np.ndarray]]) -> dict:
    """Write index.parquet from the shards' rows (in manifest order) and return the manifest's
    ``index`` record of it."""
    rows = sample_index.write_index(path, parts)
    return {"file": path.name, "sha256": sha256_of(path), "bytes": path.stat().st_size, "rows": rows}


def _manifest_entry(path: Path, split: str, samples: int, counts: np.ndarray,
                    truth_counts: np.ndarray | None) -> dict:
    """The manifest's record of one written shard (``truth_class_pixels`` only with truth)."""
    entry = {"file": path.name, "split": split, "samples": samples, "sha256": sha256_of(path),
             "bytes": path.stat().st_size, "class_pixels": [int(x) for x in counts]}
    if truth_counts is not None:
        entry["truth_class_pixels"] = [int(x) for x in truth_counts]
    return entry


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
    _need(_is_int(version) and version in READABLE_SCHEMAS, src, _unsupported_schema(version))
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


def _unsupported_schema(version: object) -> str:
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
# Reading shards

_SHARD_DATASETS = ("radar", "label", "timestamp", "pose", "sequence")


def _check_layout(f: h5py.File, path: Path | str) -> bool:
    """Check a shard's schema version and datasets before reading; True when it holds truth
    (schema 2 with has_truth; a schema-1 shard never does)."""
    version = f.attrs.get("schema_version")
    version = version.item() if isinstance(version, np.generic) else version
    if not _is_int(version) or version not in READABLE_SCHEMAS:
        raise FormatError(path, "shard " + _unsupported_schema(version))
    missing = [k for k in _SHARD_DATASETS if k not in f]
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


def _open_h5(path: Path | str) -> h5py.File:
    try:
        return h5py.File(path, "r")
    except FileNotFoundError:
        raise FormatError(path, "shard does not exist") from None
    except OSError as err:
        raise FormatError(path, f"not a readable HDF5 shard: {err}") from None


def read_shard(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """All arrays of one shard: radar (K,3,H,W), label (K,H,W), timestamp (K,), pose (K,4,4),
    sequence (K,) str, and truth (K,H,W) when the shard holds it."""
    with _open_h5(path) as f:
        has_truth = _check_layout(f, path)
        try:
            names = ("radar", "label", "timestamp", "pose") + (("truth",) if has_truth else ())
            out = {k: f[k][()] for k in names}
            out["sequence"] = np.array(f["sequence"].asstr()[()], dtype=str)
        except (OSError, TypeError, ValueError) as err:
            raise FormatError(path, f"shard data is unreadable: {err}") from None
    return out


def read_shard_attrs(path: str | os.PathLike) -> dict[str, Any]:
    """The shard's file attributes as plain Python values."""
    with _open_h5(path) as f:
        return _attrs_dict(f)


def _attrs_dict(f: h5py.File) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in f.attrs.items():
        if isinstance(v, np.ndarray):
            v = [x.decode() if isinstance(x, bytes) else str(x) if v.dtype.kind in "OSU" else x.item() for x in v]
        elif isinstance(v, np.generic):
            v = v.item()
        elif isinstance(v, bytes):
            v = v.decode()
        out[k] = v
    return out


class ShardReader:
    """Lazy per-sample access to one shard: ``len(r)``, ``r[i]`` -> dict of one sample (with
    ``truth`` when the shard holds it, see ``has_truth``).

    The HDF5 file opens on first use (so a reader can be built in one process and used in a
    DataLoader worker: pickling drops the open handle). Use as a context manager or ``close()``.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._f: h5py.File | None = None
        self._small: dict[str, np.ndarray] | None = None
        self._has_truth = False

    def _file(self) -> h5py.File:
        if self._f is None:
            f = _open_h5(self.path)
            try:
                self._has_truth = _check_layout(f, self.path)
                self._small = {"timestamp": f["timestamp"][()], "pose": f["pose"][()],
                               "sequence": np.array(f["sequence"].asstr()[()], dtype=str)}
            except BaseException:
                f.close()
                raise
            self._f = f
        return self._f

    @property
    def attrs(self) -> dict[str, Any]:
        return _attrs_dict(self._file())

    @property
    def has_truth(self) -> bool:
        """Whether samples carry ``truth`` (opens the file)."""
        self._file()
        return self._has_truth

    def __len__(self) -> int:
        return int(self._file()["radar"].shape[0])

    def __getitem__(self, i: int) -> dict[str, Any]:
        f = self._file()
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"{self.path}: sample {i} out of range (shard holds {n})")
        i %= n
        assert self._small is not None
        out = {"radar": f["radar"][i], "label": f["label"][i], "timestamp": self._small["timestamp"][i],
               "pose": self._small["pose"][i], "sequence": str(self._small["sequence"][i])}
        if self._has_truth:
            out["truth"] = f["truth"][i]
        return out

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for i in range(len(self)):
            yield self[i]

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None
            self._small = None

    def __enter__(self) -> "ShardReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __getstate__(self) -> dict:
        return {"path": self.path}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["path"])


# --------------------------------------------------------------------------------------------
# Verification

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
        counts += _class_counts(images[start:start + 8], path, what)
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
            attrs = _attrs_dict(f)
            if attrs.get("schema_version") != manifest.schema_version:
                bad(f"schema_version attribute {attrs.get('schema_version')!r}, expected {manifest.schema_version} (the manifest's)")
            for key, want in (("fingerprint", manifest.fingerprint), ("split", entry.split),
                              ("class_names", list(manifest.class_names)), ("width_px", manifest.width_px)):
                if attrs.get(key) != want:
                    bad(f"attribute {key} = {attrs.get(key)!r}, manifest says {want!r}")
            res = attrs.get("resolution_m")
            if not isinstance(res, float) or res != manifest.resolution_m:
                bad(f"attribute resolution_m = {res!r}, manifest says {manifest.resolution_m!r}")
            missing = [k for k in _SHARD_DATASETS if k not in f or not isinstance(f[k], h5py.Dataset)]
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
