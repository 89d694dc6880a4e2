"""The engine on a real distributed.LocalCluster, and killed mid-run: the same config gives the
same outputs and shards whatever the worker count, and a run killed with SIGKILL at a random
moment resumes to shards equal to an uninterrupted run's."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import load_config
from pipeline.engine.manifest import StageManifest
from pipeline.engine.runner import run_pipeline
from tests.toy_stages import fake_shards
from tests.toy_stages.project import make_project

REPO = Path(__file__).resolve().parents[1]
STAGES = ("source", "window", "sample")


def checksums(root: Path) -> dict[tuple[str, str], str]:
    out = {}
    for s in STAGES:
        for k, r in StageManifest(root / "work", s).load().items():
            assert r["status"] == "done", r
            out[(s, k)] = r["blake2b"]
    return out


def assert_same_shards(a: Path, b: Path) -> None:
    da, db = fake_shards.read_all(a), fake_shards.read_all(b)
    assert sorted(da) == sorted(db) and da
    for name in da:
        assert sorted(da[name]) == sorted(db[name])
        for field in da[name]:
            np.testing.assert_array_equal(da[name][field], db[name][field], err_msg=f"{name}:{field}")
    ma = json.loads((a / "manifest.json").read_text())
    mb = json.loads((b / "manifest.json").read_text())
    assert ma["fingerprint"] == mb["fingerprint"] and ma["shards"] == mb["shards"]


def test_same_outputs_with_synchronous_one_and_two_workers(tmp_path):
    results = {}
    for name, kw in {"sync": dict(scheduler="synchronous"), "w1": dict(scheduler="local", workers=1),
                     "w2": dict(scheduler="local", workers=2),
                     "w2-batch3": dict(scheduler="local", workers=2, batch=3)}.items():
        root = tmp_path / name
        make_project(root, n_items=8, stages={"source": {"burn_iters": 20000}})
        lines: list[str] = []
        rc = run_pipeline(load_config(root / "stages.yaml"), progress=False, shards=fake_shards,
                          out=lines.append, **kw)
        assert rc == 0, lines
        if name != "sync":
            assert any(line.startswith("dask dashboard:") for line in lines)
        results[name] = root
    ref = checksums(results["sync"])
    assert len(ref) == 3 * 16
    for name in ("w1", "w2", "w2-batch3"):
        assert checksums(results[name]) == ref
        infos = [r["info"] for r in StageManifest(results[name] / "work", "source").load().values()]
        assert {i["omp_threads"] for i in infos} == {"1"}  # the worker initialiser pinned BLAS threads
        assert_same_shards(results["sync"] / "shards/toy", results[name] / "shards/toy")


def test_independent_items_spread_over_both_workers(tmp_path):
    """Items without upstream tasks are shared out between the workers: no graph node that
    every task of a stage depends on pulls them all onto the worker holding it (before the
    fix, 22 of 24 items ran on one worker)."""
    make_project(tmp_path, n_items=24, sequences=("a",), stages={"source": {"burn_iters": 400_000}})
    rc = run_pipeline(load_config(tmp_path / "stages.yaml"), stages=["source"], scheduler="local",
                      workers=2, progress=False, out=lambda s: None)
    assert rc == 0
    pids = Counter(r["info"]["pid"] for r in StageManifest(tmp_path / "work", "source").load().values())
    assert len(pids) == 2 and min(pids.values()) >= 6, pids


def test_failure_on_the_cluster_is_recorded_and_dependents_skipped(tmp_path):
    make_project(tmp_path, n_items=5, sequences=("drive-a",))
    bad = tmp_path / "raw/drive-a/toy/1040.txt"
    bad.write_text("not a number")
    lines: list[str] = []
    rc = run_pipeline(load_config(tmp_path / "stages.yaml"), scheduler="local", workers=2, progress=False,
                      shards=fake_shards, out=lines.append)
    assert rc == 1
    src = StageManifest(tmp_path / "work", "source").load()
    assert src["drive-a/toy/1040"]["status"] == "failed" and str(bad) in src["drive-a/toy/1040"]["error"]
    win = StageManifest(tmp_path / "work", "window").load()
    assert sorted(k for k, r in win.items() if r["status"] == "skipped") == ["drive-a/toy/1030", "drive-a/toy/1040"]
    assert sum(r["status"] == "done" for r in win.values()) == 3


KILL_RUNNER = """
import sys
from pipeline.config import load_config
from pipeline.engine.runner import run_pipeline
from tests.toy_stages import fake_shards
sys.exit(run_pipeline(load_config(sys.argv[1]), scheduler="synchronous", progress=False, shards=fake_shards))
"""


def _manifest_lines(root: Path) -> int:
    n = 0
    for s in STAGES:
        try:
            n += (root / "work" / f"{s}.manifest.jsonl").read_bytes().count(b"\n")
        except FileNotFoundError:
            pass
    return n


def _run_subprocess(cfg: Path, kill_after_records: int | None = None, extra_s: float = 0.0) -> int:
    """Run the pipeline in a subprocess; with ``kill_after_records``, SIGKILL it ``extra_s``
    after that many new manifest records appeared (a random moment of its progress, whatever
    the machine's load)."""
    root = cfg.parent
    start = _manifest_lines(root)
    proc = subprocess.Popen([sys.executable, "-c", KILL_RUNNER, str(cfg)], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    if kill_after_records is None:
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, err.decode()
        return proc.returncode
    deadline = time.monotonic() + 120
    while proc.poll() is None and _manifest_lines(root) - start < kill_after_records and time.monotonic() < deadline:
        time.sleep(0.002)
    time.sleep(extra_s)
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    return proc.returncode


def test_sigkill_at_a_random_moment_then_resume_equals_uninterrupted(tmp_path):
    rng = random.Random(int.from_bytes(os.urandom(4), "little"))
    stages = {"source": {"sleep_s": 0.01}, "window": {}, "sample": {}}
    ref = tmp_path / "ref"
    make_project(ref, n_items=15, stages=stages)
    _run_subprocess(ref / "stages.yaml")
    total = 3 * 2 * 15

    root = tmp_path / "killed"
    make_project(root, n_items=15, stages=stages)
    kills = []
    for _ in range(3):  # kill three times, each at a random point of what is left
        done = sum(r["status"] == "done" for s in STAGES for r in StageManifest(root / "work", s).load().values())
        if total - done < 4:
            break
        after, extra = rng.randint(1, total - done - 2), rng.uniform(0.0, 0.02)
        kills.append((after, round(extra, 4), _run_subprocess(root / "stages.yaml", after, extra)))
    assert any(code == -signal.SIGKILL for *_, code in kills), kills
    # torn manifest lines and stray temporaries may be left; the resumed run must cope
    _run_subprocess(root / "stages.yaml")
    assert not list((root / "work").rglob(".tmp-*"))
    assert checksums(root) == checksums(ref), kills
    assert_same_shards(ref / "shards/toy", root / "shards/toy")



def test_tcp_scheduler_connects_to_an_existing_cluster(tmp_path, monkeypatch):
    import distributed
    from distributed import LocalCluster

    from pipeline.errors import PipelineError

    make_project(tmp_path, n_items=4, sequences=("drive-a",))
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster:
        lines: list[str] = []
        rc = run_pipeline(load_config(tmp_path / "stages.yaml"), scheduler=cluster.scheduler_address,
                          progress=False, shards=fake_shards, out=lines.append)
        assert rc == 0, lines

        def mismatch(self, check=False, packages=None):
            raise ValueError("Mismatched versions found: numpy 1.0 vs 2.0")

        monkeypatch.setattr(distributed.Client, "get_versions", mismatch)
        with pytest.raises(PipelineError, match="package versions differ .* numpy 1.0 vs 2.0"):
            run_pipeline(load_config(tmp_path / "stages.yaml"), scheduler=cluster.scheduler_address, force=("sample",),
                         progress=False, shards=fake_shards, out=lines.append)
    assert len(StageManifest(tmp_path / "work", "sample").load()) == 4


def test_cli_run_exit_codes(tmp_path):
    """python -m pipeline run end to end (real shard writer), then a broken input -> exit 1."""
    make_project(tmp_path, n_items=4, sequences=("drive-a",))
    cmd = [sys.executable, "-m", "pipeline", "run", "--config", str(tmp_path / "stages.yaml"),
           "--scheduler", "synchronous", "--no-remote"]
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "written to" in r.stdout and "pixels per class:" in r.stdout
    (tmp_path / "raw/drive-a/toy/1000.txt").write_text("x")
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "FAILED" in r.stdout and "1000.txt" in r.stdout
    r = subprocess.run(cmd + ["--stages", "nope"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "unknown stage 'nope'" in r.stderr


def test_rerun_with_nothing_to_do_starts_no_cluster_and_a_bad_worker_count_is_reported(tmp_path):
    """The cluster opens in the background while the client plans only when the run will use
    it: a re-run of a finished dataset prints no dashboard line, and opening's errors (here
    --workers -1) still reach the caller as a PipelineError."""
    from pipeline.errors import PipelineError
    make_project(tmp_path, n_items=2)
    cfg = load_config(tmp_path / "stages.yaml")
    with pytest.raises(PipelineError, match="--workers"):
        run_pipeline(cfg, scheduler="local", workers=-1, progress=False, shards=fake_shards, out=lambda s: None)
    lines: list[str] = []
    assert run_pipeline(cfg, scheduler="local", workers=1, progress=False, shards=fake_shards,
                        out=lines.append) == 0
    assert sum(line.startswith("dask dashboard:") for line in lines) == 1
    again: list[str] = []
    assert run_pipeline(cfg, scheduler="local", workers=1, progress=False, shards=fake_shards,
                        out=again.append) == 0
    assert not any(line.startswith("dask dashboard:") for line in again) and "up to date" in again[-1]
