"""The chunks of a run, planned as they are asked for (``ChunkFeed``): each piece of the plan
(``plan.plan_pieces``: one stage of one sequence at a time, or the whole plan) is selected (what runs),
split into bounded chunks (``graph.split_chunks``) and each chunk grouped into tasks; the
executor takes the next chunk while the earlier ones run. What was planned is summed up on
the way: the lines ``run`` prints, the items blocked and the last stage's items (the dataset)."""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import replace
from typing import Any, Callable, Iterable, Iterator

from pipeline.engine.graph import Chunk, batch_sizes, split_chunks, task_groups
from pipeline.engine.items import Plan, PlannedItem
from pipeline.engine.plan import Piece, Planner, Selector
from pipeline.engine.preflight import FreeSpace
from pipeline.engine.report import describe_counts, reason_head
from pipeline.stage_api import Item

# Items per chunk, and tasks in the scheduler at once (see README "Planning at scale"): a chunk
# of ~16k items is ~2k tasks of up to 8 items; 20k tasks keep every worker of a large cluster
# busy while the scheduler (in this process on a local cluster) holds a bounded graph.
CHUNK_ITEMS = 16_384
MAX_TASKS = 20_000


class ChunkFeed:
    """Iterating plans piece after piece and yields its chunks; ``n_workers()`` is asked (and
    so the cluster waited for) only once there is something to run. With ``space``, the
    shards' disk is checked for room after each piece (``preflight.FreeSpace``); ``shards``
    (``shard_stream.ShardStream``) is given the last stage's items of each piece (``add``)
    and the dataset's fingerprint once the plan is whole (``planned``); with ``count_only``,
    nothing is yielded (``drain`` plans and counts: ``--dry-run``)."""

    def __init__(self, planner: Planner, pieces: Iterable[Piece], selector: Selector, *,
                 chunk_items: int, batch: int | None, n_workers: Callable[[], int],
                 out: Callable[[str], None], timings: dict[str, Any], space: FreeSpace | None = None,
                 verb: str = "to run", count_only: bool = False, shards: Any = None):
        self.planner, self.pieces, self.selector = planner, pieces, selector
        self.chunk_items, self.batch, self.n_workers = chunk_items, batch, n_workers
        self.out, self.timings, self.verb, self.space = out, timings, verb, space
        self.count_only, self.shards = count_only, shards
        self.dataset = planner.new_plan(planner.stages)     # the last stage's items, for the dataset
        self.dataset.items[planner.stages[-1]] = []
        self.totals: Counter = Counter()
        self.reasons: dict[str, Counter] = {s: Counter() for s in planner.stages}
        self.blocked: list[PlannedItem] = []
        self.n_chunks = self.n_tasks = 0
        timings.setdefault("plan", 0.0)

    def __iter__(self) -> Iterator[Chunk]:
        it = iter(self.pieces)
        while True:
            t0 = time.perf_counter()
            got = next(it, None)
            if got is None:
                break
            piece, last, keep = got
            runs, blocked = self.selector.select(piece, keep=keep)
            self._count(piece, runs, blocked)
            if self.space is not None and self.planner.stages[-1] in piece.items:
                self.space.add(piece.items[self.planner.stages[-1]])
                self.space.check()            # room for what is planned so far
            self._tell_shards(piece, runs, blocked, last)
            chunks = [] if self.count_only else split_chunks(runs, self.chunk_items)
            self.timings["plan"] += time.perf_counter() - t0
            if last:
                self.planner.save()
                for line in self.describe():
                    self.out(line)
            if not chunks:
                continue
            n_workers = self.n_workers()
            sizes = batch_sizes(runs, self.batch, n_workers)
            for j, items in enumerate(chunks):
                final = last and j == len(chunks) - 1
                taper = items[-1].stage if final and not self.batch else None
                chunk = Chunk(task_groups(items, sizes, n_workers, taper))
                self.n_chunks += 1
                self.n_tasks += chunk.n_tasks
                yield chunk

    def _count(self, piece: Plan, runs: list[PlannedItem], blocked: list[PlannedItem]) -> None:
        last = self.planner.stages[-1]
        for stage in piece.stages:
            self.totals[stage] += len(piece.items[stage])
        if last in piece.items:     # what the dataset needs of them: key, fingerprint, output
            self.dataset.items[last] += [replace(pi, item=Item(key=pi.key), part_values=(), record=None)
                                         for pi in piece.items[last]]
        for pi in runs:
            self.reasons[pi.stage][reason_head(pi.reason)] += 1
        self.blocked += blocked

    def _tell_shards(self, piece: Plan, runs: list[PlannedItem], blocked: list[PlannedItem], last: bool) -> None:
        """``shards``: the last stage's items of this piece (which run, which are blocked), and
        once it is the last piece, the dataset's fingerprint."""
        if self.shards is None:
            return
        stage = self.planner.stages[-1]
        if stage in piece.items:
            self.shards.add(piece.items[stage], {pi.key for pi in runs if pi.stage == stage},
                            {pi.key for pi in blocked if pi.stage == stage})
        if last:
            self.shards.planned(self.dataset.dataset_fingerprint())

    def describe(self) -> list[str]:
        """Per stage: how many items run, of how many, and why (``report.describe_runs``'s lines)."""
        nb = Counter(pi.stage for pi in self.blocked)
        return describe_counts(self.planner.stages, self.totals, self.reasons, nb, self.verb)

    def drain(self) -> None:
        """Plan and count every piece (``count_only``: ``--dry-run``)."""
        for _ in self:
            pass
