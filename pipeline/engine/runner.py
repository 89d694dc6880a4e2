"""``run``: plan, skip what is up to date, build ONE Dask graph over the items of all stages
(so stages overlap), record every result in the stage manifests, then write and verify the
dataset of shards from the last stage's outputs."""

from __future__ import annotations

import contextlib
import fcntl
import importlib
import os
import shutil
import tempfile
import threading
import time
import traceback
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any, Callable

from pipeline.config import Config
from pipeline.engine.dataset_check import check_dataset
from pipeline.engine.manifest import StageManifest, utc_now
from pipeline.engine.plan import Plan, PlannedItem, build_plan, select_runs
from pipeline.engine.tasks import ItemTask, StageSpec, clean_stale_tmp, run_batch
from pipeline.errors import PipelineError

MAX_FAILURES_SHOWN = 5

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


@contextlib.contextmanager
def work_lock(work: Path, what: str = "another run is using this work directory"):
    """One run at a time per work dir (a second would delete the first's temporary files)."""
    try:
        work.mkdir(parents=True, exist_ok=True)
        fh = open(work / ".lock", "w")
    except OSError as err:   # a file in the way, a read-only disk
        raise PipelineError(f"{work}: cannot use as a working directory: "
                            f"{err.strerror or err}{_in_the_way(work)}") from None
    try:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise PipelineError(f"{work}: {what} (.lock is held)") from None
        yield
    finally:
        fh.close()


def _in_the_way(path: Path) -> str:
    """' (<p> is a file)' for the first of ``path`` and its parents that exists and is no folder."""
    for p in [Path(path), *Path(path).parents]:
        if p.exists():
            return "" if p.is_dir() else f" ({p} is a file, not a directory)"
    return ""


def _where(config: Config, *key: str) -> str:
    """``<file>:<line>: <key>`` of a config key (``<file>: <key> (default)`` when not set)."""
    line = config.line_of(*key)
    dotted = ".".join(key)
    return f"{config.file_of(*key)}:{line}: {dotted}" if line else f"{config.path}: {dotted} (default)"


def check_output_dirs(config: Config) -> None:
    """Before anything runs: ``paths.work`` and ``paths.shards`` are (or can be made) folders
    this process can write into; otherwise a PipelineError naming the key, file and line."""
    for key, d in (("work", config.work_dir), ("shards", config.shards_dir)):
        try:
            d.mkdir(parents=True, exist_ok=True)
            fd, probe = tempfile.mkstemp(prefix=".write-probe-", dir=d)
            os.close(fd)
            os.unlink(probe)
        except OSError as err:
            raise PipelineError(f"{_where(config, 'paths', key)}: {d} is not writable: "
                                f"{err.strerror or err}{_in_the_way(d)}") from None


# The shards hold the stack outputs gzip-compressed: on the default drive 24 MB of shards for
# 77 MB of (uncompressed) .npz samples. Half is a safe bound; plus room for the index and manifest.
SHARDS_PER_SAMPLE_BYTE = 0.5
SHARDS_SPARE_BYTES = 16 << 20


def check_free_space(plan: Plan) -> None:
    """The shards' disk has room for the dataset, estimated from the last stage's outputs on
    disk (the missing ones counted at their median size; none yet: no estimate, checked again
    before writing). A PipelineError naming the folder, the free and the needed bytes."""
    sizes = []
    for pi in plan.items[plan.last_stage]:
        try:
            sizes.append(pi.output.stat().st_size)
        except OSError:
            pass
    n = len(plan.items[plan.last_stage])
    if not sizes:
        return
    sizes.sort()
    samples = sum(sizes) + sizes[len(sizes) // 2] * (n - len(sizes))
    need = int(samples * SHARDS_PER_SAMPLE_BYTE) + SHARDS_SPARE_BYTES
    shards_dir = plan.config.shards_dir
    free = shutil.disk_usage(shards_dir).free
    if free < need:
        raise PipelineError(f"{shards_dir}: not enough free space for the dataset: {free / 1e6:.1f} MB free, "
                            f"about {need / 1e6:.1f} MB needed (estimated from {len(sizes)} of {n} "
                            f"{plan.last_stage} outputs, {samples / 1e6:.1f} MB); free some space or "
                            f"set paths.shards elsewhere")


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


@dataclass(frozen=True)
class DriveJob:
    """One ``dataset.simulate`` drive: a task of its own on the cluster."""
    seed: int
    out: str
    preset: str
    seconds: float | None


def simulate_drive(job: DriveJob) -> dict:
    """Write one synthetic drive in this (worker) process; a result, never an exception. The
    simulator writes ``<out>.partial`` and renames it when complete, so a failed or killed task
    leaves no half drive; the same seed gives the same bytes whichever worker runs it."""
    t0 = time.perf_counter()
    try:
        from pipeline.sim.drive import simulate
        simulate(job.out, preset=job.preset, seconds=job.seconds, seed=job.seed, workers=1, progress=False)
    except Exception as err:
        return {"status": "failed", "error": f"{type(err).__name__}: {err}", "traceback": traceback.format_exc(),
                "duration_s": time.perf_counter() - t0}
    return {"status": "done", "duration_s": time.perf_counter() - t0}


def describe_drives(config: Config, verb: str = "to simulate") -> list[str]:
    """One line on the ``dataset.simulate`` drives still missing (none: no line)."""
    todo = config.drives_to_simulate()
    sim = config.dataset.simulate
    if not todo or sim is None:
        return []
    names = ", ".join(d.name for _, d in todo[:4]) + (", ..." if len(todo) > 4 else "")
    seconds = f"{sim.seconds:g} s" if sim.seconds is not None else "the preset's length"
    return [f"simulate: {len(todo)} of {len(config.simulated)} drives {verb} ({names}; preset {sim.preset}, "
            f"{seconds}) into {sim.root}"]


def simulate_drives(config: Config, ex: Any, *, progress: bool = True, out: Callable[[str], None] = print) -> int:
    """Simulate every missing ``dataset.simulate`` drive of ``config`` on executor ``ex`` (one
    task per drive, on the cluster that then runs the stages); returns how many failed (each
    reported by name; it left only ``<drive>.partial``, which the next run starts again)."""
    todo = config.drives_to_simulate()
    sim = config.dataset.simulate
    if not todo or sim is None:
        return 0
    for line in describe_drives(config):
        out(line)
    jobs = [DriveJob(seed=s, out=str(d), preset=sim.preset, seconds=sim.seconds) for s, d in todo]
    from tqdm import tqdm
    failed: list[tuple[DriveJob, dict]] = []
    # two simulations of one drive would share (and delete) its <drive>.partial
    with work_lock(sim.root, "another process is simulating drives here"):
        todo = config.drives_to_simulate()     # what the lock holder before us left to do
        jobs = [j for j in jobs if Path(j.out) in {d for _, d in todo}]
        bar = tqdm(total=len(jobs), desc=f"{'simulate':<12}", unit="drive", disable=not progress,
                   dynamic_ncols=True)
        try:
            _simulate_jobs(ex, jobs, failed, bar)
        finally:
            bar.close()
    if failed:
        out(f"FAILED: simulate: {len(failed)} of {len(jobs)} drives")
        for job, res in sorted(failed, key=lambda f: f[0].seed)[:MAX_FAILURES_SHOWN]:
            where = _last_frame(res.get("traceback", ""))
            out(f"  {job.out} (seed {job.seed}): {res['error']}" + (f" ({where})" if where else ""))
        if len(failed) > MAX_FAILURES_SHOWN:
            out(f"  ... and {len(failed) - MAX_FAILURES_SHOWN} more")
        out("a failed drive leaves only <drive>.partial; the next run simulates it again "
            "(the stages run once every drive is there)")
    return len(failed)


def _simulate_jobs(ex: Any, jobs: list[DriveJob], failed: list, bar: Any) -> None:
    for i, res in ex.each(simulate_drive, jobs, names=[f"simulate-{Path(j.out).name}" for j in jobs]):
        if isinstance(res, BaseException):   # the task itself died (worker killed, out of memory)
            res = {"status": "failed", "error": f"task lost: {type(res).__name__}: {res}", "traceback": ""}
        if res["status"] != "done":
            failed.append((jobs[i], res))
            bar.set_postfix_str(f"{len(failed)} failed", refresh=False)
        bar.update()


def _last_frame(tb: str) -> str:
    """``file:line in function`` of a traceback's innermost frame ('' if none)."""
    frames = [ln.strip() for ln in tb.splitlines() if ln.strip().startswith('File "')]
    if not frames:
        return ""
    parts = frames[-1].split('"')
    rest = parts[2] if len(parts) > 2 else ""
    line = rest.split("line", 1)[-1].split(",")[0].strip()
    func = rest.split(" in ", 1)[-1].strip() if " in " in rest else ""
    return f"at {parts[1]}:{line}" + (f" in {func}" if func else "")

class _Cluster:
    """The executor, opened on first use (``get``) or ahead of it in a background thread
    (``start``: the cluster starts while the client plans, and the workers import the stage
    modules meanwhile). ``release`` closes it in the background once no task is left (while the
    client verifies the dataset); ``close`` waits for that. The lines opening prints are held
    back and printed by ``get``, so the output's order does not depend on the thread."""

    def __init__(self, scheduler: str, workers: int | None, out: Callable[[str], None],
                 modules: list[str], timings: dict[str, float]):
        self.scheduler, self.workers, self.out = scheduler, workers, out
        self.modules, self.timings = modules, timings
        self._lines: list[str] = []
        self._cm: Any = None
        self._ex: Any = None
        self._error: BaseException | None = None
        self._opening: threading.Thread | None = None
        self._closing: threading.Thread | None = None

    def start(self) -> None:
        """Open the executor in a background thread (``get`` waits for it)."""
        self._opening = threading.Thread(target=self._open, name="rss-open-executor", daemon=True)
        self._opening.start()

    def _open(self) -> None:
        from pipeline.engine.scheduler import open_executor
        t0 = time.perf_counter()
        try:
            cm = open_executor(self.scheduler, self.workers, self._lines.append)
            ex = cm.__enter__()
        except BaseException as err:   # raised again by get, in the caller's thread
            self._error = err
            return
        self._cm, self._ex = cm, ex
        self.timings["startup"] = time.perf_counter() - t0
        with contextlib.suppress(Exception):
            ex.warm(self.modules)

    def _wait_open(self) -> None:
        if self._opening is not None:
            self._opening.join()
        elif self._ex is None and self._error is None:
            self._open()

    def get(self) -> Any:
        """The executor (opened now if ``start`` was not called); raises what opening raised."""
        t0 = time.perf_counter()
        self._wait_open()
        self.timings["startup_wait"] = self.timings.get("startup_wait", 0.0) + time.perf_counter() - t0
        for line in self._lines:
            self.out(line)
        self._lines.clear()
        if self._error is not None:
            err, self._error = self._error, None
            raise err
        return self._ex

    @property
    def started(self) -> bool:
        """Whether ``start`` or ``get`` was called (the executor is or is being opened)."""
        return self._opening is not None or self._ex is not None

    def release(self) -> None:
        """No more tasks: close the executor in a background thread."""
        if self._ex is not None and self._closing is None:
            self._closing = threading.Thread(target=self._exit, name="rss-close-executor", daemon=True)
            self._closing.start()

    def _exit(self) -> None:
        cm, self._cm = self._cm, None
        if cm is not None:
            cm.__exit__(None, None, None)

    def close(self) -> None:
        """Close the executor (or wait for ``release`` to have closed it)."""
        if self._opening is not None:
            self._opening.join()
        if self._closing is not None:
            self._closing.join()
        else:
            self._exit()


def start_cluster_early(config: Config, scheduler: str, remote: bool, force: tuple[str, ...]) -> bool:
    """Whether to open the cluster before planning: only where the run will almost surely use
    it (a distributed scheduler; no dataset at ``paths.shards/<name>`` yet, or stages forced;
    no shared copy to pull instead), so a re-run with nothing to do starts no cluster."""
    if scheduler == "synchronous":
        return False
    if remote and config.remote.url and config.remote.reuse:
        return False
    return bool(force) or not config.dataset_dir.exists()


class _Recorder:
    """Client side: turns task results into manifest records and progress."""

    def __init__(self, plan: Plan, members: dict[str, list[PlannedItem]], progress: bool):
        self.plan = plan
        self.members = members
        self.manifests = {s: StageManifest(plan.work, s) for s in plan.stages}
        self.results: dict[tuple[str, str], dict] = {}
        self.bars: dict[str, Any] = {}
        self.n_bad: Counter = Counter()
        if progress:
            from tqdm import tqdm
            todo = Counter(pi.stage for items in members.values() for pi in items)
            for i, s in enumerate(s for s in plan.stages if todo[s]):
                self.bars[s] = tqdm(total=todo[s], desc=f"{s:<12}", unit="item", position=i, leave=True,
                                    dynamic_ncols=True)

    def __call__(self, tk: str, results: Any) -> None:
        items = self.members[tk]
        if isinstance(results, BaseException):  # the task itself died (worker lost, cancelled)
            results = [self._lost(pi, results) for pi in items]
        for pi, result in zip(items, results):
            self._record(pi, result)

    def _lost(self, pi: PlannedItem, err: BaseException) -> dict:
        up = [d for d in pi.item.deps if d in self.results and self.results[d]["status"] != "done"]
        if up:
            return {"status": "skipped", "error": f"upstream failed: {up[0][0]}/{up[0][1]}", "duration_s": 0.0}
        return {"status": "failed", "error": f"task lost: {type(err).__name__}: {err}", "duration_s": 0.0}

    def _record(self, pi: PlannedItem, result: dict) -> None:
        rec = {"key": pi.key, "stage": pi.stage, "status": result["status"], "fingerprint": pi.fingerprint,
               "parts": pi.parts}
        if result["status"] == "done":
            rec |= {"output": pi.rel_output, "blake2b": result["blake2b"], "bytes": result["bytes"]}
        else:
            rec |= {"error": result.get("error", ""), "traceback": result.get("traceback", "")}
            self.n_bad[pi.stage] += 1
        rec |= {"duration_s": result.get("duration_s", 0.0), "info": result.get("info", {}), "time": utc_now()}
        self.manifests[pi.stage].append(rec)
        self.results[(pi.stage, pi.key)] = rec
        bar = self.bars.get(pi.stage)
        if bar is not None:
            bar.update()
            if self.n_bad[pi.stage]:
                bar.set_postfix_str(f"{self.n_bad[pi.stage]} failed", refresh=False)

    def close(self) -> None:
        """Close the bars and manifests and compact the manifests this run appended to."""
        self.close_later().join()

    def close_later(self) -> "_Background":
        """``close``, compacting in a background thread (join it before the run returns): the
        client has nothing else to do while the workers write the shards."""
        for bar in self.bars.values():
            bar.close()
        stages = {s for s, _ in self.results}
        touched = [m for s, m in self.manifests.items() if s in stages]
        for m in self.manifests.values():
            m.close()
        return _Background(lambda: [m.compact() for m in touched], "rss-compact-manifests")


class _Background:
    """``fn`` in a daemon thread; ``join`` waits and raises what ``fn`` raised."""

    def __init__(self, fn: Callable[[], Any], name: str):
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(fn,), name=name, daemon=True)
        self._thread.start()

    def _run(self, fn: Callable[[], Any]) -> None:
        try:
            fn()
        except BaseException as err:
            self._error = err

    def join(self) -> None:
        self._thread.join()
        if self._error is not None:
            err, self._error = self._error, None
            raise err


def _shards_module(name: str | ModuleType) -> ModuleType:
    if isinstance(name, ModuleType):
        return name
    try:
        return importlib.import_module(name)
    except ImportError as err:
        raise PipelineError(f"cannot write the dataset: {name} is not available ({err})") from None


def _dataset_up_to_date(dataset_dir: Path, fp: str, verify: bool, out: Callable[[str], None]) -> bool:
    """True when ``dataset_dir`` holds dataset ``fp`` with every listed file at its size (and
    sha256 with ``verify``); a damaged one is reported (and then rewritten by the caller)."""
    state = check_dataset(dataset_dir, fp, hashes=verify)
    if state.fingerprint == fp and state.problems:
        out(f"dataset {fp} at {dataset_dir} is damaged ({len(state.problems)} problem(s)); rewriting it:")
        for p in state.problems[:MAX_FAILURES_SHOWN]:
            out(f"  {p}")
    return state.up_to_date(fp)


def describe_runs(plan: Plan, runs: list[PlannedItem], blocked: list[PlannedItem],
                  verb: str = "to run") -> list[str]:
    """Per stage: how many items would run, and why."""
    lines = []
    for stage in plan.stages:
        mine = [pi for pi in runs if pi.stage == stage]
        total = len(plan.items[stage])
        why = Counter(_reason_head(pi.reason) for pi in mine)
        detail = ", ".join(f"{n} {r}" for r, n in why.most_common())
        lines.append(f"{stage}: {len(mine)} of {total} items {verb}" + (f" ({detail})" if detail else ""))
        nb = sum(1 for pi in blocked if pi.stage == stage)
        if nb:
            lines.append(f"{stage}: {nb} items blocked: upstream not done and its stage not selected")
    return lines


def _reason_head(reason: str) -> str:
    return reason.split(":", 1)[0] if reason.startswith(("failed before", "skipped before")) else reason


def run_pipeline(config: Config, *, stages: list[str] | None = None, force: tuple[str, ...] = (),
                 dry_run: bool = False, scheduler: str = "local", workers: int | None = None,
                 remote: bool = True, progress: bool = True, batch: int | None = None,
                 shards: str | ModuleType = "pipeline.shards",
                 out: Callable[[str], None] = print, timings: dict[str, float] | None = None,
                 verify: bool = False) -> int:
    """Run the pipeline of ``config``; returns the exit code (0 = dataset written and verified).
    An existing dataset counts as up to date when its fingerprint matches and every file its
    manifest lists is there with its size (``verify``: and its sha256); otherwise it is rewritten.
    ``timings`` (optional) receives seconds spent in plan / startup / graph / dataset.
    ``batch`` = items per Dask task (None: chosen per stage by ``auto_batch``)."""
    timings = {} if timings is None else timings
    clock = time.perf_counter
    for s in list(stages or []) + list(force):
        if s not in config.stage_names:
            raise PipelineError(f"unknown stage {s!r} (stages in {config.path.name}: {', '.join(config.stage_names)})")
    if dry_run:
        return _dry_run(config, stages=stages, force=force, remote=remote, out=out, verify=verify)
    check_output_dirs(config)
    with work_lock(config.work_dir), contextlib.ExitStack() as stack:
        cluster = _Cluster(scheduler, workers, out, [config.stage_module_name(s) for s in config.stage_names],
                           timings)
        stack.callback(cluster.close)
        if start_cluster_early(config, scheduler, remote, force):
            cluster.start()
        n_tmp = clean_stale_tmp(config.work_dir)
        if n_tmp:
            out(f"removed {n_tmp} temporary files left by an interrupted run")
        from pipeline.shards import remove_leftovers
        gone = remove_leftovers(config.dataset_dir)
        if gone:
            out(f"removed {len(gone)} temporary dataset folder(s) left by an interrupted write: "
                + ", ".join(p.name for p in gone[:3]) + (" ..." if len(gone) > 3 else ""))
        if config.drives_to_simulate():
            t0 = clock()
            n_bad = simulate_drives(config, cluster.get(), progress=progress, out=out)
            timings["simulate"] = clock() - t0
            if n_bad:
                return 1
        t0 = clock()
        plan = build_plan(config, hash_progress=progress)
        fp = plan.dataset_fingerprint()
        timings["plan"] = clock() - t0
        whole = not stages or plan.last_stage in stages
        dataset_dir = config.dataset_dir
        if whole and not force:
            if _dataset_up_to_date(dataset_dir, fp, verify, out):
                out(f"dataset {fp} is up to date at {dataset_dir}; nothing to do")
                return 0
            if remote and config.remote.url and config.remote.reuse and _pull(config, fp, out):
                out(f"pulled dataset {fp} from {config.remote.url} instead of recomputing")
                return 0
        runs, blocked = select_runs(plan, stages=stages, force=force)
        if whole:
            check_free_space(plan)
        for line in describe_runs(plan, runs, blocked):
            out(line)
        if not runs:
            ex = None
            if cluster.started:                         # started early: write the shards there
                with contextlib.suppress(PipelineError):   # (a bad --workers: in this process)
                    ex = cluster.get()
            return _finish(plan, fp, {}, blocked, whole, stages, shards, progress, out, timings,
                           _map_of(ex), cluster.release)
        ex = cluster.get()
        graph, keys, members = build_graph(plan, runs, pin_threads=scheduler != "synchronous",
                                           batch=batch, n_workers=ex.n_workers)
        rec = _Recorder(plan, members, progress)
        t0 = clock()
        try:
            ex.execute(graph, keys, rec)
        finally:
            stack.callback(rec.close_later().join)
            timings["graph"] = clock() - t0
            timings["n_workers"] = ex.n_workers
            timings["task_s"] = sum(r.get("duration_s", 0.0) for r in rec.results.values())
        # the shards are written by the workers too, while they are still up
        return _finish(plan, fp, rec.results, blocked, whole, stages, shards, progress, out, timings,
                       _map_of(ex), cluster.release)


def _map_of(ex: Any) -> Callable[[Callable, list], list] | None:
    """The executor's parallel map for writing shards (None: write them in this process)."""
    return ex.map if ex is not None and ex.n_workers > 1 else None


def _pull(config: Config, fp: str, out: Callable[[str], None]) -> bool:
    """``remote.reuse``: pull dataset ``fp`` if the shared location has it. A shared copy that
    fails its checks is reported by name and the dataset computed locally (the shared copy is
    left as it is: ``run`` never writes to the shared location)."""
    from pipeline.errors import FormatError
    from pipeline.sharing import pull_if_available
    try:
        return pull_if_available(config.remote.url, fp, config.dataset_dir)
    except FormatError as err:
        first = str(err).splitlines()[0]
        out(f"warning: the shared dataset {fp} at {config.remote.url} is damaged ({first}); computing "
            f"it locally (the shared copy is left as it is: push a good one to replace it)")
        return False


def _finish(plan: Plan, fp: str, results: dict, blocked: list[PlannedItem], whole: bool, stages,
            shards: str | ModuleType, progress: bool, out, timings: dict, map_fn,
            release: Callable[[], None] = lambda: None) -> int:
    """After the graph: report failures, or write and verify the dataset (``release`` is called
    once the executor has no more work: after the shards are written)."""
    failures = [r for r in results.values() if r["status"] != "done"]
    if failures or blocked:
        _print_failures(plan, failures, blocked, out)
        return 1
    if not whole:
        out(f"stages {', '.join(stages)} done; the dataset is written when {plan.last_stage} runs")
        return 0
    t0 = time.perf_counter()
    rc = _write_dataset(plan, fp, _shards_module(shards), progress, out, map_fn, release)
    timings["dataset"] = time.perf_counter() - t0
    return rc


def _dry_run(config: Config, *, stages, force, remote, out, verify: bool = False) -> int:
    if config.drives_to_simulate():
        for line in describe_drives(config, verb="would be simulated first"):
            out(line)
        out("the stages are planned once those drives exist")
        return 0
    plan = build_plan(config)
    fp = plan.dataset_fingerprint()
    whole = not stages or plan.last_stage in stages
    if whole and not force:
        if _dataset_up_to_date(config.dataset_dir, fp, verify, out):
            out(f"dataset {fp} is up to date at {config.dataset_dir}; nothing would run")
            return 0
        if remote and config.remote.url and config.remote.reuse:
            out(f"would first try to pull dataset {fp} from {config.remote.url}")
    runs, blocked = select_runs(plan, stages=stages, force=force)
    for line in describe_runs(plan, runs, blocked, verb="would run"):
        out(line)
    if whole:
        out(f"then write dataset {fp} to {config.dataset_dir}")
    return 0


def _print_failures(plan: Plan, failures: list[dict], blocked: list[PlannedItem], out) -> None:
    by_stage = Counter((r["stage"], r["status"]) for r in failures)
    out("FAILED: " + ", ".join(f"{s}: {n} {st}" for (s, st), n in sorted(by_stage.items())) if failures else
        "not finished:")
    for r in [r for r in failures if r["status"] == "failed"][:MAX_FAILURES_SHOWN]:
        out(f"  {r['stage']} {r['key']}: {r['error']}")
    n_failed = sum(1 for r in failures if r["status"] == "failed")
    if n_failed > MAX_FAILURES_SHOWN:
        out(f"  ... and {n_failed - MAX_FAILURES_SHOWN} more (python -m pipeline status)")
    if blocked:
        out(f"  {len(blocked)} items blocked: their upstream is not done and its stage was not selected")
    out("tracebacks are in the stage manifests (<work>/<stage>.manifest.jsonl); "
        "the next run retries only the failed and skipped items")


def _write_dataset(plan: Plan, fp: str, shards: ModuleType, progress: bool, out, map_fn=None,
                   release: Callable[[], None] = lambda: None) -> int:
    cfg = plan.config
    last = sorted(plan.items[plan.last_stage], key=lambda pi: pi.key)
    out_dir = cfg.dataset_dir
    check_free_space(plan)                       # every output is there now: the full estimate
    s = cfg.shards
    manifest = shards.write_dataset([pi.output for pi in last], out_dir, name=cfg.dataset.name, fingerprint=fp,
                                    config=cfg.raw, samples_per_shard=s.samples_per_shard,
                                    compression=s.compression, compression_level=s.compression_level,
                                    progress=progress, map_fn=map_fn, warn=out)
    release()                                    # the cluster closes while this process verifies
    problems = shards.verify_dataset(out_dir)
    if problems:
        out(f"dataset at {out_dir} FAILED verification:")
        for p in problems[:10]:
            out(f"  {p}")
        return 1
    splits = manifest.get("splits", {})
    out(f"dataset {fp} written to {out_dir}: " + ", ".join(f"{k} {v}" for k, v in splits.items()) + " samples, "
        f"{len(manifest.get('shards', []))} shards, verified")
    if not sum(splits.values()):
        out(f"warning: the dataset has no samples: every {plan.last_stage} output fell in split 'none' "
            "(a short drive inside the split padding? see stages.stack.split_region_m / split_padding_m)")
    names = manifest.get("class_names") or []
    totals = [0] * len(names)
    for sh in manifest.get("shards", []):
        for i, n in enumerate(sh.get("class_pixels", [])[:len(totals)]):
            totals[i] += int(n)
    whole = sum(totals) or 1
    if names:
        out("pixels per class: " + ", ".join(f"{n} {c} ({100 * c / whole:.1f}%)" for n, c in zip(names, totals)))
    return 0
