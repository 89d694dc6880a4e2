"""The Dask graph of a run: which items share a task (``auto_batch``, ``chunk_sizes``) and
the task per group of items, with its stage's spec and the upstream tasks it waits for."""

from __future__ import annotations

from typing import Any

from pipeline.engine.plan import Plan, PlannedItem
from pipeline.engine.tasks import ItemTask, StageSpec, run_batch

# Automatic items per task (``batch=None``): consecutive items of a stage share inputs (an
# image serves several LiDAR scans, a radar scan three stack samples, a LiDAR scan forty
# radar scans), and every task costs the scheduler ~2.5 ms. Packing up to AUTO_BATCH_MAX of
# them per task while leaving each worker at least AUTO_TASKS_PER_WORKER tasks of the stage
# took the default drive from 47.4 s to 35.0 s on 2 workers (measured: 1 vs 8 per task).
AUTO_BATCH_MAX = 8
AUTO_TASKS_PER_WORKER = 4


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


def build_graph(plan: Plan, runs: list[PlannedItem], *, pin_threads: bool = True,
                batch: int | None = 1, n_workers: int = 1) -> tuple[dict, list[str], dict[str, list[PlannedItem]]]:
    """The Dask graph: one task per ``batch`` consecutive items of a stage (None: per stage,
    ``auto_batch`` for ``n_workers``, the graph's last stage tapering off, see ``chunk_sizes``);
    a task's arguments are its stage's spec (small, embedded in every task) and the results of
    the tasks holding the upstream items that also run. Returns (graph, task keys,
    task key -> its items).

    The spec is embedded rather than a graph node of its own: a node that every task of a
    stage depends on makes the distributed scheduler place them all on the worker holding it
    (data locality), and a stage without upstream tasks then runs on one worker only."""
    cfg = plan.config
    graph: dict[str, Any] = {}
    specs: dict[str, StageSpec] = {}
    calibration = {k: str(v) for k, v in cfg.calibration().items()}
    for stage in dict.fromkeys(pi.stage for pi in runs):
        specs[stage] = StageSpec(stage=stage, module=plan.modules[stage], params=cfg.stage_params(stage),
                                           work=str(cfg.work_dir), exts=dict(plan.exts), seed=cfg.seed,
                                           stage_params=cfg.params_by_stage, calibration=calibration,
                                           pin_threads=pin_threads)
    task_of: dict[tuple[str, str], str] = {}
    members: dict[str, list[PlannedItem]] = {}
    keys = []
    by_stage: dict[str, list[PlannedItem]] = {}
    for pi in runs:
        by_stage.setdefault(pi.stage, []).append(pi)
    last = list(by_stage)[-1] if by_stage else None
    for stage, items in by_stage.items():
        size = max(1, int(batch)) if batch else auto_batch(len(items), n_workers)
        i = 0
        for n in chunk_sizes(len(items), size, n_workers, taper=not batch and stage == last):
            chunk = items[i:i + n]
            i += n
            tk = task_key(stage, chunk[0].key)
            deps = list(dict.fromkeys(task_of[d] for pi in chunk for d in pi.item.deps if d in task_of))
            graph[tk] = (run_batch, specs[stage], [ItemTask(pi.item, pi.rel_output) for pi in chunk], deps)
            for pi in chunk:
                task_of[(stage, pi.key)] = tk
            members[tk] = chunk
            keys.append(tk)
    return graph, keys, members
