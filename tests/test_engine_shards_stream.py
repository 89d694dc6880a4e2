"""Shards written as their samples complete (issue 16, ``engine.shard_stream``), with the real
shard writer on toy projects whose last stage assigns splits at plan time (like stack): a
streamed run writes every shard during the graph and installs the very bytes of the end-of-run
writer (shards, index.parquet, manifest.json); truth decided over the whole; a sample not as
planned falls back to the end-of-run write; a failure installs nothing and leaves nothing; a
run killed mid-way resumes to the same dataset."""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.config import load_config
from pipeline.engine.runner import run_pipeline
from pipeline.shards import streamed
from tests.toy_stages.project import make_project

REPO = Path(__file__).resolve().parents[1]
EPOCH = "1700000000"


@pytest.fixture(autouse=True)
def _fixed_time(monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", EPOCH)      # the manifest's "created"


def project(root: Path, **sample) -> Path:
    make_project(root, n_items=12, sequences=("a", "b", "c"),
                 stages={"sample": {"module": "tests.toy_stages.sample_split", **sample}})
    return root


def run(root: Path, **kw) -> tuple[int, list[str], dict]:
    lines: list[str] = []
    timings: dict = {}
    kw.setdefault("scheduler", "synchronous")
    rc = run_pipeline(load_config(root / "stages.yaml"), progress=False, shards="pipeline.shards",
                      out=lines.append, timings=timings, **kw)
    return rc, lines, timings


def files(dataset: Path) -> dict[str, str]:
    """File name -> sha256 of every file of a dataset folder."""
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(dataset.iterdir())}


def fresh(root: Path) -> None:
    """Forget every output (the same config, the same paths: a run from scratch)."""
    for d in ("work", "shards"):
        shutil.rmtree(root / d, ignore_errors=True)


def leftovers(root: Path) -> list[str]:
    return sorted(p.name for p in (root / "shards").iterdir() if p.name.startswith("."))


def end_of_run(root: Path) -> tuple[dict[str, str], list[str]]:
    """The dataset as the end-of-run writer writes it (one graph), and what the run said."""
    fresh(root)
    rc, out, t = run(root, chunk_items=0)
    assert rc == 0 and t["shards_streamed"] == 0 and t["shards_after"] > 0, out
    return files(root / "shards/toy"), out


@pytest.mark.parametrize("workers", [None, 2])
def test_shards_streamed_during_the_graph_are_the_end_of_run_bytes(tmp_path, workers):
    root = project(tmp_path)
    ref, _ = end_of_run(root)
    assert {"manifest.json", "index.parquet"} <= set(ref) and len(ref) > 8
    fresh(root)
    kw = dict(scheduler="local", workers=workers) if workers else {}
    rc, out, t = run(root, chunk_items=5, **kw)
    assert rc == 0, out
    assert t["n_chunks"] > 5 and t["shards_streamed"] == len(ref) - 2 and t["shards_after"] == 0, t
    assert files(root / "shards/toy") == ref
    assert leftovers(root) == []


@pytest.mark.parametrize("truth", [["a", "b", "c"], ["b"]])
def test_truth_is_decided_over_the_whole_dataset(tmp_path, truth):
    """Every sample with truth: every shard holds it. Only drive b's: the shards written with
    truth while the graph ran (those of b's samples alone) are rewritten without it."""
    root = project(tmp_path, truth_sequences=truth)
    ref, said = end_of_run(root)
    fresh(root)
    rc, out, t = run(root, chunk_items=5)
    assert rc == 0, out
    assert files(root / "shards/toy") == ref
    warnings = [line for line in out if line.startswith("warning:")]
    assert warnings == [line for line in said if line.startswith("warning:")]
    if len(truth) == 3:
        assert not warnings and t["shards_after"] == 0
    else:
        assert "WITHOUT truth" in warnings[0]
        assert 0 < t["shards_after"] < t["shards_streamed"], t       # only the shards of b alone
    assert leftovers(root) == []


def test_a_sample_not_as_planned_falls_back_to_the_end_of_run_write(tmp_path):
    root = project(tmp_path, lie_keys=["b/toy/1050"])
    ref, _ = end_of_run(root)
    fresh(root)
    rc, out, t = run(root, chunk_items=5)
    assert rc == 0, out
    assert any(line.startswith("note: the dataset is written after the graph") and "b/sample/toy/1050.npz" in line
               for line in out), out
    assert t["shards_streamed"] == 0 and t["shards_after"] == len(ref) - 2
    assert files(root / "shards/toy") == ref
    assert leftovers(root) == []


def test_a_failed_sample_installs_nothing_and_leaves_nothing(tmp_path, monkeypatch):
    root = project(tmp_path, fail_keys=["c/toy/1100"])
    seen: list[list[str]] = []
    abort = streamed.StreamedWrite.abort

    def spy(self):
        if self.tmp is not None:
            seen.append(sorted(p.name for p in self.tmp.iterdir()))
        abort(self)

    monkeypatch.setattr(streamed.StreamedWrite, "abort", spy)
    rc, out, t = run(root, chunk_items=5)
    assert rc == 1 and any(line.startswith("FAILED:") for line in out), out
    assert seen and any(name.endswith(".h5") for name in seen[0]), seen    # shards were written...
    assert not (root / "shards/toy").exists() and leftovers(root) == []     # ...and removed


KILL_AFTER_SHARDS = """
import os, signal, sys
from pipeline.config import load_config
from pipeline.engine import shard_stream
from pipeline.engine.runner import run_pipeline

put, n = shard_stream.ShardStream.put, []

def put_or_die(self, name, result):
    put(self, name, result)
    n.extend([name] if name.endswith(".h5") else [])
    if len(n) == int(sys.argv[2]):          # shards written into the temporary folder
        os.kill(os.getpid(), signal.SIGKILL)

shard_stream.ShardStream.put = put_or_die
run_pipeline(load_config(sys.argv[1]), scheduler="synchronous", progress=False, chunk_items=5)
"""


def test_a_run_killed_mid_way_resumes_to_the_same_dataset(tmp_path):
    root = project(tmp_path)
    ref, _ = end_of_run(root)
    fresh(root)
    env = {**os.environ, "SOURCE_DATE_EPOCH": EPOCH, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-c", KILL_AFTER_SHARDS, str(root / "stages.yaml"), "4"], cwd=REPO,
                          capture_output=True, timeout=120, env=env)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    left = leftovers(root)
    assert len(left) == 1 and left[0].startswith(".toy.tmp-"), left
    assert len(list((root / "shards" / left[0]).glob("*.h5"))) == 4
    assert not (root / "shards/toy").exists()
    rc, out, t = run(root, chunk_items=5)
    assert rc == 0, out
    assert any("temporary dataset folder" in line for line in out), out
    assert t["shards_streamed"] == len(ref) - 2, t        # the shards of samples done before: at once
    assert files(root / "shards/toy") == ref
    assert leftovers(root) == []
