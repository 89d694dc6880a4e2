"""Folders written whole or not at all: a writer works in a temporary sibling folder it holds
(``holding``), renames it into place (``install_directory``), and what killed writers left
behind is removed by the next one (``remove_leftovers``). Used by the shard writer and by pulls.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import uuid
from pathlib import Path
from typing import Iterable, Iterator

from pipeline.errors import PipelineError


def fsync_dir(path: Path) -> None:
    """Flush a folder's entries (renames into it) to disk, where the platform allows."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def holding(folder: Path) -> Iterator[Path]:
    """Hold an exclusive flock on ``folder`` (a temporary folder this process works in) while
    the block runs, so ``remove_leftovers`` in another process knows it is live. The lock goes
    with the process: a killed writer's folder is free to remove."""
    fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise PipelineError(f"{folder}: another process is writing here") from None
        yield folder
    finally:
        os.close(fd)


def remove_leftovers(dataset_dir: str | os.PathLike, *, pulls: str | Iterable[str] = (),
                     keep: Iterable[Path] = ()) -> list[Path]:
    """Remove what killed or refused writers of dataset folder ``dataset_dir`` left beside it:
    ``.<name>.tmp-*`` (write_dataset) always, ``.<name>.pull-<fp>`` for the fingerprints in
    ``pulls`` ("all": every one) - but only folders no live process holds (``holding``), and
    never those in ``keep``. Returns the removed paths."""
    dataset_dir = Path(dataset_dir)
    parent, name = dataset_dir.parent, dataset_dir.name
    keep = {Path(k).absolute() for k in keep}
    removed: list[Path] = []
    if not parent.is_dir():
        return removed
    prefix = f".{name}."
    for entry in os.scandir(parent):
        if not entry.name.startswith(prefix):
            continue
        rest = entry.name[len(prefix):]
        if rest.startswith("tmp-"):
            pass
        elif rest.startswith("pull-"):
            if pulls != "all" and rest[len("pull-"):] not in set(pulls):
                continue
        else:
            continue
        path = Path(entry.path)
        if path.absolute() in keep:
            continue
        if entry.is_symlink() or not entry.is_dir():
            path.unlink(missing_ok=True)
            removed.append(path)
            continue
        try:
            with holding(path):
                shutil.rmtree(path, ignore_errors=True)
        except PipelineError:          # a live writer or puller: leave it alone
            continue
        except FileNotFoundError:
            continue
        removed.append(path)
    return removed


def install_directory(tmp: Path, dest: Path) -> None:
    """Move the finished folder ``tmp`` to ``dest`` by rename; an existing ``dest`` is renamed
    away first and deleted after, so ``dest`` is never a mix of old and new files."""
    tmp, dest = Path(tmp), Path(dest)
    old = None
    if dest.exists() or dest.is_symlink():
        old = dest.with_name(f".{dest.name}.old-{uuid.uuid4().hex[:8]}")
        os.rename(dest, old)
    try:
        os.rename(tmp, dest)
    except BaseException:
        if old is not None:
            os.rename(old, dest)
        raise
    fsync_dir(dest.parent)
    if old is not None:
        if old.is_dir() and not old.is_symlink():
            shutil.rmtree(old, ignore_errors=True)
        else:
            old.unlink(missing_ok=True)
