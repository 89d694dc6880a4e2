"""Run stages in order in this process, without the engine: plan each stage, run its items in
order, write each output to a temporary name and rename it into place. Used by the tests and
by ``evaluate-labels --ablations`` (variants of one config that share their common upstream
outputs: each stage's outputs live under ``<work>/<stage>@<hash of its params and those of
the stages before it>/``, so changing an accumulate param reuses segment and fuse).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from pipeline.stage_api import Item, PlanContext, RunContext

STAGES = ("segment", "fuse", "accumulate", "stack")


def stage_module(name: str):
    return importlib.import_module(f"pipeline.stages.{name}")


def make_params(name: str, config: Mapping[str, Any], overrides: Mapping[str, Any] | None = None):
    """The stage's Params from ``config["stages"][name]`` plus overrides (unknown keys dropped)."""
    mod = stage_module(name)
    fields = {f.name for f in dataclasses.fields(mod.Params)}
    raw = dict(((config.get("stages") or {}).get(name)) or {})
    raw.update(overrides or {})
    return mod.Params(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in raw.items() if k in fields})


@dataclass
class StageRun:
    name: str
    items: list[Item]
    results: dict[str, dict] = field(default_factory=dict)
    errors: dict[str, str] = field(default_factory=dict)
    out_dir: Path | None = None
    params: Any = None

    def output(self, key: str, ext: str) -> Path:
        return self.out_dir / f"{key}{ext}"


def run_pipeline(sequences: list[Path], work: Path, config: Mapping[str, Any], *, seed: int = 0,
                 stages: tuple[str, ...] = STAGES, calibration: Mapping[str, Path] | None = None,
                 overrides: Mapping[str, Mapping[str, Any]] | None = None, reuse: bool = True,
                 progress: bool = False, item_filter=None) -> dict[str, StageRun]:
    """Plan and run ``stages`` in order; returns one StageRun per stage (results and errors by
    key). An item whose upstream failed is recorded as failed without running.
    ``item_filter(stage, items) -> items`` may thin a stage's items (e.g. every k-th scan);
    only the items the last stage's items need (transitively) are run."""
    work = Path(work)
    calibration = {k: Path(v) for k, v in (calibration or {}).items()}
    overrides = overrides or {}
    upstream: dict[str, list[Item]] = {}
    runs: dict[str, StageRun] = {}
    chain_hash = hashlib.sha256(str(seed).encode())
    stage_params = {n: make_params(n, config, overrides.get(n)) for n in dict.fromkeys([*(config.get("stages") or {}), *stages])}
    poses = str((config.get("dataset") or {}).get("poses", "ins"))
    for name in stages:
        mod = stage_module(name)
        params = make_params(name, config, overrides.get(name))
        chain_hash.update(name.encode() + json.dumps(dataclasses.asdict(params), sort_keys=True,
                                                     default=str).encode())
        ctx = PlanContext(sequences=[Path(s) for s in sequences], calibration=calibration, poses=poses,
                          seed=seed, upstream=dict(upstream), stage_params=stage_params)
        items = mod.plan(ctx, params)
        if item_filter is not None:
            items = item_filter(name, items)
        sr = StageRun(name, items, out_dir=work / f"{name}@{chain_hash.hexdigest()[:12]}")
        sr.params = params
        runs[name] = sr
        upstream[name] = items

    needed: set[tuple[str, str]] = {(stages[-1], it.key) for it in runs[stages[-1]].items}
    for name in reversed(stages):
        for it in runs[name].items:
            if (name, it.key) in needed:
                needed.update(it.deps)
    for name in stages:
        mod = stage_module(name)
        sr = runs[name]
        params = sr.params
        sr.items = [it for it in sr.items if (name, it.key) in needed]
        items = sr.items

        def upstream_output(stage: str, key: str) -> Path:
            return runs[stage].output(key, stage_module(stage).OUTPUT_EXT)

        it = items
        if progress:
            from tqdm import tqdm
            it = tqdm(items, desc=f"{name:<12}", unit="item")
        for item in it:
            out = sr.output(item.key, mod.OUTPUT_EXT)
            failed_dep = next((f"{s}:{k}" for s, k in item.deps if k in runs[s].errors), None)
            if failed_dep:
                sr.errors[item.key] = f"upstream item failed: {failed_dep}"
                continue
            if reuse and out.exists():
                sr.results[item.key] = {}
                continue
            out.parent.mkdir(parents=True, exist_ok=True)
            tmp = out.with_name(out.name + f".tmp{os.getpid()}")
            rctx = RunContext(output_path=tmp, seed=seed, upstream_output=upstream_output,
                              calibration=calibration, stage_params=stage_params)
            try:
                sr.results[item.key] = mod.run(item, params, rctx)
                os.replace(tmp, out)
            except Exception as err:  # recorded per item, like the engine does
                sr.errors[item.key] = f"{type(err).__name__}: {err}"
                if tmp.exists():
                    tmp.unlink()
    return runs
