"""Write a toy project (drives of numbered text files + a stages.yaml using the toy stages)."""

from __future__ import annotations

from pathlib import Path

import yaml

TOY_STAGES = {
    "source": {"module": "tests.toy_stages.source"},
    "window": {"module": "tests.toy_stages.window"},
    "sample": {"module": "tests.toy_stages.sample"},
}


def make_drive(root: Path, name: str, n: int, start: int = 1000) -> Path:
    seq = root / "raw" / name
    (seq / "toy").mkdir(parents=True, exist_ok=True)
    for i in range(n):
        (seq / "toy" / f"{start + 10 * i}.txt").write_text(f"{i * 0.5}\n")
    return seq


def make_project(root: Path, *, n_items: int = 6, sequences: tuple[str, ...] = ("drive-a", "drive-b"),
                 stages: dict | None = None, extra: dict | None = None) -> Path:
    """A toy stages.yaml under ``root`` (paths relative to it); returns the config path."""
    for name in sequences:
        make_drive(root, name, n_items)
    stage_cfg = {k: dict(v) for k, v in TOY_STAGES.items()}
    for k, v in (stages or {}).items():
        stage_cfg.setdefault(k, {}).update(v)
    doc = {
        "dataset": {"name": "toy", "sequences": [f"raw/{s}" for s in sequences]},
        "paths": {"work": "work", "shards": "shards", "runs": "runs"},
        "seed": 3,
        "stages": stage_cfg,
        "shards": {"samples_per_shard": 2, "compression": "gzip", "compression_level": 1},
        "remote": {"url": None, "reuse": True},
    }
    doc.update(extra or {})
    path = root / "stages.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path
