"""``<sensor>.timestamps`` files: one line per frame, ``"<ts> <chunk>"`` (µs, int); only the
first column matters."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pipeline.errors import FormatError

from ._io import atomic_write_text, read_bytes


def read_timestamps(path: str | os.PathLike) -> np.ndarray:
    """The first column as int64, in file order. Blank lines are skipped; anything else that is
    not one or two integers raises FormatError naming the file and line."""
    text = read_bytes(path, "timestamps").decode("utf-8", errors="replace")
    out = []
    for n, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) > 2:
            raise FormatError(path, f"line {n}: expected '<timestamp> <chunk>', got {line.strip()!r}")
        try:
            ts = int(parts[0])
            if len(parts) == 2:
                int(parts[1])
        except ValueError:
            raise FormatError(path, f"line {n}: expected '<timestamp> <chunk>' integers, "
                                    f"got {line.strip()!r}") from None
        out.append(ts)
    return np.array(out, dtype=np.int64)


def write_timestamps(path: str | os.PathLike, timestamps: np.ndarray, chunk: int = 1) -> Path:
    """Write ``"<ts> <chunk>"`` lines (atomically)."""
    ts = np.asarray(timestamps).astype(np.int64).ravel()
    text = "".join(f"{int(t)} {int(chunk)}\n" for t in ts)
    return atomic_write_text(path, text)
