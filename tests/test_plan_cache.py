"""The plan cache (issue 16): an unchanged drive is neither re-planned from its files nor
re-fingerprinted, and a cached plan is the fresh plan (keys, items, fingerprints, states against
the manifest as it is now); any change a plan or a fingerprint can see is a miss for the stages
and drives it touches, and a broken entry is only a miss."""

from __future__ import annotations

import gzip
import json
import os
from pathlib import Path

import pytest
import yaml

from pipeline.config import load_config
from pipeline.engine import plan_cache
from pipeline.engine.plan import Planner, plan_pieces
from pipeline.engine.runner import run_pipeline
from pipeline.stage_api import Item
from tests.toy_stages import fake_shards, sample, source, window
from tests.toy_stages.project import make_project

REPO = Path(__file__).resolve().parents[1]
MODULES = {"source": source, "window": window, "sample": sample}


def counting(monkeypatch) -> list[tuple[str, str]]:
    """Every toy stage plan call, as (stage, drive names)."""
    calls: list[tuple[str, str]] = []
    for name, mod in MODULES.items():
        def wrapped(ctx, params, _plan=mod.plan, _name=name):
            calls.append((_name, ",".join(Path(s).name for s in ctx.sequences)))
            return _plan(ctx, params)
        monkeypatch.setattr(mod, "plan", wrapped)
    return calls


def planned(cfg_path: Path, cache: bool | None = None, pieces: bool = True) -> dict:
    """{stage: [(key, fingerprint, state, inputs, deps, meta)]} of a plan in pieces (or whole)."""
    planner = Planner(load_config(cfg_path), plan_cache=cache)
    plans = [p for p, *_ in plan_pieces(planner)] if pieces else [planner.plan(planner.config.sequences, planner.stages)]
    return {s: [(pi.key, pi.fingerprint, pi.state, pi.item.inputs, pi.item.deps, pi.item.meta)
                for p in plans for pi in p.items.get(s, [])] for s in planner.stages}


def edit_yaml(path: Path, fn) -> None:
    doc = yaml.safe_load(path.read_text())
    fn(doc)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))


@pytest.fixture
def project(tmp_path):
    make_project(tmp_path, n_items=5, sequences=("a", "b"))
    return tmp_path / "stages.yaml"


def test_second_plan_hits_and_equals_the_fresh_plan(project, monkeypatch):
    calls = counting(monkeypatch)
    first = planned(project)
    assert len(calls) == 6 and sum(map(len, first.values())) == 30
    calls.clear()
    assert planned(project) == first and calls == []
    assert planned(project, pieces=False) == first and calls == []        # the whole plan, drive by drive
    assert planned(project, cache=False) == first and len(calls) == 6     # uncached: planned again
    monkeypatch.setenv(plan_cache.ENV, "0")
    calls.clear()
    assert planned(project) == first and len(calls) == 6


def test_a_cached_plan_has_the_states_of_now(project):
    """Only items and fingerprints are cached: whether an item is done is read from its
    manifest and output every time."""
    planned(project)
    rc = run_pipeline(load_config(project), scheduler="synchronous", progress=False, shards=fake_shards,
                      out=lambda *_: None)
    assert rc == 0
    fresh = planned(project, cache=False)
    assert {r[2] for rows in fresh.values() for r in rows} == {"done"}
    assert planned(project) == fresh
    out = project.parent / "work" / "a" / "source" / "toy" / "1010.npy"
    out.unlink()
    got = planned(project)
    assert got == planned(project, cache=False)
    assert [r[2] for r in got["source"] if r[0] == "a/toy/1010"] == ["missing"]


def test_an_input_changed_in_place_misses(project, monkeypatch):
    """A sensor file rewritten under its own name (its folder's mtime unchanged) changes the
    item's fingerprint: the cache checks the inputs' content hashes on every hit."""
    first = planned(project)
    f = project.parent / "raw" / "a" / "toy" / "1020.txt"
    folder = f.parent.stat()
    f.write_text("7.25\n")
    os.utime(f.parent, ns=(folder.st_atime_ns, folder.st_mtime_ns))
    calls = counting(monkeypatch)
    got = planned(project)
    assert sorted(calls) == [("sample", "a"), ("source", "a"), ("window", "a")]
    assert got == planned(project, cache=False)
    changed = {r[0] for r, o in zip(got["source"], first["source"]) if r[1] != o[1]}
    assert changed == {"a/toy/1020"}


@pytest.mark.parametrize("stage", ["source", "window", "sample"])
def test_a_param_of_any_stage_misses_every_stage(project, monkeypatch, stage):
    planned(project)
    key = {"source": "scale", "window": "half_width", "sample": "width_px"}[stage]
    edit_yaml(project, lambda d: d["stages"][stage].update({key: 3}))
    calls = counting(monkeypatch)
    got = planned(project)
    assert len(calls) == 6               # plans read other stages' params: all of them miss
    assert got == planned(project, cache=False)


def test_code_change_misses_that_stage_and_downstream(project, monkeypatch):
    planned(project)
    code = dict(Planner(load_config(project)).code)
    real_init = Planner.__init__

    def init(self, *a, **kw):
        real_init(self, *a, **kw)
        self.code = {**code, "window": "0" * 32}
    monkeypatch.setattr(Planner, "__init__", init)
    calls = counting(monkeypatch)
    got = planned(project)
    assert sorted(calls) == sorted([("window", "a"), ("window", "b"), ("sample", "a"), ("sample", "b")])
    assert [r[:3] for r in got["window"]] == [r[:3] for r in planned(project, cache=False)["window"]]


def test_an_engine_change_misses_every_stage(project, monkeypatch):
    """Fingerprints made by another engine recipe are not served (FINGERPRINT_VERSION bumped or not)."""
    from pipeline.engine import plan as plan_module
    planned(project)
    monkeypatch.setattr(plan_module, "engine_code", lambda: "another engine")
    calls = counting(monkeypatch)
    got = planned(project)
    assert len(calls) == 6 and got == planned(project, cache=False)


def test_drive_changes_miss_that_drive_only(project, monkeypatch):
    first = planned(project)
    calls = counting(monkeypatch)
    toy = project.parent / "raw" / "a" / "toy"
    (toy / "1050.txt").write_text("9\n")                      # a frame added to a sensor folder
    got = planned(project)
    assert sorted(calls) == [("sample", "a"), ("source", "a"), ("window", "a")]
    assert got == planned(project, cache=False) and len(got["source"]) == len(first["source"]) + 1
    calls.clear()
    ts = project.parent / "raw" / "b" / "toy.timestamps"     # a file beside the sensor folders
    ts.write_text("1000\n")
    planned(project)
    assert sorted(calls) == [("sample", "b"), ("source", "b"), ("window", "b")]
    calls.clear()
    st = ts.stat()
    os.utime(ts, ns=(st.st_atime_ns, st.st_mtime_ns + 1000))    # touched
    planned(project)
    assert {c[1] for c in calls} == {"b"} and len(calls) == 3


def test_calibration_change_misses(project, monkeypatch):
    planned(project)
    cal = project.parent / "raw" / "extrinsics"              # the default calibration dir: the drives' parent
    cal.mkdir()
    calls = counting(monkeypatch)
    (cal / "radar.txt").write_text("0 0 0 0 0 0\n")
    got = planned(project)
    assert len(calls) == 6
    assert got == planned(project, cache=False)


def test_upstream_change_misses_downstream_even_without_the_chain(project, monkeypatch):
    """A stage given other upstream items than its cached entry was planned from misses."""
    planner = Planner(load_config(project))
    seq = planner.config.sequences[0]
    base = planner.plan([seq], ["source"]).items["source"]
    ups = [pi.item for pi in base]
    index = {("source", pi.key): pi for pi in base}
    calls = counting(monkeypatch)
    Planner(load_config(project)).plan([seq], ["window"], upstream={"source": ups}, index=index)
    Planner(load_config(project)).plan([seq], ["window"], upstream={"source": ups}, index=index)
    assert len(calls) == 1
    changed = [Item(key=it.key, inputs=it.inputs, deps=it.deps, meta={**it.meta, "t": it.meta["t"] + 1})
               for it in ups]
    Planner(load_config(project)).plan([seq], ["window"], upstream={"source": changed}, index=index)
    assert len(calls) == 2


def test_a_broken_entry_is_a_miss(project, monkeypatch):
    first = planned(project)
    root = project.parent / "work" / plan_cache.DIRNAME
    files = sorted(root.iterdir())
    assert len(files) == 6 and not any(p.name.startswith(".tmp-") for p in files)
    files[0].write_bytes(files[0].read_bytes()[:20])             # truncated
    with gzip.open(files[1], "wt") as f:                         # valid gzip, wrong content
        f.write('{"version": 2, "key": "x", "n": 0}')
    doc = json.loads(gzip.decompress(files[2].read_bytes()))      # right header, a malformed item
    doc["paths"][0] = [1]
    files[2].write_bytes(gzip.compress(json.dumps(doc).encode()))
    doc = json.loads(gzip.decompress(files[3].read_bytes()))      # a dep that is no upstream item
    if any(doc["deps"]):
        doc["deps"] = [[d + 10**6 for d in ds] for ds in doc["deps"]]
    else:
        doc["fingerprints"] = doc["fingerprints"][:-1]
    files[3].write_bytes(gzip.compress(json.dumps(doc).encode()))
    calls = counting(monkeypatch)
    assert planned(project) == first and len(calls) == 4
    assert len(sorted(root.iterdir())) == 6                      # rewritten, old keys not kept


def test_entries_round_trip_exactly(project):
    """Tuples and non-str keys in meta come back as they were; a value JSON cannot hold
    exactly (a Path) makes the piece uncached, not wrong."""
    meta = {"a": (1, 2.5, "x", None, True), "b": [1, [2, (3,)]], "c": {1: "one", "k": -0.0},
            "d": 1e-300, "e": 2 ** 70, "f": float("inf")}
    ups = [Item(key="s/j", inputs=("/x/j",)), Item(key="s/i")]
    items = [Item(key="s/k", inputs=("/x/y",), deps=(("u", "s/i"), ("u", "s/j")), meta=meta),
             Item(key="s/l", meta={})]
    piece = plan_cache.CachedPiece(items, [(2, "st", "s/k", 7), (2, "st", "s/l", 8)], ["f1", "f2"], "h")
    cache = plan_cache.PlanCache(project.parent / "work")
    assert cache.store("st", "s", "k" * 32, piece, {"u": ups})
    back = cache.load("st", "s", "k" * 32, {"u": ups})
    assert back == piece and back.items[0].deps[0] == ("u", "s/i") and type(back.items[0].meta["a"]) is tuple
    assert type(back.items[0].meta["b"][1][1]) is tuple and type(back.items[0].meta["b"]) is list
    assert list(back.items[0].meta["c"]) == [1, "k"] and type(back.items[0].meta["e"]) is int
    assert back.part_values[0][2] is back.items[0].key          # the key column is the items' keys
    assert cache.load("st", "s", "k" * 32, {"u": ups[:1]}) is None    # other upstream: a miss
    assert not cache.store("st", "s", "p" * 32, plan_cache.CachedPiece(
        [Item(key="s/k", meta={"p": Path("/x")})], [(1,)], ["f"], "h"), {})
    assert not cache.store("st", "s", "q" * 32, plan_cache.CachedPiece(
        [Item(key="s/k", deps=(("u", "s/zz"),))], [(1,)], ["f"], "h"), {"u": ups})


@pytest.mark.slow
def test_real_stages_cached_plan_is_the_fresh_plan(small_drive, tmp_path, monkeypatch):
    from pipeline.stages import accumulate, fuse, segment
    doc = yaml.safe_load((REPO / "stages.yaml").read_text())
    doc["dataset"].update(name="small", sequences=[str(small_drive)])
    doc["paths"] = {"work": str(tmp_path / "work"), "shards": str(tmp_path / "shards"), "runs": str(tmp_path / "runs")}
    doc["stages"]["segment"].update(cameras=["stereo/centre"], lidars=["velodyne_left"])
    cfg_path = tmp_path / "stages.yaml"
    cfg_path.write_text(yaml.safe_dump(doc, sort_keys=False))
    fresh = planned(cfg_path, cache=False)
    assert planned(cfg_path) == fresh                       # cold: stored
    calls: list[str] = []
    for mod in (segment, fuse, accumulate):
        monkeypatch.setattr(mod, "plan", lambda ctx, params, _p=mod.plan, _n=mod.NAME: calls.append(_n) or _p(ctx, params))
    warm = planned(cfg_path)
    assert calls == [] and warm == fresh and all(len(v) > 0 for v in warm.values())
