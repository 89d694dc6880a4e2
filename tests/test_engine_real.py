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
    doc["stages"]["accumulate"]["resolve"] = "vote"
    cfg_path.write_text(yaml.safe_dump(doc, sort_keys=False))
    plan = build_plan(load_config(cfg_path))
    changed = {s: sum(pi.state != "done" for pi in plan.items[s]) for s in plan.stages}
    assert changed["segment"] == 0 and changed["fuse"] == 0
    assert changed["accumulate"] == len(plan.items["accumulate"]) and changed["stack"] == len(plan.items["stack"])
