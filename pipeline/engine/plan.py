"""Planning: every stage's items, their output paths, fingerprints and state against the
stage manifests. Imports neither dask nor torch (``status`` and ``dag`` use it).

``Planner`` prepares what every piece of planning shares (the stage modules and code hashes,
the file-hash cache, the calibration digests, the portable paths, each stage's params) once;
``build_plan`` then plans every stage over every sequence at once, ``plan_pieces`` one
sequence at a time for the leading stages that say they may be (``PLAN_PER_SEQUENCE``), so a
run can start on the first drive while it plans the next. ``Selector`` decides what runs."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any, Iterator

from pipeline.config import Config, to_plain
from pipeline.engine.calibration import CalibrationDigests, param_files
from pipeline.engine.fingerprint import (FileHashCache, PortablePaths, canonical_json, code_hash, fingerprint_of,
                                         item_parts, short_hash)
from pipeline.engine.item_filter import ItemFilter, needed_only
from pipeline.engine.items import (PART_NAMES, SCHEMA_VERSION_DEFAULT, Plan, PlannedItem, classify, compact_items,
                                   relative_output, schema_version)
from pipeline.engine.manifest import Entries, StageManifest
from pipeline.errors import ConfigError, PipelineError
from pipeline.stage_api import Item, PlanContext

__all__ = ["PART_NAMES", "SCHEMA_VERSION_DEFAULT", "Plan", "PlannedItem", "Planner", "Selector", "build_plan",
           "check_pose_files", "classify", "compact_items", "pieces_of", "plan_pieces", "relative_output", "schema_version",
           "select_runs", "split_stages"]

FILEHASHES = ".filehashes.json"


class Planner:
    """What planning prepares once and every piece of it shares; ``plan`` plans some stages
    over some sequences. A stage module with ``PLAN_PER_SEQUENCE = True`` promises that its
    ``plan`` over one sequence returns exactly that sequence's items of a plan over all of
    them, in the same order, and that a plan over all returns them sequence after sequence."""

    def __init__(self, config: Config, *, hash_progress: bool = False):
        self.config = config
        self.stages = list(config.stage_names)
        self.modules = {s: config.stage_module_name(s) for s in self.stages}
        self.exts: dict[str, str] = {}
        self.upstream: dict[str, tuple[str, ...]] = {}
        self.code: dict[str, str] = {}
        self.per_sequence: dict[str, bool] = {}
        for s in self.stages:
            mod = config.stage_module(s)
            self.exts[s] = str(mod.OUTPUT_EXT)
            self.upstream[s] = tuple(mod.UPSTREAM)
            self.code[s] = code_hash(self.modules[s])
            self.per_sequence[s] = getattr(mod, "PLAN_PER_SEQUENCE", False) is True
        self.hash_progress = hash_progress
        self.cache = FileHashCache(config.work_dir / FILEHASHES)
        self.calib = CalibrationDigests(config.sequences, config.calibration(), self.cache)
        roots = [(str(Path(config.path).resolve().parent), "@config")]
        roots += [(str(Path(s).resolve()), f"@seq/{Path(s).name}") for s in config.sequences]
        roots += [(str(Path(c).resolve()), f"@calib/{n}") for n, c in config.calibration().items()]
        self.portable = PortablePaths(roots)
        self._params: dict[str, tuple[str, str]] = {}
        self._records: dict[str, Entries] = {}

    def new_plan(self, stages: list[str]) -> Plan:
        return Plan(config=self.config, stages=list(stages), modules=self.modules, exts=self.exts,
                    upstream=self.upstream, code=self.code)

    def plan(self, sequences: list[Path], stages: list[str], *, item_filter: ItemFilter | None = None,
             upstream: dict[str, list[Item]] | None = None,
             index: dict[tuple[str, str], PlannedItem] | None = None) -> Plan:
        """``stages`` over ``sequences``; ``upstream`` / ``index``: the items (and planned
        items) of earlier stages planned in an earlier piece that these stages read."""
        plan = self.new_plan(stages)
        plan.index.update(index or {})
        planned = self._plan_items(list(sequences), stages, item_filter, dict(upstream or {}))
        # a missing input fails only its item (and what depends on it) when it runs, not the plan
        digests = self.cache.digests((p for items in planned.values() for it in items for p in it.inputs),
                                     progress=self.hash_progress, missing_ok=True)
        for stage in stages:
            plan.items[stage] = self._fingerprint(plan, stage, planned[stage], digests)
        return plan

    def _stage_params(self, stage: str) -> tuple[str, str]:
        """(params as portable canonical JSON, the param_files part) of one stage, made once."""
        if stage not in self._params:
            plain = to_plain(self.config.stage_params(stage))
            self._params[stage] = (canonical_json(self.portable(plain)),
                                   _param_files_part(plain, self.portable, self.cache))
        return self._params[stage]

    def _fingerprint(self, plan: Plan, stage: str, items: list[Item], digests: dict[str, str]) -> list[PlannedItem]:
        """Each item's fingerprint and state against its manifest record (``manifest.Entries``)."""
        params_json, files_part = self._stage_params(stage)
        if stage not in self._records:
            self._records[stage] = StageManifest(self.config.work_dir, stage).entries()
        records = self._records[stage].get_many([it.key for it in items])
        portable, calib = self.portable, self.calib
        work, ext, code, seed = Path(self.config.work_dir), self.exts[stage], self.code[stage], self.config.seed
        out = []
        for it, rec in zip(items, records):
            meta = to_plain(dict(it.meta))
            try:
                meta_json = canonical_json(portable(meta))
            except PipelineError:
                raise PipelineError(f"stage {stage}: item {it.key}: meta is not JSON-able: {dict(it.meta)!r}") from None
            cal_part, pose_part = calib.parts(it.key, meta)
            parts = item_parts(stage=stage, key=it.key, params_json=params_json, code=code,
                               input_digests=[digests[p] for p in it.inputs],
                               upstream=[(s, k, plan.index[(s, k)].fingerprint) for s, k in it.deps],
                               meta=None, meta_json=meta_json, seed=seed,
                               calibration=cal_part, poses=pose_part, param_files=files_part)
            relative_output(stage, it.key, ext)   # a bad key fails the plan
            pi = PlannedItem(stage=stage, item=it, work=work, ext=ext, part_values=tuple(parts.values()),
                             fingerprint=fingerprint_of(parts), record=rec)
            pi.state, pi.reason = classify(pi)
            plan.index[(stage, it.key)] = pi
            out.append(pi)
        return out

    def _plan_items(self, sequences: list[Path], stages: list[str], item_filter: ItemFilter | None,
                    given: dict[str, list[Item]]) -> dict[str, list[Item]]:
        """Every stage's items from its ``plan`` (checked, and compacted: see ``compact_items``)."""
        config = self.config
        planned: dict[str, list[Item]] = {}
        shared: dict[type, dict] = {int: {}, str: {}}
        for stage in stages:
            mod = config.stage_module(stage)
            upstream = {u: planned[u] if u in planned else given.get(u, []) for u in self.upstream[stage]}
            ctx = PlanContext(sequences=sequences, calibration=config.calibration(), poses=config.dataset.poses,
                              seed=config.seed, upstream=upstream, stage_params=config.params_by_stage)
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
            _check_items(stage, items, self.upstream[stage], upstream)
            planned[stage] = compact_items(items, shared)
        if item_filter is not None:
            planned = needed_only(planned, stages)
        return planned

    def save(self) -> None:
        """Keep the input hashes made so far (the next run hashes only what changed)."""
        self.cache.save()


def build_plan(config: Config, *, hash_progress: bool = False, item_filter: ItemFilter | None = None) -> Plan:
    """Plan all stages in order and classify each item against its stage manifest
    (``item_filter``: only some items, see ``item_filter.needed_only``)."""
    check_pose_files(config)
    planner = Planner(config, hash_progress=hash_progress)
    plan = planner.plan(config.sequences, planner.stages, item_filter=item_filter)
    planner.save()
    return plan


def split_stages(planner: Planner) -> tuple[list[str], list[str], set[str]]:
    """(the leading stages that plan per sequence, the others, the former the latter read)."""
    stages = planner.stages
    n = 0
    while n < len(stages) and planner.per_sequence[stages[n]]:
        n += 1
    head, tail = stages[:n], stages[n:]
    return head, tail, {u for s in tail for u in planner.upstream[s] if u in head}


Piece = tuple[Plan, bool, "set[str] | None"]


def plan_pieces(planner: Planner) -> Iterator[Piece]:
    """The plan in pieces, in order, each as (plan, whether it is the last, the stages whose
    selection later pieces need: ``Selector.select``'s ``keep``, None for all): per sequence
    and stage, the leading stages that plan per sequence (``PLAN_PER_SEQUENCE``), so the first
    drive's first stage runs while its next stages are planned; then the other stages over
    all sequences at once (they see every upstream item they read, kept from the pieces
    before, in their ``index``). No such leading stage: one piece, the whole plan."""
    head, tail, kept = split_stages(planner)
    sequences = list(planner.config.sequences)
    if not head or not sequences:
        yield planner.plan(sequences, planner.stages), True, None
        return
    items: dict[str, list[Item]] = {u: [] for u in kept}
    index: dict[tuple[str, str], PlannedItem] = {}
    for n, seq in enumerate(sequences):
        mine: dict[str, list[Item]] = {}          # this sequence's items so far, by stage
        known: dict[tuple[str, str], PlannedItem] = {}
        for j, stage in enumerate(head):
            piece = planner.plan([seq], [stage], upstream=mine, index=known)
            mine[stage] = [pi.item for pi in piece.items[stage]]
            known.update(((stage, pi.key), pi) for pi in piece.items[stage])
            if stage in kept:
                items[stage] += mine[stage]
                index.update(((stage, pi.key), pi) for pi in piece.items[stage])
            end = j == len(head) - 1
            yield piece, not tail and end and n == len(sequences) - 1, kept if end else kept | set(head)
    if tail:
        yield planner.plan(sequences, tail, upstream=items, index=index), True, None


def pieces_of(config: Config, *, hash_progress: bool = False) -> Iterator[Piece]:
    """``plan_pieces`` of a new ``Planner`` (the pose files checked first; the input hashes
    kept once the last piece is planned): ``status`` and ``--dry-run`` count piece by piece."""
    check_pose_files(config)
    planner = Planner(config, hash_progress=hash_progress)
    yield from plan_pieces(planner)
    planner.save()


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


class Selector:
    """Which items run, piece after piece of a plan. An item runs when it is not done, its
    stage is forced, or an item it depends on runs (so --force and re-runs propagate
    downstream). ``stages`` limits which stages run; an item whose upstream is not done in a
    stage not selected is blocked. What later pieces may depend on is kept (``keep``)."""

    def __init__(self, stages: list[str] | None = None, force: tuple[str, ...] = (), all_stages: list[str] = ()):
        self.selected = set(stages) if stages else set(all_stages)
        self.force = tuple(force)
        self.runs: set[tuple[str, str]] = set()
        self.blocked: set[tuple[str, str]] = set()

    def select(self, plan: Plan, keep: set[str] | None = None) -> tuple[list[PlannedItem], list[PlannedItem]]:
        """(items of ``plan`` to run in stage order, items blocked); then only the run and
        blocked keys of the stages in ``keep`` are remembered (None: all of them)."""
        runs, blocked = self.runs, self.blocked
        out: list[PlannedItem] = []
        blocked_items: list[PlannedItem] = []
        for stage in plan.stages:
            for pi in plan.items[stage]:
                reason = None
                if any(d in blocked for d in pi.item.deps):
                    reason = "blocked"
                elif stage in self.force:
                    reason = "forced"
                elif pi.state != "done":
                    reason = pi.reason
                elif any(d in runs for d in pi.item.deps):
                    reason = "upstream reruns"
                if reason is None:
                    continue
                key = (stage, pi.key)
                if stage not in self.selected or reason == "blocked":
                    blocked.add(key)
                    if stage in self.selected:
                        blocked_items.append(dataclasses.replace(pi, reason="upstream not done (stage not selected)"))
                    continue
                runs.add(key)
                out.append(dataclasses.replace(pi, reason=reason))
        if keep is not None:
            self.runs = {k for k in runs if k[0] in keep}
            self.blocked = {k for k in blocked if k[0] in keep}
        return out, blocked_items


def select_runs(plan: Plan, *, stages: list[str] | None = None, force: tuple[str, ...] = ()) -> tuple[
        list[PlannedItem], list[PlannedItem]]:
    """(items to run in stage order, items blocked because an unselected upstream is not done);
    see ``Selector``."""
    return Selector(stages, force, plan.stages).select(plan)
