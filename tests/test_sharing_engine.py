"""End to end with the engine: teammate A runs the (toy) pipeline with the real shard writer and
pushes; teammate B, same config elsewhere, gets the shards by a verified pull, not a recompute."""

from __future__ import annotations

from pathlib import Path

import yaml

from pipeline.config import load_config
from pipeline.engine.runner import run_pipeline
from pipeline.shards import open_dataset, verify_dataset
from pipeline.sharing import push
from tests.toy_stages.project import make_project


def _run(cfg: Path) -> tuple[int, list[str]]:
    lines: list[str] = []
    rc = run_pipeline(load_config(cfg), scheduler="synchronous", progress=False, out=lines.append,
                      shards="pipeline.shards")
    return rc, lines


def _set_remote(cfg: Path, url: str) -> None:
    doc = yaml.safe_load(cfg.read_text())
    doc["remote"]["url"] = url
    cfg.write_text(yaml.safe_dump(doc, sort_keys=False))


def test_teammate_pulls_instead_of_recomputing(tmp_path):
    shared = tmp_path / "shared"
    cfg_a = make_project(tmp_path / "alice", n_items=4)
    rc, out = _run(cfg_a)
    assert rc == 0, out
    dataset_a = tmp_path / "alice" / "shards" / "toy"
    assert verify_dataset(dataset_a) == []
    push(dataset_a, str(shared), progress=False)

    cfg_b = make_project(tmp_path / "bob", n_items=4)
    _set_remote(cfg_b, str(shared))
    rc, out = _run(cfg_b)
    assert rc == 0, out
    fp = open_dataset(dataset_a).fingerprint
    assert out[-1] == f"pulled dataset {fp} from {shared} instead of recomputing"
    assert not (tmp_path / "bob" / "work" / "source.manifest.jsonl").exists()  # nothing computed
    dataset_b = tmp_path / "bob" / "shards" / "toy"
    assert verify_dataset(dataset_b) == []
    assert {p.name: p.read_bytes() for p in dataset_b.iterdir()} == {p.name: p.read_bytes() for p in dataset_a.iterdir()}
    # A config change gives another fingerprint: nothing to pull, so B computes.
    doc = yaml.safe_load(cfg_b.read_text())
    doc["seed"] = 4
    cfg_b.write_text(yaml.safe_dump(doc, sort_keys=False))
    rc, out = _run(cfg_b)
    assert rc == 0 and not any("pulled" in line for line in out)
    assert open_dataset(dataset_b).fingerprint != fp and verify_dataset(dataset_b) == []
