"""The Dask graph of a run, in chunks: which items go together (``split_chunks``: bounded
chunks, each closed under "depends on" but for items of earlier chunks), which items share a
task (``auto_batch``, ``chunk_sizes``) and the task per group of items, with its stage's spec
and what it waits for: the tasks of its chunk and the still running tasks of earlier chunks
holding its upstream items (``chunk_graph``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping

from pipeline.engine.items import Plan, PlannedItem
from pipeline.engine.tasks import Finished, ItemTask, StageSpec, run_batch

# Automatic items per task (``batch=None``): consecutive items of a stage share inputs (an
# image serves several LiDAR scans, a radar scan three stack samples, a LiDAR scan forty
# radar scans), and every task costs the scheduler ~2.5 ms. Packing up to AUTO_BATCH_MAX of
# them per task while leaving each worker at least AUTO_TASKS_PER_WORKER tasks of the stage
# took the default drive from 47.4 s to 35.0 s on 2 workers (measured: 1 vs 8 per task).
AUTO_BATCH_MAX = 8
AUTO_TASKS_PER_WORKER = 4

Key = tuple[str, str]


def auto_batch(n_items: int, n_workers: int) -> int:
    """Items per task for a stage of ``n_items`` items on ``n_workers`` workers."""
    return max(1, min(AUTO_BATCH_MAX, int(n_items) // (AUTO_TASKS_PER_WORKER * max(1, int(n_workers)))))


def chunk_sizes(n_items: int, size: int, n_workers: int, taper: bool = False) -> list[int]:
    """Items per task for ``n_items`` consecutive items: ``size`` each; with ``taper`` the last
    tasks shrink (each at most 1/(2 * n_workers) of what is left, down to one item), so that
    at the end of the graph no worker idles while the other finishes a full-size task (on
    the default drive a stack task of 8 items is ~0.9 s)."""
    sizes, left = [], int(n_items)
    while left > 0:
        s = min(size, max(1, left // (2 * max(1, int(n_workers))))) if taper else size
        sizes.append(min(s, left))
        left -= sizes[-1]
    return sizes


def task_key(stage: str, key: str) -> str:
    return f"{stage}|{key}"


def split_chunks(runs: list[PlannedItem], size: int) -> list[list[PlannedItem]]:
    """``runs`` (in stage order) in chunks of about ``size`` items (0: one chunk), each in
    stage and plan order. The items nothing else in ``runs`` depends on (the last stage's,
    first, in plan order) are taken one after the other with every item they need that no
    earlier chunk holds, and a chunk closes once it has ``size`` items: so an item's upstream
    items are in its chunk or an earlier one, and a chunk holds consecutive samples."""
    if not size or len(runs) <= size:
        return [runs] if runs else []
    pos = {(pi.stage, pi.key): i for i, pi in enumerate(runs)}
    rank = {s: i for i, s in enumerate(dict.fromkeys(pi.stage for pi in runs))}
    consumed = {d for pi in runs for d in pi.item.deps if d in pos}
    sinks = sorted((i for i, pi in enumerate(runs) if (pi.stage, pi.key) not in consumed),
                   key=lambda i: (-rank[runs[i].stage], i))
    chunk_of = [-1] * len(runs)
    current, count = 0, 0
    for s in sinks:
        stack = [s]
        while stack:
            i = stack.pop()
            if chunk_of[i] >= 0:
                continue
            chunk_of[i] = current
            count += 1
            stack += [j for d in runs[i].item.deps if (j := pos.get(d)) is not None and chunk_of[j] < 0]
        if count >= size:
            current, count = current + 1, 0
    chunks: list[list[PlannedItem]] = [[] for _ in range(current + (count > 0))]
    for i, pi in enumerate(runs):
        chunks[chunk_of[i]].append(pi)
    return chunks


@dataclass
class Chunk:
    """One submission: its tasks as (stage, items) in stage order (see ``task_groups``)."""

    tasks: list[tuple[str, list[PlannedItem]]]

    @property
    def n_tasks(self) -> int:
        return len(self.tasks)

    @property
    def n_items(self) -> int:
        return sum(len(items) for _, items in self.tasks)


def batch_sizes(runs: list[PlannedItem], batch: int | None, n_workers: int) -> dict[str, int]:
    """Items per task per stage: ``batch``, or (None) ``auto_batch`` of the stage's items in ``runs``."""
    counts: dict[str, int] = {}
    for pi in runs:
        counts[pi.stage] = counts.get(pi.stage, 0) + 1
    return {s: max(1, int(batch)) if batch else auto_batch(n, n_workers) for s, n in counts.items()}


def task_groups(items: list[PlannedItem], sizes: Mapping[str, int], n_workers: int,
                taper_stage: str | None = None) -> list[tuple[str, list[PlannedItem]]]:
    """``items`` (stage order) as tasks of ``sizes[stage]`` consecutive items of one stage; the
    tasks of ``taper_stage`` taper off (``chunk_sizes``)."""
    by_stage: dict[str, list[PlannedItem]] = {}
    for pi in items:
        by_stage.setdefault(pi.stage, []).append(pi)
    tasks = []
    for stage, mine in by_stage.items():
        i = 0
        for n in chunk_sizes(len(mine), sizes[stage], n_workers, taper=stage == taper_stage):
            tasks.append((stage, mine[i:i + n]))
            i += n
    return tasks


def stage_specs(plan: Plan, stages, *, pin_threads: bool = True) -> dict[str, StageSpec]:
    """The spec of each of ``stages`` (made once a run: its token names it in every graph)."""
    cfg = plan.config
    calibration = {k: str(v) for k, v in cfg.calibration().items()}
    return {stage: StageSpec(stage=stage, module=plan.modules[stage], params=cfg.stage_params(stage),
                             work=str(cfg.work_dir), exts=dict(plan.exts), seed=cfg.seed,
                             stage_params=cfg.params_by_stage, calibration=calibration, pin_threads=pin_threads)
            for stage in stages}


def chunk_graph(chunk: Chunk, specs: Mapping[str, StageSpec], running: Mapping[Key, str],
                failed: Mapping[Key, dict], ref: Callable[[str], Any]) -> tuple[dict, list[str], dict]:
    """The Dask graph of one chunk: (graph, task keys, task key -> its items). A task's
    arguments are its stage's spec (small, embedded in every task), its items, the results of
    the tasks holding the upstream items that also run (a key of this chunk, or ``ref(task
    key)`` of an earlier chunk's task still ``running``: item -> task key) and, as a
    ``Finished``, the results of upstream items of earlier chunks that ``failed`` (item ->
    result); upstream items done in earlier chunks are left out, as cached ones are.

    The spec is embedded rather than a graph node of its own: a node that every task of a
    stage depends on makes the distributed scheduler place them all on the worker holding it
    (data locality), and a stage without upstream tasks then runs on one worker only."""
    graph: dict[str, Any] = {}
    task_of: dict[Key, str] = {}
    members: dict[str, list[PlannedItem]] = {}
    for stage, items in chunk.tasks:
        tk = task_key(stage, items[0].key)
        local: dict[str, None] = {}
        outer: dict[str, None] = {}
        bad: list[dict] = []
        for pi in items:
            for d in pi.item.deps:
                if (t := task_of.get(d)) is not None:
                    local[t] = None
                elif (t := running.get(d)) is not None:
                    outer[t] = None
                elif (r := failed.get(d)) is not None:
                    bad.append(r)
        deps = list(local) + [ref(t) for t in outer]
        graph[tk] = (run_batch, specs[stage], [ItemTask(pi.item, pi.rel_output) for pi in items], deps,
                     Finished(tuple(bad)))
        for pi in items:
            task_of[(stage, pi.key)] = tk
        members[tk] = items
    return graph, list(graph), members


def build_graph(plan: Plan, runs: list[PlannedItem], *, pin_threads: bool = True,
                batch: int | None = 1, n_workers: int = 1) -> tuple[dict, list[str], dict[str, list[PlannedItem]]]:
    """All of ``runs`` as one graph: one task per ``batch`` consecutive items of a stage (None:
    per stage, ``auto_batch`` for ``n_workers``, the graph's last stage tapering off, see
    ``chunk_sizes``). Returns (graph, task keys, task key -> its items)."""
    stages = list(dict.fromkeys(pi.stage for pi in runs))
    tasks = task_groups(runs, batch_sizes(runs, batch, n_workers), n_workers,
                        taper_stage=stages[-1] if stages and not batch else None)
    specs = stage_specs(plan, stages, pin_threads=pin_threads)
    return chunk_graph(Chunk(tasks), specs, {}, {}, lambda t: t)
