"""Fingerprints: what decides whether an item's output is still valid.

Per item (``item_fingerprint``), the hash of a canonical JSON of these parts, each itself a
hash (kept in the stage manifest so ``status``/``--dry-run`` can say *why* an item is stale):

- ``engine``:   FINGERPRINT_VERSION (bumped when this recipe changes)
- ``stage``:    the stage name, and ``key``: the item key
- ``params``:   the stage's validated ``Params`` as canonical JSON
- ``code``:     the source bytes of the stage module and of every module of this repo's
                packages (``pipeline.*``, ``model.*``, and the stage module's own top-level
                package) it imports, transitively (found by parsing ``import`` statements)
- ``inputs``:   the content hashes (blake2b) of ``item.inputs`` in order (paths do not enter,
                so a moved drive stays valid; ``meta`` usually carries the paths anyway)
- ``upstream``: ``(stage, key, fingerprint)`` of every ``item.deps`` entry, in order
- ``meta``:     ``item.meta`` as canonical JSON
- ``seed``:     the global seed
- ``calibration``: content hashes of the extrinsics and camera models (and LUTs) of the
                sensors the item uses (its key's sensor and the ones its meta names), see
                ``calibration.py``
- ``poses``:    content hash of the pose file of the item's ``meta["pose_source"]`` (and the
                extrinsics that chain applies); empty when the item names no pose source
- ``param_files``: content hashes of the files named by the stage's params (a checkpoint):
                a retrained model under the same name must not pass for the old one

Paths in ``params`` and ``meta`` enter in portable form (``portable_paths``): a sequence
directory becomes ``@seq/<name>``, a calibration directory ``@calib/<name>``, anything under
the config file's folder a path relative to it. So two teammates with the same drives and
config at different places on disk get the same fingerprints (and can share datasets).

Not included: other config sections (paths, shards, remote, train) and other stages' params
(those reach an item only through its upstream fingerprints).
"""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib.util
import json
import os
import stat
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Iterable, Iterator

from pipeline.errors import FormatError, PipelineError

FINGERPRINT_VERSION = 2  # 2: calibration, poses and param_files parts
REPO_PACKAGES = ("pipeline", "model")
_CHUNK = 1 << 20


def short_hash(data: bytes | str, size: int = 16) -> str:
    if isinstance(data, str):
        data = data.encode()
    return hashlib.blake2b(data, digest_size=size).hexdigest()


# what json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=True) builds per call
_CANONICAL = json.JSONEncoder(sort_keys=True, separators=(",", ":"), allow_nan=True)


def canonical_json(value: Any) -> str:
    """Sorted-key compact JSON; tuples become lists; anything else not JSON-able is an error."""
    try:
        return _CANONICAL.encode(value)
    except TypeError as err:
        raise PipelineError(f"value is not JSON-able for fingerprinting: {err}") from None


def file_digest(path: str | os.PathLike) -> str:
    """blake2b-256 of a file's content (hex)."""
    h = hashlib.blake2b(digest_size=32)
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


MISSING_INPUT = "missing"   # the digest of an item input that is not on disk


class FileHashCache:
    """Content hashes of input files, cached by (path, size, mtime_ns) in a JSON file so a
    re-run hashes only what changed."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._entries: dict[str, list] = {}
        self._dirty = False
        try:
            self._entries = json.loads(self.path.read_text())
            if not isinstance(self._entries, dict):
                self._entries = {}
        except (OSError, ValueError):
            self._entries = {}

    def digests(self, paths: Iterable[str], *, threads: int = 4, progress: bool = False,
                missing_ok: bool = False) -> dict[str, str]:
        """path -> content hash for every path; a missing file raises FormatError, or with
        ``missing_ok`` gets MISSING_INPUT (the item is planned and fails alone when it runs)."""
        out: dict[str, str] = {}
        todo: list[tuple[str, int, int]] = []
        for p in dict.fromkeys(paths):
            try:
                st = os.stat(p)
            except FileNotFoundError:
                if missing_ok:
                    out[p] = MISSING_INPUT
                    continue
                raise FormatError(p, "input file not found") from None
            if not stat.S_ISREG(st.st_mode):
                raise FormatError(p, "input is not a regular file (list files, not directories, in Item.inputs)")
            entry = self._entries.get(p)
            if entry and entry[0] == st.st_size and entry[1] == st.st_mtime_ns:
                out[p] = entry[2]
            else:
                todo.append((p, st.st_size, st.st_mtime_ns))
        if todo:
            bar = None
            if progress:
                from tqdm import tqdm
                bar = tqdm(total=len(todo), desc="hashing inputs", unit="file", leave=False)
            with ThreadPoolExecutor(max_workers=threads) as pool:
                for (p, size, mtime), digest in zip(todo, pool.map(lambda t: file_digest(t[0]), todo)):
                    out[p] = digest
                    self._entries[p] = [size, mtime, digest]
                    if bar is not None:
                        bar.update()
            if bar is not None:
                bar.close()
            self._dirty = True
        return out

    def save(self) -> None:
        if not self._dirty:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".tmp-{os.getpid()}-{self.path.name}")
        tmp.write_text(json.dumps(self._entries, separators=(",", ":")))
        os.replace(tmp, self.path)
        self._dirty = False


# --------------------------------------------------------------------------- code hashing
def _module_file(name: str) -> str | None:
    mod = sys.modules.get(name)
    origin = getattr(mod, "__file__", None) if mod is not None else None
    if origin is None:
        try:
            spec = importlib.util.find_spec(name)
        except (ImportError, ValueError, AttributeError):
            return None
        origin = spec.origin if spec is not None else None
    if origin is None or not origin.endswith(".py"):
        return None
    return origin


def _imported_names(source: str, module: str, is_package: bool) -> list[str]:
    """Fully-qualified names of the modules ``source`` imports (and ``from x import y`` as
    both ``x`` and ``x.y``, one of which is a module). Memoised on the source: the four
    stages' closures share most modules, and parsing them was half of planning."""
    return list(_imported_names_cached(source, module, is_package))


@functools.lru_cache(maxsize=1024)
def _imported_names_cached(source: str, module: str, is_package: bool) -> tuple[str, ...]:
    names: list[str] = []
    package = module if is_package else module.rpartition(".")[0]
    for node in _import_statements(ast.parse(source).body):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        else:
            base = node.module or ""
            if node.level:
                try:
                    base = importlib.util.resolve_name("." * node.level + base, package)
                except (ImportError, ValueError):
                    continue
            names.append(base)
            names += [f"{base}.{a.name}" for a in node.names if a.name != "*"]
    return tuple(names)


_BLOCKS = ("body", "orelse", "finalbody", "handlers", "cases")


def _import_statements(body: list[ast.stmt]) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import statement in ``body`` and the blocks nested in it (functions, classes,
    if/try/with/match...): the imports ``ast.walk`` finds, without visiting any expression (an
    import is always a statement; walking every node took 0.6 of the 1.0 s that the four
    stages' code hashes cost each command, now 0.3 s in all)."""
    todo = list(body)
    while todo:
        node = todo.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
            continue
        for field in _BLOCKS:
            todo += getattr(node, field, None) or ()


def module_closure(name: str, packages: tuple[str, ...] = REPO_PACKAGES) -> dict[str, str]:
    """module name -> file for ``name`` and every module of ``packages`` it imports, transitively."""
    packages = tuple(dict.fromkeys(packages + (name.split(".")[0],)))
    seen: dict[str, str] = {}
    stack = [name]
    while stack:
        mod = stack.pop()
        if mod in seen or mod.split(".")[0] not in packages:
            continue
        path = _module_file(mod)
        if path is None:
            continue
        seen[mod] = path
        source = Path(path).read_text(encoding="utf-8")
        stack += _imported_names(source, mod, path.endswith("__init__.py"))
    return seen


def code_hash(module_name: str) -> str:
    """Hash of the stage module's source and of the repo modules it imports (sorted by name)."""
    h = hashlib.blake2b(digest_size=16)
    for mod, path in sorted(module_closure(module_name).items()):
        h.update(mod.encode() + b"\x00")
        h.update(Path(path).read_bytes())
        h.update(b"\x00")
    return h.hexdigest()


# --------------------------------------------------------------------------- fingerprints
def portable_paths(value: Any, roots: list[tuple[str, str]]) -> Any:
    """``value`` with every string that is (or lies under) one of ``roots``' absolute paths
    rewritten to that root's token; ``roots`` = [(absolute path, token)], longest first wins."""
    return PortablePaths(roots)(value)


_SCALARS = frozenset({int, float, bool, type(None)})


class PortablePaths:
    """``portable_paths`` for one set of roots, prepared once: planning applies it to the meta
    of every item (accumulate's: hundreds of timestamps and LiDAR names each), so a value that
    cannot hold a path (a number, a string not starting with a separator when every root is
    absolute) is passed over without a call, and each path string is rewritten once."""

    def __init__(self, roots: list[tuple[str, str]]):
        ordered = sorted(roots, key=lambda r: len(r[0]), reverse=True)
        self._roots = [(prefix, prefix.rstrip(os.sep) + os.sep, token) for prefix, token in ordered]
        self._absolute = all(prefix.startswith(os.sep) for prefix, _ in ordered)
        self._done: dict[str, str] = {}

    def fix_str(self, v: str) -> str:
        if self._absolute and not v.startswith(os.sep):
            return v
        done = self._done.get(v)
        if done is not None and type(v) is str:
            return done
        out = v
        for prefix, under, token in self._roots:
            if v == prefix:
                out = token
                break
            if v.startswith(under):
                out = token + "/" + Path(v[len(under):]).as_posix()
                break
        if type(v) is str and len(self._done) < 100_000:
            self._done[v] = out
        return out

    def __call__(self, v: Any) -> Any:
        t = type(v)
        if t in _SCALARS:
            return v
        if t is str or isinstance(v, str):
            return self.fix_str(v)
        if isinstance(v, dict):
            return {k: self._one(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [self._one(x) for x in v] if not self._absolute else [
                x if type(x) in _SCALARS or (type(x) is str and not x.startswith(os.sep)) else self(x) for x in v]
        return v

    def _one(self, x: Any) -> Any:
        return x if type(x) in _SCALARS else self(x)


def item_parts(*, stage: str, key: str, params_json: str, code: str, input_digests: list[str],
               upstream: list[tuple[str, str, str]], meta: Any, seed: int, calibration: str = "",
               poses: str = "", param_files: str = "", meta_json: str | None = None) -> dict[str, Any]:
    """The parts of an item's fingerprint (see the module docstring); ``meta_json``: the
    canonical JSON of ``meta`` when the caller has it already."""
    return {
        "engine": FINGERPRINT_VERSION,
        "stage": stage,
        "key": key,
        "params": short_hash(params_json),
        "code": code,
        "inputs": short_hash(canonical_json(input_digests)),
        "upstream": short_hash(canonical_json([list(u) for u in upstream])),
        "meta": short_hash(canonical_json(meta) if meta_json is None else meta_json),
        "seed": int(seed),
        "calibration": calibration,
        "poses": poses,
        "param_files": param_files,
    }


def fingerprint_of(parts: dict[str, Any]) -> str:
    return short_hash(canonical_json(parts))


def dataset_fingerprint(items: Iterable[tuple[str, str]], *, schema_version: int,
                        samples_per_shard: int, compression: str, compression_level: int) -> str:
    """Hash of the shard schema version, the shard settings and the sorted (key, fingerprint)
    of the last stage's items: equal fingerprints mean equal datasets."""
    return short_hash(canonical_json({
        "schema_version": int(schema_version),
        "shards": {"samples_per_shard": samples_per_shard, "compression": compression,
                   "compression_level": compression_level},
        "items": sorted([k, f] for k, f in items),
    }))


PART_REASONS = {
    "params": "params changed", "code": "code changed", "inputs": "inputs changed",
    "upstream": "upstream changed", "meta": "meta changed", "seed": "seed changed",
    "engine": "engine version changed", "calibration": "calibration changed", "poses": "poses changed",
    "param_files": "a file named in params changed",
}


def why_changed(old: dict[str, Any] | None, new: dict[str, Any]) -> str:
    """'params changed, code changed' from two parts dicts."""
    if not old:
        return "fingerprint changed"
    # a part the old recipe did not have is no news: "engine version changed" says it
    diff = [PART_REASONS[k] for k in PART_REASONS if k in old and old.get(k) != new.get(k)]
    return ", ".join(diff) or "fingerprint changed"
