"""Checks before anything runs: one run per work dir (``work_lock``), output folders that
can be written, and room on the shards' disk for the dataset."""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import tempfile
from pathlib import Path

from pipeline.config import Config
from pipeline.engine.plan import Plan
from pipeline.errors import PipelineError


@contextlib.contextmanager
def work_lock(work: Path, what: str = "another run is using this work directory"):
    """One run at a time per work dir (a second would delete the first's temporary files)."""
    try:
        work.mkdir(parents=True, exist_ok=True)
        fh = open(work / ".lock", "w")
    except OSError as err:   # a file in the way, a read-only disk
        raise PipelineError(f"{work}: cannot use as a working directory: "
                            f"{err.strerror or err}{_in_the_way(work)}") from None
    try:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise PipelineError(f"{work}: {what} (.lock is held)") from None
        yield
    finally:
        fh.close()


def _in_the_way(path: Path) -> str:
    """' (<p> is a file)' for the first of ``path`` and its parents that exists and is no folder."""
    for p in [Path(path), *Path(path).parents]:
        if p.exists():
            return "" if p.is_dir() else f" ({p} is a file, not a directory)"
    return ""


def _where(config: Config, *key: str) -> str:
    """``<file>:<line>: <key>`` of a config key (``<file>: <key> (default)`` when not set)."""
    line = config.line_of(*key)
    dotted = ".".join(key)
    return f"{config.file_of(*key)}:{line}: {dotted}" if line else f"{config.path}: {dotted} (default)"


def check_output_dirs(config: Config) -> None:
    """Before anything runs: ``paths.work`` and ``paths.shards`` are (or can be made) folders
    this process can write into; otherwise a PipelineError naming the key, file and line."""
    for key, d in (("work", config.work_dir), ("shards", config.shards_dir)):
        try:
            d.mkdir(parents=True, exist_ok=True)
            fd, probe = tempfile.mkstemp(prefix=".write-probe-", dir=d)
            os.close(fd)
            os.unlink(probe)
        except OSError as err:
            raise PipelineError(f"{_where(config, 'paths', key)}: {d} is not writable: "
                                f"{err.strerror or err}{_in_the_way(d)}") from None


# The shards hold the stack outputs gzip-compressed: on the default drive 24 MB of shards for
# 77 MB of (uncompressed) .npz samples. Half is a safe bound; plus room for the index and manifest.
SHARDS_PER_SAMPLE_BYTE = 0.5
SHARDS_SPARE_BYTES = 16 << 20


def check_free_space(plan: Plan) -> None:
    """The shards' disk has room for the dataset, estimated from the last stage's outputs on
    disk (the missing ones counted at their median size; none yet: no estimate, checked again
    before writing). A PipelineError naming the folder, the free and the needed bytes."""
    space = FreeSpace(plan.config, plan.last_stage)
    space.add(plan.items[plan.last_stage])
    space.check()


class FreeSpace:
    """``check_free_space`` piece by piece of a streamed plan: ``add`` the last stage's items
    of each piece (their outputs are looked at once), ``check`` against what is known so far
    (a lower bound of the whole dataset's need, so a failing check is never premature)."""

    def __init__(self, config: Config, stage: str):
        self.config, self.stage = config, stage
        self.sizes: list[int] = []
        self.n = 0

    def add(self, items) -> None:
        for pi in items:
            self.n += 1
            try:
                self.sizes.append(pi.output.stat().st_size)
            except OSError:
                pass

    def check(self) -> None:
        sizes, n = self.sizes, self.n
        if not sizes:
            return
        sizes.sort()
        samples = sum(sizes) + sizes[len(sizes) // 2] * (n - len(sizes))
        need = int(samples * SHARDS_PER_SAMPLE_BYTE) + SHARDS_SPARE_BYTES
        shards_dir = self.config.shards_dir
        free = shutil.disk_usage(shards_dir).free
        if free < need:
            raise PipelineError(f"{shards_dir}: not enough free space for the dataset: {free / 1e6:.1f} MB free, "
                                f"about {need / 1e6:.1f} MB needed (estimated from {len(sizes)} of {n} "
                                f"{self.stage} outputs, {samples / 1e6:.1f} MB); free some space or "
                                f"set paths.shards elsewhere")
