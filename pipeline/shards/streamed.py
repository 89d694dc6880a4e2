"""Writing a dataset shard by shard as its samples appear (``StreamedWrite``): for a caller that
knows the samples before they exist (the engine's streamed run, from the planned items of the
last stage), so each shard is written as soon as its samples are there, anywhere (a cluster's
workers), while the rest are still being made. The shards, index and manifest are the very
bytes ``write_dataset`` (writer.py) writes of the same samples, installed the same way; each
sample is checked against what was planned when its shard is written, and wherever they
differ the caller is told (``NotStreamable``) to write the dataset with write_dataset instead.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from pipeline.errors import PipelineError
from pipeline.shards.folders import holding
from pipeline.shards.format import LEFT_OUT_SPLIT, SPLITS
from pipeline.shards.samples import read_sample_meta
from pipeline.shards.writer import (
    _check_alike, _check_options, _duplicate, _install, _jsonable, _make_tmp, _manifest_of, _NoBar, _order,
    _print_warning, _shard_jobs, _ShardResult, _truth_decision, _write_failure, _write_shard,
)


@dataclass(frozen=True)
class PlannedSample:
    """A sample as its planned item says it will be: its file and what orders it in the dataset."""

    path: str
    split: str
    sequence: str
    timestamp: int


def planned_sample(path: str | os.PathLike, meta: Mapping[str, Any]) -> PlannedSample | None:
    """What a stack-stage sample will say of its split, sequence and timestamp, read off its
    planned item's meta (pipeline/stages/stack.py: ``split``; the ``sequence`` folder, whose
    name it writes; ``timestamps``, newest first, whose first it writes); None where the meta
    does not say. Only a forecast: ``StreamedWrite`` checks it against each sample's header."""
    try:
        split, sequence = meta["split"], Path(meta["sequence"]).name
        timestamp = meta["timestamps"][0]
    except (KeyError, IndexError, TypeError):
        return None
    if split not in SPLITS + (LEFT_OUT_SPLIT,) or type(timestamp) is not int:
        return None
    return PlannedSample(os.fspath(path), sys.intern(split), sys.intern(sequence), timestamp)


class NotStreamable(PipelineError):
    """The samples are not what was planned, or not one dataset as planned: write it with
    ``write_dataset`` instead (which says what is wrong, or writes what is right)."""


@dataclass(frozen=True)
class StreamJob:
    """One shard to write (``file``), or for split ``none`` (``file`` None) samples to check only."""

    file: str | None
    split: str
    samples: tuple[PlannedSample, ...]
    with_truth: bool | None = None      # None: exactly when each of its samples carries truth


@dataclass(frozen=True)
class StreamResult:
    """What a ``StreamJob`` found: its shard (None for a check), whether written with truth,
    and what the checks of the whole dataset need of its samples."""

    shard: _ShardResult | None
    with_truth: bool
    n_truth: int
    having: str | None              # its first sample with truth
    lacking: str | None             # its first sample without
    radar_shape: tuple[int, ...]
    resolution_m: float
    first: str                      # its first sample


@dataclass(frozen=True)
class _StreamShardJob:
    """Does one ``StreamJob`` (picklable: a task on a worker): reads its samples' headers,
    checks them against the plan and writes its shard."""

    tmp: Path
    opts: dict

    def __call__(self, job: StreamJob) -> StreamResult:
        metas = [read_sample_meta(Path(s.path)) for s in job.samples]
        for s, m in zip(job.samples, metas):
            if (m.split, m.sequence, m.timestamp) != (s.split, s.sequence, s.timestamp):
                raise NotStreamable(f"{m.path}: the sample says split {m.split!r}, sequence {m.sequence!r}, "
                                    f"timestamp {m.timestamp}; its planned item said {s.split!r}, "
                                    f"{s.sequence!r}, {s.timestamp}")
        first = _check_alike(metas)
        n_truth = sum(m.has_truth for m in metas)
        with_truth = (n_truth == len(metas)) if job.with_truth is None else job.with_truth
        shard = None
        if job.file is not None:
            shard = _write_shard(self.tmp / job.file, metas, split=job.split, resolution_m=first.resolution_m,
                                 with_truth=with_truth, progress_bar=_NoBar(), **self.opts)
        having = next((str(m.path) for m in metas if m.has_truth), None)
        lacking = next((str(m.path) for m in metas if not m.has_truth), None)
        return StreamResult(shard, with_truth and job.file is not None, n_truth, having, lacking,
                            first.radar_shape, first.resolution_m, str(first.path))


class StreamedWrite:
    """``write_dataset`` in parts, for a caller that knows the samples before they exist (the
    engine, from the planned items): ``jobs`` are the shards in manifest order (then checks of
    the split-``none`` samples), each done by ``task`` once its samples are there (anywhere:
    on a cluster's workers) into a temporary folder this process holds (``open``). ``finish``
    does the jobs not done yet, checks the whole as write_dataset does, rewrites the shards
    whose truth the whole's decision changes, then writes the index and manifest and installs
    the folder: the bytes write_dataset writes of the same samples. ``NotStreamable`` where
    the samples are not what was planned: ``abort``, then write_dataset."""

    def __init__(self, samples: Sequence[PlannedSample], out_dir: str | os.PathLike, *, name: str,
                 fingerprint: str, config: Mapping[str, Any] | Any, samples_per_shard: int,
                 compression: str = "gzip", compression_level: int = 1):
        _check_options(name, fingerprint, samples_per_shard, compression, compression_level)
        self.out_dir, self.name, self.fingerprint = Path(out_dir), name, fingerprint
        self.config_json = _jsonable(config)
        if not samples:
            raise NotStreamable(f"no samples to write into {out_dir}")
        kept = sorted((s for s in samples if s.split != LEFT_OUT_SPLIT), key=_order)
        if (dup := _duplicate(kept)) is not None:
            raise NotStreamable(f"{dup[1].path}: planned with the same sequence and timestamp as {dup[0].path}")
        shards, self.splits = _shard_jobs(kept, samples_per_shard)
        left_out = [s for s in samples if s.split == LEFT_OUT_SPLIT]
        n = samples_per_shard
        self.jobs = [StreamJob(file, split, tuple(part)) for file, split, part in shards]
        self.jobs += [StreamJob(None, LEFT_OUT_SPLIT, tuple(left_out[i:i + n])) for i in range(0, len(left_out), n)]
        self.opts = dict(fingerprint=fingerprint, compression=compression, compression_level=int(compression_level))
        self.tmp: Path | None = None
        self._hold = contextlib.ExitStack()

    def open(self) -> Path:
        """Make the temporary folder and hold it (so no other run removes it as a leftover)."""
        tmp = _make_tmp(self.out_dir, self.fingerprint)
        try:
            self._hold.enter_context(holding(tmp))
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self.tmp = tmp
        return tmp

    @property
    def task(self) -> Callable[[StreamJob], StreamResult]:
        """What does one job (picklable; ``open`` first)."""
        assert self.tmp is not None, "StreamedWrite.open() first"
        return _StreamShardJob(self.tmp, self.opts)

    def _run(self, jobs: list[StreamJob], map_fn: Callable[[Callable, list], list] | None) -> list[StreamResult]:
        """``jobs`` done (through ``map_fn`` where given); NotStreamable where one fails."""
        if not jobs:
            return []
        try:
            return list(map_fn(self.task, jobs)) if map_fn is not None else [self.task(j) for j in jobs]
        except Exception as err:
            raise NotStreamable(f"writing a shard failed: {type(err).__name__}: {err}") from err

    def finish(self, results: Sequence[StreamResult | None], *, map_fn: Callable[[Callable, list], list] | None = None,
               warn: Callable[[str], None] | None = None) -> tuple[dict, int]:
        """The dataset installed at ``out_dir`` from the jobs' ``results`` (None: not done yet,
        done now); (its manifest, how many shards were written or rewritten here)."""
        results = list(results)
        todo = [i for i, r in enumerate(results) if r is None]
        for i, r in zip(todo, self._run([self.jobs[i] for i in todo], map_fn)):
            results[i] = r
        first = self._check_alike(results)
        has_truth = self._decide_truth(results, warn or _print_warning)
        redo = [i for i, (j, r) in enumerate(zip(self.jobs, results)) if j.file is not None and r.with_truth != has_truth]
        for i, r in zip(redo, self._run([dataclasses.replace(self.jobs[i], with_truth=has_truth) for i in redo], map_fn)):
            results[i] = r
        written = [(j, r) for j, r in zip(self.jobs, results) if j.file is not None]
        try:
            manifest = _manifest_of(self.tmp, [(j.file, j.split, len(j.samples)) for j, _ in written],
                                    [r.shard for _, r in written], name=self.name, fingerprint=self.fingerprint,
                                    config_json=self.config_json, resolution_m=first.resolution_m,
                                    width_px=int(first.radar_shape[2]), has_truth=has_truth, splits=self.splits)
            _install(self.tmp, self.out_dir, manifest)
        except OSError as err:
            self.abort()
            raise _write_failure(self.out_dir, err) from None
        self._hold.close()
        self.tmp = None
        return manifest, sum(self.jobs[i].file is not None for i in todo + redo)

    def _check_alike(self, results: Sequence[StreamResult]) -> StreamResult:
        """The first job's result; NotStreamable where another's samples differ in radar shape
        or resolution (write_dataset then names them)."""
        first = results[0]
        for r in results[1:]:
            if (r.radar_shape, r.resolution_m) != (first.radar_shape, first.resolution_m):
                raise NotStreamable(f"{r.first}: radar shape {r.radar_shape} at {r.resolution_m} m differs from "
                                    f"{first.radar_shape} at {first.resolution_m} m of {first.first}")
        return first

    def _decide_truth(self, results: Sequence[StreamResult], warn: Callable[[str], None]) -> bool:
        """``_decide_truth`` over the written samples, from the jobs' counts (in dataset order)."""
        mine = [(j, r) for j, r in zip(self.jobs, results) if j.file is not None]
        having = next((r.having for _, r in mine if r.having), None)
        lacking = next((r.lacking for _, r in mine if r.lacking), None)
        return _truth_decision(sum(r.n_truth for _, r in mine), sum(len(j.samples) for j, _ in mine),
                               having, lacking, warn)

    def abort(self) -> None:
        """Remove the temporary folder (nothing is installed); again: nothing."""
        self._hold.close()
        if self.tmp is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            self.tmp = None
