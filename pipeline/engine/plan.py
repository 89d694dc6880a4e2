"""Planning: every stage's items, their output paths, fingerprints and state against the
stage manifests. Imports neither dask nor torch (``status`` and ``dag`` use it).

``Planner`` prepares what every piece of planning shares (the stage modules and code hashes,
the file-hash cache, the calibration digests, the portable paths, each stage's params) once;
``build_plan`` then plans every stage over every sequence at once, ``plan_pieces`` one
sequence at a time for the leading stages that say they may be (``PLAN_PER_SEQUENCE``), so a
run can start on the first drive while it plans the next; one such stage's plan of one drive
is kept in the plan cache (``plan_cache``), so an unchanged drive is neither planned from its
files nor fingerprinted again. ``Selector`` (``selector``) decides what runs."""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path
from typing import Any, Iterator

from pipeline.config import Config, to_plain
from pipeline.engine.calibration import CalibrationDigests, param_files
from pipeline.engine.fingerprint import (FINGERPRINT_VERSION, FileHashCache, PortablePaths, canonical_json, code_hash,
                                         fingerprint_of, item_parts, short_hash)
from pipeline.engine.item_filter import ItemFilter, needed_only
from pipeline.engine.items import (PART_NAMES, SCHEMA_VERSION_DEFAULT, Plan, PlannedItem, classify, compact_items,
                                   relative_output, schema_version)
from pipeline.engine.manifest import Entries, StageManifest
from pipeline.engine.plan_cache import CachedPiece, PlanCache, PoseChecks, cache_key, inputs_hash, piece_parts
from pipeline.engine.plan_cache import enabled as plan_cache_enabled
from pipeline.engine.selector import Selector, select_runs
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

    def __init__(self, config: Config, *, hash_progress: bool = False, plan_cache: bool | None = None):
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
        # one PLAN_PER_SEQUENCE stage's plan of one drive is kept (plan_cache.py; RSS_PLAN_CACHE=0: off)
        self.plan_cache = PlanCache(config.work_dir) if plan_cache_enabled(plan_cache) else None
        self._cache_base: dict[str, Any] | None = None
        self._drive_parts: dict[Path, dict[str, Any]] = {}
        self.pose_checks = PoseChecks(config.work_dir) if self.plan_cache is not None else None

    def new_plan(self, stages: list[str]) -> Plan:
        return Plan(config=self.config, stages=list(stages), modules=self.modules, exts=self.exts,
                    upstream=self.upstream, code=self.code)

    def plan(self, sequences: list[Path], stages: list[str], *, item_filter: ItemFilter | None = None,
             upstream: dict[str, list[Item]] | None = None,
             index: dict[tuple[str, str], PlannedItem] | None = None) -> Plan:
        """``stages`` over ``sequences``; ``upstream`` / ``index``: the items (and planned
        items) of earlier stages planned in an earlier piece that these stages read. One
        ``PLAN_PER_SEQUENCE`` stage over one drive comes from the plan cache when it holds it."""
        if (self.plan_cache is not None and item_filter is None and not upstream and not index
                and list(stages) == self.stages and list(sequences) == list(self.config.sequences)
                and self.per_sequence[self.stages[0]] and sequences and (len(sequences) > 1 or len(stages) > 1)):
            return self._whole(plan_pieces(self))     # the whole plan, from the cached pieces
        plan = self.new_plan(stages)
        plan.index.update(index or {})
        cached = self._cache_slot(sequences, stages, item_filter, upstream or {}, plan.index)
        if cached is not None and self._from_cache(plan, *cached, upstream or {}):
            return plan
        planned = self._plan_items(list(sequences), stages, item_filter, dict(upstream or {}))
        # a missing input fails only its item (and what depends on it) when it runs, not the plan
        digests = self.cache.digests((p for items in planned.values() for it in items for p in it.inputs),
                                     progress=self.hash_progress, missing_ok=True)
        for stage in stages:
            plan.items[stage] = self._fingerprint(plan, stage, planned[stage], digests)
        if cached is not None:
            self._to_cache(plan, *cached, digests, upstream or {})
        return plan

    def _whole(self, pieces: Iterator[Piece]) -> Plan:
        """One plan of every stage over every drive from its pieces (``plan_pieces``): the
        same items in the same order as a plan of everything at once (``PLAN_PER_SEQUENCE``'s
        promise), with the drives' pieces the plan cache holds not planned again."""
        plan = self.new_plan(self.stages)
        for piece, *_ in pieces:
            for stage, items in piece.items.items():
                plan.items.setdefault(stage, []).extend(items)
            plan.index.update(piece.index)
        return plan

    def _cache_slot(self, sequences: list[Path], stages: list[str], item_filter: ItemFilter | None,
                    upstream: dict[str, list[Item]], index: dict[tuple[str, str], PlannedItem]
                    ) -> tuple[str, str, str] | None:
        """(stage, drive name, plan cache key) when this plan is one the cache keeps: the cache
        on, one ``PLAN_PER_SEQUENCE`` stage, one drive, every item, and each upstream item
        given planned (its fingerprint in ``index``)."""
        if self.plan_cache is None or item_filter is not None or len(sequences) != 1 or len(stages) != 1:
            return None
        stage, seq = stages[0], Path(sequences[0])
        if not self.per_sequence[stage]:
            return None
        chained = []
        for u in self.upstream[stage]:
            h = hashlib.blake2b(digest_size=16)
            for it in upstream.get(u, []):
                pi = index.get((u, it.key)) if isinstance(it, Item) else None
                if pi is None or pi.item is not it:
                    return None
                h.update("\0".join((it.key, pi.fingerprint, *it.inputs)).encode() + b"\n")
            chained.append([u, h.hexdigest()])
        if self._cache_base is None:
            params = to_plain(self.config.params_by_stage)
            self._cache_base = {"params": canonical_json(params), "portable_params": canonical_json(self.portable(params)),
                                "param_files": [self._stage_params(s)[1] for s in self.stages],
                                "poses": str(self.config.dataset.poses), "seed": self.config.seed,
                                "engine": FINGERPRINT_VERSION, "engine_code": engine_code(),
                                "config_dir": str(Path(self.config.path).resolve().parent)}
        if seq not in self._drive_parts:     # the drive's files: listed once per planner
            self._drive_parts[seq] = piece_parts(seq, self.config.calibration().get(seq.name), self.portable)
        parts = {"stage": stage, "code": self.code[stage], **self._drive_parts[seq]}
        return stage, seq.name, cache_key({**self._cache_base, **parts, "upstream": chained})

    def _from_cache(self, plan: Plan, stage: str, drive: str, key: str, upstream: dict[str, list[Item]]) -> bool:
        """Fill ``plan`` with the cached piece: its items and fingerprints as stored, their
        states against the manifest as now. False (nothing filled) on a miss, or when an
        item's input files changed since (their content hashes, by size and mtime)."""
        assert self.plan_cache is not None
        piece = self.plan_cache.load(stage, drive, key, {u: upstream.get(u, []) for u in self.upstream[stage]})
        if piece is None:
            return False
        digests = self.cache.digests((p for it in piece.items for p in it.inputs), progress=self.hash_progress,
                                     missing_ok=True)
        if inputs_hash(digests[p] for it in piece.items for p in it.inputs) != piece.inputs_hash:
            return False
        items = compact_items(piece.items, {int: {}, str: {}, tuple: {d: d for it in piece.items for d in it.deps}})
        records = self._manifest(stage).get_many([it.key for it in items])
        work, ext = Path(self.config.work_dir), self.exts[stage]
        out = []
        for it, parts, fp, rec in zip(items, piece.part_values, piece.fingerprints, records):
            pi = PlannedItem(stage=stage, item=it, work=work, ext=ext, part_values=parts, fingerprint=fp, record=rec)
            pi.state, pi.reason = classify(pi)
            plan.index[(stage, it.key)] = pi
            out.append(pi)
        plan.items[stage] = out
        return True

    def _to_cache(self, plan: Plan, stage: str, drive: str, key: str, digests: dict[str, str],
                  upstream: dict[str, list[Item]]) -> None:
        """Keep the piece just planned (a piece the cache cannot store exactly is not kept)."""
        assert self.plan_cache is not None
        pis = plan.items[stage]
        self.plan_cache.store(stage, drive, key, CachedPiece(
            items=[pi.item for pi in pis], part_values=[pi.part_values for pi in pis],
            fingerprints=[pi.fingerprint for pi in pis],
            inputs_hash=inputs_hash(digests[p] for pi in pis for p in pi.item.inputs)),
            {u: upstream.get(u, []) for u in self.upstream[stage]})

    def _manifest(self, stage: str) -> Entries:
        """The stage manifest's last record per key (read once per planner)."""
        if stage not in self._records:
            self._records[stage] = StageManifest(self.config.work_dir, stage).entries()
        return self._records[stage]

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
        records = self._manifest(stage).get_many([it.key for it in items])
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
    planner = Planner(config, hash_progress=hash_progress)
    check_pose_files(config, planner)
    plan = planner.plan(config.sequences, planner.stages, item_filter=item_filter)
    planner.save()
    return plan


ENGINE_MODULES = ("pipeline.engine.plan", "pipeline.engine.plan_cache", "pipeline.engine.items",
                  "pipeline.engine.fingerprint", "pipeline.engine.calibration")


def engine_code() -> str:
    """Hash of the source of the engine modules that make items' fingerprints and states: a
    changed recipe is not served the fingerprints of the old one from the plan cache, whether
    or not FINGERPRINT_VERSION was bumped."""
    h = hashlib.blake2b(digest_size=16)
    for name in ENGINE_MODULES:
        h.update(Path(sys.modules[name].__file__).read_bytes() + b"\0")
    return h.hexdigest()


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
    planner = Planner(config, hash_progress=hash_progress)
    check_pose_files(config, planner)
    yield from plan_pieces(planner)
    planner.save()


def check_pose_files(config: Config, planner: Planner | None = None) -> None:
    """Read the pose file of ``dataset.poses`` of every sequence once, before anything runs: a
    short row, a NaN or a broken chain is a FormatError naming the file and line now, not a
    failure of every item that uses the poses after the stages before them ran. Sequences
    without that file are left to the stages (not every project has poses). With the
    ``planner`` of the run and its plan cache on, a pose file found sound before (the same
    content and extrinsics) is not read again."""
    from pipeline.engine.calibration import POSE_FILES

    source = str(config.dataset.poses)
    if source not in POSE_FILES:
        return
    rel = POSE_FILES[source][0]
    cal = config.calibration()
    known = planner.pose_checks if planner is not None else None
    for root in config.sequences:
        root = Path(root)
        if not (root / rel).is_file():
            continue
        mark = planner.calib.poses_part(root.name, source) if known is not None and planner is not None else None
        if mark is not None and mark in known:
            continue
        from pipeline.robotcar import Sequence
        try:
            Sequence(root, cal.get(root.name)).pose_chain(source)
        except PipelineError:
            raise
        except Exception as err:
            raise PipelineError(f"{root / rel}: cannot build the {source} pose chain: "
                                f"{type(err).__name__}: {err}") from None
        if mark is not None and known is not None:
            known.add(mark)
    if known is not None:
        known.save()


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
