"""Engine benchmarks on toy stages (tests/toy_stages):

- overhead per item: 2000 trivial items through the graph on a LocalCluster;
  (graph wall - ideal) / items, ideal = sum of the items' own run() time / workers.
  Cluster start-up (a fixed cost per run) is reported on its own row.
- speed-up from 1 to 2 workers on a CPU-bound toy stage (graph wall time, medians).

`python tests/bench/run.py engine`; BENCH_ENGINE_ITEMS / BENCH_ENGINE_WORKERS override sizes.
"""

from __future__ import annotations

import logging
import os
import statistics
import sys
import tempfile
from pathlib import Path

import yaml

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO))

from common import Row  # noqa: E402

from pipeline.config import load_config  # noqa: E402
from pipeline.engine.runner import run_pipeline  # noqa: E402
from tests.toy_stages.project import make_project  # noqa: E402
from tests.toy_stages.source import burn  # noqa: E402
from pipeline.engine.tasks import run_batch  # noqa: E402

N_TRIVIAL = int(os.environ.get("BENCH_ENGINE_ITEMS", 2000))
N_CPU_ITEMS = 24
BURN_ITERS = 400_000          # ~20-40 ms of pure Python per item
REPEAT = 3
BATCH = 8                     # items per task for the --batch row


def _project(root: Path, n: int, **source) -> Path:
    cfg = make_project(root, n_items=n, sequences=("bench",), stages={"source": source})
    return cfg


def _run(cfg: Path, *, workers: int | None, scheduler: str = "local", force: bool = False, batch: int = 1) -> dict:
    timings: dict = {}
    rc = run_pipeline(load_config(cfg), stages=["source"], force=("source",) if force else (),
                      scheduler=scheduler, workers=workers, progress=False, out=lambda s: None, timings=timings,
                      batch=batch)
    assert rc == 0
    return timings


def engine_code_ms() -> tuple[float, float]:
    """(engine code per item, run() per item) in this process, no scheduler: the wrapper that
    writes to a temporary name, checksums and renames, plus the client's manifest record."""
    import time

    from pipeline.engine.plan import build_plan, select_runs
    from pipeline.engine.graph import build_graph
    from pipeline.engine.recorder import Recorder

    with tempfile.TemporaryDirectory() as tmp:
        cfg = load_config(_project(Path(tmp), N_TRIVIAL, size=1))
        plan = build_plan(cfg)
        runs, _ = select_runs(plan, stages=["source"])
        graph, keys, members = build_graph(plan, runs)
        spec = graph[keys[0]][1]
        rec = Recorder(plan.work, plan.stages, members, progress=False)
        t0 = time.perf_counter()
        results = []
        for k in keys:
            r = run_batch(spec, graph[k][2], [])
            rec(k, r)
            results += r
        wall = time.perf_counter() - t0
        rec.close()
    run_s = sum(r["duration_s"] for r in results)
    return (wall - run_s) / N_TRIVIAL * 1e3, run_s / N_TRIVIAL * 1e3


def overhead_rows(workers: int) -> list[Row]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cfg = _project(Path(tmp), N_TRIVIAL, size=1)
        per_item, startup, plan = [], [], []
        for i in range(REPEAT):
            t = _run(cfg, workers=workers, force=i > 0)
            ideal = t["task_s"] / t["n_workers"]
            per_item.append((t["graph"] - ideal) / N_TRIVIAL * 1e3)
            startup.append(t["startup"])
            plan.append(t["plan"] / N_TRIVIAL * 1e3)
        batched = []
        for _ in range(REPEAT):
            t = _run(cfg, workers=workers, force=True, batch=BATCH)
            batched.append((t["graph"] - t["task_s"] / t["n_workers"]) / N_TRIVIAL * 1e3)
        sync = []
        for _ in range(REPEAT):
            t = _run(cfg, workers=None, scheduler="synchronous", force=True)
            sync.append((t["graph"] - t["task_s"]) / N_TRIVIAL * 1e3)
        ideal_ms = t["task_s"] / N_TRIVIAL * 1e3
    rows.append(Row("engine", f"overhead/item, LocalCluster {workers} workers, {N_TRIVIAL} trivial items",
                    statistics.median(per_item), "ms/item", "run() itself", ideal_ms, "<= 5 ms/item"))
    rows.append(Row("engine", f"overhead/item, LocalCluster {workers} workers, --batch {BATCH}",
                    statistics.median(batched), "ms/item", "run() itself", ideal_ms, "<= 5 ms/item"))
    rows.append(Row("engine", "bare dask: no-op task through LocalCluster (baseline)", bare_dask_ms(workers),
                    "ms/task"))
    code, run_ms = engine_code_ms()
    rows.append(Row("engine", "engine code/item (tmp write, checksum, rename, manifest), no scheduler", code,
                    "ms/item", "run() itself", run_ms))
    rows.append(Row("engine", f"overhead/item, synchronous, {N_TRIVIAL} trivial items",
                    statistics.median(sync), "ms/item", "run() itself", ideal_ms))
    rows.append(Row("engine", f"planning (plan + fingerprints + manifest read), {N_TRIVIAL} items",
                    statistics.median(plan), "ms/item"))
    rows.append(Row("engine", f"LocalCluster start-up, {workers} workers", statistics.median(startup), "s"))
    return rows


def _bare_pool_wall(workers: int) -> float:
    """The same CPU work in a bare multiprocessing pool: what this machine allows right now."""
    import multiprocessing as mp
    import time

    with mp.get_context("spawn").Pool(workers) as pool:
        pool.map(burn, [1000] * workers)  # start-up out of the timing
        t0 = time.perf_counter()
        pool.map(burn, [BURN_ITERS] * N_CPU_ITEMS, chunksize=1)
        return time.perf_counter() - t0


def _noop(spec, i, deps):
    return {"status": "done", "i": i}


def bare_dask_ms(workers: int) -> float:
    """Baseline: a bare dict graph of no-op tasks (same shape: one shared node + one task per
    item) through the same kind of LocalCluster and as_completed loop."""
    import time

    from distributed import Client, LocalCluster, as_completed

    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0",
                      silence_logs=logging.CRITICAL) as cl, \
            Client(cl) as client:
        out = []
        for rep in range(REPEAT):
            graph = {"spec": {"shared": 1}}
            keys = [f"noop-{rep}-{i}" for i in range(N_TRIVIAL)]
            graph.update({k: (_noop, "spec", i, []) for i, k in enumerate(keys)})
            t0 = time.perf_counter()
            futures = client.get(graph, keys, sync=False)
            for batch in as_completed(futures).batches():
                client.gather(batch)
            out.append((time.perf_counter() - t0) / N_TRIVIAL * 1e3)
            del futures
    return statistics.median(out)


def speedup_rows() -> list[Row]:
    walls: dict[int, list[float]] = {1: [], 2: []}
    bare: dict[int, list[float]] = {1: [], 2: []}
    with tempfile.TemporaryDirectory() as tmp:
        cfg = _project(Path(tmp), N_CPU_ITEMS, burn_iters=BURN_ITERS)
        for i in range(REPEAT):
            for w in (1, 2):
                walls[w].append(_run(cfg, workers=w, force=True)["graph"])
                bare[w].append(_bare_pool_wall(w))
    w1, w2 = statistics.median(walls[1]), statistics.median(walls[2])
    b1, b2 = statistics.median(bare[1]), statistics.median(bare[2])
    return [Row("engine", f"CPU-bound toy stage, {N_CPU_ITEMS} items, 2 workers", w2, "s", "1 worker", w1),
            Row("engine", "speed-up 1 -> 2 workers (engine)", w1 / w2, "x", "bare multiprocessing pool", b1 / b2,
                target=">= 1.7x")]


def run() -> list[Row]:
    workers = int(os.environ.get("BENCH_ENGINE_WORKERS", 2))
    return overhead_rows(workers) + speedup_rows()


if __name__ == "__main__":
    for r in run():
        print(r)
