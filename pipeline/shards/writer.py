"""Writing a dataset: ``write_dataset`` streams stack-stage samples into shards and the manifest.

Samples are read one at a time (one in memory), written into a temporary sibling folder and the
folder is renamed into place, so a reader sees either the old dataset or the whole new one.
Shard bytes are deterministic: the same samples give byte-identical files (no HDF5 timestamps,
fixed write order), so checksums are stable across machines and reruns. ``index.parquet``
(pipeline/sample_index.py) is computed while the shards are written. The shards hold ``truth``
exactly when every written sample carries it; a mix is written without truth, with a warning.
"""

from __future__ import annotations

import dataclasses
import errno as _errno
import json
import math
import os
import shutil
import sys
import uuid
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import h5py
import numpy as np

from pipeline import sample_index
from pipeline.classes import RADAR_CLASSES
from pipeline.errors import FormatError, PipelineError
from pipeline.sample_index import INDEX_FILE
from pipeline.shards.folders import fsync_dir, holding, install_directory, remove_leftovers
from pipeline.shards.format import (
    LEFT_OUT_SPLIT, MANIFEST, N_CLASSES, SCHEMA_VERSION, SPLITS, class_counts, is_safe_component, is_safe_name,
    sha256_of, shard_name,
)
from pipeline.shards.samples import SampleMeta, load_images, read_sample_meta

COMPRESSIONS = ("gzip", "lzf")
_STR_DTYPE = h5py.string_dtype("utf-8")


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


@dataclass(frozen=True)
class _ShardResult:
    """What writing one shard found (picklable: it comes back from parallel writers): the class
    pixels of label and of truth (None without truth), the shard's index rows, and the file's
    sha256 and size (hashed where it was written, while its bytes are still in the page cache)."""

    counts: np.ndarray
    truth_counts: np.ndarray | None
    rows: dict[str, np.ndarray]
    sha256: str
    bytes: int


def _write_shard(path: Path, metas: Sequence[SampleMeta], *, split: str, fingerprint: str,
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
            r, lab, pose, tru = load_images(meta, with_truth)
            near[i], far[i] = (a[0] for a in sample_index.label_counts(lab[None], near_mask, meta.path))
            radar[i] = r
            label[i] = lab
            if truth is not None:
                truth_counts += class_counts(tru, meta.path, "truth")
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
    return _ShardResult(near.sum(axis=0) + far.sum(axis=0), truth_counts, rows, sha256_of(path),
                        path.stat().st_size)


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


def _decide_truth(kept: Sequence[SampleMeta], warn: Callable[[str], None]) -> bool:
    """True when every written sample carries truth. Some but not all (e.g. synthetic and real
    drives in one dataset) gives False and a warning naming one sample of each kind: truth is
    for scoring only, so the weak labels still make a good dataset, but half a truth would make
    truth scores silently cover a different set of samples than the label scores."""
    having = next((m.path for m in kept if m.has_truth), None)
    lacking = next((m.path for m in kept if not m.has_truth), None)
    return _truth_decision(sum(m.has_truth for m in kept), len(kept), having, lacking, warn)


def _truth_decision(n_having: int, n_kept: int, having: Any, lacking: Any, warn: Callable[[str], None]) -> bool:
    """``_decide_truth`` from counts and the first sample with (``having``) and without truth."""
    if not n_having or n_having == n_kept:
        return bool(n_having)
    warn(f"warning: {n_having} of {n_kept} samples carry truth (e.g. {having}) but "
         f"{n_kept - n_having} do not (e.g. {lacking}): writing the dataset WITHOUT truth "
         f"(has_truth false); evaluate will score against the weak labels only")
    return False


def _check_options(name: str, fingerprint: str, samples_per_shard: Any, compression: str,
                   compression_level: Any) -> None:
    """ValueError for a dataset name, fingerprint or shard setting write_dataset cannot use."""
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


def _check_alike(metas: Sequence[SampleMeta]) -> SampleMeta:
    """The first sample; FormatError naming a sample whose radar shape or resolution differs from it."""
    first = metas[0]
    for m in metas[1:]:
        if m.radar_shape != first.radar_shape:
            raise FormatError(m.path, f"sample radar shape {m.radar_shape} differs from {first.radar_shape} of {first.path}")
        if m.resolution_m != first.resolution_m:
            raise FormatError(m.path, f"sample resolution_m {m.resolution_m} differs from {first.resolution_m} of {first.path}")
    return first


def _order(m: Any) -> tuple[int, str, int]:
    """Where a sample goes in the dataset: by split, then sequence name, then timestamp."""
    return SPLITS.index(m.split), m.sequence, m.timestamp


def _duplicate(kept: Sequence[Any]) -> tuple[Any, Any] | None:
    """The first two of ``kept`` (in order) with the same sequence and timestamp, or None."""
    seen: dict[tuple[str, int], Any] = {}
    for m in kept:
        other = seen.setdefault((m.sequence, m.timestamp), m)
        if other is not m:
            return other, m
    return None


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
    _check_options(name, fingerprint, samples_per_shard, compression, compression_level)
    config_json = _jsonable(config)

    paths = [Path(p) for p in sample_paths]
    if not paths:
        raise ValueError(f"no samples to write into {out_dir}")
    metas = [read_sample_meta(p) for p in tqdm(paths, desc="shards: index samples", unit="sample",
                                                 disable=not progress, leave=False)]
    first = _check_alike(metas)
    kept = sorted((m for m in metas if m.split != LEFT_OUT_SPLIT), key=_order)
    dup = _duplicate(kept)
    if dup is not None:
        other, m = dup
        raise FormatError(m.path, f"duplicate sample: {other.path} has the same sequence and timestamp (splits {other.split}, {m.split})")
    has_truth = _decide_truth(kept, warn or _print_warning)

    tmp = _make_tmp(out_dir, fingerprint)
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


def _make_tmp(out_dir: Path, fingerprint: str) -> Path:
    """A new temporary sibling folder of ``out_dir`` to write the dataset into, once the
    leftovers of killed writers (and a pull of this very dataset, which it makes obsolete) are
    removed."""
    try:
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        remove_leftovers(out_dir, pulls=(fingerprint,))
        tmp = out_dir.with_name(f".{out_dir.name}.tmp-{uuid.uuid4().hex[:8]}")
        tmp.mkdir()
    except OSError as err:
        raise _write_failure(out_dir, err) from None
    return tmp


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
    manifest = _manifest_of(tmp, [(file, split, len(part)) for file, split, part in jobs], results,
                            name=name, fingerprint=fingerprint, config_json=config_json,
                            resolution_m=first.resolution_m, width_px=int(first.radar_shape[2]),
                            has_truth=has_truth, splits=splits)
    _install(tmp, out_dir, manifest)
    return manifest


def _manifest_of(tmp: Path, shards: Sequence[tuple[str, str, int]], results: Sequence[_ShardResult], *,
                 name: str, fingerprint: str, config_json: Any, resolution_m: float, width_px: int,
                 has_truth: bool, splits: dict[str, int]) -> dict:
    """The manifest of the shards (file, split, samples) written into ``tmp`` (in manifest
    order, with their ``results``); writes index.parquet on the way."""
    entries = [_manifest_entry(file, split, n, r) for (file, split, n), r in zip(shards, results)]
    return {
        "schema_version": SCHEMA_VERSION,
        "name": name,
        "fingerprint": fingerprint,
        "created": created_time(),
        "config": config_json,
        "class_names": list(RADAR_CLASSES),
        "resolution_m": resolution_m,
        "width_px": width_px,
        "has_truth": has_truth,
        "splits": splits,
        "index": _write_index(tmp / INDEX_FILE, [r.rows for r in results]),
        "shards": entries,
    }


def _install(tmp: Path, out_dir: Path, manifest: dict) -> None:
    """manifest.json into ``tmp``, everything flushed to disk, then ``tmp`` renamed to ``out_dir``."""
    with open(tmp / MANIFEST, "w", encoding="utf-8") as fh:
        json.dump(manifest, fh, indent=2, allow_nan=False)
        fh.write("\n")
        fh.flush()
        os.fsync(fh.fileno())
    fsync_dir(tmp)
    install_directory(tmp, out_dir)


def _shard_jobs(kept: Sequence[Any], samples_per_shard: int) -> tuple[list[tuple], dict[str, int]]:
    """(file, split, samples) of every shard in manifest order, and the samples per split
    (``kept``: samples in dataset order, anything with a ``split``)."""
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


def _manifest_entry(file: str, split: str, samples: int, r: _ShardResult) -> dict:
    """The manifest's record of one written shard (``truth_class_pixels`` only with truth)."""
    entry = {"file": file, "split": split, "samples": samples, "sha256": r.sha256,
             "bytes": r.bytes, "class_pixels": [int(x) for x in r.counts]}
    if r.truth_counts is not None:
        entry["truth_class_pixels"] = [int(x) for x in r.truth_counts]
    return entry

