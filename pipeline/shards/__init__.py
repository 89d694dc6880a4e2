"""HDF5 shards and the dataset manifest: the product teammates share.

A dataset is a folder of ``<split>-<i:05d>-of-<n:05d>.h5`` shards, ``index.parquet`` and
``manifest.json`` (format: pipeline/README.md, "Shards"). The package's modules, one job each:

- ``format``   the format itself: names, schema versions, ``DatasetManifest`` / ``ShardEntry`` /
               ``IndexEntry``, manifest parsing (``open_dataset``), ``read_index`` and the HDF5
               layout check. Everyone who reads a dataset reads it through this module.
- ``reader``   shard contents: ``read_shard``, ``read_shard_attrs``, ``ShardReader``.
- ``samples``  the stack stage's .npz samples, as the writer reads them.
- ``folders``  folders written whole or not at all: ``holding``, ``install_directory``,
               ``remove_leftovers`` (the writer and pulls).
- ``writer``   ``write_dataset``: samples -> shards, index and manifest, deterministic bytes.
- ``streamed`` ``StreamedWrite``: the same bytes, shard by shard as the samples appear (the engine).
- ``verify``   ``verify_dataset`` and ``python -m pipeline verify``.

Schema 2 adds the simulator's *visible* radar truth: a ``truth`` dataset (like ``label``) in every
shard of a dataset exactly when every written sample carries ``truth`` (synthetic drives); a mix
(e.g. synthetic and real drives in one dataset) is written without truth and with a warning, as
truth is for scoring only and the weak labels are still good training data. Every schema-2
dataset also has ``index.parquet`` (pipeline/sample_index.py): one row per sample, computed while
the shards are written and listed in the manifest's ``index`` with its sha256. Schema-1 datasets
(written before truth and the index existed) are still read and verified.
"""

from pipeline.shards.folders import holding, install_directory, remove_leftovers
from pipeline.shards.format import (
    MANIFEST, READABLE_SCHEMAS, SCHEMA_VERSION, SPLITS, DatasetManifest, IndexEntry, ShardEntry, check_layout,
    is_safe_component, is_safe_name, manifest_from_dict, open_dataset, parse_manifest_bytes, read_index, sha256_of,
)
from pipeline.shards.reader import ShardReader, read_shard, read_shard_attrs
from pipeline.shards.verify import deep_problems, verify_dataset, verify_main
from pipeline.shards.streamed import NotStreamable, PlannedSample, StreamedWrite, StreamJob, planned_sample
from pipeline.shards.writer import created_time, write_dataset

__all__ = [
    "MANIFEST", "READABLE_SCHEMAS", "SCHEMA_VERSION", "SPLITS", "DatasetManifest", "IndexEntry", "NotStreamable",
    "PlannedSample", "ShardEntry", "ShardReader", "StreamJob", "StreamedWrite", "check_layout", "created_time", "deep_problems", "holding", "install_directory",
    "is_safe_component", "is_safe_name", "manifest_from_dict", "open_dataset", "parse_manifest_bytes",
    "planned_sample", "read_index", "read_shard", "read_shard_attrs", "remove_leftovers", "sha256_of", "verify_dataset",
    "verify_main", "write_dataset",
]
