"""The executor of a run, opened ahead of use in a background thread and closed in one once
no task is left (``Cluster``); whether to open it before planning (``start_cluster_early``)."""

from __future__ import annotations

import contextlib
import threading
import time
from typing import Any, Callable

from pipeline.config import Config


class Cluster:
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


class Background:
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
