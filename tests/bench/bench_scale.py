"""Planning and submitting at scale (issue 16): the four scale toy stages (tests/toy_stages/
scale.py: the real stages' items per radar scan and fan-in, trivial work) on a LocalCluster.

Per tree (this one, and RSS_BENCH_SCALE_BASELINE=<tree> beside it, in the same loop):

- a fresh run of RSS_BENCH_SCALE_ITEMS items (default 200,000; 3,000,000 is the whole
  Oxford Radar RobotCar release) in drives of RSS_BENCH_SCALE_SEQ_SCANS radar scans (2,000;
  the release's drives are ~8,000), with a shards module that writes only a manifest: wall
  time end to end (the whole client process: imports, cluster start, planning, every task,
  the records), planning s, client peak RSS (the client process only, not the workers), time
  from the process start to the first task start (the earliest start a task recorded);
- the no-op Dask baseline: the same number of tasks (items / 8: the engine packs up to 8
  items a task) of a function that does nothing, mapped straight onto the same kind of
  LocalCluster and gathered as they complete, wall time from the cluster start to the end;
  the engine's overhead per item = (engine wall - baseline wall) / items;
- the same tasks and dependencies as the engine's graph of those items, with no-op functions
  (one graph; planning left out): what Dask itself costs for that shape;
- resume: the same run killed (SIGKILL, with its workers) once half the items are recorded,
  then run again: how many items the second run runs, and its wall time.

RSS_BENCH_SCALE_WORKERS (2) workers, RSS_BENCH_SCALE_REPEATS (1) rounds, medians;
RSS_BENCH_SCALE_RESUME=0 leaves the kill and resume out.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(REPO))

from common import Row  # noqa: E402

ITEMS = int(os.environ.get("RSS_BENCH_SCALE_ITEMS", 200_000))
SEQ_SCANS = int(os.environ.get("RSS_BENCH_SCALE_SEQ_SCANS", 2000))
WORKERS = int(os.environ.get("RSS_BENCH_SCALE_WORKERS", 2))
REPEATS = int(os.environ.get("RSS_BENCH_SCALE_REPEATS", 1))
RESUME = os.environ.get("RSS_BENCH_SCALE_RESUME", "1") != "0"
ITEMS_PER_TASK = 8

RUNNER = r"""
import json, sys, time
t_start = time.time()
from pipeline.config import load_config
from pipeline.engine.runner import run_pipeline
from tests.toy_stages import null_shards
lines, timings = [], {}
rc = run_pipeline(load_config(sys.argv[1]), scheduler="local", workers=int(sys.argv[2]), progress=False,
                  remote=False, shards=null_shards, out=lines.append, timings=timings)
import pipeline
print(json.dumps({"rc": rc, "t_start": t_start, "wall": time.time() - t_start, "lines": lines, "pipeline": pipeline.__file__,
                  "timings": {k: v for k, v in timings.items() if isinstance(v, (int, float))}}))
"""

NOOP = r"""
import json, logging, sys, time
t0 = time.time()
from distributed import Client, LocalCluster, as_completed

def noop(i):
    return i

with LocalCluster(n_workers=int(sys.argv[2]), threads_per_worker=1, processes=True, dashboard_address=":0",
                  silence_logs=logging.CRITICAL) as cl, Client(cl) as client:
    futures = client.map(noop, range(int(sys.argv[1])), pure=False)
    for batch in as_completed(futures).batches():
        client.gather(batch)
    del futures
print(json.dumps({"wall": time.time() - t0}))
"""


SHAPE = r"""
import json, logging, sys, time
from distributed import Client, LocalCluster, as_completed
from pipeline.config import load_config
from pipeline.engine.graph import build_graph
from pipeline.engine.plan import build_plan, select_runs

def noop(*deps):
    return []

def main():
    plan = build_plan(load_config(sys.argv[1]))
    runs, _ = select_runs(plan, force=tuple(plan.stages))
    graph, keys, _ = build_graph(plan, runs, batch=None, n_workers=int(sys.argv[2]))
    shape = {k: (noop, *task[3]) for k, task in graph.items()}     # the same tasks and edges, no work
    t0 = time.time()
    with LocalCluster(n_workers=int(sys.argv[2]), threads_per_worker=1, processes=True, dashboard_address=":0",
                      silence_logs=logging.CRITICAL) as cl, Client(cl) as client:
        futures = client.get(shape, keys, sync=False)
        for batch in as_completed(futures).batches():
            client.gather(batch)
        del futures
    print(json.dumps({"wall": time.time() - t0, "tasks": len(keys)}))

if __name__ == "__main__":
    main()
"""


def child_env(tree: Path, tmp: Path) -> dict:
    """PYTHONPATH for a child running ``tree``'s engine with this tree's toy stages (a tree
    without tests/toy_stages/scale*.py still runs them: they come first, by a symlink)."""
    shim = tmp / "shim"
    if not (shim / "tests" / "toy_stages").exists():
        (shim / "tests").mkdir(parents=True, exist_ok=True)
        (shim / "tests" / "toy_stages").symlink_to(REPO / "tests" / "toy_stages")
    return dict(os.environ, PYTHONPATH=f"{shim}{os.pathsep}{tree}")


def spawn(code: str, args: list[str], env: dict, cwd: Path) -> subprocess.Popen:
    """``code`` in a child of its own process group (killpg ends it and its workers); ``-P``
    and ``cwd``: its ``pipeline`` is the tree's on PYTHONPATH, not this one's."""
    return subprocess.Popen([sys.executable, "-P", "-c", code, *args], cwd=cwd, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True)


def run_child(code: str, args: list[str], env: dict, cwd: Path) -> tuple[dict, float]:
    """Run a child to its end: (the JSON it printed last, its peak RSS in MB)."""
    proc = spawn(code, args, env, cwd)
    _, status, usage = os.wait4(proc.pid, 0)
    out, err = proc.stdout.read(), proc.stderr.read()
    rc = os.waitstatus_to_exitcode(status)
    proc.returncode = rc
    if rc != 0:
        raise RuntimeError(f"bench child failed ({rc}):\n{err.decode(errors='replace')[-3000:]}")
    return json.loads(out.decode().strip().splitlines()[-1]), usage.ru_maxrss / 1024


def manifest_lines(work: Path) -> int:
    n = 0
    for p in work.glob("*.manifest.jsonl") if work.is_dir() else []:
        try:
            with open(p, "rb") as f:
                n += sum(chunk.count(b"\n") for chunk in iter(lambda: f.read(1 << 20), b""))
        except FileNotFoundError:
            pass
    return n


def first_task_start(work: Path) -> float:
    """The earliest start time a task recorded (the scale stages' ``info.t``)."""
    best = float("inf")
    pat = re.compile(rb'"info":\{"t":([0-9.]+)')
    for p in work.glob("*.manifest.jsonl"):
        with open(p, "rb") as f:
            for line in f:
                m = pat.search(line)
                if m:
                    best = min(best, float(m.group(1)))
    return best


def items_to_run(lines: list[str]) -> tuple[int, int]:
    """(items to run, items planned) from run's "<stage>: N of M items to run" lines."""
    runs = [tuple(map(int, m.groups())) for line in lines if (m := re.match(r"^\w+: (\d+) of (\d+) items to run",
                                                                          line))]
    return sum(r for r, _ in runs), sum(t for _, t in runs)


def fresh_run(tree: Path, tmp: Path, n_scans: int) -> dict:
    from tests.toy_stages.scale import make_scale_project

    root = tmp / "fresh"
    shutil.rmtree(root, ignore_errors=True)
    cfg = make_scale_project(root, n_scans, SEQ_SCANS)
    res, rss = run_child(RUNNER, [str(cfg), str(WORKERS)], child_env(tree, tmp), tree)
    assert res["rc"] == 0, res["lines"][-10:]
    assert Path(res["pipeline"]).resolve().is_relative_to(tree.resolve()), (res["pipeline"], tree)
    todo, total = items_to_run(res["lines"])
    first = first_task_start(root / "work") - res["t_start"]
    return {"wall": res["wall"], "rss": rss, "first": first, "items": total, "plan": res["timings"].get("plan"),
            "ran": todo}


def killed_and_resumed(tree: Path, tmp: Path, n_scans: int, total: int) -> dict:
    """Kill a fresh run once half its items are recorded; then the resumed run's figures."""
    from tests.toy_stages.scale import make_scale_project

    root = tmp / "resume"
    shutil.rmtree(root, ignore_errors=True)
    cfg = make_scale_project(root, n_scans, SEQ_SCANS)
    env = child_env(tree, tmp)
    proc = spawn(RUNNER, [str(cfg), str(WORKERS)], env, tree)
    while proc.poll() is None and manifest_lines(root / "work") < total // 2:
        time.sleep(0.2)
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done_at_kill = manifest_lines(root / "work")
    time.sleep(1.0)
    res, rss = run_child(RUNNER, [str(cfg), str(WORKERS)], env, tree)
    assert res["rc"] == 0, res["lines"][-10:]
    todo, planned = items_to_run(res["lines"])
    return {"wall": res["wall"], "rss": rss, "ran": todo, "planned": planned, "at_kill": done_at_kill}


def noop_baseline(tmp: Path, n_tasks: int) -> float:
    res, _ = run_child(NOOP, [str(n_tasks), str(WORKERS)], child_env(REPO, tmp), REPO)
    return res["wall"]


def shape_baseline(tmp: Path) -> float:
    """No-op tasks in the graph this tree's engine makes of the fresh run's items (the same
    tasks and dependencies, one graph), on the same kind of LocalCluster: Dask's own cost of
    the shape, planning left out."""
    script = tmp / "shape.py"
    script.write_text(SHAPE)
    env = child_env(REPO, tmp)
    proc = subprocess.run([sys.executable, "-P", str(script), str(tmp / "fresh" / "stages.yaml"), str(WORKERS)],
                          cwd=REPO, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"shape baseline failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])["wall"]


def run() -> list[Row]:
    from tests.toy_stages.scale import scans_for

    baseline = os.environ.get("RSS_BENCH_SCALE_BASELINE")
    trees = {"now": REPO} | ({"before": Path(baseline).resolve()} if baseline else {})
    n_scans = scans_for(ITEMS)
    res: dict[str, list[dict]] = {t: [] for t in trees}
    resumed: dict[str, list[dict]] = {t: [] for t in trees}
    noop: list[float] = []
    shape: list[float] = []
    with tempfile.TemporaryDirectory(prefix="bench-scale-") as tmp:
        tmp = Path(tmp)
        for _ in range(REPEATS):
            for t, tree in trees.items():
                print(f"bench_scale: {t}: fresh run of ~{ITEMS:,} items", file=sys.stderr, flush=True)
                res[t].append(fresh_run(tree, tmp, n_scans))
                items = res[t][-1]["items"]
                if RESUME:
                    print(f"bench_scale: {t}: kill at 50 % and resume", file=sys.stderr, flush=True)
                    resumed[t].append(killed_and_resumed(tree, tmp, n_scans, items))
            noop.append(noop_baseline(tmp, -(-items // ITEMS_PER_TASK)))
            shape.append(shape_baseline(tmp))
    return rows(res, resumed, noop, shape, items)


def rows(res: dict, resumed: dict, noop: list[float], shape: list[float], items: int) -> list[Row]:
    med = {t: {k: statistics.median(r[k] for r in runs) for k in ("wall", "rss", "first", "plan")}
           for t, runs in res.items() if all(r.get("plan") is not None for r in runs)}
    noop_s = statistics.median(noop)
    base = "before" if "before" in med else None
    out = []

    def row(case: str, key: str, unit: str, scale: float = 1.0, target: str = "") -> None:
        b = med[base][key] * scale if base else None
        out.append(Row("scale", f"{case} ({items:,} items)", med["now"][key] * scale, unit,
                       "before tree" if base else None, b, target))

    row("planning", "plan", "s")
    row("client peak RSS", "rss", "MB", target="<= 4 GB at 3 M items")
    row("process start -> first task start", "first", "s", target="<= 30 s at 3 M items")
    row("end to end, LocalCluster", "wall", "s")
    out.append(Row("scale", f"no-op Dask baseline, {-(-items // ITEMS_PER_TASK):,} tasks (items / 8)", noop_s, "s"))
    shape_s = statistics.median(shape)
    out.append(Row("scale", "no-op tasks in the engine's graph shape (same tasks and edges, one graph)", shape_s, "s"))
    for t in med:
        out.append(Row("scale", f"engine overhead/item beyond the no-op baseline ({t} tree)",
                       (med[t]["wall"] - noop_s) / items * 1e3, "ms/item", target="<= 1 ms/item"))
        out.append(Row("scale", f"engine overhead/item beyond the no-op graph of its shape ({t} tree)",
                       (med[t]["wall"] - shape_s) / items * 1e3, "ms/item"))
    for t, runs in resumed.items():
        if not runs:
            continue
        ran = statistics.median(r["ran"] for r in runs)
        at_kill = statistics.median(r["at_kill"] for r in runs)
        out.append(Row("scale", f"resume after a kill at {at_kill / items:.0%}: items run again ({t} tree)", ran,
                       "items", "items left at the kill", items - at_kill))
        out.append(Row("scale", f"resume after a kill: wall ({t} tree)", statistics.median(r["wall"] for r in runs),
                       "s"))
    return out


if __name__ == "__main__":
    for r in run():
        print(r)
