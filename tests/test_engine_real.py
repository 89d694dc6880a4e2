"""The engine with the real stages (segment -> fuse -> accumulate -> stack) and the real
shard writer on the small simulated drive: runs end to end, then has nothing left to do,
and a changed accumulate param reruns accumulate and stack only."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.config import load_config
from pipeline.engine.manifest import StageManifest
from pipeline.engine.plan import build_plan
from pipeline.engine.runner import run_pipeline

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def test_real_stages_through_the_engine(small_drive, tmp_path):
    doc = yaml.safe_load((REPO / "stages.yaml").read_text())
    doc["dataset"].update(name="small", sequences=[str(small_drive)])
    doc["paths"] = {"work": str(tmp_path / "work"), "shards": str(tmp_path / "shards"), "runs": str(tmp_path / "runs")}
    doc["stages"]["segment"].update(cameras=["stereo/centre"], lidars=["velodyne_left"])
    doc["stages"]["accumulate"].update(window_before_s=2.0, window_after_s=2.0)
    cfg_path = tmp_path / "stages.yaml"
    cfg_path.write_text(yaml.safe_dump(doc, sort_keys=False))

    lines: list[str] = []
    rc = run_pipeline(load_config(cfg_path), scheduler="synchronous", progress=False, out=lines.append)
    assert rc == 0, "\n".join(lines)
    plan = build_plan(load_config(cfg_path))
    assert all(pi.state == "done" for s in plan.stages for pi in plan.items[s])
    assert len(plan.items["stack"]) > 0
    for pi in plan.items["stack"]:
        with np.load(pi.output) as z:
            assert {"radar", "label", "timestamp", "pose", "sequence", "split", "resolution_m"} <= set(z.files)
            assert z["radar"].dtype == np.uint8 and z["radar"].shape[0] == 3
    splits = [r["info"]["split"] for r in StageManifest(tmp_path / "work", "stack").load().values()]
    manifest = json.loads((tmp_path / "shards/small/manifest.json").read_text())
    assert manifest["fingerprint"] == plan.dataset_fingerprint()
    assert sum(manifest["splits"].values()) == sum(s != "none" for s in splits)

    lines.clear()
    assert run_pipeline(load_config(cfg_path), scheduler="synchronous", progress=False, out=lines.append) == 0
    assert lines[-1].endswith("nothing to do")

    # A param that only accumulate reads (lidar_stride also decides which scans segment and
    # fuse plan, so it would add upstream items).
    doc["stages"]["accumulate"]["resolve"] = {"vote": "random", "random": "vote"}[doc["stages"]["accumulate"]["resolve"]]
    cfg_path.write_text(yaml.safe_dump(doc, sort_keys=False))
    plan = build_plan(load_config(cfg_path))
    changed = {s: sum(pi.state != "done" for pi in plan.items[s]) for s in plan.stages}
    assert changed["segment"] == 0 and changed["fuse"] == 0
    assert changed["accumulate"] == len(plan.items["accumulate"]) and changed["stack"] == len(plan.items["stack"])


def test_real_stages_planned_in_pieces_give_the_whole_plan(small_drive, tmp_path, monkeypatch):
    """segment, fuse and accumulate say PLAN_PER_SEQUENCE: planned one drive and stage at a
    time (what a streamed run does), two drives give the whole plan's items and fingerprints,
    stack planned last over both."""
    from pipeline.engine.plan import Planner, plan_pieces

    drives = []
    for name in ("drive-a", "drive-b"):
        d = tmp_path / "raw" / name
        d.mkdir(parents=True)
        for entry in small_drive.iterdir():
            (d / entry.name).symlink_to(entry.resolve())
        drives.append(str(d))
    doc = yaml.safe_load((REPO / "stages.yaml").read_text())
    doc["dataset"].update(name="two", sequences=drives, calibration=str(small_drive.parent))
    doc["paths"] = {"work": str(tmp_path / "work"), "shards": str(tmp_path / "shards"), "runs": str(tmp_path / "runs")}
    doc["stages"]["segment"].update(cameras=["stereo/centre"], lidars=["velodyne_left"])
    doc["shards"]["samples_per_shard"] = 4                     # several shards
    cfg_path = tmp_path / "stages.yaml"
    cfg_path.write_text(yaml.safe_dump(doc, sort_keys=False))
    cfg = load_config(cfg_path)

    whole = build_plan(cfg)
    pieces = list(plan_pieces(Planner(cfg)))
    assert [p.stages for p, *_ in pieces] == [["segment"], ["fuse"], ["accumulate"]] * 2 + [["stack"]]
    got = {s: [(pi.key, pi.fingerprint) for p, *_ in pieces for pi in p.items.get(s, [])] for s in whole.stages}
    assert got == {s: [(pi.key, pi.fingerprint) for pi in whole.items[s]] for s in whole.stages}
    assert all(len(whole.items[s]) > 0 for s in whole.stages)
    assert {pi.item.sequence for pi in whole.items["accumulate"]} == {"drive-a", "drive-b"}

    # run streamed in small chunks (planned piece by piece, each shard written as its samples
    # are done) and as one graph (the shards written after it): the same outputs, and the very
    # bytes of every shard, index.parquet and manifest.json (the same paths: the manifest
    # holds the config)
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    doc["paths"] = {k: str(tmp_path / "run" / k) for k in ("work", "shards", "runs")}
    cfg_path.write_text(yaml.safe_dump(doc, sort_keys=False))
    digests, fingerprints, datasets = [], [], []
    for name, chunk_items in (("one", 0), ("chunked", 40)):
        lines: list[str] = []
        timings: dict = {}
        rc = run_pipeline(load_config(cfg_path), scheduler="synchronous", progress=False, out=lines.append,
                          chunk_items=chunk_items, timings=timings)
        assert rc == 0, "\n".join(lines)
        assert (timings["n_chunks"] == 1) == (chunk_items == 0), timings
        (tmp_path / "run").rename(tmp_path / name)
        digests.append({(s, k): r["blake2b"] for s in whole.stages
                        for k, r in StageManifest(tmp_path / name / "work", s).load().items()})
        dataset = tmp_path / name / "shards/two"
        manifest = json.loads((dataset / "manifest.json").read_text())
        fingerprints.append((manifest["fingerprint"], manifest["splits"]))
        datasets.append({p.name: p.read_bytes() for p in sorted(dataset.iterdir())})
        n_shards = len(manifest["shards"])
        streamed = (0, n_shards) if chunk_items == 0 else (n_shards, 0)
        assert (timings["shards_streamed"], timings["shards_after"]) == streamed, timings
        assert n_shards > 3 and not [p for p in dataset.parent.iterdir() if p.name.startswith(".")]
    assert digests[0] == digests[1] and len(digests[0]) == sum(len(v) for v in whole.items.values())
    assert fingerprints[0] == fingerprints[1] and fingerprints[0][0] == whole.dataset_fingerprint()
    assert datasets[0].keys() == datasets[1].keys() and {"index.parquet", "manifest.json"} <= datasets[0].keys()
    assert [n for n in datasets[0] if datasets[0][n] != datasets[1][n]] == []
