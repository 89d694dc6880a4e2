"""A cache of one stage's plan of one drive (``PLAN_PER_SEQUENCE`` stages): the items and
their fingerprints, so an unchanged drive is neither re-planned from its files nor
re-fingerprinted (issue 16: for Oxford-scale data both are minutes of client CPU).

The key is deliberately broad (a stale hit is a wrong plan; a miss only costs the plan): the
stage, its code hash, every stage's params and the files they name, the pose source, the
seed, the engine's fingerprint version, the drive's and its calibration's absolute and
portable paths, a signature of the files a plan can read (``drive_signature``) and the keys,
inputs and fingerprints of the upstream items the stage was given. The items' own input
files are checked on every hit: the entry keeps the hash of their content hashes (which
``FileHashCache`` knows by size and mtime), and any change is a miss. Entries are gzipped JSON
(never pickle), in columns: deps as indices into the upstream items given (so they come back
as those items' very keys), meta with tuples and non-string dict keys tagged, so items come
back exactly as planned; anything unreadable or malformed is a miss. Beside the entries,
``PoseChecks`` remembers the pose files already read whole and found sound.

Off with ``RSS_PLAN_CACHE=0`` (or ``Planner(plan_cache=False)``); ``rm -r <work>/.plancache``
forgets it all (only planning time is lost)."""

from __future__ import annotations

import gzip
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

from pipeline.stage_api import Item

VERSION = 2   # 2: items and fingerprints, columns, deps as upstream indices
ENV = "RSS_PLAN_CACHE"                 # "0": plan every stage from the drives' files
DIRNAME = ".plancache"
POSE_DIRS = ("gps", "vo", "gt", "sim")  # scanned one level: pose CSVs, the simulator's truths
_TUPLE, _DICT = "\u0000t", "\u0000d"   # tags: a tuple, a dict with keys that are not all str
_SCALARS = frozenset({str, int, float, bool, type(None)})


class Unstorable(Exception):
    """A value the cache cannot store exactly (such a piece is simply not cached)."""


def enabled(flag: bool | None = None) -> bool:
    """The cache is on unless ``flag`` is False or ``RSS_PLAN_CACHE=0``."""
    return flag if flag is not None else os.environ.get(ENV, "1").strip() not in ("0", "false", "no", "off")


def encode(v: Any) -> Any:
    """``v`` as plain JSON with tuples and non-str-key dicts tagged; Unstorable otherwise."""
    t = type(v)
    if t in _SCALARS:
        return v
    if t is list or t is tuple:
        out = v if set(map(type, v)) <= _SCALARS else [encode(x) for x in v]
        return {_TUPLE: list(out)} if t is tuple else list(out)
    if t is dict:
        if all(type(k) is str and not k.startswith("\u0000") for k in v):
            return {k: encode(x) for k, x in v.items()}
        return {_DICT: [[encode(k), encode(x)] for k, x in v.items()]}
    raise Unstorable(f"{t.__name__} value {v!r}")


def _decode_hook(d: dict) -> Any:
    if _TUPLE in d:
        if len(d) != 1 or type(d[_TUPLE]) is not list:
            raise ValueError("bad tuple tag")
        return tuple(d[_TUPLE])
    if _DICT in d:
        if len(d) != 1 or type(d[_DICT]) is not list:
            raise ValueError("bad dict tag")
        return {k: x for k, x in d[_DICT]}
    return d


def _entries(d: str, deep: bool = False) -> list[list]:
    """[relative path, 'f' | 'd', size (files), st_mtime_ns] of the entries of ``d`` (all of
    them below it when ``deep``); [] when it is missing. Symlinks are followed."""
    out: list[list] = []
    try:
        with os.scandir(d) as it:
            for e in it:
                try:
                    st = e.stat()
                except FileNotFoundError:
                    out.append([e.name, "broken", 0, 0])
                    continue
                is_dir = e.is_dir()
                out.append([e.name, "d" if is_dir else "f", 0 if is_dir else st.st_size, st.st_mtime_ns])
                if deep and is_dir:
                    out += [[f"{e.name}/{r[0]}", *r[1:]] for r in _entries(e.path, deep=True)]
    except (FileNotFoundError, NotADirectoryError):
        pass
    return sorted(out)


def drive_signature(seq: str | os.PathLike, calibration: str | os.PathLike) -> list:
    """What a plan can read of a drive without opening per-item files: every entry directly
    in the sequence dir (files: size and mtime; sensor dirs: their mtime, which changes when
    a frame is added or removed), one level into gps/, vo/, gt/, sim/ and into the dirs that
    hold nested sensor dirs (stereo/centre...), and every file of the calibration's
    extrinsics/ and models/ plus the files directly in it."""
    from pipeline.robotcar.sequence import KNOWN_SENSORS

    seq = str(seq)
    nested = sorted({s.split("/", 1)[0] for s in KNOWN_SENSORS if "/" in s})
    sig: dict[str, Any] = {"seq": _entries(seq)}
    for d in (*POSE_DIRS, *nested):
        sig[d] = _entries(os.path.join(seq, d))
    cal = str(calibration)
    sig["calibration"] = [r for r in _entries(cal) if r[1] == "f"]
    for d in ("extrinsics", "models"):
        sig[f"calibration/{d}"] = _entries(os.path.join(cal, d), deep=True)
    return sorted(sig.items())


def cache_key(parts: dict[str, Any]) -> str:
    """blake2b of the key's parts as canonical JSON (with the cache's format version)."""
    text = json.dumps({"version": VERSION, **parts}, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      default=str)
    return hashlib.blake2b(text.encode(), digest_size=16).hexdigest()


@dataclass
class CachedPiece:
    """One stage's plan of one drive: its items in plan order, each item's fingerprint parts
    (``items.PART_NAMES`` order) and fingerprint, and the hash of its items' input digests
    in order (``inputs_hash``)."""

    items: list[Item]
    part_values: list[tuple]
    fingerprints: list[str]
    inputs_hash: str


def inputs_hash(digests: Iterable[str]) -> str:
    """Hash of the content hashes of a piece's inputs, item after item (``CachedPiece.inputs_hash``)."""
    return hashlib.blake2b("\n".join(digests).encode(), digest_size=16).hexdigest()


_STR, _INT, _LIST = frozenset({str}), frozenset({int}), frozenset({list})


def _dep_codes(items: list[Item], upstream: dict[str, list[Item]]) -> tuple[list[str], list[list[int]]]:
    """(the upstream stages, each item's deps as ``stage index << 32 | item index`` into
    ``upstream``): deps are most of an entry as strings, and as indices they come back as the
    very (stage, key) tuples of the upstream items, shared, with no strings to parse."""
    names = sorted(upstream)
    where = {(u, it.key): (n << 32) | i for n, u in enumerate(names) for i, it in enumerate(upstream[u])}
    try:
        return names, [[where[d] for d in it.deps] for it in items]
    except (KeyError, TypeError):
        raise Unstorable("a dep is not an upstream item given to the plan") from None


def _column(values: list, keys: list[str]) -> list:
    """One fingerprint part over the items: ["same", v], ["keys"] (each item's key) or ["each", [v...]]."""
    if values == keys:
        return ["keys"]
    first = values[0] if values else None
    if all(v == first and type(v) is type(first) for v in values):
        return ["same", encode(first)]
    return ["each", encode(values)]


def _uncolumn(col: Any, n: int, keys: list[str]) -> list:
    if type(col) is not list or not col or col[0] not in ("same", "keys", "each"):
        raise ValueError("malformed part column")
    if col[0] == "keys":
        return keys
    if col[0] == "same":
        return [col[1]] * n
    if type(col[1]) is not list or len(col[1]) != n:
        raise ValueError("malformed part column")
    return col[1]


def _encode_piece(key: str, piece: CachedPiece, upstream: dict[str, list[Item]]) -> str:
    items = piece.items
    if any(type(it) is not Item or type(it.inputs) is not tuple or not set(map(type, it.inputs)) <= _STR
           or type(it.meta) is not dict for it in items):
        raise Unstorable("an item is not an Item with a tuple of input paths and a dict meta")
    names, deps = _dep_codes(items, upstream)
    keys = [it.key for it in items]
    width = len(piece.part_values[0]) if piece.part_values else 0
    parts = [_column([p[j] for p in piece.part_values], keys) for j in range(width)]
    return json.dumps({"version": VERSION, "key": key, "n": len(items), "inputs": piece.inputs_hash,
                       "upstream": names, "keys": keys, "paths": [list(it.inputs) for it in items], "deps": deps,
                       "meta": [encode(it.meta) for it in items], "parts": parts,
                       "fingerprints": list(piece.fingerprints)}, separators=(",", ":"), ensure_ascii=False)


def _decode_piece(raw: bytes, key: str, upstream: dict[str, list[Item]]) -> CachedPiece:
    """The piece of an entry's bytes; ValueError (or KeyError, TypeError) when it is not one."""
    doc = json.loads(raw, object_hook=_decode_hook) if b"\\u0000" in raw else json.loads(raw)
    if type(doc) is not dict or doc.get("version") != VERSION or doc.get("key") != key:
        raise ValueError("wrong header")
    n, keys, paths, deps, metas = doc["n"], doc["keys"], doc["paths"], doc["deps"], doc["meta"]
    fps, parts, names = doc["fingerprints"], doc["parts"], doc["upstream"]
    if not (type(n) is int and type(keys) is type(paths) is type(deps) is type(metas) is type(fps) is list
            and n == len(keys) == len(paths) == len(deps) == len(metas) == len(fps) and type(parts) is list
            and type(doc["inputs"]) is str and names == sorted(upstream)):
        raise ValueError("wrong item count or upstream")
    if n and not (set(map(type, keys)) <= _STR and set(map(type, fps)) <= _STR and set(map(type, paths)) <= _LIST
                  and set(map(type, deps)) <= _LIST and all(type(m) is dict for m in metas)):
        raise ValueError("malformed items")
    dep_of = {(u << 32) | i: (name, it.key) for u, name in enumerate(names) for i, it in enumerate(upstream[name])}
    items = []
    for k, ins, ds, meta in zip(keys, paths, deps, metas):
        if not set(map(type, ins)) <= _STR:
            raise ValueError("an input is not a path")
        items.append(Item(key=k, inputs=tuple(ins), deps=tuple(map(dep_of.__getitem__, ds)), meta=meta))
    columns = [_uncolumn(c, n, keys) for c in parts]
    return CachedPiece(items, list(zip(*columns)) if columns else [()] * n, fps, doc["inputs"])


class PlanCache:
    """``<work>/.plancache/<stage>--<drive>--<key>.json.gz`` (flat: nothing under it looks
    like a ``<work>/<drive>/<stage>/`` output dir): one entry per stage and drive (a new key
    replaces the drive's older entries)."""

    def __init__(self, work_dir: str | os.PathLike):
        self.root = Path(work_dir) / DIRNAME

    def path(self, stage: str, drive: str, key: str) -> Path:
        return self.root / f"{stage}--{drive}--{key}.json.gz"

    def load(self, stage: str, drive: str, key: str, upstream: dict[str, list[Item]]) -> CachedPiece | None:
        """The cached piece (its deps the (stage, key) of ``upstream``'s items, the very lists
        it was stored with), or None: missing, unreadable or malformed is a miss."""
        try:
            with gzip.open(self.path(stage, drive, key), "rb") as f:
                piece = _decode_piece(f.read(), key, upstream)
        except (OSError, EOFError, ValueError, TypeError, KeyError, IndexError, RecursionError):
            return None
        return piece

    def store(self, stage: str, drive: str, key: str, piece: CachedPiece, upstream: dict[str, list[Item]]) -> bool:
        """Write the entry atomically (tmp + rename) and drop the drive's other entries;
        False (nothing written) when the piece cannot be stored exactly or the write fails."""
        try:
            text = _encode_piece(key, piece, upstream)
        except Unstorable:
            return False
        path = self.path(stage, drive, key)
        tmp = path.with_name(f".tmp-{path.name}.{os.getpid()}")     # engine.tasks.clean_stale_tmp's prefix
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with gzip.open(tmp, "wt", encoding="utf-8", compresslevel=1) as f:
                f.write(text)
            os.replace(tmp, path)
        except OSError:
            tmp.unlink(missing_ok=True)
            return False
        prefix = f"{stage}--{drive}--"
        for old in path.parent.iterdir():
            name = old.name
            if (old != path and name.startswith(prefix) and name.endswith(".json.gz")
                    and len(name) == len(path.name) and name[len(prefix):-8].isalnum()):
                old.unlink(missing_ok=True)
        return True


def piece_parts(seq: Path, calibration: Path | None, portable: Any) -> dict[str, Any]:
    """The key's parts of one drive: the drive's and its calibration dir's paths (as the plan
    sees them, resolved, and portable: items hold absolute paths) and their files' signature."""
    cal = Path(calibration) if calibration is not None else Path(seq).parent
    return {"sequence": [str(seq), str(Path(seq).resolve()), portable(str(seq))],
            "calibration": [None if calibration is None else str(calibration), str(cal), str(cal.resolve()),
                            portable(str(cal))],
            "files": drive_signature(seq, cal)}


class PoseChecks:
    """The pose files already read whole and found sound (``plan.check_pose_files``), by the
    hash of their content and of the extrinsics their chain applies (the ``poses`` part of
    a fingerprint): ``<work>/.plancache/pose-checks.json``. A changed file has a new hash and
    is read again; an unreadable record is an empty one."""

    def __init__(self, work_dir: str | os.PathLike):
        self.path = Path(work_dir) / DIRNAME / "pose-checks.json"
        self._known: set[str] = set()
        self._dirty = False
        try:
            doc = json.loads(self.path.read_text())
            if type(doc) is list and all(type(x) is str for x in doc):
                self._known = set(doc)
        except (OSError, ValueError):
            pass

    def __contains__(self, mark: str) -> bool:
        return mark in self._known

    def add(self, mark: str) -> None:
        if mark not in self._known:
            self._known.add(mark)
            self._dirty = True

    def save(self) -> None:
        """Write the record atomically (a failed write only costs the next run a read)."""
        if not self._dirty:
            return
        tmp = self.path.with_name(f".tmp-{self.path.name}.{os.getpid()}")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(sorted(self._known)))
            os.replace(tmp, self.path)
            self._dirty = False
        except OSError:
            tmp.unlink(missing_ok=True)
