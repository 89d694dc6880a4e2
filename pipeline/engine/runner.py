"""``run``: plan, skip what is up to date, submit the items of all stages in bounded chunks
(stages overlap; the next chunk is planned while the earlier ones run), record every result
in the stage manifests as it comes, then write and verify the dataset of shards from the
last stage's outputs.

The parts, one module each: ``preflight`` (checks before anything runs), ``cluster`` (the
executor), ``simulate`` (missing ``dataset.simulate`` drives), ``plan`` (items, by piece),
``feed`` (pieces -> chunks), ``graph`` (chunk -> tasks), ``recorder`` (results -> manifests),
``shard_stream`` (each shard written once its samples are done, in a streamed run),
``dataset_output`` (the dataset at the end), ``report`` (what it says)."""

from __future__ import annotations

import contextlib
import itertools
import time
from types import ModuleType
from typing import Any, Callable

from pipeline.config import Config
from pipeline.engine.cluster import Cluster, start_cluster_early
from pipeline.engine.dataset_output import (dataset_up_to_date, pull_dataset, shards_module, verify_and_report,
                                            write_dataset_of)
from pipeline.engine.feed import CHUNK_ITEMS, MAX_TASKS, ChunkFeed
from pipeline.engine.graph import chunk_graph, stage_specs
from pipeline.engine.item_filter import ItemFilter
from pipeline.engine.plan import Plan, PlannedItem, Planner, Selector, check_pose_files, plan_pieces
from pipeline.engine.preflight import FreeSpace, check_free_space, check_output_dirs, work_lock
from pipeline.engine.recorder import Recorder
from pipeline.engine.report import print_failures
from pipeline.engine.shard_stream import ShardStream
from pipeline.engine.simulate import describe_drives, simulate_drives
from pipeline.engine.tasks import clean_stale_tmp
from pipeline.errors import PipelineError


def run_pipeline(config: Config, *, stages: list[str] | None = None, force: tuple[str, ...] = (),
                 dry_run: bool = False, scheduler: str = "local", workers: int | None = None,
                 remote: bool = True, progress: bool = True, batch: int | None = None,
                 shards: str | ModuleType = "pipeline.shards",
                 out: Callable[[str], None] = print, timings: dict[str, float] | None = None,
                 verify: bool = False, item_filter: ItemFilter | None = None,
                 chunk_items: int = CHUNK_ITEMS, max_tasks: int = MAX_TASKS) -> int:
    """Run the pipeline of ``config``; returns the exit code (0 = dataset written and verified).
    An existing dataset counts as up to date when its fingerprint matches and every file its
    manifest lists is there with its size (``verify``: and its sha256); otherwise it is rewritten.
    ``timings`` (optional) receives seconds spent in plan / startup / graph / dataset, and
    ``dataset_wait`` (from the last task result to the dataset installed), ``shards_streamed``
    (shards written while the graph ran) and ``shards_after`` (written or rewritten after it).
    ``batch`` = items per Dask task (None: chosen per stage by ``auto_batch``).
    ``scheduler``: local | synchronous (in this process) | tcp://host:port.
    ``item_filter``: run only some items (see ``item_filter``).
    ``chunk_items``: items per submitted chunk (0: plan everything, then one graph);
    ``max_tasks``: tasks in the scheduler at once (see ``_plan_first``, ``feed``)."""
    timings = {} if timings is None else timings
    for s in list(stages or []) + list(force):
        if s not in config.stage_names:
            raise PipelineError(f"unknown stage {s!r} (stages in {config.path.name}: {', '.join(config.stage_names)})")
    if dry_run:
        return _dry_run(config, stages=stages, force=force, remote=remote, out=out, verify=verify,
                        item_filter=item_filter)
    check_output_dirs(config)
    with work_lock(config.work_dir), contextlib.ExitStack() as stack:
        cluster = Cluster(scheduler, workers, out, [config.stage_module_name(s) for s in config.stage_names],
                          timings)
        stack.callback(cluster.close)
        if start_cluster_early(config, scheduler, remote, force):
            cluster.start()
        _remove_leftovers(config, out)
        if config.drives_to_simulate():
            t0 = time.perf_counter()
            n_bad = simulate_drives(config, cluster.get(), progress=progress, out=out)
            timings["simulate"] = time.perf_counter() - t0
            if n_bad:
                return 1
        t0 = time.perf_counter()
        planner = Planner(config, hash_progress=progress)
        check_pose_files(config, planner)
        whole = not stages or planner.stages[-1] in stages
        selector = Selector(stages, force, planner.stages)
        streamed = not _plan_first(config, whole, force, remote, chunk_items, item_filter)
        if not streamed:
            plan = planner.plan(config.sequences, planner.stages, item_filter=item_filter)
            timings["plan"] = time.perf_counter() - t0
            if whole and not force and _have_dataset(config, plan.dataset_fingerprint(), remote=remote,
                                                     verify=verify, out=out):
                planner.save()
                return 0
            if whole:
                check_free_space(plan)
            pieces: Any = [(plan, True, None)]
        else:                                   # no dataset to find: plan while the first chunks run
            pieces = plan_pieces(planner)
            timings["plan"] = time.perf_counter() - t0
        space = FreeSpace(config, planner.stages[-1]) if whole and streamed else None
        sharding = _shard_stream(config, shards, out) if whole and streamed else None
        feed = ChunkFeed(planner, pieces, selector, chunk_items=chunk_items, batch=batch,
                         n_workers=lambda: cluster.get().n_workers, out=out, timings=timings, space=space,
                         shards=sharding)
        rec = Recorder(config.work_dir, planner.stages, progress=progress,
                       on_done={planner.stages[-1]: sharding.done} if sharding else None)
        if sharding is not None:               # a failure: no dataset this run, no more shards
            sharding.stop = lambda: bool(rec.failures or feed.blocked)
            stack.callback(sharding.abort)     # (nothing installed: its folder removed)
        try:
            ex = _execute(feed, rec, cluster, planner, pin_threads=scheduler != "synchronous",
                          max_tasks=max_tasks, timings=timings, side=sharding)
        finally:    # the manifests are compacted in the background while the shards are written
            stack.callback(rec.close_later().join)
        if ex is None and cluster.started:      # started early: write the shards there
            with contextlib.suppress(PipelineError):   # (a bad --workers: in this process)
                ex = cluster.get()
        # the shards are written by the workers too, while they are still up
        return _finish(feed.dataset, feed.dataset.dataset_fingerprint(), rec.failures, feed.blocked, whole, stages,
                       shards, progress, out, timings, _map_of(ex), cluster.release, sharding, rec.last_result)


def _plan_first(config: Config, whole: bool, force: tuple[str, ...], remote: bool, chunk_items: int,
                item_filter: ItemFilter | None) -> bool:
    """Whether to plan everything before anything runs: where a dataset may already be there
    (at ``paths.shards``, or to pull from ``remote.url``), its fingerprint, which needs every
    item's, decides whether anything runs at all; also with one graph (``chunk_items`` 0) and
    with an item filter (it keeps what the last stage needs, over the whole plan)."""
    if not chunk_items or item_filter is not None:
        return True
    if not whole or force:
        return False
    return config.dataset_dir.exists() or bool(remote and config.remote.url and config.remote.reuse)


def _shard_stream(config: Config, shards: str | ModuleType, out: Callable[[str], None]) -> ShardStream | None:
    """A ``ShardStream`` where the shards module can write shard by shard (``StreamedWrite``);
    None where not (or it cannot be imported: the end of the run says so)."""
    try:
        mod = shards_module(shards)
    except PipelineError:
        return None
    return ShardStream(config, mod, out) if hasattr(mod, "StreamedWrite") else None


def _remove_leftovers(config: Config, out: Callable[[str], None]) -> None:
    """Temporary outputs and dataset folders an interrupted run left behind."""
    n_tmp = clean_stale_tmp(config.work_dir)
    if n_tmp:
        out(f"removed {n_tmp} temporary files left by an interrupted run")
    from pipeline.shards import remove_leftovers
    gone = remove_leftovers(config.dataset_dir)
    if gone:
        out(f"removed {len(gone)} temporary dataset folder(s) left by an interrupted write: "
            + ", ".join(p.name for p in gone[:3]) + (" ..." if len(gone) > 3 else ""))


def _have_dataset(config: Config, fp: str, *, remote: bool, verify: bool, out: Callable[[str], None]) -> bool:
    """Dataset ``fp`` is whole at ``paths.shards`` already, or was pulled from ``remote.url``."""
    if dataset_up_to_date(config.dataset_dir, fp, verify, out):
        out(f"dataset {fp} is up to date at {config.dataset_dir}; nothing to do")
        return True
    if remote and config.remote.url and config.remote.reuse and pull_dataset(config, fp, out):
        out(f"pulled dataset {fp} from {config.remote.url} instead of recomputing")
        return True
    return False


def _execute(feed: ChunkFeed, rec: Recorder, cluster: Cluster, planner: Planner, *, pin_threads: bool,
             max_tasks: int, timings: dict, side: ShardStream | None = None) -> Any:
    """Plan and run the chunks of ``feed`` on the cluster (opened once a chunk is ready),
    recording each result, and the ``side`` tasks (shards) beside them; the executor, or None
    where nothing ran."""
    chunks = iter(feed)
    first = next(chunks, None)                  # (plans the first piece)
    if first is None:
        return None
    ex = cluster.get()
    t0 = time.perf_counter()
    specs = stage_specs(planner.new_plan(planner.stages), planner.stages, pin_threads=pin_threads)

    def build(chunk: Any, ref: Callable[[str], Any]) -> tuple[dict, list[str]]:
        graph, keys, members = chunk_graph(chunk, specs, rec.running, rec.failed, ref)
        rec.expect(members)
        return graph, keys

    try:
        ex.stream(itertools.chain([first], chunks), build, rec, max_tasks, side=side)
    finally:
        timings["graph"] = time.perf_counter() - t0
        timings["n_workers"] = ex.n_workers
        timings["task_s"] = rec.task_s
        timings["n_chunks"], timings["n_tasks"] = feed.n_chunks, feed.n_tasks
        timings["max_in_flight"] = ex.max_in_flight
        if rec.first_result is not None:
            timings["first_result"] = rec.first_result - t0
    return ex


def _map_of(ex: Any) -> Callable[[Callable, list], list] | None:
    """The executor's parallel map for writing shards (None: write them in this process)."""
    return ex.map if ex is not None and ex.n_workers > 1 else None


def _finish(plan: Plan, fp: str, failures: list[dict], blocked: list[PlannedItem], whole: bool, stages,
            shards: str | ModuleType, progress: bool, out, timings: dict, map_fn,
            release: Callable[[], None] = lambda: None, sharding: ShardStream | None = None,
            last_result: float | None = None) -> int:
    """After the graph: report failures, or install (``sharding``: the shards written during
    the graph) or write the dataset, then verify it (``release`` is called once the executor
    has no more work: after the shards are written)."""
    if failures or blocked:
        if sharding is not None:
            sharding.abort()
        print_failures(plan, failures, blocked, out)
        return 1
    if not whole:
        out(f"stages {', '.join(stages)} done; the dataset is written when {plan.last_stage} runs")
        return 0
    t0 = time.perf_counter()
    mod = shards_module(shards)
    manifest = sharding.finish(map_fn, out) if sharding is not None else None
    if manifest is None:
        manifest = write_dataset_of(plan, fp, mod, progress, out, map_fn)
    timings["dataset_wait"] = time.perf_counter() - (t0 if last_result is None else last_result)
    installed = sharding is not None and sharding.off is None
    timings["shards_streamed"] = sharding.n_streamed if installed else 0
    timings["shards_after"] = sharding.n_late if installed else len(manifest.get("shards", []))
    release()                                    # the cluster closes while this process verifies
    rc = verify_and_report(plan, fp, mod, manifest, out)
    timings["dataset"] = time.perf_counter() - t0
    return rc


def _dry_run(config: Config, *, stages, force, remote, out, verify: bool = False,
             item_filter: ItemFilter | None = None) -> int:
    """What ``run`` would do, said and not done (planned piece by piece, as ``status``)."""
    if config.drives_to_simulate():
        for line in describe_drives(config, verb="would be simulated first"):
            out(line)
        out("the stages are planned once those drives exist")
        return 0
    planner = Planner(config)
    check_pose_files(config, planner)
    if item_filter is not None:
        pieces: Any = [(planner.plan(config.sequences, planner.stages, item_filter=item_filter), True, None)]
    else:
        pieces = plan_pieces(planner)
    feed = ChunkFeed(planner, pieces, Selector(stages, force, planner.stages), chunk_items=0,
                     batch=None, n_workers=lambda: 1, out=lambda line: None, timings={}, verb="would run",
                     count_only=True)
    feed.drain()
    fp = feed.dataset.dataset_fingerprint()
    whole = not stages or planner.stages[-1] in stages
    if whole and not force:
        if dataset_up_to_date(config.dataset_dir, fp, verify, out):
            out(f"dataset {fp} is up to date at {config.dataset_dir}; nothing would run")
            return 0
        if remote and config.remote.url and config.remote.reuse:
            out(f"would first try to pull dataset {fp} from {config.remote.url}")
    for line in feed.describe():
        out(line)
    if whole:
        out(f"then write dataset {fp} to {config.dataset_dir}")
    return 0
