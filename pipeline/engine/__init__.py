"""The engine: stages.yaml -> one Dask graph over every item of every stage, with per-item
caching (fingerprints), atomic writes, resume and clear failures.

- ``plan``:        plan all stages, fingerprint and classify each item (no dask, no torch)
- ``fingerprint``: what enters an item's fingerprint; file-hash cache; code hashing
- ``manifest``:    the per-stage JSON-lines manifests
- ``tasks``:       what runs on a worker (tmp output, checksum, rename)
- ``scheduler``:   synchronous / LocalCluster / tcp:// executors
- ``runner``:      ``run_pipeline``: the graph, the records, the dataset of shards
- ``report``:      ``status`` and ``dag`` (mermaid)
- ``cli``:         ``python -m pipeline run | status | dag``
"""
