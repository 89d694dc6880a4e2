"""Where the graph runs: in-process (``synchronous``), a fresh ``distributed.LocalCluster``
(``local``: one single-threaded worker process per core) or an existing cluster
(``tcp://host:port``). ``dask.distributed`` is imported only for the latter two."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import uuid
from typing import Any, Callable, Iterator, Protocol

from pipeline.engine.tasks import THREAD_ENV, pin_threads, warm_imports
from pipeline.errors import PipelineError

OnResult = Callable[[str, Any], None]
# build(chunk, ref) -> (graph, task keys): called just before the chunk is submitted; ``ref(task
# key)`` is what stands in the graph for a task of an earlier chunk that is still running
Build = Callable[[Any, Callable[[str], Any]], tuple[dict, list[str]]]
# Tasks beside the graph (the dataset's shards, ``shard_stream.ShardStream``): ``take()`` gives
# (name, fn, arg) of those to submit now (asked after each batch of results), ``put(name,
# result or the exception it ended with)`` takes each one's result; they do not count
# against ``max_tasks`` and go before the graph's waiting tasks (each is a shard's worth of
# samples the dataset's end waits for).
SIDE_PRIORITY = 1


class Side(Protocol):
    def take(self) -> list[tuple[str, Callable, Any]]: ...

    def put(self, name: str, result: Any) -> None: ...

# glibc malloc settings for our own worker processes, set before they start (pre-spawn). Dask's
# default, MALLOC_TRIM_THRESHOLD_=65536, hands freed memory straight back to the kernel and also
# freezes the mmap threshold at 128 KiB, so every large numpy array is a fresh mmap that
# page-faults on first touch: on the default drive that was 21.7M minor faults and 41 s of
# kernel time in a 73 s run. Keeping up to 1 GiB of freed heap and serving arrays below 32 MiB
# from it gave 167k faults, 8 s of kernel time and a 53 s run (workers stay far under 2 GB).
MALLOC_ENV = {"MALLOC_TRIM_THRESHOLD_": str(1 << 30), "MALLOC_MMAP_THRESHOLD_": str(32 << 20)}


# Local worker processes are forked from one fork server that imported these once (1.1 s of
# imports, distributed's 0.5 s of it) and loaded numba's registries (``numba_warm``, 0.56 s),
# instead of each spawned worker doing both anew: on the default drive two workers were ready
# with their imports after 1.6-1.8 s, now 1.2 s, and one worker's share of that CPU is saved.
# Only what starts no thread on import (pyarrow's allocator does) and reads no setting of ours:
# the project's own modules are imported after the fork, under this process's environment
# (``open_executor``).
FORK_SERVER_PRELOAD = ("distributed", "numpy", "numba", "cv2", "h5py", "pipeline.engine.numba_warm")


def _preload_fork_server() -> None:
    """Name ``FORK_SERVER_PRELOAD`` for the fork server distributed's context will start (it
    sets its own list once; where a server already runs, its imports stay as they are)."""
    import distributed.utils

    distributed.utils.get_mp_context().set_forkserver_preload(list(FORK_SERVER_PRELOAD))


class SyncExecutor:
    """Runs the graph in this process with dask's synchronous scheduler (debugging, tests)."""

    name = "synchronous"
    n_workers = 1
    max_in_flight = 0           # the most tasks submitted and not yet reported (``stream``)

    def execute(self, graph: dict, keys: list[str], on_result: OnResult) -> None:
        from dask.callbacks import Callback
        from dask.local import get_sync

        wanted = set(keys)

        class _Record(Callback):
            def _posttask(self, key, result, dsk, state, worker_id):
                if key in wanted:
                    on_result(key, result)

        with _Record():
            get_sync(graph, keys)

    def stream(self, chunks: Iterator[Any], build: Build, on_result: OnResult, max_tasks: int,
               side: Side | None = None) -> None:
        """Each chunk's graph in turn (an earlier chunk is over before the next is built);
        the ``side`` tasks ready before each chunk and after the last."""
        def no_ref(tk: str) -> Any:
            raise RuntimeError(f"task {tk} of an earlier chunk is still running")

        for chunk in chunks:
            _run_side(side)
            graph, keys = build(chunk, no_ref)
            self.max_in_flight = max(self.max_in_flight, len(keys))
            self.execute(graph, keys, on_result)
        _run_side(side)

    def warm(self, modules: list[str]) -> None:
        """Nothing to warm: this process imports the modules when it plans."""

    def each(self, fn: Callable, jobs: list, names: list[str] | None = None) -> Iterator[tuple[int, Any]]:
        """fn over independent jobs, in this process: (index, result or the exception raised)."""
        for i, job in enumerate(jobs):
            try:
                yield i, fn(job)
            except Exception as err:
                yield i, err


def _run_side(side: Side | None) -> None:
    """The ``side`` tasks ready now, and those they make ready, in this process."""
    while side is not None and (ready := side.take()):
        for name, fn, arg in ready:
            try:
                result = fn(arg)
            except Exception as err:
                result = err
            side.put(name, result)


def _fresh_token() -> str:
    """A suffix for this call's task keys: a cluster shared with other clients may hold older keys."""
    return uuid.uuid4().hex[:8]


class DistributedExecutor:
    """Submits the whole graph at once to a distributed client and reports results as they come."""

    def __init__(self, client: Any, name: str):
        self.client = client
        self.name = name
        self.n_workers = len(client.scheduler_info().get("workers", {})) or 1
        self.max_in_flight = 0      # the most tasks submitted and not yet reported (``stream``)

    def warm(self, modules: list[str]) -> None:
        """Start importing ``modules`` on every worker and return at once (see ``warm_imports``)."""
        self.client.run(warm_imports, list(modules), wait=False)

    def execute(self, graph: dict, keys: list[str], on_result: OnResult) -> None:
        from distributed import as_completed

        futures = self.client.get(graph, keys, sync=False)
        for batch in as_completed(futures, with_results=False).batches():
            done = [f for f in batch if f.status == "finished"]
            results = self.client.gather(done) if done else []
            for f, res in zip(done, results):
                on_result(f.key, res)
            for f in batch:
                if f.status != "finished":
                    on_result(f.key, f.exception())
        del futures

    def stream(self, chunks: Iterator[Any], build: Build, on_result: OnResult, max_tasks: int,
               side: Side | None = None) -> None:
        """Submit chunk after chunk (``build`` makes each graph just before), at most
        ``max_tasks`` tasks in the scheduler at once (a bigger chunk goes alone), and report
        results as they come. The next chunk is taken from ``chunks`` (planned) while the
        tasks already submitted run; a chunk's graph may hold earlier chunks' futures. The
        ``side`` tasks are submitted as they become ready, until all are over."""
        from distributed import as_completed

        live: dict[str, Any] = {}
        beside: dict[str, str] = {}         # side task key -> its name
        token = _fresh_token()
        done = as_completed(with_results=False)
        it = iter(chunks)
        nxt = next(it, None)
        while True:
            while nxt is not None and (not live or len(live) + nxt.n_tasks <= max_tasks):
                graph, keys = build(nxt, live.__getitem__)
                futures = self.client.get(graph, keys, sync=False)
                for f in futures:
                    live[f.key] = f
                done.update(futures)
                self.max_in_flight = max(self.max_in_flight, len(live))
                nxt = next(it, None)      # plans the next chunk while these run
            for name, fn, arg in side.take() if side is not None else ():
                f = self.client.submit(fn, arg, key=f"{name}-{token}", pure=False, priority=SIDE_PRIORITY)
                beside[f.key] = name
                done.add(f)
            if not live and not beside:   # (nothing live: every chunk was submitted)
                break
            batch = done.next_batch(block=True)
            finished = [f for f in batch if f.status == "finished"]
            results = self.client.gather(finished) if finished else []
            for f, res in zip(finished, results):
                self._report(f.key, res, beside, side, on_result)
            for f in batch:
                if f.status != "finished":
                    self._report(f.key, f.exception(), beside, side, on_result)
                live.pop(f.key, None)

    @staticmethod
    def _report(key: str, result: Any, beside: dict[str, str], side: Side | None, on_result: OnResult) -> None:
        """A task's result to ``on_result``, or a side task's to ``side``."""
        name = beside.pop(key, None)
        if name is None:
            on_result(key, result)
        else:
            side.put(name, result)

    def each(self, fn: Callable, jobs: list, names: list[str] | None = None) -> Iterator[tuple[int, Any]]:
        """fn over independent jobs on the workers (one task each, spread over them; ``names``
        key the tasks), as they finish: (index, result or the exception the task ended with)."""
        from distributed import as_completed

        token = _fresh_token()
        keys = [f"{n}-{token}" for n in names] if names else None
        futures = self.client.map(fn, jobs, pure=False, key=keys) if keys else \
            self.client.map(fn, jobs, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        for f in as_completed(futures):
            if f.status == "finished":
                yield index[f.key], f.result()
            else:
                yield index[f.key], f.exception()
        del futures

    def map(self, fn: Callable, jobs: list) -> list:
        """fn over jobs on the workers, results in order (independent jobs, e.g. shards)."""
        return self.client.gather(self.client.map(fn, jobs, pure=False))


def _make_plugin() -> Any:
    from distributed.diagnostics.plugin import WorkerPlugin

    class PinThreads(WorkerPlugin):
        """Every worker process: one BLAS/OpenCV/torch thread (the process is the unit of parallelism)."""

        name = "rss-pin-threads"

        def setup(self, worker: Any) -> None:
            pin_threads()

    return PinThreads()


def _make_fast_exit_plugin() -> Any:
    from distributed.diagnostics.plugin import WorkerPlugin

    class FastExit(WorkerPlugin):
        """Our own local worker processes hold nothing once they close: end the process at
        once instead of tearing down the interpreter (numpy, scipy, OpenCV, tornado), which
        took 1.3-1.8 s of every run's tail on a loaded 2-core machine (0.1 s with this)."""

        name = "rss-fast-exit"

        def teardown(self, worker: Any) -> None:
            for stream in (sys.stdout, sys.stderr):
                with contextlib.suppress(Exception):
                    stream.flush()
            os._exit(0)

    return FastExit()


def quiet_distributed_logs() -> None:
    """Run on each worker before shutdown: the scheduler closing first makes heartbeats fail."""
    logging.getLogger("distributed").setLevel(logging.CRITICAL)


def dashboard_line(client: Any) -> str:
    services = client.scheduler_info().get("services", {})
    if "dashboard" in services:
        return f"dask dashboard: {client.dashboard_link}"
    return f"dask dashboard: not served (install bokeh>=3.1 for {client.dashboard_link})"


@contextlib.contextmanager
def open_executor(scheduler: str = "local", workers: int | None = None,
                  out: Callable[[str], None] = print) -> Iterator[Any]:
    """A context manager giving an executor for ``scheduler`` (local | synchronous | tcp://...)."""
    if scheduler == "synchronous":
        yield SyncExecutor()
        return
    if scheduler != "local" and not scheduler.startswith(("tcp://", "tls://", "inproc://")):
        raise PipelineError(f"--scheduler: expected local | synchronous | tcp://host:port, got {scheduler!r}")
    from distributed import Client, LocalCluster

    cluster = None
    if scheduler == "local":
        n = int(workers or os.cpu_count() or 1)
        if n < 1:
            raise PipelineError(f"--workers: expected at least 1, got {n}")
        import dask.config

        spawn_env = dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}) or {})
        spawn_env.update(MALLOC_ENV)
        spawn_env.update(THREAD_ENV)           # before the fork server imports numpy's BLAS
        with dask.config.set({"distributed.nanny.pre-spawn-environ": spawn_env,
                              "distributed.worker.multiprocessing-method": "forkserver"}):
            _preload_fork_server()
            # a forked worker has the fork server's environment, fixed when it started: this
            # process's own (what a spawned worker would inherit) is set again in each worker
            # before it imports anything of ours (RSS_NUMBA, RSS_* switches...)
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                   dashboard_address=":0", silence_logs=logging.WARNING,
                                   env={**os.environ, **THREAD_ENV})
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError) as err:
            raise PipelineError(f"--scheduler {scheduler}: cannot connect: {err}") from None
        try:
            client.get_versions(check=True)
        except ValueError as err:
            client.close()
            raise PipelineError(f"--scheduler {scheduler}: package versions differ between this client and "
                                f"the cluster (install the same versions everywhere): {err}") from None
    try:
        client.register_plugin(_make_plugin())
        if cluster is not None:
            client.register_plugin(_make_fast_exit_plugin())
        out(dashboard_line(client))
        yield DistributedExecutor(client, scheduler if cluster is None else f"local ({len(cluster.workers)} workers)")
    finally:
        with contextlib.suppress(Exception):
            if cluster is not None:  # our own workers: their shutdown chatter is not news either
                client.run(quiet_distributed_logs)
        quiet = logging.getLogger("distributed")
        level = quiet.level
        quiet.setLevel(logging.CRITICAL)  # shutdown chatter (closed comms) is not news
        try:
            with contextlib.suppress(Exception):
                client.close()
            if cluster is not None:
                with contextlib.suppress(Exception):
                    cluster.close()
        finally:
            quiet.setLevel(level)
