"""A stand-in for pipeline.shards with the contract's signatures (write_dataset,
verify_dataset): npz shards instead of HDF5, the same manifest.json fields. Lets the engine
tests run without the real shard writer."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np

SCHEMA_VERSION = 1
CLASS_NAMES = ["Empty", "Construction", "Pole-like", "Pedestrian", "Vehicle", "Bike-like", "Vegetation"]
FIELDS = ("radar", "label", "timestamp", "pose", "sequence")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_dataset(sample_paths, out_dir, *, name, fingerprint, config, samples_per_shard, compression,
                  compression_level, progress, map_fn=None, warn=None):   # map_fn: tiny shards, written here; no warnings
    out_dir = Path(out_dir)
    samples = []
    for p in sample_paths:
        with np.load(p) as z:
            s = {k: z[k] for k in z.files}
        if str(s["split"]) != "none":
            samples.append(s)
    samples.sort(key=lambda s: (str(s["split"]), str(s["sequence"]), int(s["timestamp"])))
    tmp = out_dir.with_name(out_dir.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    shards, splits = [], {}
    for split in sorted({str(s["split"]) for s in samples}):
        mine = [s for s in samples if str(s["split"]) == split]
        splits[split] = len(mine)
        chunks = [mine[i:i + samples_per_shard] for i in range(0, len(mine), samples_per_shard)]
        for i, chunk in enumerate(chunks):
            fname = f"{split}-{i:05d}-of-{len(chunks):05d}.npz"
            arrays = {k: np.stack([np.asarray(s[k]) for s in chunk]) for k in FIELDS}
            with open(tmp / fname, "wb") as f:
                np.savez(f, **arrays)
            counts = np.bincount(arrays["label"].ravel(), minlength=256)[:7]
            shards.append({"file": fname, "split": split, "samples": len(chunk), "sha256": _sha256(tmp / fname),
                           "bytes": (tmp / fname).stat().st_size, "class_pixels": [int(c) for c in counts]})
    manifest = {"schema_version": SCHEMA_VERSION, "name": name, "fingerprint": fingerprint, "created": "fake",
                "config": config, "class_names": CLASS_NAMES, "resolution_m": 0.5, "width_px": 8,
                "splits": splits, "shards": shards}
    (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
    if out_dir.exists():
        shutil.rmtree(out_dir)
    os.replace(tmp, out_dir)
    return manifest


def verify_dataset(out_dir) -> list[str]:
    out_dir = Path(out_dir)
    try:
        manifest = json.loads((out_dir / "manifest.json").read_text())
    except (OSError, ValueError) as err:
        return [f"{out_dir / 'manifest.json'}: {err}"]
    problems = []
    for sh in manifest["shards"]:
        p = out_dir / sh["file"]
        if not p.is_file() or _sha256(p) != sh["sha256"]:
            problems.append(f"{p}: checksum mismatch")
    return problems


def read_all(out_dir) -> dict[str, dict[str, np.ndarray]]:
    """file -> arrays, for comparing two datasets array for array."""
    out = {}
    for p in sorted(Path(out_dir).glob("*.npz")):
        with np.load(p) as z:
            out[p.name] = {k: z[k] for k in z.files}
    return out
