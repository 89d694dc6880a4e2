"""The engine: stages.yaml -> Dask tasks over every item of every stage, submitted in bounded
chunks as they are planned, with per-item caching (fingerprints), atomic writes, resume and
clear failures.

- ``items``:       what a plan is made of (PlannedItem, Plan, an item's state)
- ``plan``:        plan all stages (or one sequence at a time), fingerprint and classify each
                   item, select what runs (no dask, no torch)
- ``feed``:        the plan's pieces -> bounded chunks of tasks, planned as they are asked for
- ``fingerprint``: what enters an item's fingerprint; file-hash cache; code hashing
- ``manifest``:    the per-stage JSON-lines manifests
- ``item_filter``: run only some items (and what they need)
- ``tasks``:       what runs on a worker (tmp output, checksum, rename)
- ``scheduler``:   synchronous / LocalCluster / tcp:// executors (local workers forked from a
                   fork server that imported the libraries once; ``numba_warm`` is its numba)
- ``runner``:      ``run_pipeline``: one run, from the plan to the verified dataset
- ``preflight``:   checks before a run (work dir lock, writable outputs, free space)
- ``cluster``:     the executor, opened and closed in the background
- ``simulate``:    the ``dataset.simulate`` drives, one task each on the cluster
- ``graph``:       items -> chunks -> Dask tasks (batching; earlier chunks' running tasks)
- ``recorder``:    task results -> manifest records and progress; what is still running
- ``shard_stream``: a streamed run's shards, each written once its samples are done
- ``dataset_output``: the dataset: up to date, pulled, or written and verified
- ``variants``:    a config with some stage params overridden, in its own work dir
- ``report``:      ``status``, ``dag`` (mermaid) and what ``run`` prints
- ``cli``:         ``python -m pipeline run | status | dag | simulate``
"""
