"""Planning: every stage's items, their output paths, fingerprints and state against the
stage manifests. Imports neither dask nor torch (``status`` and ``dag`` use it)."""

from __future__ import annotations

import dataclasses
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.config import Config, to_plain
from pipeline.engine.fingerprint import (FileHashCache, canonical_json, code_hash, dataset_fingerprint,
                                         fingerprint_of, PortablePaths, item_parts, short_hash, why_changed)
from pipeline.engine.calibration import CalibrationDigests, param_files
from pipeline.engine.item_filter import ItemFilter, needed_only
from pipeline.engine.manifest import StageManifest
from pipeline.errors import ConfigError, PipelineError
from pipeline.stage_api import Item, PlanContext

SCHEMA_VERSION_DEFAULT = 1
FILEHASHES = ".filehashes.json"


@dataclass(slots=True)
class PlannedItem:
    """One item with everything the engine decided about it. Compact (a million of them fit a
    client): slots, no per-item Path or output string (both derived from the key), and the
    fingerprint parts as a tuple of values in ``PART_NAMES`` order."""

    stage: str
    item: Item
    work: Path              # <work> (one object shared by every item)
    ext: str                # the stage's OUTPUT_EXT
    part_values: tuple
    fingerprint: str
    state: str = "new"      # done | new | stale | failed | skipped | missing
    reason: str = "new"
    record: dict[str, Any] | None = None

    @property
    def key(self) -> str:
        return self.item.key

    @property
    def rel_output(self) -> str:
        """The output path relative to <work>: ``<sequence>/<stage>/<sub/path><ext>``."""
        return relative_output(self.stage, self.item.key, self.ext)

    @property
    def output(self) -> Path:
        """The final output path (absolute)."""
        return self.work / self.rel_output

    @property
    def parts(self) -> dict[str, Any]:
        """The parts of the fingerprint (what ``item_parts`` made), as kept in the manifest."""
        return dict(zip(PART_NAMES, self.part_values))


PART_NAMES = tuple(item_parts(stage="", key="", params_json="", code="", input_digests=[], upstream=[], meta=None,
                              seed=0))


@dataclass
class Plan:
    config: Config
    stages: list[str]
    modules: dict[str, str]
    exts: dict[str, str]
    upstream: dict[str, tuple[str, ...]]
    code: dict[str, str]
    items: dict[str, list[PlannedItem]] = field(default_factory=dict)
    index: dict[tuple[str, str], PlannedItem] = field(default_factory=dict)

    @property
    def work(self) -> Path:
        return self.config.work_dir

    @property
    def last_stage(self) -> str:
        return self.stages[-1]

    def counts(self, stage: str) -> Counter:
        return Counter(pi.state for pi in self.items[stage])

    def dataset_fingerprint(self) -> str:
        s = self.config.shards
        return dataset_fingerprint(((pi.key, pi.fingerprint) for pi in self.items[self.last_stage]),
                                   schema_version=schema_version(), samples_per_shard=s.samples_per_shard,
                                   compression=s.compression, compression_level=s.compression_level)


def schema_version() -> int:
    """The shard schema version (pipeline.shards.SCHEMA_VERSION when that module is there)."""
    try:
        from pipeline import shards
    except Exception:
        return SCHEMA_VERSION_DEFAULT
    return int(getattr(shards, "SCHEMA_VERSION", SCHEMA_VERSION_DEFAULT))


def relative_output(stage: str, key: str, ext: str) -> str:
    """``<sequence>/<stage>/<sub/path><ext>``, the output path relative to <work>; a key not of
    the form ``<sequence>/<sub/path>`` (or with ``..`` or empty parts) is an error."""
    seq, sep, sub = key.partition("/")
    names = key.split("/")
    if not sep or not sub or key.startswith("/") or ".." in names or "" in names:
        raise PipelineError(f"stage {stage}: bad item key {key!r} (expected '<sequence>/<sub/path>')")
    return f"{seq}/{stage}/{sub}{ext}"


def build_plan(config: Config, *, hash_progress: bool = False, item_filter: ItemFilter | None = None) -> Plan:
    """Plan all stages in order and classify each item against its stage manifest
    (``item_filter``: only some items, see ``item_filter.needed_only``)."""
    modules = {s: config.stage_module_name(s) for s in config.stage_names}
    plan = Plan(config=config, stages=list(config.stage_names), modules=modules, exts={}, upstream={}, code={})
    check_pose_files(config)
    planned = _plan_items(config, plan, item_filter)

    cache = FileHashCache(config.work_dir / FILEHASHES)
    # a missing input fails only its item (and what depends on it) when it runs, not the plan
    digests = cache.digests((p for items in planned.values() for it in items for p in it.inputs),
                            progress=hash_progress, missing_ok=True)
    calib = CalibrationDigests(config.sequences, config.calibration(), cache)

    roots = [(str(Path(config.path).resolve().parent), "@config")]
    roots += [(str(Path(s).resolve()), f"@seq/{Path(s).name}") for s in config.sequences]
    roots += [(str(Path(c).resolve()), f"@calib/{n}") for n, c in config.calibration().items()]
    portable = PortablePaths(roots)
    work = Path(config.work_dir)
    for stage in plan.stages:
        plain_params = to_plain(config.stage_params(stage))
        params_json = canonical_json(portable(plain_params))
        files_part = _param_files_part(plain_params, portable, cache)
        records = StageManifest(config.work_dir, stage).load()
        out = []
        for it in planned[stage]:
            meta = to_plain(dict(it.meta))
            try:
                meta_json = canonical_json(portable(meta))
            except PipelineError:
                raise PipelineError(f"stage {stage}: item {it.key}: meta is not JSON-able: {dict(it.meta)!r}") from None
            cal_part, pose_part = calib.parts(it.key, meta)
            parts = item_parts(stage=stage, key=it.key, params_json=params_json, code=plan.code[stage],
                               input_digests=[digests[p] for p in it.inputs],
                               upstream=[(s, k, plan.index[(s, k)].fingerprint) for s, k in it.deps],
                               meta=None, meta_json=meta_json, seed=config.seed,
                               calibration=cal_part, poses=pose_part, param_files=files_part)
            relative_output(stage, it.key, plan.exts[stage])   # a bad key fails the plan
            pi = PlannedItem(stage=stage, item=it, work=work, ext=plan.exts[stage], part_values=tuple(parts.values()),
                             fingerprint=fingerprint_of(parts), record=records.get(it.key))
            pi.state, pi.reason = classify(pi)
            plan.index[(stage, it.key)] = pi
            out.append(pi)
        plan.items[stage] = out
    cache.save()
    return plan


def _plan_items(config: Config, plan: Plan, item_filter: ItemFilter | None) -> dict[str, list[Item]]:
    """Every stage's items from its ``plan`` (checked, and compacted: see ``compact_items``)."""
    planned: dict[str, list[Item]] = {}
    shared: dict[type, dict] = {int: {}, str: {}}
    for stage in plan.stages:
        mod = config.stage_module(stage)
        plan.exts[stage] = str(mod.OUTPUT_EXT)
        plan.upstream[stage] = tuple(mod.UPSTREAM)
        plan.code[stage] = code_hash(plan.modules[stage])
        ctx = PlanContext(sequences=config.sequences, calibration=config.calibration(), poses=config.dataset.poses,
                          seed=config.seed, upstream={u: planned[u] for u in plan.upstream[stage]},
                          stage_params=config.params_by_stage)
        try:
            items = list(mod.plan(ctx, config.stage_params(stage)))
        except ConfigError as err:        # "stages.<stage>.<key>: ...": name the file and line
            raise config.located(err) from None
        except PipelineError:
            raise
        except Exception as err:
            raise PipelineError(f"stage {stage}: plan failed: {type(err).__name__}: {err}") from err
        if item_filter is not None:
            items = list(item_filter(stage, items))
        _check_items(stage, items, plan.upstream[stage], planned)
        planned[stage] = compact_items(items, shared)
    if item_filter is not None:
        planned = needed_only(planned, plan.stages)
    return planned


def compact_items(items: list[Item], shared: dict[type, dict]) -> list[Item]:
    """``items`` with equal ints and strings in their inputs, deps and meta (and equal dep
    tuples) made one object each, from ``shared`` (type -> {value: value}, kept across stages).
    Accumulate's items list ~100 LiDAR scans each, and each scan is in ~60 windows: without
    this, every item held its own copies (most of the client's memory per item). Values and
    types stay as they were (only exact ints and strings are shared), so fingerprints do too."""
    int_of, str_of = shared[int].setdefault, shared[str].setdefault
    deps_of = shared.setdefault(tuple, {})
    dep_of = deps_of.get

    def one(v: Any) -> Any:
        t = type(v)
        if t is int:
            return int_of(v, v)
        if t is str:
            return str_of(v, v)
        if t is list or t is tuple:
            return t([int_of(x, x) if type(x) is int else str_of(x, x) if type(x) is str else one(x) for x in v])
        return v

    def new_dep(d: Any) -> Any:
        return deps_of.setdefault(d, one(d)) if type(d) is tuple else d

    out = []
    for it in items:
        if type(it) is not Item or type(it.meta) is not dict:
            out.append(it)
            continue
        out.append(Item(key=str_of(it.key, it.key), inputs=one(it.inputs),
                        deps=tuple([dep_of(d) or new_dep(d) for d in it.deps]),
                        meta={k: one(v) for k, v in it.meta.items()}))
    return out


def check_pose_files(config: Config) -> None:
    """Read the pose file of ``dataset.poses`` of every sequence once, before anything runs: a
    short row, a NaN or a broken chain is a FormatError naming the file and line now, not a
    failure of every item that uses the poses after the stages before them ran. Sequences
    without that file are left to the stages (not every project has poses)."""
    from pipeline.engine.calibration import POSE_FILES

    source = str(config.dataset.poses)
    if source not in POSE_FILES:
        return
    rel = POSE_FILES[source][0]
    cal = config.calibration()
    for root in config.sequences:
        root = Path(root)
        if not (root / rel).is_file():
            continue
        from pipeline.robotcar import Sequence
        try:
            Sequence(root, cal.get(root.name)).pose_chain(source)
        except PipelineError:
            raise
        except Exception as err:
            raise PipelineError(f"{root / rel}: cannot build the {source} pose chain: "
                                f"{type(err).__name__}: {err}") from None


def _param_files_part(plain_params: Any, portable: PortablePaths, cache: FileHashCache) -> str:
    """Hash of (portable path, content hash) of the files a stage's params name ('' = none)."""
    files = param_files(plain_params)
    if not files:
        return ""
    digests = cache.digests(files)
    return short_hash(canonical_json([[portable(f), digests[f]] for f in files]))


def _check_items(stage: str, items: list, upstream: tuple[str, ...], planned: dict[str, list[Item]]) -> None:
    keys: set[str] = set()
    known = {u: {it.key for it in planned[u]} for u in upstream}
    for it in items:
        if not isinstance(it, Item):
            raise PipelineError(f"stage {stage}: plan returned {type(it).__name__}, expected pipeline.stage_api.Item")
        if it.key in keys:
            raise PipelineError(f"stage {stage}: plan returned the key {it.key!r} twice")
        keys.add(it.key)
        for dep in it.deps:
            if not (isinstance(dep, tuple) and len(dep) == 2):
                raise PipelineError(f"stage {stage}: item {it.key}: dep {dep!r} is not (stage, key)")
            s, k = dep
            if s not in known:
                raise PipelineError(f"stage {stage}: item {it.key} depends on stage {s!r}, "
                                    f"not in its UPSTREAM {upstream}")
            if k not in known[s]:
                raise PipelineError(f"stage {stage}: item {it.key} depends on {s}/{k}, which {s} did not plan")
        for p in it.inputs:
            if not os.path.isabs(p):
                raise PipelineError(f"stage {stage}: item {it.key}: input {p!r} is not an absolute path")


def classify(pi: PlannedItem) -> tuple[str, str]:
    """(state, reason) of one item from its manifest record and its output on disk."""
    rec = pi.record
    if rec is None:
        return "new", "new"
    if rec["status"] == "failed":
        return "failed", f"failed before: {rec.get('error', '')}"
    if rec["status"] == "skipped":
        return "skipped", f"skipped before: {rec.get('error', 'upstream failed')}"
    if rec.get("fingerprint") != pi.fingerprint:
        return "stale", "stale: " + why_changed(rec.get("parts"), pi.parts)
    try:
        size = pi.output.stat().st_size
    except FileNotFoundError:
        return "missing", "output missing"
    if size != rec.get("bytes"):
        return "missing", "output size changed"
    return "done", "done"


def select_runs(plan: Plan, *, stages: list[str] | None = None, force: tuple[str, ...] = ()) -> tuple[
        list[PlannedItem], list[PlannedItem]]:
    """(items to run in stage order, items blocked because an unselected upstream is not done).

    An item runs when it is not done, its stage is forced, or an item it depends on runs
    (so --force and re-runs propagate downstream). ``stages`` limits which stages run.
    """
    selected = set(plan.stages if not stages else stages)
    runs: set[tuple[str, str]] = set()
    blocked: set[tuple[str, str]] = set()
    out: list[PlannedItem] = []
    blocked_items: list[PlannedItem] = []
    for stage in plan.stages:
        for pi in plan.items[stage]:
            reason = None
            if any(d in blocked for d in pi.item.deps):
                reason = "blocked"
            elif stage in force:
                reason = "forced"
            elif pi.state != "done":
                reason = pi.reason
            elif any(d in runs for d in pi.item.deps):
                reason = "upstream reruns"
            if reason is None:
                continue
            key = (stage, pi.key)
            if stage not in selected or reason == "blocked":
                blocked.add(key)
                if stage in selected:
                    blocked_items.append(dataclasses.replace(pi, reason="upstream not done (stage not selected)"))
                continue
            runs.add(key)
            out.append(dataclasses.replace(pi, reason=reason))
    return out, blocked_items
