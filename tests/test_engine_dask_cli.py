"""The cluster path the README documents, with the tools Dask users already have: a `dask
scheduler` and a `dask worker` process started from the command line (workers that see the
same paths), `python -m pipeline run --scheduler tcp://...` against them, in small chunks. The
outputs and the dataset equal a run in this process's synchronous scheduler."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_engine_cluster import checksums
from tests.toy_stages.project import make_project

REPO = Path(__file__).resolve().parents[1]
DASK = Path(sys.executable).with_name("dask")

pytestmark = pytest.mark.slow


def _start(cmd: list[str], log: Path, env: dict) -> subprocess.Popen:
    return subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log.open("w"), stderr=subprocess.STDOUT,
                            start_new_session=True)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _wait_for_workers(scheduler_file: Path, n: int, timeout: float = 90) -> str:
    """The scheduler's address once ``n`` workers have joined it."""
    from distributed import Client

    t0 = time.monotonic()
    while not scheduler_file.exists():
        if time.monotonic() - t0 > timeout:
            raise TimeoutError(f"dask scheduler wrote no {scheduler_file}")
        time.sleep(0.2)
    address = json.loads(scheduler_file.read_text())["address"]
    with Client(address, timeout=30) as client:
        client.wait_for_workers(n, timeout=max(1.0, timeout - (time.monotonic() - t0)))
    return address


def _run(config: Path, *extra: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "SOURCE_DATE_EPOCH": "1800000000", "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "pipeline", "run", "--config", str(config), "--no-remote", *extra]
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.skipif(not DASK.exists(), reason=f"no dask command beside {sys.executable}")
def test_pipeline_on_a_cluster_started_with_the_dask_command(tmp_path):
    for name in ("cluster", "local"):
        make_project(tmp_path / name, n_items=10, sequences=("drive-a", "drive-b"),
                     stages={"window": {"half_width": 2}})
    sched_file = tmp_path / "scheduler.json"
    env = {**os.environ, "PYTHONPATH": str(REPO)}       # the workers import the stage modules from here
    scheduler = _start([str(DASK), "scheduler", "--scheduler-file", str(sched_file), "--port", "0",
                        "--no-dashboard"], tmp_path / "scheduler.log", env)
    worker = None
    try:
        worker = _start([str(DASK), "worker", "--scheduler-file", str(sched_file), "--nworkers", "2",
                         "--nthreads", "1", "--no-dashboard", "--local-directory", str(tmp_path / "dask-worker")],
                        tmp_path / "worker.log", env)
        address = _wait_for_workers(sched_file, 2)
        assert address.startswith("tcp://")
        r = _run(tmp_path / "cluster/stages.yaml", "--scheduler", address, "--chunk-items", "6")
        assert r.returncode == 0, r.stdout + r.stderr + (tmp_path / "worker.log").read_text()[-3000:]
        assert "written to" in r.stdout
    finally:
        for proc in (worker, scheduler):
            if proc is not None:
                _stop(proc)
    r = _run(tmp_path / "local/stages.yaml", "--scheduler", "synchronous", "--chunk-items", "0")
    assert r.returncode == 0, r.stdout + r.stderr
    assert checksums(tmp_path / "cluster") == checksums(tmp_path / "local")
    a, b = (tmp_path / n / "shards/toy" for n in ("cluster", "local"))
    names = sorted(p.name for p in a.iterdir())
    assert names == sorted(p.name for p in b.iterdir()) and "manifest.json" in names
    for n in names:         # byte for byte (shards and index)
        if n != "manifest.json":
            assert (a / n).read_bytes() == (b / n).read_bytes(), n
    ma, mb = (json.loads((d / "manifest.json").read_text()) for d in (a, b))
    ma.pop("config"), mb.pop("config")               # the config names each project's own folders
    assert ma == mb                                  # the rest too (the same SOURCE_DATE_EPOCH)
    shutil.rmtree(tmp_path / "dask-worker", ignore_errors=True)
