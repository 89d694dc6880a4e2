"""Per-stage manifest: ``<work>/<stage>.manifest.jsonl``, one JSON record a line, appended by
the client process only (one writer), last record per key wins, compacted (tmp + rename) at
the end of a run. A torn last line (a run killed mid-write) is ignored on load.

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

import json
import os
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable

STATUSES = ("done", "failed", "skipped")


def manifest_path(work: Path, stage: str) -> Path:
    return Path(work) / f"{stage}.manifest.jsonl"


def utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


class StageManifest:
    """Read, append and compact one stage's manifest."""

    def __init__(self, work: Path, stage: str):
        self.path = manifest_path(work, stage)
        self.stage = stage
        self._fh = None

    def load(self) -> dict[str, dict[str, Any]]:
        """key -> last record for that key."""
        records: dict[str, dict[str, Any]] = {}
        try:
            with open(self.path, encoding="utf-8") as f:
                for line in f:
                    try:
                        rec = json.loads(line)
                    except ValueError:
                        continue  # a torn line from a killed run
                    if isinstance(rec, dict) and isinstance(rec.get("key"), str) and rec.get("status") in STATUSES:
                        records[rec["key"]] = rec
        except FileNotFoundError:
            pass
        return records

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
        """Rewrite with one record per key (sorted), keeping only ``keep`` keys when given."""
        self.close()
        records = self.load()
        if keep is not None:
            keep = set(keep)
            records = {k: v for k, v in records.items() if k in keep}
        if not records and not self.path.exists():
            return
        tmp = self.path.with_name(f".tmp-{os.getpid()}-{self.path.name}")
        with open(tmp, "w", encoding="utf-8") as f:
            for key in sorted(records):
                f.write(json.dumps(records[key], separators=(",", ":"), default=str) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
