"""The dataset's shards written while the graph runs (``ShardStream``): once the last stage is
planned, which samples go in which shard is known (the split is assigned at plan time, see
``shards.writer.planned_sample``), so each shard is written, as a task beside the stage tasks,
as soon as its last sample is done; the end of the run only writes the index and manifest and
installs the folder. Where the shards module cannot (no ``StreamedWrite``), the items do not
say their split, or a sample turns out not as planned, the dataset is written after the graph,
as before (``dataset_output.write_dataset_of``): never a dataset other than that one."""

from __future__ import annotations

from types import ModuleType
from typing import Any, Callable

from pipeline.config import Config
from pipeline.engine.items import PlannedItem

SHARD_TASK = "shard"        # the side tasks' key prefix


class ShardStream:
    """Collects the last stage's planned samples (``add``, piece by piece), opens the writer
    once the plan is whole (``planned``), counts each job's samples done (``done``: the items
    done before this run, then each result) and hands the executor the jobs whose samples are
    all done (``take``) and takes their results back (``put``); ``finish`` installs the
    dataset, ``abort`` removes what was written. ``stop()`` true (a failure: no dataset this
    run) ends the handing out."""

    def __init__(self, config: Config, shards: ModuleType, out: Callable[[str], None],
                 stop: Callable[[], bool] = lambda: False):
        self.config, self.shards, self.out, self.stop = config, shards, out, stop
        self.samples: list[Any] = []
        self.job_of: dict[str, int] = {}          # sample key -> its job (once planned)
        self.early: set[str] = set()              # keys done before ``planned``
        self.writer: Any = None
        self.left: list[int] = []                 # per job: samples not done yet
        self.ready: list[int] = []
        self.pending: dict[str, int] = {}         # task name -> its job, while it runs
        self.results: list[Any] = []
        self.n_streamed = 0                       # shards written by tasks while the graph ran
        self.n_late = 0                           # shards written (or rewritten) after it
        self.off: str | None = None               # why the shards are written at the end instead

    def add(self, items: list[PlannedItem], runs: set[str], blocked: set[str]) -> None:
        """The last stage's items of a piece: their planned samples; those that do not run
        (and are not blocked) are done already."""
        if self.off is not None:
            return
        for pi in items:
            s = self.shards.planned_sample(pi.output, pi.item.meta)
            if s is None:
                self._off(f"{pi.stage} item {pi.key} does not say its split and order at plan time")
                return
            self.samples.append((pi.key, s))
            if pi.key not in runs and pi.key not in blocked:
                self.early.add(pi.key)

    def planned(self, fingerprint: str) -> None:
        """The plan is whole: the shard jobs, the temporary folder, the jobs ready already."""
        if self.off is not None:
            return
        s = self.config.shards
        try:
            self.writer = self.shards.StreamedWrite(
                [p for _, p in self.samples], self.config.dataset_dir, name=self.config.dataset.name,
                fingerprint=fingerprint, config=self.config.raw, samples_per_shard=s.samples_per_shard,
                compression=s.compression, compression_level=s.compression_level)
        except self.shards.NotStreamable as err:
            self._off(str(err))
            return
        by_path = {p.path: k for k, p in self.samples}
        self.samples = []
        for j, job in enumerate(self.writer.jobs):
            for p in job.samples:
                self.job_of[by_path[p.path]] = j
        self.left = [len(job.samples) for job in self.writer.jobs]
        self.results = [None] * len(self.writer.jobs)
        self.writer.open()
        for key in self.early:
            self.done(key)
        self.early = set()

    @property
    def streaming(self) -> bool:
        return self.writer is not None and self.off is None

    def done(self, key: str) -> None:
        """Sample ``key`` is done (its output in place)."""
        if self.writer is None:
            if self.off is None:
                self.early.add(key)
            return
        j = self.job_of.get(key)
        if j is None:
            return
        self.left[j] -= 1
        if self.left[j] == 0:
            self.ready.append(j)

    def take(self) -> list[tuple[str, Callable, Any]]:
        """The jobs to submit now, as (name, fn, arg); none once ``stop()`` or off."""
        if not self.streaming or self.stop():
            self.ready = []
            return []
        ready, self.ready = self.ready, []
        task, jobs = self.writer.task, self.writer.jobs
        out = []
        for j in ready:
            name = f"{SHARD_TASK}-{jobs[j].file or f'check-{j}'}"
            self.pending[name] = j
            out.append((name, task, jobs[j]))
        return out

    def put(self, name: str, result: Any) -> None:
        """A job's result (or the exception its task ended with)."""
        j = self.pending.pop(name, None)
        if j is None or not self.streaming:
            return
        if isinstance(result, BaseException):
            self._off(f"{name}: {type(result).__name__}: {result}")
            return
        self.results[j] = result
        self.n_streamed += self.writer.jobs[j].file is not None

    def _off(self, why: str) -> None:
        """Write the dataset at the end instead (what was written is removed then, by
        ``finish`` or ``abort``: shard tasks still running write into the folder until the
        graph is over)."""
        if self.off is None:
            self.off = why
            if self.writer is not None:
                self.out(f"note: the dataset is written after the graph instead of shard by shard: {why}")

    def finish(self, map_fn: Callable | None, warn: Callable[[str], None]) -> dict | None:
        """The dataset installed (its manifest), or None where it is to be written at the end."""
        if not self.streaming:
            self.abort()
            return None
        try:
            manifest, self.n_late = self.writer.finish(self.results, map_fn=map_fn, warn=warn)
        except self.shards.NotStreamable as err:
            self._off(str(err))
            self.abort()
            return None
        self.writer = None
        return manifest

    def abort(self) -> None:
        """Nothing installed: the temporary folder removed (again: nothing)."""
        if self.writer is not None:
            self.writer.abort()
