"""A shards module that writes only a manifest (the sample count): the scale benchmark
measures the engine, not the shard writer (tests/bench/bench_shards.py does)."""

from __future__ import annotations

import json
from pathlib import Path

SCHEMA_VERSION = 1


def write_dataset(sample_paths, out_dir, *, name, fingerprint, config, samples_per_shard, compression,
                  compression_level, progress, map_fn=None, warn=None) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest = {"schema_version": SCHEMA_VERSION, "name": name, "fingerprint": fingerprint,
                "splits": {"train": len(list(sample_paths))}, "shards": []}
    (out_dir / "manifest.json").write_text(json.dumps(manifest))
    return manifest


def verify_dataset(out_dir) -> list[str]:
    return [] if (Path(out_dir) / "manifest.json").is_file() else [f"{out_dir}: no manifest.json"]
