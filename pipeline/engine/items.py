"""What a plan is made of: ``PlannedItem`` (one item and what the engine decided about it),
``Plan`` (the items of some stages, by stage and by (stage, key)), the output path of an
item (``relative_output``), its state against its manifest record (``classify``) and the
sharing of equal values between items (``compact_items``). No planning here (``plan``)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

from pipeline.config import Config
from pipeline.engine.fingerprint import dataset_fingerprint, item_parts, why_changed
from pipeline.engine.manifest import RecordRef
from pipeline.errors import PipelineError
from pipeline.stage_api import Item

SCHEMA_VERSION_DEFAULT = 1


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
    record: dict[str, Any] | RecordRef | None = None    # its manifest record (or where it is)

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

    def full_record(self) -> dict[str, Any] | None:
        """The whole manifest record (read from the manifest the first time it is asked for)."""
        if isinstance(self.record, RecordRef):
            self.record = self.record.load()
        return self.record

    @property
    def parts(self) -> dict[str, Any]:
        """The parts of the fingerprint (what ``item_parts`` made), as kept in the manifest."""
        return dict(zip(PART_NAMES, self.part_values))


PART_NAMES = tuple(item_parts(stage="", key="", params_json="", code="", input_digests=[], upstream=[], meta=None,
                              seed=0))


@dataclass
class Plan:
    """The planned items of ``stages`` by stage (in plan order) and by (stage, key); ``index``
    also holds the upstream items a piece of a streamed plan depends on (``plan.plan_pieces``)."""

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
        return dataset_fingerprint_of(self.config, ((pi.key, pi.fingerprint) for pi in self.items[self.last_stage]))


def dataset_fingerprint_of(config: Config, items: Iterable[tuple[str, str]]) -> str:
    """The dataset's fingerprint from the last stage's (key, fingerprint) pairs and ``config``'s shard settings."""
    s = config.shards
    return dataset_fingerprint(items, schema_version=schema_version(), samples_per_shard=s.samples_per_shard,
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


_INT, _STR = {int}, {str}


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
            kinds = set(map(type, v))
            if kinds == _INT:                  # most lists: timestamps, or sensor names (one C loop)
                return t(map(int_of, v, v))
            if kinds == _STR:
                return t(map(str_of, v, v))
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


def classify(pi: PlannedItem) -> tuple[str, str]:
    """(state, reason) of one item from its manifest record and its output on disk (the
    whole record is read only for an item that is not done: its error, or why it is stale)."""
    rec = pi.record
    if rec is None:
        return "new", "new"
    ref = isinstance(rec, RecordRef)
    status = rec.status if ref else rec["status"]
    if status == "failed":
        return "failed", f"failed before: {pi.full_record().get('error', '')}"
    if status == "skipped":
        return "skipped", f"skipped before: {pi.full_record().get('error', 'upstream failed')}"
    if (rec.fingerprint if ref else rec.get("fingerprint")) != pi.fingerprint:
        return "stale", "stale: " + why_changed(pi.full_record().get("parts"), pi.parts)
    try:
        size = pi.output.stat().st_size
    except FileNotFoundError:
        return "missing", "output missing"
    if size != (rec.bytes if ref else rec.get("bytes")):
        return "missing", "output size changed"
    return "done", "done"
