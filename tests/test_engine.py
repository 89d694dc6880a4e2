"""The engine on toy stages with the synchronous scheduler: caching, invalidation by params /
code / inputs, --force, failures and retries, dry-run, status, dag, remote reuse."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.config import load_config
from pipeline.engine import fingerprint as fpmod
from pipeline.engine.manifest import StageManifest
from pipeline.engine.plan import build_plan
from pipeline.engine.report import mermaid, status_dict
from pipeline.engine.runner import run_pipeline
from pipeline.errors import PipelineError
from tests.toy_stages import fake_shards
from tests.toy_stages.project import make_project

REPO = Path(__file__).resolve().parents[1]
N = 6  # items per drive; two drives


def run(cfg_path: Path, **kw) -> tuple[int, list[str]]:
    lines: list[str] = []
    kw.setdefault("scheduler", "synchronous")
    kw.setdefault("shards", fake_shards)
    rc = run_pipeline(load_config(cfg_path), progress=False, out=lines.append, **kw)
    return rc, lines


def records(root: Path, stage: str) -> dict[str, dict]:
    return StageManifest(root / "work", stage).load()


def mtimes(root: Path, stage: str) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in sorted((root / "work").glob(f"*/{stage}/**/*.*"))}


def edit_yaml(path: Path, fn) -> None:
    doc = yaml.safe_load(path.read_text())
    fn(doc)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))


@pytest.fixture
def project(tmp_path) -> Path:
    make_project(tmp_path, n_items=N)
    return tmp_path


def test_first_run_writes_everything_and_second_run_nothing(project):
    rc, out = run(project / "stages.yaml")
    assert rc == 0, out
    for stage in ("source", "window", "sample"):
        recs = records(project, stage)
        assert len(recs) == 2 * N and all(r["status"] == "done" for r in recs.values())
        r = recs["drive-a/toy/1010"]
        path = project / "work" / r["output"]
        assert path.stat().st_size == r["bytes"]
        assert r["blake2b"] == fpmod.file_digest(path)
        assert set(r) >= {"key", "fingerprint", "parts", "output", "blake2b", "bytes", "status", "duration_s",
                          "info", "time"}
    assert records(project, "window")["drive-a/toy/1000"]["info"] == {"n": 2}  # first item: itself + next
    assert records(project, "window")["drive-a/toy/1010"]["info"] == {"n": 3}
    # window 1010 = source 1000 + 1010 + 1020
    w = np.load(project / "work/drive-a/window/toy/1010.npz")["total"]
    src = [np.load(project / f"work/drive-a/source/toy/{t}.npy") for t in (1000, 1010, 1020)]
    np.testing.assert_allclose(w, np.sum(src, axis=0))
    manifest = json.loads((project / "shards/toy/manifest.json").read_text())
    assert sum(manifest["splits"].values()) == 2 * N
    assert any("written to" in line for line in out)
    before = {s: mtimes(project, s) for s in ("source", "window", "sample")}
    rc, out = run(project / "stages.yaml")
    assert rc == 0 and any("up to date" in line for line in out)
    # the dataset gone: nothing reruns, only the shards are written again
    import shutil
    shutil.rmtree(project / "shards")
    rc, out = run(project / "stages.yaml")
    assert rc == 0
    assert "source: 0 of 12 items to run" in out and "sample: 0 of 12 items to run" in out
    assert {s: mtimes(project, s) for s in before} == before
    assert (project / "shards/toy/manifest.json").is_file()


def test_param_change_reruns_that_stage_and_downstream_only(project):
    assert run(project / "stages.yaml")[0] == 0
    src_before, win_before = mtimes(project, "source"), mtimes(project, "window")
    edit_yaml(project / "stages.yaml", lambda d: d["stages"]["window"].update(offset=2.5))
    plan = build_plan(load_config(project / "stages.yaml"))
    assert {pi.reason for pi in plan.items["window"]} == {"stale: params changed"}
    assert {pi.reason for pi in plan.items["sample"]} == {"stale: upstream changed"}
    assert {pi.state for pi in plan.items["source"]} == {"done"}
    rc, out = run(project / "stages.yaml", dry_run=True)
    assert "window: 12 of 12 items would run (12 stale: params changed)" in out
    assert mtimes(project, "window") == win_before  # dry run touches nothing
    rc, out = run(project / "stages.yaml")
    assert rc == 0
    assert mtimes(project, "source") == src_before
    win_after = mtimes(project, "window")
    assert all(win_after[k] != win_before[k] for k in win_before)
    assert "source: 0 of 12 items to run" in out


def test_input_change_reruns_only_affected_items(project):
    assert run(project / "stages.yaml")[0] == 0
    (project / "raw/drive-a/toy/1030.txt").write_text("42\n")
    plan = build_plan(load_config(project / "stages.yaml"))
    stale = {s: sorted(pi.key for pi in plan.items[s] if pi.state != "done") for s in plan.stages}
    assert stale["source"] == ["drive-a/toy/1030"]
    assert stale["window"] == ["drive-a/toy/1020", "drive-a/toy/1030", "drive-a/toy/1040"]
    assert stale["sample"] == stale["window"]
    assert plan.index[("source", "drive-a/toy/1030")].reason == "stale: inputs changed"
    rc, out = run(project / "stages.yaml")
    assert rc == 0 and "window: 3 of 12 items to run (3 stale: upstream changed)" in out


def test_force_reruns_stage_and_downstream(project):
    assert run(project / "stages.yaml")[0] == 0
    src = mtimes(project, "source")
    rc, out = run(project / "stages.yaml", force=("window",))
    assert rc == 0
    assert "window: 12 of 12 items to run (12 forced)" in out
    assert "sample: 12 of 12 items to run (12 upstream reruns)" in out
    assert mtimes(project, "source") == src
    with pytest.raises(PipelineError, match="unknown stage 'nope'"):
        run(project / "stages.yaml", force=("nope",))


def test_missing_output_reruns_that_item(project):
    assert run(project / "stages.yaml")[0] == 0
    (project / "work/drive-b/sample/toy/1020.npz").unlink()
    assert run(project / "stages.yaml")[1][0].endswith("nothing to do")  # the dataset is what counts
    (project / "shards/toy/manifest.json").unlink()
    plan = build_plan(load_config(project / "stages.yaml"))
    assert [(pi.key, pi.reason) for pi in plan.items["sample"] if pi.state != "done"] == [
        ("drive-b/toy/1020", "output missing")]
    rc, out = run(project / "stages.yaml")
    assert rc == 0 and "sample: 1 of 12 items to run (1 output missing)" in out


def test_code_change_reruns_stage_and_downstream(tmp_path, monkeypatch):
    """A private copy of the window stage (and a helper it imports) in a temporary package."""
    pkg = tmp_path / "toypkg_code"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "helper.py").write_text("OFFSET = 0.0\n")
    src = (REPO / "tests/toy_stages/window.py").read_text()
    src = src.replace("from pipeline.stage_api import", "from toypkg_code.helper import OFFSET\nfrom pipeline.stage_api import")
    (pkg / "window.py").write_text(src)
    monkeypatch.syspath_prepend(str(tmp_path))
    root = tmp_path / "proj"
    make_project(root, n_items=N, stages={"window": {"module": "toypkg_code.window"}})
    assert run(root / "stages.yaml")[0] == 0
    closure = fpmod.module_closure("toypkg_code.window")
    assert {"toypkg_code.window", "toypkg_code.helper", "pipeline.stage_api"} <= set(closure)
    assert "numpy" not in closure
    (pkg / "helper.py").write_text("OFFSET = 0.0  # a comment is a code change too\n")
    plan = build_plan(load_config(root / "stages.yaml"))
    assert {pi.reason for pi in plan.items["window"]} == {"stale: code changed"}
    assert {pi.state for pi in plan.items["source"]} == {"done"}
    assert {pi.reason for pi in plan.items["sample"]} == {"stale: upstream changed"}
    src_before = mtimes(root, "source")
    rc, out = run(root / "stages.yaml")
    assert rc == 0 and "window: 12 of 12 items to run (12 stale: code changed)" in out
    assert mtimes(root, "source") == src_before


def test_real_stage_code_hash_covers_imported_pipeline_modules():
    closure = fpmod.module_closure("pipeline.stages.accumulate")
    assert "pipeline.stages.accumulate" in closure
    assert any(m.startswith("pipeline.geometry") for m in closure)
    assert not any(m.startswith("pipeline.engine") for m in closure)


def _walk_imports(source: str) -> list[str]:
    """The reference: every Import / ImportFrom node ``ast.walk`` visits, as text."""
    import ast
    return sorted(ast.dump(n) for n in ast.walk(ast.parse(source)) if isinstance(n, (ast.Import, ast.ImportFrom)))


NESTED_IMPORTS = textwrap.dedent("""
    import a.b as c, d
    from . import e
    from ..f import g, h as i
    def fn(x):
        import j
        if x:
            from k import l
        elif x > 1:
            import m
        else:
            for _ in x:
                import n
            else:
                import o
        while x:
            import p
        return x
    class K:
        import q
        async def meth(self):
            async with self as s:
                import r
            async for _ in s:
                from s import t
    try:
        import u
    except ImportError:
        import v
    else:
        import w
    finally:
        import x
    with open(__file__) as fh:
        import y
    match fh:
        case 1:
            import z
        case _:
            from zz import *
    lam = lambda: __import__("not_a_statement")
""")


def test_import_statements_finds_what_ast_walk_finds():
    """The statement-only search (no expression visited) against ast.walk: a source with an
    import in every kind of block, and every module of the repository."""
    import ast
    found = lambda src: sorted(ast.dump(n) for n in fpmod._import_statements(ast.parse(src).body))
    assert found(NESTED_IMPORTS) == _walk_imports(NESTED_IMPORTS) and len(_walk_imports(NESTED_IMPORTS)) == 19
    repo = Path(__file__).resolve().parents[1]
    for path in sorted([*repo.glob("pipeline/**/*.py"), *repo.glob("model/**/*.py"), *repo.glob("tests/**/*.py")]):
        src = path.read_text(encoding="utf-8")
        assert found(src) == _walk_imports(src), path


def test_failure_is_recorded_run_continues_and_retry_runs_only_failed(project):
    bad = project / "raw/drive-a/toy/1020.txt"
    bad.write_text("garbage\n")
    rc, out = run(project / "stages.yaml")
    assert rc == 1
    src = records(project, "source")
    rec = src["drive-a/toy/1020"]
    assert rec["status"] == "failed" and str(bad) in rec["error"] and "expected a number" in rec["error"]
    assert "\n" not in rec["error"] and "Traceback" in rec["traceback"] and "FormatError" in rec["traceback"]
    assert sum(r["status"] == "done" for r in src.values()) == 2 * N - 1
    win = records(project, "window")
    skipped = sorted(k for k, r in win.items() if r["status"] == "skipped")
    assert skipped == ["drive-a/toy/1010", "drive-a/toy/1020", "drive-a/toy/1030"]
    assert win["drive-a/toy/1010"]["error"] == "upstream failed: source/drive-a/toy/1020"
    assert sum(r["status"] == "done" for r in win.values()) == 2 * N - 3
    smp = records(project, "sample")
    assert sorted(k for k, r in smp.items() if r["status"] == "skipped") == skipped
    assert any(line.startswith("FAILED:") for line in out)
    assert any(str(bad) in line for line in out)
    assert not (project / "shards/toy").exists()
    # status says why
    st = status_dict(build_plan(load_config(project / "stages.yaml")))
    assert st["stages"]["source"]["failed"] == 1 and st["stages"]["window"]["skipped"] == 3
    assert str(bad) in st["stages"]["source"]["failures"][0]["error"]
    # still broken: the same failure again, nothing else reruns
    rc, out = run(project / "stages.yaml")
    assert rc == 1 and "source: 1 of 12 items to run (1 failed before)" in out
    # fixed: only the failed and skipped items run
    bad.write_text("1.0\n")
    rc, out = run(project / "stages.yaml")
    assert rc == 0, out
    assert "source: 1 of 12 items to run (1 failed before)" in out
    assert "window: 3 of 12 items to run (3 skipped before)" in out
    assert (project / "shards/toy/manifest.json").is_file()


def test_stale_tmp_files_are_cleaned_and_never_trusted(project):
    assert run(project / "stages.yaml")[0] == 0
    stray = project / "work/drive-a/window/toy/.tmp-deadbeef-1000.npz"
    stray.write_bytes(b"half written")
    (project / "work/drive-a/window/toy/1000.npz").unlink()
    rc, out = run(project / "stages.yaml")
    assert rc == 0 and not stray.exists()
    assert any("removed 1 temporary files" in line for line in out)
    assert not list((project / "work").rglob(".tmp-*"))


def test_dry_run_changes_nothing(project):
    rc, out = run(project / "stages.yaml", dry_run=True)
    assert rc == 0
    assert out[:3] == ["source: 12 of 12 items would run (12 new)", "window: 12 of 12 items would run (12 new)",
                       "sample: 12 of 12 items would run (12 new)"]
    assert not (project / "work" / "source.manifest.jsonl").exists()


def test_stage_selection_runs_only_those_stages(project):
    rc, out = run(project / "stages.yaml", stages=["source"])
    assert rc == 0 and not (project / "shards/toy").exists()
    assert not records(project, "window") and len(records(project, "source")) == 2 * N
    rc, out = run(project / "stages.yaml", stages=["sample"])
    assert rc == 1 and any("blocked" in line for line in out)
    assert not records(project, "sample")
    rc, out = run(project / "stages.yaml", stages=["window", "sample"])
    assert rc == 0 and (project / "shards/toy/manifest.json").is_file()


def test_remote_reuse_pulls_instead_of_computing(project, monkeypatch):
    import pipeline.sharing as sharing
    calls = []

    def fake_pull(url, fingerprint, dest):
        calls.append((url, fingerprint, Path(dest)))
        return True

    monkeypatch.setattr(sharing, "pull_if_available", fake_pull)
    edit_yaml(project / "stages.yaml", lambda d: d["remote"].update(url="remote-store"))
    cfg = load_config(project / "stages.yaml")
    fp = build_plan(cfg).dataset_fingerprint()
    rc, out = run(project / "stages.yaml")
    assert rc == 0
    assert calls == [(str(project / "remote-store"), fp, project / "shards" / "toy")]
    assert out[-1] == f"pulled dataset {fp} from {project / 'remote-store'} instead of recomputing"
    assert not (project / "work/source.manifest.jsonl").exists()
    rc, out = run(project / "stages.yaml", remote=False)
    assert rc == 0 and len(calls) == 1 and (project / "shards/toy/manifest.json").is_file()


def test_dataset_fingerprint_depends_on_items_and_shard_settings(project):
    fp = build_plan(load_config(project / "stages.yaml")).dataset_fingerprint()
    edit_yaml(project / "stages.yaml", lambda d: d["shards"].update(samples_per_shard=3))
    fp_shards = build_plan(load_config(project / "stages.yaml")).dataset_fingerprint()
    edit_yaml(project / "stages.yaml", lambda d: d["stages"]["source"].update(scale=2.0))
    fp_params = build_plan(load_config(project / "stages.yaml")).dataset_fingerprint()
    edit_yaml(project / "stages.yaml", lambda d: d["stages"]["source"].update(scale=1.0))
    edit_yaml(project / "stages.yaml", lambda d: d["shards"].update(samples_per_shard=2))
    assert len({fp, fp_shards, fp_params}) == 3
    assert build_plan(load_config(project / "stages.yaml")).dataset_fingerprint() == fp


def test_dag_is_mermaid_with_counts_and_upstream_edges(project):
    plan = build_plan(load_config(project / "stages.yaml"))
    text = mermaid(plan.stages, plan.upstream, {s: len(plan.items[s]) for s in plan.stages})
    assert text.splitlines()[0] == "flowchart LR"
    assert 'st_source["source<br/>12 items"]' in text
    assert "st_source --> st_window" in text and "st_window --> st_sample" in text
    assert "st_sample --> shards" in text and "st_source --> st_sample" not in text


def test_status_and_dag_cli_import_neither_torch_nor_distributed(project):
    code = textwrap.dedent(f"""
        import sys, json, io, contextlib
        from pipeline.__main__ import main
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            rc = main(["status", "--config", {str(project / 'stages.yaml')!r}, "--json"])
            rc2 = main(["dag", "--config", {str(project / 'stages.yaml')!r}])
        bad = [m for m in ("torch", "distributed") if m in sys.modules]
        print(json.dumps({{"rc": rc, "rc2": rc2, "bad": bad, "out": buf.getvalue()}}))
    """)
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout.splitlines()[-1])
    assert res["rc"] == 0 and res["rc2"] == 0 and res["bad"] == []
    st = json.loads(res["out"][: res["out"].index("flowchart")])
    assert st["stages"]["source"]["missing"] == 2 * N and st["stages"]["source"]["done"] == 0
    assert "st_window --> st_sample" in res["out"]


def test_plan_errors_are_clear(project):
    edit_yaml(project / "stages.yaml", lambda d: d["dataset"].update(sequences=["raw/drive-a", "raw/drive-a"]))
    with pytest.raises(PipelineError, match="two sequences share the name 'drive-a'"):
        load_config(project / "stages.yaml")


def test_real_shard_writer_accepts_engine_output(project):
    """The real pipeline.shards (HDF5) on the toy samples: written, verified, counts match."""
    shards = pytest.importorskip("pipeline.shards")
    rc, out = run(project / "stages.yaml", shards=shards)
    assert rc == 0, out
    assert shards.verify_dataset(project / "shards/toy") == []
    manifest = json.loads((project / "shards/toy/manifest.json").read_text())
    splits = [str(np.load(p)["split"]) for p in sorted((project / "work").glob("*/sample/toy/*.npz"))]
    assert manifest["splits"] == {s: splits.count(s) for s in sorted(set(splits))} or \
        sum(manifest["splits"].values()) == len(splits)
    assert any(line.startswith("pixels per class:") for line in out)


def test_manifest_ignores_a_torn_line_and_last_record_wins(tmp_path):
    m = StageManifest(tmp_path, "toy")
    m.append({"key": "s/a", "status": "failed", "error": "x"})
    m.append({"key": "s/a", "status": "done", "bytes": 3})
    m.close()
    with open(m.path, "a") as f:
        f.write('{"key": "s/b", "status": "do')  # a run killed mid-line
    assert set(m.load()) == {"s/a"} and m.load()["s/a"]["status"] == "done"
    m.append({"key": "s/c", "status": "done"})
    m.close()
    assert set(m.load()) == {"s/a", "s/c"}
    m.compact()
    lines = m.path.read_text().splitlines()
    assert [json.loads(x)["key"] for x in lines] == ["s/a", "s/c"]


def test_batched_tasks_give_the_same_outputs_and_failure_semantics(tmp_path):
    plain, batched = tmp_path / "plain", tmp_path / "batched"
    for root in (plain, batched):
        make_project(root, n_items=N)
        (root / "raw/drive-b/toy/1030.txt").write_text("oops")
    rc1, _ = run(plain / "stages.yaml")
    rc2, _ = run(batched / "stages.yaml", batch=4)
    assert rc1 == rc2 == 1
    for stage in ("source", "window", "sample"):
        def summary(root):
            return {k: (r["status"], r.get("blake2b"), r.get("error", "").replace(str(root), "<root>"))
                    for k, r in records(root, stage).items()}

        assert summary(plain) == summary(batched)
    assert sum(r["status"] == "skipped" for r in records(batched, "window").values()) == 3


def test_portable_paths_rewrite_roots_and_keep_other_strings():
    from pipeline.engine.fingerprint import portable_paths

    roots = [("/a/proj", "@config"), ("/a/proj/data/raw/seq1", "@seq/seq1"), ("/a/proj/data/raw", "@calib/seq1")]
    meta = {"sequence": "/a/proj/data/raw/seq1", "calibration": "/a/proj/data/raw",
            "files": ["/a/proj/data/raw/seq1/radar/1.png", "/a/projX/y", "radar"], "n": 3}
    out = portable_paths(meta, roots)
    assert out == {"sequence": "@seq/seq1", "calibration": "@calib/seq1",
                   "files": ["@seq/seq1/radar/1.png", "/a/projX/y", "radar"], "n": 3}
    moved = portable_paths({"sequence": "/b/elsewhere/seq1"}, [("/b/elsewhere/seq1", "@seq/seq1")])
    assert moved["sequence"] == out["sequence"]


def test_auto_batch_packs_short_stages_but_leaves_every_worker_several_tasks():
    from pipeline.engine.graph import AUTO_BATCH_MAX, AUTO_TASKS_PER_WORKER, auto_batch
    rng = np.random.default_rng(3)
    for n, w in zip(rng.integers(0, 5000, 300), rng.integers(1, 33, 300)):
        b = auto_batch(int(n), int(w))
        tasks = -(-int(n) // b)
        assert 1 <= b <= AUTO_BATCH_MAX
        assert tasks >= min(int(n), AUTO_TASKS_PER_WORKER * int(w)), (n, w, b)
        if n >= AUTO_BATCH_MAX * AUTO_TASKS_PER_WORKER * w:
            assert b == AUTO_BATCH_MAX


def test_chunk_sizes_cover_every_item_once_and_taper_off_at_the_end():
    from pipeline.engine.graph import chunk_sizes
    rng = np.random.default_rng(5)
    for n, size, w in zip(rng.integers(0, 400, 200), rng.integers(1, 9, 200), rng.integers(1, 9, 200)):
        n, size, w = int(n), int(size), int(w)
        plain = chunk_sizes(n, size, w)
        assert sum(plain) == n and all(s == size for s in plain[:-1]) and (not plain or plain[-1] <= size)
        tapered = chunk_sizes(n, size, w, taper=True)
        assert sum(tapered) == n and all(1 <= s <= size for s in tapered)
        assert tapered == sorted(tapered, reverse=True)     # never a bigger task after a smaller one
        if n >= 2 * w:
            assert tapered[-1] == 1                         # the very last tasks are single items
        assert len(tapered) <= len(plain) + 2 * w * size     # a few more tasks, not one per item


def test_the_cluster_starts_early_only_where_the_run_will_use_it(tmp_path):
    from pipeline.engine.cluster import start_cluster_early
    make_project(tmp_path, n_items=2)
    cfg = load_config(tmp_path / "stages.yaml")
    assert not start_cluster_early(cfg, "synchronous", True, ())
    assert start_cluster_early(cfg, "local", True, ())             # no dataset yet
    cfg.dataset_dir.mkdir(parents=True)
    assert not start_cluster_early(cfg, "local", True, ())         # a re-run may find nothing to do
    assert start_cluster_early(cfg, "local", True, ("source",))    # forced: it runs


def test_dask_names_a_graph_without_walking_each_task_spec():
    """``client.get`` tokenizes the whole graph; every task embeds its stage's spec (the whole
    config), and hashing those took 1.5-2.3 s before the first task ran. The spec and item
    wrappers give dask a short token of their own instead."""
    from collections.abc import Mapping

    from dask.tokenize import normalize_token

    from pipeline.engine.tasks import ItemTask, StageSpec
    from pipeline.stage_api import Item

    class Untouchable(Mapping):
        def __getitem__(self, k):
            raise AssertionError("the config was walked")

        def __iter__(self):
            raise AssertionError("the config was walked")

        def __len__(self):
            raise AssertionError("the config was walked")

    def spec() -> StageSpec:
        return StageSpec(stage="s", module="m", params=None, work="/w", exts={}, seed=0, stage_params=Untouchable(),
                         calibration={})

    a, b = spec(), spec()
    assert normalize_token(a) == a.token and a.token != b.token   # two specs never share a token
    item = Item(key="seq/1", inputs=("/x",), deps=(), meta={"big": list(range(10))})
    assert normalize_token(ItemTask(item, "seq/s/1.npz")) == ("seq/1", "seq/s/1.npz")


def test_an_item_filter_runs_only_those_items_and_what_they_need(project):
    """The engine's item filter (what the in-process runner once offered): thin one stage, and
    only the upstream items the kept ones need run; the rest stay unplanned."""
    from pipeline.engine.report import stage_outcomes

    keep = {"drive-a/toy/1020"}

    def only(stage, items):
        return [it for it in items if stage != "sample" or it.key in keep]

    rc, out = run(project / "stages.yaml", item_filter=only)
    assert rc == 0, out
    runs = stage_outcomes(build_plan(load_config(project / "stages.yaml"), item_filter=only))
    assert [it.key for it in runs["sample"].items] == sorted(keep)
    window = runs["window"].items
    assert [it.key for it in window] == sorted(keep)
    assert {it.key for it in runs["source"].items} == {k for _, k in window[0].deps}
    assert not any(r.errors for r in runs.values())
    for name, r in runs.items():
        assert set(r.results) == {it.key for it in r.items}
        assert all(r.output(it.key).is_file() for it in r.items)
    # nothing outside the filter ran
    assert set(records(project, "sample")) == keep
    assert len(records(project, "source")) == len(runs["source"].items) < 2 * N


def test_a_config_variant_runs_in_its_own_work_dir(project):
    from pipeline.engine.variants import config_variant

    base = load_config(project / "stages.yaml")
    var = config_variant(base, {"window": {"half_width": 2}}, work=project / "v" / "work",
                         shards=project / "v" / "shards", path=project / "v" / "stages.yaml")
    assert var.work_dir == project / "v" / "work" and var.shards_dir == project / "v" / "shards"
    assert var.stage_params("window").half_width == 2
    assert var.stage_params("sample") == base.stage_params("sample")
    assert load_config(project / "v" / "stages.yaml").raw == var.raw
    rc, out = run(project / "v" / "stages.yaml")
    assert rc == 0, out
    assert not (project / "work").exists()
