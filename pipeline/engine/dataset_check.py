"""Is the dataset on disk really the one the plan wants? ``run`` and ``status`` ask this
before calling a dataset up to date: a matching fingerprint in manifest.json is not enough
when a shard was deleted, truncated or edited since.

Cheap check (always): every file the manifest lists (``shards[*]`` and ``index``) exists as a
regular file with the manifest's size. With ``hashes`` (``--verify``): also its sha256.
Works on the manifest as plain JSON, not through ``pipeline.shards.format.open_dataset``: the
engine takes any shards module (``run_pipeline(shards=...)``; the engine tests use a toy one),
so this checks only the contract's manifest fields (``fingerprint``, ``shards[*]`` / ``index``
with ``file``, ``bytes``, ``sha256``); ``verify`` checks the whole format.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.shards.format import MANIFEST, sha256_of


@dataclass(frozen=True)
class DatasetState:
    """What is at a dataset folder: the manifest's fingerprint (None: no readable manifest)
    and the problems of its listed files (checked only when the fingerprint is the wanted one)."""

    path: Path
    fingerprint: str | None
    problems: tuple[str, ...] = ()

    def up_to_date(self, fp: str) -> bool:
        return self.fingerprint == fp and not self.problems

    def describe(self, fp: str) -> str:
        """'up to date', 'missing', 'stale (has X)' or 'damaged: <first problem> (+n more)'."""
        if self.fingerprint is None:
            return "missing"
        if self.fingerprint != fp:
            return f"stale (has {self.fingerprint})"
        if not self.problems:
            return "up to date"
        more = f" (+{len(self.problems) - 1} more)" if len(self.problems) > 1 else ""
        return f"damaged: {self.problems[0]}{more}"


def listed_files(manifest: Any, source: Path) -> tuple[list[dict], list[str]]:
    """(entries with file / bytes / sha256, problems of the manifest itself)."""
    if not isinstance(manifest, dict) or not isinstance(manifest.get("shards"), list):
        return [], [f"{source}: no 'shards' list"]
    entries = list(manifest["shards"])
    if manifest.get("index") is not None:
        entries.append(manifest["index"])
    good, problems = [], []
    for e in entries:
        name = e.get("file") if isinstance(e, dict) else None
        if not isinstance(name, str) or not name or "/" in name or "\\" in name or name.startswith("."):
            problems.append(f"{source}: bad file entry {e!r}")
        elif not isinstance(e.get("bytes"), int) or not isinstance(e.get("sha256"), str):
            problems.append(f"{source}: entry for {name} lacks bytes or sha256")
        else:
            good.append(e)
    return good, problems


def file_problem(path: Path, entry: dict, hashes: bool) -> str | None:
    """Why one listed file does not match its entry (None: it does)."""
    try:
        st = path.lstat()
    except FileNotFoundError:
        return f"{path}: missing"
    if not path.is_file() or path.is_symlink():
        return f"{path}: not a regular file"
    if st.st_size != entry["bytes"]:
        return f"{path}: {st.st_size} bytes, the manifest says {entry['bytes']} (truncated or replaced)"
    if hashes and sha256_of(path) != entry["sha256"]:
        return f"{path}: sha256 differs from the manifest's (edited or corrupt)"
    return None


def check_dataset(dataset_dir: Path, want: str | None = None, *, hashes: bool = False) -> DatasetState:
    """The state of the dataset at ``dataset_dir``; its files are checked when its fingerprint
    is ``want`` (or always when ``want`` is None)."""
    dataset_dir = Path(dataset_dir)
    source = dataset_dir / MANIFEST
    try:
        manifest = json.loads(source.read_text(encoding="utf-8"))
        fp = manifest.get("fingerprint")
    except (OSError, ValueError, AttributeError):
        return DatasetState(dataset_dir, None)
    if not isinstance(fp, str):
        return DatasetState(dataset_dir, None)
    if want is not None and fp != want:
        return DatasetState(dataset_dir, fp)
    entries, problems = listed_files(manifest, source)
    for e in entries:
        found = file_problem(dataset_dir / e["file"], e, hashes)
        if found:
            problems.append(found)
    return DatasetState(dataset_dir, fp, tuple(problems))
