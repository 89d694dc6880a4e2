"""Client side of a run: every task result becomes a stage-manifest record (appended at once,
so a killed run resumes with what is left) and a step of its stage's progress bar; and which
items are still running, in which task, or ended without their output (what the graphs of
later chunks need to know: ``running``, ``failed``). Keeps no record of an item done, so
its memory does not grow with the run."""

from __future__ import annotations

import time
from collections import Counter
from typing import Any, Callable

from pipeline.engine.cluster import Background
from pipeline.engine.items import PlannedItem
from pipeline.engine.manifest import StageManifest, utc_now


class Recorder:
    """Turns task results into manifest records and progress; ``expect`` the tasks of each
    chunk before it is submitted."""

    def __init__(self, work: Any, stages: list[str], members: dict[str, list[PlannedItem]] | None = None,
                 progress: bool = False, on_done: dict[str, Callable[[str], None]] | None = None):
        self.work = work
        self.stages = list(stages)
        self.manifests: dict[str, StageManifest] = {}
        self.members: dict[str, list[PlannedItem]] = {}
        self.running: dict[tuple[str, str], str] = {}     # item -> task key, until its result is in
        self.failed: dict[tuple[str, str], dict] = {}     # item -> its stub result, not done
        self.failures: list[dict] = []
        self.n_done = 0
        self.task_s = 0.0
        self.touched: set[str] = set()
        self.progress = progress
        self.bars: dict[str, Any] = {}
        self.n_bad: Counter = Counter()
        self.first_result: float | None = None    # perf_counter() of the first result
        self.last_result: float | None = None     # and of the last
        self.on_done = dict(on_done or {})        # stage -> called with each key done, once recorded
        if members:
            self.expect(members)

    def expect(self, members: dict[str, list[PlannedItem]]) -> None:
        """The tasks of a chunk about to be submitted (task key -> its items)."""
        todo: Counter = Counter()
        for tk, items in members.items():
            self.members[tk] = items
            for pi in items:
                self.running[(pi.stage, pi.key)] = tk
                todo[pi.stage] += 1
        if self.progress:
            self._grow_bars(todo)

    def _grow_bars(self, todo: Counter) -> None:
        from tqdm import tqdm
        for s in self.stages:
            if not todo[s]:
                continue
            if s not in self.bars:
                self.bars[s] = tqdm(total=0, desc=f"{s:<12}", unit="item", position=len(self.bars), leave=True,
                                    dynamic_ncols=True)
            self.bars[s].total += todo[s]
            self.bars[s].refresh()

    def __call__(self, tk: str, results: Any) -> None:
        self.last_result = time.perf_counter()
        if self.first_result is None:
            self.first_result = self.last_result
        items = self.members.pop(tk)
        if isinstance(results, BaseException):  # the task itself died (worker lost, cancelled)
            results = [self._lost(pi, results) for pi in items]
        for pi, result in zip(items, results):
            self.running.pop((pi.stage, pi.key), None)
            self._record(pi, result)

    def _lost(self, pi: PlannedItem, err: BaseException) -> dict:
        up = [d for d in pi.item.deps if d in self.failed]
        if up:
            return {"status": "skipped", "error": f"upstream failed: {up[0][0]}/{up[0][1]}", "duration_s": 0.0}
        return {"status": "failed", "error": f"task lost: {type(err).__name__}: {err}", "duration_s": 0.0}

    def _record(self, pi: PlannedItem, result: dict) -> None:
        rec = {"key": pi.key, "stage": pi.stage, "status": result["status"], "fingerprint": pi.fingerprint,
               "parts": pi.parts}
        if result["status"] == "done":
            rec |= {"output": pi.rel_output, "blake2b": result["blake2b"], "bytes": result["bytes"]}
            self.n_done += 1
        else:
            rec |= {"error": result.get("error", ""), "traceback": result.get("traceback", "")}
            self.n_bad[pi.stage] += 1
            self.failed[(pi.stage, pi.key)] = {"stage": pi.stage, "key": pi.key, "status": result["status"]}
        rec |= {"duration_s": result.get("duration_s", 0.0), "info": result.get("info", {}), "time": utc_now()}
        self.task_s += rec["duration_s"] or 0.0
        if pi.stage not in self.manifests:
            self.manifests[pi.stage] = StageManifest(self.work, pi.stage)
        self.manifests[pi.stage].append(rec)
        self.touched.add(pi.stage)
        if result["status"] != "done":
            self.failures.append({k: rec[k] for k in ("key", "stage", "status", "error")})
        elif pi.stage in self.on_done:
            self.on_done[pi.stage](pi.key)
        bar = self.bars.get(pi.stage)
        if bar is not None:
            bar.update()
            if self.n_bad[pi.stage]:
                bar.set_postfix_str(f"{self.n_bad[pi.stage]} failed", refresh=False)

    def close(self) -> None:
        """Close the bars and manifests and compact the manifests this run appended to."""
        self.close_later().join()

    def close_later(self) -> "Background":
        """``close``, compacting in a background thread (join it before the run returns): the
        client has nothing else to do while the workers write the shards."""
        for bar in self.bars.values():
            bar.close()
        touched = [m for s, m in self.manifests.items() if s in self.touched]
        for m in self.manifests.values():
            m.close()
        return Background(lambda: [m.compact() for m in touched], "rss-compact-manifests")
