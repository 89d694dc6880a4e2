"""Client side of a run: every task result becomes a stage-manifest record and a step of its
stage's progress bar."""

from __future__ import annotations

from collections import Counter
from typing import Any

from pipeline.engine.cluster import Background
from pipeline.engine.manifest import StageManifest, utc_now
from pipeline.engine.plan import Plan, PlannedItem


class Recorder:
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

    def close_later(self) -> "Background":
        """``close``, compacting in a background thread (join it before the run returns): the
        client has nothing else to do while the workers write the shards."""
        for bar in self.bars.values():
            bar.close()
        stages = {s for s, _ in self.results}
        touched = [m for s, m in self.manifests.items() if s in stages]
        for m in self.manifests.values():
            m.close()
        return Background(lambda: [m.compact() for m in touched], "rss-compact-manifests")
