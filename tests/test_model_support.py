"""Tiny shard datasets written with h5py in exactly the format of pipeline/README.md "Shards"
(independent of the shard writer, pipeline/shards/; index.parquet by pipeline/sample_index.py),
for the model tests and benchmarks.

Each sample's radar is random uint8 except channel 2, which is constant = the sample's id (so a
test can tell samples apart after flips); channel 1 carries an asymmetric ramp (row + column)
so flips are visible; the label is a deterministic function of channel 0 (``label_fn``), and so
is the truth when asked for (``truth_fn``: schema 2's ``truth`` dataset, ``has_truth``)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Callable

import h5py
import numpy as np

from pipeline import sample_index

CLASS_NAMES = ["Empty", "Construction", "Pole-like", "Pedestrian", "Vehicle", "Bike-like", "Vegetation"]


def label_mod7(radar0: np.ndarray) -> np.ndarray:
    """label = radar[0] % 7, and 255 (ignore) where radar[0] >= 250."""
    lab = (radar0 % 7).astype(np.uint8)
    lab[radar0 >= 250] = 255
    return lab


def truth_shifted(radar0: np.ndarray) -> np.ndarray:
    """A truth unlike label_mod7: (radar[0] // 3) % 7, and 255 (hidden) where radar[0] < 10."""
    truth = ((radar0 // 3) % 7).astype(np.uint8)
    truth[radar0 < 10] = 255
    return truth


def _class_pixels(images: np.ndarray) -> list[int]:
    return np.bincount(images[images != 255], minlength=7).astype(int).tolist()


def label_bands(radar0: np.ndarray) -> np.ndarray:
    """A learnable rule: intensity bands of channel 0 -> class (0 below 100)."""
    return np.where(radar0 < 100, 0, (radar0.astype(np.int64) - 100) // 26 + 1).clip(0, 6).astype(np.uint8)


def make_radar(rng: np.random.Generator, sample_id: int, size: int, blobby: bool, block_px: int = 1
               ) -> np.ndarray:
    radar = np.empty((3, size, size), np.uint8)
    if block_px > 1:  # piecewise-constant blocks: labels a stride-4 network can resolve
        cells = rng.integers(0, 256, (-(-size // block_px),) * 2)
        radar[0] = np.kron(cells, np.ones((block_px, block_px), np.int64))[:size, :size]
    elif blobby:  # mostly dark with bright squares: closer to a radar scan, compressible
        base = rng.integers(0, 60, (size, size))
        for _ in range(max(1, size // 16)):
            y, x = rng.integers(0, size - 8, 2)
            s = int(rng.integers(3, 9))
            base[y:y + s, x:x + s] = rng.integers(100, 256)
        radar[0] = base
    else:
        radar[0] = rng.integers(0, 256, (size, size))
    yy, xx = np.mgrid[0:size, 0:size]
    radar[1] = ((2 * yy + xx) % 256).astype(np.uint8)
    radar[2] = sample_id % 256
    return radar


def make_dataset(root: Path, splits: dict[str, int], *, size: int = 32, per_shard: int = 4, seed: int = 0,
                 label_fn: Callable[[np.ndarray], np.ndarray] = label_mod7, resolution_m: float = 0.5,
                 compression: str = "gzip", blobby: bool = False, block_px: int = 1,
                 name: str = "tiny", truth_fn: Callable[[np.ndarray], np.ndarray] | None = None,
                 fingerprint: str = "f" * 16) -> Path:
    """Write ``root/name`` with ``<split>-<i>-of-<n>.h5`` shards and manifest.json; returns it."""
    out = Path(root) / name
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    shards, sample_id, index_rows = [], 0, []
    for split in ("train", "val", "test"):
        n = splits.get(split, 0)
        if n == 0:
            continue
        n_shards = -(-n // per_shard)
        for i in range(n_shards):
            k = min(per_shard, n - i * per_shard)
            radar = np.stack([make_radar(rng, sample_id + j, size, blobby, block_px) for j in range(k)])
            label = np.stack([label_fn(r[0]) for r in radar])
            sample_id += k
            fname = f"{split}-{i:05d}-of-{n_shards:05d}.h5"
            path = out / fname
            opts = {"compression": compression}
            if compression == "gzip":
                opts["compression_opts"] = 4
            with h5py.File(path, "w") as f:
                f.create_dataset("radar", data=radar, chunks=(1, 3, size, size), **opts)
                f.create_dataset("label", data=label, chunks=(1, size, size), **opts)
                if truth_fn is not None:
                    truth = np.stack([truth_fn(r[0]) for r in radar])
                    f.create_dataset("truth", data=truth, chunks=(1, size, size), **opts)
                f.create_dataset("timestamp", data=np.arange(k, dtype=np.int64) + 10**15, chunks=(1,))
                f.create_dataset("pose", data=np.tile(np.eye(4), (k, 1, 1)), chunks=(1, 4, 4))
                f.create_dataset("sequence", data=np.array(["tiny-seq"] * k, dtype=object),
                                 dtype=h5py.string_dtype("utf-8"), chunks=(1,))
                f.attrs.update(schema_version=2, fingerprint=fingerprint, class_names=CLASS_NAMES,
                               resolution_m=resolution_m, width_px=size, split=split)
                f.attrs["has_truth"] = np.bool_(truth_fn is not None)
            shards.append({"file": fname, "split": split, "samples": k,
                           "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
                           "bytes": path.stat().st_size, "class_pixels": _class_pixels(label)})
            if truth_fn is not None:
                shards[-1]["truth_class_pixels"] = _class_pixels(truth)
            near, far = sample_index.label_counts(label, sample_index.near_mask((size, size), resolution_m), path)
            index_rows.append(sample_index.shard_rows(
                split=split, shard=fname, sequences=["tiny-seq"] * k, timestamps=np.arange(k) + 10**15,
                poses=np.tile(np.eye(4), (k, 1, 1)), near=near, far=far, has_truth=truth_fn is not None))
    index = out / sample_index.INDEX_FILE
    rows = sample_index.write_index(index, index_rows)
    manifest = {"schema_version": 2, "name": name, "fingerprint": fingerprint, "created": "2026-01-01T00:00:00Z",
                "config": {}, "class_names": CLASS_NAMES, "resolution_m": resolution_m, "width_px": size,
                "has_truth": truth_fn is not None,
                "splits": {s: int(v) for s, v in splits.items()},
                "index": {"file": index.name, "sha256": hashlib.sha256(index.read_bytes()).hexdigest(),
                          "bytes": index.stat().st_size, "rows": rows},
                "shards": shards}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return out
