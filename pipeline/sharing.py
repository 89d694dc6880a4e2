"""Share datasets of shards across a team: push, pull, list, and reuse before recomputing.

Labelling a full drive is expensive; a teammate with the same config gets the shards in a
copy, not a recompute, and must be able to trust them. The shared location is a directory
(NFS, a mounted drive: a plain path or ``file://``) or any fsspec URL (``s3://``, ``gs://``...,
with the user's own fsspec backend installed); one code path through fsspec serves all.

Layout: ``<url>/<fingerprint>/`` holds the shards, ``index.parquet`` (schema 2) and
``manifest.json``. A dataset is visible iff its manifest.json exists, and the manifest is copied
last, after every shard and the index have arrived and matched their sha256: a push killed at any moment shows no dataset, and the next push resumes
(files already there with the right size and sha256 are skipped). Each file is copied to a
temporary name and moved into place. A pull lands in a temporary local folder, every checksum
and the schema are checked before any shard is used, and the folder is renamed into place.
A manifest read from the shared location is untrusted input (``shards.manifest_from_dict``).
The command lines (push, pull, datasets) are in pipeline/sharing_cli.py.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import fsspec
from fsspec.implementations.local import LocalFileSystem

from pipeline.errors import FormatError, PipelineError
from pipeline.shards import (
    MANIFEST, DatasetManifest, IndexEntry, ShardEntry, holding, install_directory, is_safe_component, open_dataset,
    parse_manifest_bytes, remove_leftovers, verify_dataset,
)

ListedFile = ShardEntry | IndexEntry

MAX_MANIFEST_BYTES = 64 << 20
_BLOCK = 4 << 20
_LOCAL = LocalFileSystem()


# --------------------------------------------------------------------------------------------
# Locations and file transfer

def open_location(url: str | os.PathLike) -> tuple[fsspec.AbstractFileSystem, str]:
    """(filesystem, root path) for a plain path, a file:// URL or any fsspec URL."""
    fs, root = fsspec.core.url_to_fs(os.fspath(url))
    return fs, (root.rstrip("/") or "/")


def _display(fs: fsspec.AbstractFileSystem, path: str) -> str:
    return path if isinstance(fs, LocalFileSystem) else fs.unstrip_protocol(path)


def file_sha256(fs: fsspec.AbstractFileSystem, path: str) -> str:
    """Hex sha256 of a file on any filesystem, streamed."""
    h = hashlib.sha256()
    with fs.open(path, "rb") as f:
        for block in iter(lambda: f.read(_BLOCK), b""):
            h.update(block)
    return h.hexdigest()


def copy_file(src_fs: fsspec.AbstractFileSystem, src: str, dst_fs: fsspec.AbstractFileSystem, dst: str,
              progress: Callable[[int], object] | None = None) -> None:
    """Stream one file between filesystems (the one place bytes move; tests patch it)."""
    with src_fs.open(src, "rb") as fin, dst_fs.open(dst, "wb") as fout:
        for block in iter(lambda: fin.read(_BLOCK), b""):
            fout.write(block)
            if progress is not None:
                progress(len(block))


def _matches(fs: fsspec.AbstractFileSystem, path: str, entry: ListedFile) -> bool:
    """True when ``path`` exists with the entry's size and sha256."""
    try:
        if fs.size(path) != entry.bytes:
            return False
    except (FileNotFoundError, OSError):
        return False
    return file_sha256(fs, path) == entry.sha256


def _transfer(src_fs, src: str, dst_fs, dst: str, entry: ListedFile, progress=None) -> bool:
    """Copy one listed file (a shard or the index) unless ``dst`` already matches; checked at
    the destination before it is moved to its final name. Returns True when bytes were copied."""
    if _matches(dst_fs, dst, entry):
        if progress is not None:
            progress(entry.bytes)
        return False
    try:
        info = src_fs.info(src)
    except FileNotFoundError:
        raise FormatError(_display(src_fs, src), "listed in the manifest but missing") from None
    if info.get("islink"):
        raise FormatError(_display(src_fs, src), "is a link; dataset files must be plain files")
    tmp = f"{dst}.partial-{uuid.uuid4().hex[:8]}"
    try:
        copy_file(src_fs, src, dst_fs, tmp, progress)
        size = dst_fs.size(tmp)
        if size != entry.bytes:
            raise FormatError(_display(src_fs, src), f"{size} bytes arrived, the manifest says {entry.bytes}")
        digest = file_sha256(dst_fs, tmp)
        if digest != entry.sha256:
            raise FormatError(_display(src_fs, src),
                              f"sha256 {digest[:12]}... differs from the manifest's {entry.sha256[:12]}... "
                              "(corrupt or tampered file; refused)")
        dst_fs.mv(tmp, dst)
    except BaseException:
        try:
            if dst_fs.exists(tmp):
                dst_fs.rm(tmp)
        except Exception:  # cleanup is best effort; the original error matters
            pass
        raise
    return True


def _put_bytes(fs, path: str, data: bytes) -> None:
    """Write small bytes atomically (tmp name, then move)."""
    tmp = f"{path}.partial-{uuid.uuid4().hex[:8]}"
    with fs.open(tmp, "wb") as f:
        f.write(data)
    fs.mv(tmp, path)


def _read_manifest(fs, path: str, root: Path) -> tuple[DatasetManifest, bytes]:
    """Read and validate a manifest from the shared location (size-capped, untrusted)."""
    with fs.open(path, "rb") as f:
        raw = f.read(MAX_MANIFEST_BYTES + 1)
    if len(raw) > MAX_MANIFEST_BYTES:
        raise FormatError(_display(fs, path), f"manifest is larger than {MAX_MANIFEST_BYTES} bytes")
    return parse_manifest_bytes(raw, root, source=_display(fs, path)), raw


def _bar(total: int, desc: str, progress: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="B", unit_scale=True, unit_divisor=1024, disable=not progress)


# --------------------------------------------------------------------------------------------
# Push, pull, reuse

@dataclass
class TransferReport:
    """What a push or pull did."""

    location: str
    fingerprint: str
    name: str
    copied: int          # files (shards and index) copied
    skipped: int         # files already there, matching
    bytes: int


def push(dataset_dir: str | os.PathLike, url: str, *, progress: bool = True) -> TransferReport:
    """Copy the dataset at ``dataset_dir`` to ``<url>/<fingerprint>/`` (resumable; the manifest
    last). The local dataset must pass ``verify`` first; a different dataset already published
    under the same fingerprint is never overwritten."""
    dataset_dir = Path(dataset_dir)
    problems = verify_dataset(dataset_dir, deep=True)
    if problems:
        raise FormatError(dataset_dir, "refusing to push a dataset that fails verify:\n  " + "\n  ".join(problems))
    manifest = open_dataset(dataset_dir)
    raw_manifest = (dataset_dir / MANIFEST).read_bytes()
    fs, root = open_location(url)
    rdir = f"{root}/{manifest.fingerprint}"
    rmanifest = f"{rdir}/{MANIFEST}"
    if fs.exists(rmanifest):
        remote, _ = _read_manifest(fs, rmanifest, dataset_dir)
        if _listing(remote) != _listing(manifest):
            raise PipelineError(f"{_display(fs, rdir)}: already holds a different dataset with fingerprint "
                                f"{manifest.fingerprint} (published {remote.created}); shards are immutable, "
                                "not overwriting")
    fs.makedirs(rdir, exist_ok=True)
    copied = skipped = 0
    with _bar(manifest.files_bytes, f"push {manifest.name}", progress) as bar:
        for entry in manifest.files:
            if _transfer(_LOCAL, str(entry.path), fs, f"{rdir}/{entry.file}", entry, bar.update):
                copied += 1
            else:
                skipped += 1
    # Every shard and the index are there and matched their checksums: now the dataset may appear.
    if not fs.exists(rmanifest):
        _put_bytes(fs, rmanifest, raw_manifest)
    return TransferReport(_display(fs, rdir), manifest.fingerprint, manifest.name, copied, skipped,
                          manifest.files_bytes)


def _listing(manifest: DatasetManifest) -> tuple[list[dict], dict | None]:
    """What makes two manifests the same dataset: their shard entries and index record."""
    return [e.to_dict() for e in manifest.entries], (manifest.index.to_dict() if manifest.index else None)


def find_remote(url: str, *, fingerprint: str | None = None, name: str | None = None) -> str | None:
    """The remote dataset folder for a fingerprint, or the newest one with ``name``; None if absent."""
    fs, root = open_location(url)
    if fingerprint is not None:
        if not is_safe_component(fingerprint):
            raise PipelineError(f"fingerprint {fingerprint!r} is not a plain folder name")
        rdir = f"{root}/{fingerprint}"
        return rdir if fs.exists(f"{rdir}/{MANIFEST}") else None
    best: tuple[str, str] | None = None
    for rdir, found in list_remote(url):
        if isinstance(found, DatasetManifest) and found.name == name:
            if best is None or found.created > best[0]:
                best = (found.created, rdir)
    return None if best is None else best[1]


def pull(url: str, *, fingerprint: str | None = None, name: str | None = None,
         shards_dir: str | os.PathLike | None = None, dest: str | os.PathLike | None = None,
         progress: bool = True) -> TransferReport:
    """Copy a dataset from the shared location into ``dest`` (default ``<shards_dir>/<name>``).

    Shards land in ``.<dest name>.pull-<fingerprint>`` beside ``dest`` (so an interrupted pull
    resumes), each checked against the manifest's size and sha256 as it arrives; the whole
    folder passes ``verify_dataset(deep=True)`` (every chunk decompressed) before it is renamed
    into place; a refused folder is deleted. Raises ``FormatError``
    naming the file for anything that does not match.
    """
    if (fingerprint is None) == (name is None):
        raise ValueError("pull needs exactly one of fingerprint or name")
    if dest is None and shards_dir is None:
        raise ValueError("pull needs dest or shards_dir")
    fs, root = open_location(url)
    rdir = find_remote(url, fingerprint=fingerprint, name=name)
    if rdir is None:
        what = f"fingerprint {fingerprint}" if fingerprint is not None else f"name {name!r}"
        raise PipelineError(f"{url}: no dataset with {what}")
    rmanifest = f"{rdir}/{MANIFEST}"
    manifest, raw = _read_manifest(fs, rmanifest, Path("."))
    if manifest.fingerprint != rdir.rsplit("/", 1)[-1]:
        raise FormatError(_display(fs, rmanifest),
                          f"fingerprint {manifest.fingerprint!r} differs from its folder {rdir.rsplit('/', 1)[-1]!r}")
    dest = Path(dest) if dest is not None else Path(shards_dir) / manifest.name
    dest = dest.absolute()
    if (dest / MANIFEST).is_file():
        try:
            local = open_dataset(dest)
        except FormatError:
            local = None
        if local is not None and local.fingerprint == manifest.fingerprint and not verify_dataset(dest, deep=True):
            return TransferReport(str(dest), manifest.fingerprint, manifest.name, 0, len(manifest.files),
                                  manifest.files_bytes)
    tmp = dest.with_name(f".{dest.name}.pull-{manifest.fingerprint}")
    # what killed writers and pulls of other fingerprints left (not the ones a live process holds);
    # this fingerprint's own folder stays: an interrupted pull resumes from it
    remove_leftovers(dest, pulls="all", keep=(tmp,))
    if tmp.is_symlink() or (tmp.exists() and not tmp.is_dir()):
        tmp.unlink()
    tmp.mkdir(parents=True, exist_ok=True)
    with holding(tmp):
        try:
            copied, skipped = _pull_into(fs, rdir, tmp, manifest, raw, progress)
        except FormatError:                       # refused: keep nothing of it
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        install_directory(tmp, dest)
    return TransferReport(str(dest), manifest.fingerprint, manifest.name, copied, skipped, manifest.files_bytes)


def _pull_into(fs, rdir: str, tmp: Path, manifest: DatasetManifest, raw: bytes, progress: bool) -> tuple[int, int]:
    """Copy (resume) the listed files into ``tmp`` and verify the whole folder deeply; returns
    (copied, skipped). FormatError for anything that does not match."""
    wanted = {e.file for e in manifest.files}
    for p in tmp.iterdir():  # leftovers of an earlier attempt that this manifest does not list
        if p.name not in wanted:
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
    copied = skipped = 0
    with _bar(manifest.files_bytes, f"pull {manifest.name}", progress) as bar:
        for entry in manifest.files:
            if _transfer(fs, f"{rdir}/{entry.file}", _LOCAL, str(tmp / entry.file), entry, bar.update):
                copied += 1
            else:
                skipped += 1
    _put_bytes(_LOCAL, str(tmp / MANIFEST), raw)
    problems = verify_dataset(tmp, deep=True)     # a chunk that does not decompress is refused too
    if problems:
        raise FormatError(_display(fs, rdir), "pulled dataset fails verify (nothing kept):\n  " + "\n  ".join(problems))
    return copied, skipped


def pull_if_available(url: str, fingerprint: str, dest: Path, *, progress: bool = True) -> bool:
    """Before recomputing: pull the dataset with ``fingerprint`` from ``url`` into the dataset
    folder ``dest``. True after a verified pull (or when ``dest`` already holds it verified);
    False when the shared location has none, or is unreachable (a warning line on stderr).
    A dataset there that fails its checksums or schema raises ``FormatError``."""
    if not url:
        return False
    try:
        found = find_remote(url, fingerprint=fingerprint)
    except PipelineError:
        raise
    except Exception as err:  # any backend's failure to reach the location means "compute locally"
        print(f"warning: shared location {url} is unreachable ({type(err).__name__}: {err}); computing locally",
              file=sys.stderr)
        return False
    if found is None:
        return False
    try:
        pull(url, fingerprint=fingerprint, dest=dest, progress=progress)
    except OSError as err:
        print(f"warning: pull from {url} failed midway ({err}); computing locally (a later pull resumes)",
              file=sys.stderr)
        return False
    return True


# --------------------------------------------------------------------------------------------
# Listing

def list_local(shards_dir: str | os.PathLike) -> list[tuple[str, DatasetManifest | FormatError]]:
    """(folder, manifest or the error reading it) for each dataset folder under ``shards_dir``."""
    shards_dir = Path(shards_dir)
    out: list[tuple[str, DatasetManifest | FormatError]] = []
    if not shards_dir.is_dir():
        return out
    for d in sorted(shards_dir.iterdir()):
        if d.is_dir() and not d.name.startswith(".") and (d / MANIFEST).exists():
            try:
                out.append((str(d), open_dataset(d)))
            except FormatError as err:
                out.append((str(d), err))
    return out


def list_remote(url: str) -> list[tuple[str, DatasetManifest | FormatError]]:
    """(remote folder, manifest or the error reading it) for each dataset at ``url``."""
    fs, root = open_location(url)
    out: list[tuple[str, DatasetManifest | FormatError]] = []
    for mpath in sorted(fs.glob(f"{root}/*/{MANIFEST}")):
        rdir = mpath.rsplit("/", 1)[0]
        try:
            manifest, _ = _read_manifest(fs, mpath, Path("."))
            out.append((rdir, manifest))
        except FormatError as err:
            out.append((rdir, err))
        except OSError as err:
            out.append((rdir, FormatError(_display(fs, mpath), f"unreadable: {err}")))
    return out
