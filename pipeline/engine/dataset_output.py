"""The dataset at the end of a run: already there and whole (``dataset_up_to_date``), pulled
from the shared location (``pull_dataset``), or written from the last stage's outputs and
verified (``write_and_verify``)."""

from __future__ import annotations

import importlib
from pathlib import Path
from types import ModuleType
from typing import Callable

from pipeline.config import Config
from pipeline.engine.dataset_check import check_dataset
from pipeline.engine.plan import Plan
from pipeline.engine.preflight import check_free_space
from pipeline.engine.report import MAX_FAILURES_SHOWN
from pipeline.errors import PipelineError


def shards_module(name: str | ModuleType) -> ModuleType:
    if isinstance(name, ModuleType):
        return name
    try:
        return importlib.import_module(name)
    except ImportError as err:
        raise PipelineError(f"cannot write the dataset: {name} is not available ({err})") from None


def dataset_up_to_date(dataset_dir: Path, fp: str, verify: bool, out: Callable[[str], None]) -> bool:
    """True when ``dataset_dir`` holds dataset ``fp`` with every listed file at its size (and
    sha256 with ``verify``); a damaged one is reported (and then rewritten by the caller)."""
    state = check_dataset(dataset_dir, fp, hashes=verify)
    if state.fingerprint == fp and state.problems:
        out(f"dataset {fp} at {dataset_dir} is damaged ({len(state.problems)} problem(s)); rewriting it:")
        for p in state.problems[:MAX_FAILURES_SHOWN]:
            out(f"  {p}")
    return state.up_to_date(fp)


def pull_dataset(config: Config, fp: str, out: Callable[[str], None]) -> bool:
    """``remote.reuse``: pull dataset ``fp`` if the shared location has it. A shared copy that
    fails its checks is reported by name and the dataset computed locally (the shared copy is
    left as it is: ``run`` never writes to the shared location)."""
    from pipeline.errors import FormatError
    from pipeline.sharing import pull_if_available
    try:
        return pull_if_available(config.remote.url, fp, config.dataset_dir)
    except FormatError as err:
        first = str(err).splitlines()[0]
        out(f"warning: the shared dataset {fp} at {config.remote.url} is damaged ({first}); computing "
            f"it locally (the shared copy is left as it is: push a good one to replace it)")
        return False


def write_and_verify(plan: Plan, fp: str, shards: ModuleType, progress: bool, out: Callable[[str], None],
                  map_fn: Callable | None = None, release: Callable[[], None] = lambda: None) -> int:
    """Write the dataset ``fp`` of the last stage's outputs with the ``shards`` module (on the
    workers through ``map_fn``), call ``release`` (the cluster may close), verify it and say
    what it holds; 0, or 1 when it fails verification."""
    manifest = write_dataset_of(plan, fp, shards, progress, out, map_fn)
    release()                                    # the cluster closes while this process verifies
    return verify_and_report(plan, fp, shards, manifest, out)


def write_dataset_of(plan: Plan, fp: str, shards: ModuleType, progress: bool, out: Callable[[str], None],
                     map_fn: Callable | None = None) -> dict:
    """Write (and install) the dataset ``fp`` of the last stage's outputs with the ``shards``
    module (on the workers through ``map_fn``); its manifest."""
    cfg = plan.config
    last = sorted(plan.items[plan.last_stage], key=lambda pi: pi.key)
    check_free_space(plan)                       # every output is there now: the full estimate
    s = cfg.shards
    return shards.write_dataset([pi.output for pi in last], cfg.dataset_dir, name=cfg.dataset.name, fingerprint=fp,
                                config=cfg.raw, samples_per_shard=s.samples_per_shard,
                                compression=s.compression, compression_level=s.compression_level,
                                progress=progress, map_fn=map_fn, warn=out)


def verify_and_report(plan: Plan, fp: str, shards: ModuleType, manifest: dict, out: Callable[[str], None]) -> int:
    """Verify the installed dataset ``fp`` and say what it holds; 0, or 1 when it fails verification."""
    out_dir = plan.config.dataset_dir
    problems = shards.verify_dataset(out_dir)
    if problems:
        out(f"dataset at {out_dir} FAILED verification:")
        for p in problems[:10]:
            out(f"  {p}")
        return 1
    splits = manifest.get("splits", {})
    out(f"dataset {fp} written to {out_dir}: " + ", ".join(f"{k} {v}" for k, v in splits.items()) + " samples, "
        f"{len(manifest.get('shards', []))} shards, verified")
    if not sum(splits.values()):
        out(f"warning: the dataset has no samples: every {plan.last_stage} output fell in split 'none' "
            "(a short drive inside the split padding? see stages.stack.split_region_m / split_padding_m)")
    names = manifest.get("class_names") or []
    totals = [0] * len(names)
    for sh in manifest.get("shards", []):
        for i, n in enumerate(sh.get("class_pixels", [])[:len(totals)]):
            totals[i] += int(n)
    whole = sum(totals) or 1
    if names:
        out("pixels per class: " + ", ".join(f"{n} {c} ({100 * c / whole:.1f}%)" for n, c in zip(names, totals)))
    return 0
