"""Chunked, streamed submission (issue 16): the plan in pieces (one stage of one sequence at a time) gives
the same items and fingerprints as the whole plan; chunks are closed under "depends on"; a
run in many small chunks (several in the scheduler at once, bounded) gives the same outputs,
records and shards as one graph; failures cross chunk borders; a run killed between chunks
resumes with only the rest."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.config import load_config
from pipeline.engine.graph import split_chunks
from pipeline.engine.manifest import StageManifest
from pipeline.engine.plan import Planner, Selector, build_plan, plan_pieces
from pipeline.engine.runner import run_pipeline
from tests.test_engine_cluster import STAGES, assert_same_shards, checksums
from tests.toy_stages import fake_shards
from tests.toy_stages.project import make_project
from tests.toy_stages.scale import make_scale_project

REPO = Path(__file__).resolve().parents[1]


def run(root: Path, **kw) -> tuple[int, list[str], dict]:
    lines: list[str] = []
    timings: dict = {}
    kw.setdefault("scheduler", "synchronous")
    rc = run_pipeline(load_config(root / "stages.yaml"), progress=False, shards=fake_shards, out=lines.append,
                      timings=timings, **kw)
    return rc, lines, timings


def summary(root: Path) -> dict:
    """Per stage and key: status, output digest and error (paths of the project left out)."""
    return {s: {k: (r["status"], r.get("blake2b"), r.get("error", "").replace(str(root), "<root>"))
                for k, r in StageManifest(root / "work", s).load().items()} for s in STAGES}


@pytest.mark.parametrize("whole_last_stage", [False, True])
def test_planning_in_pieces_gives_the_whole_plan(tmp_path, whole_last_stage):
    stages = {"sample": {"module": "tests.toy_stages.sample_whole"}} if whole_last_stage else None
    make_project(tmp_path, n_items=5, sequences=("a", "b", "c"), stages=stages)
    cfg = load_config(tmp_path / "stages.yaml")
    whole = build_plan(cfg)
    pieces = list(plan_pieces(Planner(cfg)))
    per_sequence = 2 if whole_last_stage else 3          # a piece per sequence and stage
    assert len(pieces) == 3 * per_sequence + whole_last_stage
    assert [last for _, last, _ in pieces] == [False] * (len(pieces) - 1) + [True]
    assert [p.stages for p, *_ in pieces[:per_sequence]] == [[s] for s in whole.stages[:per_sequence]]
    got = {s: [(pi.key, pi.fingerprint) for p, *_ in pieces for pi in p.items.get(s, [])] for s in whole.stages}
    assert got == {s: [(pi.key, pi.fingerprint) for pi in whole.items[s]] for s in whole.stages}
    if whole_last_stage:       # planned once, over every sequence
        assert pieces[-1][0].stages == ["sample"] and len(pieces[-1][0].items["sample"]) == 15


def test_chunks_hold_their_upstream_items_or_follow_the_chunks_that_do(tmp_path):
    make_scale_project(tmp_path, n_scans=80, scans_per_sequence=40, half_window=6)
    plan = build_plan(load_config(tmp_path / "stages.yaml"))
    runs, _ = Selector(all_stages=plan.stages).select(plan)
    chunks = split_chunks(runs, 150)
    assert sorted((pi.stage, pi.key) for c in chunks for pi in c) == sorted((pi.stage, pi.key) for pi in runs)
    chunk_of = {(pi.stage, pi.key): n for n, c in enumerate(chunks) for pi in c}
    assert all(chunk_of[d] <= chunk_of[(pi.stage, pi.key)] for pi in runs for d in pi.item.deps)
    assert len(chunks) >= len(runs) // 400 and max(map(len, chunks)) < 400   # bounded, not one per sink
    stk = [[pi.key for pi in c if pi.stage == "stk"] for c in chunks]       # consecutive samples a chunk
    assert [k for c in stk for k in c] == [pi.key for pi in runs if pi.stage == "stk"]
    assert split_chunks(runs, 0) == [runs]


def test_many_small_chunks_give_what_one_graph_gives(tmp_path):
    """One graph (in this process) against small chunks on two workers (several chunks in
    the scheduler at once, never more than max_tasks tasks, futures of earlier chunks in
    later graphs) and against small chunks of 2-item tasks in this process."""
    roots = {name: tmp_path / name for name in ("one", "local", "sync")}
    for root in roots.values():
        make_project(root, n_items=12, stages={"window": {"half_width": 2}})
    rc, out, t = run(roots["one"], chunk_items=0)
    assert rc == 0 and t["n_chunks"] == 1, out
    rc, out, t = run(roots["local"], scheduler="local", workers=2, chunk_items=5, max_tasks=6, batch=1)
    assert rc == 0, out
    assert t["n_chunks"] >= 14 and 6 >= t["max_in_flight"] > 3, t    # counted by the executor
    rc, out, t = run(roots["sync"], chunk_items=7, batch=2)
    assert rc == 0 and t["n_chunks"] >= 10, out
    assert "window: 24 of 24 items to run (24 new)" in out
    ref = checksums(roots["one"])
    for name in ("local", "sync"):
        assert checksums(roots[name]) == ref
        assert_same_shards(roots["one"] / "shards/toy", roots[name] / "shards/toy")


def test_a_failure_in_one_chunk_skips_its_dependents_in_later_chunks(tmp_path):
    for name, chunk in (("one", 0), ("chunked", 4)):
        make_project(tmp_path / name, n_items=8)
        (tmp_path / name / "raw/drive-b/toy/1030.txt").write_text("oops")
        rc, out, t = run(tmp_path / name, chunk_items=chunk)
        assert rc == 1 and any(line.startswith("FAILED:") for line in out)
    assert summary(tmp_path / "one") == summary(tmp_path / "chunked")
    window = summary(tmp_path / "chunked")["window"]
    assert sorted(k for k, r in window.items() if r[0] == "skipped") == [
        "drive-b/toy/1020", "drive-b/toy/1030", "drive-b/toy/1040"]


KILL_BETWEEN_CHUNKS = """
import os, signal, sys
from pipeline.config import load_config
from pipeline.engine import scheduler
from pipeline.engine.runner import run_pipeline
from tests.toy_stages import fake_shards

stream, built = scheduler.SyncExecutor.stream, []

def killed(self, chunks, build, on_result, max_tasks, side=None):
    def build_or_die(chunk, ref):
        if len(built) == int(sys.argv[2]):          # the chunks before are over and recorded
            os.kill(os.getpid(), signal.SIGKILL)
        built.append(chunk.n_items)
        return build(chunk, ref)
    return stream(self, chunks, build_or_die, on_result, max_tasks, side)

scheduler.SyncExecutor.stream = killed
run_pipeline(load_config(sys.argv[1]), scheduler="synchronous", progress=False, shards=fake_shards, chunk_items=6)
"""


def test_a_run_killed_between_chunks_resumes_with_only_the_rest(tmp_path):
    ref, root = tmp_path / "ref", tmp_path / "killed"
    for r in (ref, root):
        make_project(r, n_items=10)
    assert run(ref)[0] == 0
    proc = subprocess.run([sys.executable, "-c", KILL_BETWEEN_CHUNKS, str(root / "stages.yaml"), "3"], cwd=REPO,
                          capture_output=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    done = {s: {k for k, r in StageManifest(root / "work", s).load().items() if r["status"] == "done"}
            for s in STAGES}
    n_done = sum(map(len, done.values()))
    assert 0 < n_done < 60
    outputs = {p: p.stat().st_mtime_ns for p in (root / "work").glob("*/*/**/*.*")}
    rc, out, t = run(root)
    assert rc == 0, out
    ran = sum(int(m.group(1)) for line in out if (m := re.match(r"^\w+: (\d+) of 20 items to run", line)))
    assert ran == 60 - n_done, out
    assert all(p.stat().st_mtime_ns == m for p, m in outputs.items())     # nothing done ran again
    assert checksums(root) == checksums(ref)
    assert_same_shards(ref / "shards/toy", root / "shards/toy")
    assert not os.path.exists(root / "shards/toy.partial")


def test_status_and_dry_run_counted_piece_by_piece_say_what_the_whole_plan_says(tmp_path):
    from pipeline.engine.plan import pieces_of
    from pipeline.engine.report import status_dict, status_of

    make_project(tmp_path, n_items=5, sequences=("a", "b", "c"))
    (tmp_path / "raw/b/toy/1020.txt").write_text("oops")
    assert run(tmp_path)[0] == 1
    (tmp_path / "raw/c/toy/1000.txt").write_text("9\n")          # stale: one source, two windows, two samples
    cfg = load_config(tmp_path / "stages.yaml")
    st = status_of(cfg, cfg.stage_names, (p for p, *_ in pieces_of(cfg)))
    assert st == status_dict(build_plan(cfg))
    assert st["stages"]["source"]["failed"] == 1 and st["stages"]["window"]["stale"] == 2
    rc, out, _ = run(tmp_path, dry_run=True)
    assert out == ["source: 2 of 15 items would run (1 failed before, 1 stale: inputs changed)",
                   "window: 5 of 15 items would run (3 skipped before, 2 stale: upstream changed)",
                   "sample: 5 of 15 items would run (3 skipped before, 2 stale: upstream changed)",
                   f"then write dataset {st['dataset_fingerprint']} to {tmp_path / 'shards/toy'}"]
