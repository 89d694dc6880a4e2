"""The stage manifests' index (issue 16, state that scales): after a run, status, --dry-run
and a resume read the index and parse only the manifest lines of what changed since (lines
appended, items not done), counted here; the index agrees with the plain reading of the
file, a stale or foreign index is ignored, and a big manifest is not rewritten for a few
re-run items."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import load_config
from pipeline.engine import manifest as mmod
from pipeline.engine.manifest import StageManifest
from pipeline.engine.plan import build_plan
from pipeline.engine.report import status_dict
from pipeline.engine.runner import run_pipeline
from tests.toy_stages import fake_shards
from tests.toy_stages.project import make_project

N = 40    # items per drive and stage: 240 records in all


class CountingJson:
    """``json`` as the manifest module sees it, counting the lines it parses."""

    def __init__(self):
        self.parsed = 0

    def loads(self, s):
        self.parsed += 1
        return json.loads(s)

    def __getattr__(self, name):
        return getattr(json, name)


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("index")
    make_project(root, n_items=N)
    rc = run_pipeline(load_config(root / "stages.yaml"), scheduler="synchronous", progress=False,
                      shards=fake_shards, out=lambda s: None)
    assert rc == 0
    return root


@pytest.fixture
def ran(finished, tmp_path) -> Path:
    """A copy of a finished toy project (paths in it are relative)."""
    shutil.copytree(finished, tmp_path / "p")
    return tmp_path / "p"


def counted_status(root: Path, monkeypatch) -> tuple[dict, int]:
    counter = CountingJson()
    monkeypatch.setattr(mmod, "json", counter)
    st = status_dict(build_plan(load_config(root / "stages.yaml")))
    monkeypatch.setattr(mmod, "json", json)
    return st, counter.parsed


def test_status_parses_only_the_lines_of_what_changed(ran, monkeypatch):
    st, parsed = counted_status(ran, monkeypatch)
    assert st["stages"]["source"]["done"] == 2 * N and parsed == 0          # all from the index
    (ran / "raw/drive-a/toy/1030.txt").write_text("7\n")                   # 1 source, 3 window, 3 sample stale
    st, parsed = counted_status(ran, monkeypatch)
    assert st["stages"]["window"]["stale"] == 3 and parsed == 7             # each stale item's own line
    m = StageManifest(ran / "work", "sample")
    m.append({"key": "drive-b/toy/1300", "stage": "sample", "status": "failed", "error": "boom"})
    m.append({"key": "drive-b/toy/1310", "stage": "sample", "status": "done", "fingerprint": "x", "bytes": 1})
    m.close()
    st, parsed = counted_status(ran, monkeypatch)
    assert st["stages"]["sample"]["failed"] == 1 and st["stages"]["sample"]["stale"] == 4
    assert st["stages"]["sample"]["failures"] == [{"key": "drive-b/toy/1300", "error": "boom"}]
    assert parsed == 7 + 2 + 1 + 1       # + the 2 appended lines, the failure's and the new stale item's record


def test_the_index_agrees_with_reading_every_line(ran):
    for stage in ("source", "window", "sample"):
        m = StageManifest(ran / "work", stage)
        plain = m.load()
        keys = sorted(plain) + ["drive-a/toy/10", "drive-a/toy/10000", "zzz/none"]
        refs = m.entries().get_many(keys)
        assert [r.key if r else None for r in refs] == sorted(plain) + [None] * 3
        for r in refs[:len(plain)]:
            rec = plain[r.key]
            assert (r.status, r.fingerprint, r.bytes) == (rec["status"], rec["fingerprint"], rec["bytes"])
            assert r.load() == rec


def test_a_stale_index_is_ignored_and_a_big_manifest_is_not_rewritten(ran, monkeypatch):
    m = StageManifest(ran / "work", "source")
    index = m.path.with_name("source.manifest.index.npz")
    assert index.is_file()
    with np.load(index) as z:
        assert len(z["keys"]) == 2 * N and int(z["size"]) == m.path.stat().st_size
    before = m.load()
    m.path.write_text(m.path.read_text().replace('"status":"done"', '"status":"failed"', 1))  # edited in place
    entries = m.entries()
    assert entries.lines_parsed == 2 * N                                    # the index no longer matches
    assert sum(r.status == "failed" for r in entries.get_many(sorted(before))) == 1
    monkeypatch.setattr(mmod, "REWRITE_BELOW", 0)          # as if it were a big manifest
    rec = dict(before["drive-a/toy/1000"], duration_s=9.0)
    m.append(rec)
    m.compact()
    lines = m.path.read_text().splitlines()
    assert len(lines) == 2 * N + 1                                          # 1 superseded line: kept
    assert m.load()["drive-a/toy/1000"]["duration_s"] == 9.0 and m.entries().lines_parsed == 0
    for r in before.values():
        m.append(dict(r, duration_s=1.0))
    m.compact()                                                             # most lines superseded: rewritten
    assert len(m.path.read_text().splitlines()) == 2 * N and m.entries().lines_parsed == 0
