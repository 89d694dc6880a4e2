"""Per-stage manifest: ``<work>/<stage>.manifest.jsonl``, one JSON record a line, appended by
the client process only (one writer), last record per key wins. A torn last line (a run
killed mid-write) is ignored on load.

Beside it, ``<stage>.manifest.index.npz`` (written when a run ends, ``compact``): per key,
sorted, the last record's status, fingerprint, output bytes and line offset, for the file's
first ``size`` bytes. Planning reads the index (numpy arrays, no JSON) and parses only the
lines after ``size`` (what runs appended since) and the lines of items that are not done
(their error, or the parts that say why they are stale): in time proportional to what
changed, not to the manifest's millions of rows (``entries``). The file itself is rewritten
only when more than half its lines are superseded. The index is checked against the file's
size and its first and last bytes before ``size``; one that does not match is ignored.

Record fields::

    key          item key
    stage        stage name
    status       "done" | "failed" | "skipped" (an upstream item failed)
    fingerprint  the item's fingerprint when it ran
    parts        the fingerprint's parts (see fingerprint.py), to tell why an item is stale
    output       output path relative to <work> (done only)
    blake2b      blake2b-256 hex of the output (done only)
    bytes        output size in bytes (done only)
    error        one line: what failed and the input file (failed / skipped)
    traceback    the worker's traceback (failed)
    duration_s   seconds ``run`` took
    info         the dict ``run`` returned
    time         ISO-8601 UTC time the client recorded it
"""

from __future__ import annotations

import hashlib
import json
import os
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

STATUSES = ("done", "failed", "skipped")
INDEX_SUFFIX = ".index.npz"
_CHECK_BYTES = 4096
REWRITE_BELOW = 64 << 20      # a manifest smaller than this is rewritten whenever lines are superseded


def manifest_path(work: Path, stage: str) -> Path:
    return Path(work) / f"{stage}.manifest.jsonl"


def utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _valid(rec: Any) -> bool:
    return isinstance(rec, dict) and isinstance(rec.get("key"), str) and rec.get("status") in STATUSES


class RecordRef:
    """One key's last record, compactly: its status, fingerprint and bytes, and where its line
    is (``load`` parses it: only for items whose error or parts are wanted)."""

    __slots__ = ("key", "status", "fingerprint", "bytes", "path", "offset")

    def __init__(self, key: str, status: str, fingerprint: Any, nbytes: Any, path: Path, offset: int):
        self.key, self.status, self.fingerprint, self.bytes = key, status, fingerprint, nbytes
        self.path, self.offset = path, offset

    def load(self) -> dict[str, Any]:
        """The whole record (a manifest rewritten since: looked up again, by key)."""
        with open(self.path, "rb") as f:
            f.seek(self.offset)
            line = f.readline()
        try:
            rec = json.loads(line)
        except ValueError:
            rec = None
        if _valid(rec) and rec["key"] == self.key:
            return rec
        found = StageManifest(self.path.parent, self.path.name.removesuffix(".manifest.jsonl")).load()
        return found.get(self.key, {"key": self.key, "status": self.status})


class Entries:
    """The last record of every key of a manifest as ``RecordRef``s, from the index and the
    lines after it (``lines_parsed`` counts the lines this parsed)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.keys = np.zeros(0, "S1")
        self.cols: dict[str, np.ndarray] = {}
        self.tail: dict[str, RecordRef] = {}
        self.lines = 0               # lines in the file (index's and parsed)
        self.lines_parsed = 0
        start = self._read_index()
        for offset, line in _lines(self.path, start):
            self.lines += 1
            self.lines_parsed += 1
            try:
                rec = json.loads(line)
            except ValueError:
                continue                  # a torn line from a killed run
            if _valid(rec):
                self.tail[rec["key"]] = RecordRef(rec["key"], rec["status"], rec.get("fingerprint"),
                                                  rec.get("bytes"), self.path, offset)

    def _read_index(self) -> int:
        """Load the index if it matches the file; the offset where the unindexed lines start."""
        try:
            with np.load(_index_path(self.path)) as z:
                size, check = int(z["size"]), bytes(z["check"])
                if _check(self.path, size) != check:
                    return 0
                self.keys = z["keys"]
                self.cols = {k: z[k] for k in ("status", "fingerprint", "bytes", "offset")}
                self.lines = int(z["lines"])
                return size
        except (OSError, KeyError, ValueError):
            return 0

    def get_many(self, keys: list[str]) -> list[RecordRef | None]:
        """The ``RecordRef`` of each key (None: no record)."""
        out: list[RecordRef | None] = [self.tail.get(k) for k in keys]
        if not len(self.keys):
            return out
        want = np.array([k.encode() for k in keys]) if keys else np.zeros(0, "S1")   # its own width:
        rows = np.minimum(np.searchsorted(self.keys, want), len(self.keys) - 1)
        hit = self.keys[rows] == want
        st, fp, nb, off = (self.cols[k] for k in ("status", "fingerprint", "bytes", "offset"))
        for i in np.nonzero(hit)[0]:
            if out[i] is None:
                r = rows[i]
                out[i] = RecordRef(keys[i], STATUSES[st[r]], fp[r].decode(), None if nb[r] < 0 else int(nb[r]),
                                   self.path, int(off[r]))
        return out

    def columns(self) -> dict[str, np.ndarray]:
        """Every key's last record as index columns (keys, status, fingerprint, bytes, offset):
        the index rows no parsed line supersedes, then the parsed ones; in numpy, so a manifest
        of millions of rows is merged without an object per row."""
        tail = list(self.tail.values())
        new = _columns(tail)
        if not len(self.keys):
            return new
        live = ~np.isin(self.keys, new["keys"]) if tail else np.ones(len(self.keys), bool)
        old = {"keys": self.keys[live], **{k: v[live] for k, v in self.cols.items()}}
        return {k: np.concatenate([old[k], new[k]]) for k in old}


def _columns(refs: list[RecordRef]) -> dict[str, np.ndarray]:
    """``RecordRef``s as index columns."""
    def strings(values: list[str]) -> np.ndarray:
        return np.array([v.encode() for v in values], dtype="S") if values else np.zeros(0, "S1")

    return {"keys": strings([r.key for r in refs]),
            "status": np.array([STATUSES.index(r.status) for r in refs], np.uint8),
            "fingerprint": strings([str(r.fingerprint or "") for r in refs]),
            "bytes": np.array([r.bytes if isinstance(r.bytes, int) else -1 for r in refs], np.int64),
            "offset": np.array([r.offset for r in refs], np.int64)}


def _index_path(path: Path) -> Path:
    """``<stage>.manifest.index.npz`` beside ``<stage>.manifest.jsonl``."""
    return path.with_name(path.name.removesuffix(".jsonl") + INDEX_SUFFIX)


def _check(path: Path, size: int) -> bytes:
    """Size, first and last bytes of the file's first ``size`` bytes (b"" when shorter)."""
    try:
        with open(path, "rb") as f:
            head = f.read(min(size, _CHECK_BYTES))
            f.seek(max(0, size - _CHECK_BYTES))
            tail = f.read(min(size, _CHECK_BYTES))
            if f.seek(0, os.SEEK_END) < size:
                return b""
    except OSError:
        return b""
    return hashlib.blake2b(str(size).encode() + b"\0" + head + b"\0" + tail, digest_size=16).digest()


def _lines(path: Path, start: int = 0) -> Iterator[tuple[int, bytes]]:
    """(offset, line) of the file's lines from ``start`` on."""
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        return
    with f:
        f.seek(start)
        offset = start
        for line in f:
            yield offset, line
            offset += len(line)


class StageManifest:
    """Read, append and compact one stage's manifest."""

    def __init__(self, work: Path, stage: str):
        self.path = manifest_path(work, stage)
        self.stage = stage
        self._fh = None

    def load(self) -> dict[str, dict[str, Any]]:
        """key -> last record for that key (every line parsed: small manifests, tests)."""
        records: dict[str, dict[str, Any]] = {}
        for _, line in _lines(self.path):
            try:
                rec = json.loads(line)
            except ValueError:
                continue  # a torn line from a killed run
            if _valid(rec):
                records[rec["key"]] = rec
        return records

    def entries(self) -> Entries:
        """The last record per key, compactly, reading only what the index does not cover."""
        return Entries(self.path)

    def append(self, record: dict[str, Any]) -> None:
        """Append one record and flush it to the OS (a crash loses at most this line)."""
        if self._fh is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path, "a+", encoding="utf-8")
            if self._fh.tell() > 0:  # a torn last line from a killed run: start on a fresh line
                self._fh.seek(self._fh.tell() - 1)
                last = self._fh.read(1)
                self._fh.seek(0, os.SEEK_END)
                if last != "\n":
                    self._fh.write("\n")
        self._fh.write(json.dumps(record, separators=(",", ":"), default=str) + "\n")
        self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def compact(self, keep: Iterable[str] | None = None) -> None:
        """Index the last record per key (keeping only ``keep`` keys when given). The file is
        rewritten (one line per key, sorted) where ``keep`` drops keys, or lines are superseded
        or torn and either the file is small or they are a quarter of it: a big manifest is
        not rewritten for a few re-run items. Memory: the index's columns, not the records."""
        self.close()
        if not self.path.exists():
            return
        entries = Entries(self.path)
        cols = entries.columns()
        if keep is not None:
            wanted = np.isin(cols["keys"], np.array([k.encode() for k in keep] or [b""]))
            cols = {k: v[wanted] for k, v in cols.items()}
        order = np.argsort(cols["keys"], kind="stable")
        cols = {k: v[order] for k, v in cols.items()}
        n = len(cols["keys"])
        dead, lines = entries.lines - n, entries.lines
        if keep is not None or dead > 0 and (self.path.stat().st_size < REWRITE_BELOW or 4 * dead > lines):
            cols["offset"], lines = self._rewrite(cols["offset"]), n
        self._write_index(cols, lines)

    def _rewrite(self, offsets: np.ndarray) -> np.ndarray:
        """The file with only the lines at ``offsets`` (in that order); their new offsets."""
        tmp = self.path.with_name(f".tmp-{os.getpid()}-{self.path.name}")
        out, at = np.zeros(len(offsets), np.int64), 0
        with open(self.path, "rb") as src, open(tmp, "wb") as dst:
            for i, offset in enumerate(offsets.tolist()):
                src.seek(offset)
                line = src.readline()
                line = line if line.endswith(b"\n") else line + b"\n"
                dst.write(line)
                out[i] = at
                at += len(line)
            dst.flush()
            os.fsync(dst.fileno())
        os.replace(tmp, self.path)
        return out

    def _write_index(self, cols: dict[str, np.ndarray], lines: int) -> None:
        size = self.path.stat().st_size
        index = _index_path(self.path)
        tmp = index.with_name(f".tmp-{os.getpid()}-{index.name}")
        with open(tmp, "wb") as f:
            np.savez(f, size=np.int64(size), check=np.frombuffer(_check(self.path, size), np.uint8),
                     lines=np.int64(lines), **cols)
        os.replace(tmp, index)
